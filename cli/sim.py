"""``mjca simulate`` and ``mjca demo``: closed-loop simulated Kinect sessions."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import click

from ._errors import failure
from ._interrupt import StopRequest, exit_if_interrupt
from ._live import live_address, live_options, live_server
from ._progress import Progress, quiet_option
from .recordings import load_payloads, parameter_options, payload_option

from mjca.sim._bundled import bundled_scenarios

_SIMULATE_HELP = """Simulate SCENARIO in closed loop and record it to an MCAP file.

SCENARIO is a bundled name ({names}) or the path of a scenario TOML file. The robot (with
any --payload it carries), a depth camera (Kinect V2 by default, the scenario's [camera] sensor
otherwise; rendered with noise), the pipeline and the controller run
together: control at 500 Hz, camera at 30 Hz, each frame seen one camera period after it was
taken. The recording holds the inputs as a real capture would (16UC1 depth, CameraInfo,
JointState, /tf_static), mjca's outputs (/mjca/...) and the ground truth (/sim/obstacles,
/sim/clearance), so that `mjca filter`, `replay` and `evaluate` take it like a real session.

Parameters: the defaults, then the scenario's own [pipeline] and [control] tables, then
--config FILE.toml (as for mjca filter), then the options below, each winning over the one
before.

\b
Examples:
  mjca simulate exp1                 # -> ./exp1.mcap
  mjca simulate my_scene.toml -o runs/scene.mcap
  mjca simulate exp2 --config params.toml --rho 0.35
  mjca simulate exp1 --live          # watch it in Foxglove (ws://127.0.0.1:8765) as it runs
  mjca evaluate exp1.mcap --json

With --live the session is also served to Foxglove as it is made, paced to real time (--speed;
pacing only ever waits: a simulation ahead of real time is held back to it, one behind goes
out as it is made); the file is written all the same.

With --oracle the controller is given the obstacles' true surfaces at once instead of the
camera's view (the image is still rendered and recorded): what perfect perception reaches.

