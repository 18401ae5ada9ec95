"""``mjca sweep``: many simulated sessions at once, on a Dask cluster (``mjca.batch``)."""

from __future__ import annotations

import os
from pathlib import Path

import click

from ._errors import ProcessingFailure
from ._progress import Progress, quiet_option

_SWEEP_HELP = """Run every SCENARIO under every combination of settings, in parallel.

Each run is a task: the scenario simulated in closed loop (as mjca simulate), its recording
filtered (as mjca filter) and evaluated (as mjca evaluate). The results have one row per run:
run, scenario, the settings (columns named as given in --set), every mjca evaluate figure
(nested ones flattened with dots: time_in_state_s.avoid), filter.frames,
filter.min_distance_m, replay_difference_m, elapsed_s, and error (empty unless the run failed:
a failing run is a row with its error, the others go on). Beside the results, a PNG (same
stem): the worst-case clearance against each swept parameter, one line per scenario.

--set NAME=V1,V2,... sweeps a [pipeline] or [control] parameter (any field --config takes);
prefix it (control.rho) to set one table only; a bare name that both have (rho) sets both, as
mjca filter --rho does. Vectors go in brackets: --set crop_lower=[-1,-1,0.03],[-1,-1,0.05].
Bools are true/false, words are written bare (force_mode=all,nearest), none is the robot's own.

Where the work runs: by default a Dask LocalCluster on this machine with --workers processes
(one per core); --scheduler ADDRESS sends the same tasks to a running Dask cluster instead
(dask scheduler, then dask worker ADDRESS on each machine, with mjca installed; --keep must
then be a folder every worker can write). Ctrl-C cancels the runs not finished and writes the
finished ones (exit 130). The per-run MCAPs are deleted unless --keep DIR.

\b
Examples:
  mjca sweep exp1 exp2 --set rho=0.25,0.3,0.35            # -> sweep.csv, sweep.png
  mjca sweep exp1 --set rho=0.25,0.3 --set voxel_size=0.02,0.03 -o tune.parquet
  mjca sweep my_scene.toml --set control.joint_damping=20,30,40 --keep runs/
  mjca sweep exp1 --set crop_lower=[-1,-1,0.03],[-1,-1,0.06] --workers 2
  mjca sweep exp1 --set rho=0.2,0.3 --scheduler tcp://sched-host:8786
"""


def workers_option(default, text: str):
    return click.option("--workers", type=click.IntRange(min=1), default=default, show_default=default is not None,
                        help=text)


@click.command("sweep", help=_SWEEP_HELP)
@click.argument("scenarios", nargs=-1, required=True)
@click.option("--set", "sets", multiple=True, metavar="NAME=V1,V2,...",
              help="A parameter and its values (repeat for several: every combination runs).")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=Path("sweep.csv"),
              help="Results: .csv or .parquet (a summary PNG is written beside it).")
@click.option("--keep", "keep_dir", type=click.Path(path_type=Path), default=None,
              help="Keep each run's MCAPs (<run>-<scenario>.mcap, .mjca.mcap) in this folder.  [default: deleted]")
@workers_option(os.cpu_count() or 1, "Worker processes of the local cluster (one per core).")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Run on the Dask cluster at this scheduler address instead (tcp://HOST:PORT).")
@click.option("--config", type=click.Path(path_type=Path), default=None,
              help="TOML of [pipeline] and [control] parameters for every run (as for mjca simulate).")
@quiet_option
def sweep_command(scenarios, sets, output, keep_dir, workers, scheduler, config, quiet):
    from mjca.batch import (SweepResult, check_results_path, parse_setting, run_sweep, sweep_tasks,
                            temporary_runs_dir, write_figure, write_results)

    settings = [parse_setting(s) for s in sets]  # an InputError: exit 2 (main's handler)
    output = check_results_path(output)
    figure = output.with_suffix(".png")
    folder, clean = temporary_runs_dir(keep_dir)
    result = SweepResult()
    try:
        tasks = sweep_tasks(scenarios, settings, config=config, out_dir=folder, keep=keep_dir is not None)
        with Progress("runs", quiet=quiet) as shown:
            shown.stage(f"sweep ({len(tasks)} runs)", len(tasks))
            try:
                run_sweep(tasks, workers=workers, scheduler=scheduler, result=result,
                          progress=lambda done, total, row: shown.update(done, total))
            except KeyboardInterrupt:
                if result.rows:
                    write_results(result.rows, output)
                shown.close()
                click.echo(f"\ninterrupted: {len(result.rows)} of {len(tasks)} runs finished"
                           + (f", kept in {output}" if result.rows else ", nothing written"), err=True)
                raise SystemExit(130) from None
    finally:
        clean()
    write_results(result.rows, output)
    write_figure(result.rows, [s.name for s in settings], figure)
    click.echo(f"{output}: {len(result.rows)} runs on {result.workers} worker(s), {result.failed} failed; "
               f"summary figure {figure}" + (f"; run files in {keep_dir}" if keep_dir is not None else ""))
    for row in result.rows:
        if row.get("error"):
            click.echo(f"warning: run {row['run']} ({row['scenario']}) failed: {row['error']}", err=True)
    if result.rows and result.failed == len(result.rows):
        raise ProcessingFailure(f"every run failed (first: {result.rows[0]['error']}); the errors are in {output}")