With --duration only the scenario's first SECONDS are simulated (a quick look at a long
scenario); the recording is the full run's up to there.
"""


@click.command("simulate", help=_SIMULATE_HELP.format(names=", ".join(bundled_scenarios())))
@click.argument("scenario")
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None, show_default=False,
              help="Output MCAP.  [default: <scenario name>.mcap in the current folder]")
@payload_option
@click.option("--duration", type=float, default=None, metavar="SECONDS", show_default=False,
              help="Simulate only the scenario's first SECONDS (> 0, at most its duration).  "
                   "[default: the scenario's own]")
@click.option("--oracle", is_flag=True, default=False, show_default=True,
              help="Perceive the obstacles' true surfaces (every side, no occlusion, noise or self-filter), "
                   "each frame used at once (no latency): whether the scenario is fair.")
@parameter_options
@live_options(speed=1.0)
@quiet_option
def simulate_command(scenario: str, output: Path | None, payload_files: tuple[Path, ...], duration: float | None,
                     oracle: bool, config: Path | None, control_rate: float | None, live: str | None, speed: float,
                     live_wait: float, quiet: bool, **pipeline) -> None:
    from mjca.sim._frames import frames_process
    from mjca.sim.scenario import load_scenario, with_parameters

    # an InputError (the scenario, --config or an option): exit 2 (main's handler)
    spec = with_parameters(load_scenario(scenario), config, pipeline, {"control_rate": control_rate})
    if payload_files:
        spec = dataclasses.replace(spec, payloads=tuple(spec.payloads) + load_payloads(payload_files))
    if duration is not None:
        if not (math.isfinite(duration) and 0 < duration <= spec.duration):
            raise click.BadParameter(f"{duration!r}: must be > 0 and at most {spec.name}'s own {spec.duration:g} s",
                                     param_hint="--duration")
        spec = dataclasses.replace(spec, duration=duration)
    # the frames process (where simulate would start one) started before the simulator's own
    # imports, so that its set-up runs beside them (about 1 s less of the whole command)
    child = frames_process(spec, oracle=oracle)
    try:
        from mjca.sim.loop import simulate

        robot = spec.load_robot() if spec.payloads else None
        address = live_address(live, live_wait)
    except BaseException:
        if child is not None:
            child.close()
        raise
    out = output if output is not None else Path.cwd() / f"{spec.name}.mcap"
    shown = Progress("frames", quiet=quiet)
    frames = int(spec.duration / spec.camera.period) + 1  # the camera frames simulate takes
    stop = StopRequest()

    def progress(fraction: float) -> None:
        shown.update(round(fraction * frames))
        stop.check()

    try:
        with stop, live_server(address, speed, live_wait, stop.check) as server:
            shown.stage(f"simulate {spec.name}", frames)
            summary = simulate(spec, out, robot=robot, progress=progress, live=server, oracle=oracle, frames=child)
        shown.update(frames)
    except BaseException as exc:
        exit_if_interrupt(exc, f"\ninterrupted: the steps simulated so far are in {out} (complete = false)")
        if not isinstance(exc, Exception):  # SystemExit and the like
            raise
        # report, keep what was written
        raise failure(exc, f"simulation of {spec.name} failed") from None
    finally:
        shown.close()
        if child is not None:  # (simulate closed it; not where the live server failed to start)
            child.close()
    clearance = "none" if not math.isfinite(summary.min_clearance_m) else f"{summary.min_clearance_m:.3f} m"
    click.echo(f"{out}: {summary.frames} frames, {summary.steps} control steps; closest true clearance "
               f"{clearance}, collision {'yes' if summary.collision else 'no'}, "
               f"{summary.avoid_entries} avoidance entr{'y' if summary.avoid_entries == 1 else 'ies'}")


def _metric(value, unit: str = "m", scale: float = 1.0, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return f"{value * scale:.{digits}f} {unit}".strip()


@click.command("demo")
@click.option("-o", "--output", "out_dir", type=click.Path(path_type=Path), default=Path("mjca-demo"),
              help="Folder for the recordings, filtered files and plots.")
@click.option("--scenario", "scenarios", multiple=True, default=("exp1", "exp2"),
              help="Scenario(s) to run (repeat the option for several).")
@quiet_option
def demo_command(out_dir: Path, scenarios: tuple[str, ...], quiet: bool) -> None:
    """Reproduce the paper's two experiments in simulation and print their figures.

    For each scenario (default: exp1 and exp2, SPEC 8): simulate it in closed loop, filter the
    recording as a real one, evaluate it against the ground truth and plot it (Fig. 9 and
    Fig. 10 style) into the output folder, then print the figures beside the paper's.
    """
    from mjca.sim.demo import PAPER_FIGURES, run_demo

    shown = Progress("frames", quiet=quiet)
    stop = StopRequest()

    def progress(stage: str, done: int, total: int) -> None:
        stop.check()
        if stage != shown.label:
            shown.stage(stage, total)
        shown.update(done, total)

    try:
        with stop:
            runs = run_demo(out_dir, scenarios, progress=progress)
    except BaseException as exc:
        exit_if_interrupt(exc, f"\ninterrupted: what was finished is in {out_dir}/ (complete = false)")
        raise  # an InputError: exit 2; anything else: internal (main's handler)
    finally:
        shown.close()
    rows = [("figure", *[r.scenario for r in runs])]

    def row(label, key, unit="m", scale=1.0, digits=3, paper=True):
        cells = []
        for r in runs:
            cell = _metric(r.figures.get(key), unit, scale, digits)
            ref = PAPER_FIGURES.get(r.scenario, {}).get(key)
            if paper and ref is not None:
                cell += f" (paper {ref * scale:.{digits}f})"
            cells.append(cell)
        rows.append((label, *cells))

    row("closest true clearance", "min_clearance_m")
    row("  at", "min_clearance_time_s", "s", digits=2, paper=False)
    row("static clearance (robot held still)", "static_clearance_m")
    row("collision", "collision", paper=False)
    row("return error (hold)", "return_error_m", "mm", 1000.0, 3)
    row("max tracking error in task", "max_tracking_error_m", "mm", 1000.0, 3)
    row("perception error p95", "perception_error_p95_m", "mm", 1000.0, 1)
    rows.append(("avoidance entries", *[str(r.figures.get("avoid_entries")) for r in runs]))
    rows.append(("filter replay |d difference|", *[_metric(r.replay_difference_m, "m", 1.0, 9) for r in runs]))
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    for k, r in enumerate(rows):
        click.echo("  ".join(str(c).ljust(w) for c, w in zip(r, widths)).rstrip())
        if k == 0:
            click.echo("  ".join("-" * w for w in widths))
    click.echo(f"\nrecordings, filtered files and plots in {out_dir}/ (open the .mcap files in Foxglove)")
