"""``mjca sweep`` and ``evaluate --workers`` (mjca.batch): many sessions on a Dask cluster.

The oracle of a sweep's figures is the serial path a user types by hand: ``mjca simulate``
with the options, then ``mjca evaluate``, one combination at a time, in this process.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mjca.batch import Setting, SweepResult, parse_setting, run_sweep, sweep_tasks
from mjca.errors import InputError
from mjca_cli.main import main
from test_cli import TINY

BIN = Path(sys.executable).parent
MJCA = str(BIN / "mjca")
# q0 of one joint for a seven-joint arm: the worker's simulation rejects it
BROKEN = TINY.replace('name = "tiny"', 'name = "broken"').replace('config = "panda"', 'config = "panda"\nq0 = [0.0]')


def _env() -> dict:
    return dict(os.environ, MJCA_PROGRESS_INTERVAL="0.5")


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A sweep of two voxel sizes of the tiny scenario on a 2-process LocalCluster, run files kept
    (two runs: every run costs a simulation, a filter and an evaluation in a worker; the order of
    a many-setting product is checked without running, below)."""
    folder = tmp_path_factory.mktemp("sweep")
    (folder / "tiny.toml").write_text(TINY)
    run = subprocess.run([MJCA, "sweep", "tiny.toml", "--set", "voxel_size=0.02,0.03",
                          "--workers", "2", "-o", "r.csv", "--keep", "runs"],
                         cwd=folder, env=_env(), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    return folder, run, pd.read_csv(folder / "r.csv")


def _same(a, b, key):
    if isinstance(b, bool) or isinstance(a, (bool, np.bool_)):
        assert bool(a) == b, key
    elif isinstance(b, (int, float)):
        assert abs(float(a) - b) <= 1e-9, (key, a, b)
    elif b is None:
        assert a is None or (isinstance(a, float) and math.isnan(a)), (key, a)
    else:
        assert str(a) == str(b), (key, a, b)


def test_a_sweep_gives_the_figures_of_each_setting_run_alone(swept, tmp_path):
    folder, run, rows = swept
    assert "r.csv: 2 runs on 2 worker(s), 0 failed" in run.stdout
    assert (folder / "r.png").stat().st_size > 0
    assert list(rows["run"]) == [0, 1] and rows["error"].isna().all()
    assert list(rows["voxel_size"]) == [0.02, 0.03]
    runner = CliRunner()
    for _, row in rows.iterrows():
        out = tmp_path / f"alone-{row['run']}.mcap"
        done = runner.invoke(main, ["simulate", str(folder / "tiny.toml"), "-o", str(out), "-q",
                                    "--voxel-size", str(row["voxel_size"])])
        assert done.exit_code == 0, done.output
        scored = runner.invoke(main, ["evaluate", str(out), "--json"])
        assert scored.exit_code == 0, scored.output
        alone = json.loads(scored.output)
        checked = 0
        for key, value in alone.items():
            if key == "file":
                continue
            if isinstance(value, dict):
                for sub, v in value.items():
                    _same(row[f"{key}.{sub}"], v, f"{key}.{sub}")
                    checked += 1
            elif isinstance(value, list):
                assert row[key] == " -> ".join(value)
            else:
                _same(row[key], value, key)
                checked += 1
        assert checked > 15 and math.isfinite(row["min_clearance_m"])
        assert row["filter.frames"] == alone["frames"] == 10 and row["replay_difference_m"] < 1e-9
    # the settings did reach the runs: a coarser voxel grid moves the perceived distance
    assert rows["min_distance_m"][0] != rows["min_distance_m"][1]


@pytest.fixture(scope="module")
def dask_address(tmp_path_factory):
    """A scheduler and one worker, started here as a user would (``dask scheduler``, ``dask worker``)."""
    info = tmp_path_factory.mktemp("dask") / "scheduler.json"
    procs = []
    try:
        procs.append(subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--no-dashboard", "--scheduler-file", str(info)],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        deadline = time.monotonic() + 60
        while not info.is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                                       "--no-dashboard", "--host", "127.0.0.1"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield address
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def test_keep_holds_the_runs_and_evaluate_on_a_cluster_prints_what_the_serial_path_does(swept, dask_address):
    folder, _, rows = swept
    kept = sorted((folder / "runs").glob("*.mcap"))
    assert [p.name for p in kept] == sorted([f"{i:04d}-tiny{s}" for i in range(2) for s in (".mcap", ".mjca.mcap")])
    assert [Path(f).name for f in rows["file"]] == [f"{i:04d}-tiny.mcap" for i in range(2)]
    # paths relative to the folder: the workers, started elsewhere, must still find the files
    files = [p.name for p in kept]
    runner = CliRunner()
    here = os.getcwd()
    os.chdir(folder / "runs")
    try:
        serial = {extra: runner.invoke(main, ["evaluate", *files, *extra]) for extra in [(), ("--json",)]}
    finally:
        os.chdir(here)
    # (--workers N runs the same tasks on a LocalCluster, the path the 2x2 sweep above takes)
    for extra, cluster in [((), ["--scheduler", dask_address]), (("--json",), ["--scheduler", dask_address])]:
        parallel = subprocess.run([MJCA, "evaluate", *files, *extra, *cluster, "-q"], cwd=folder / "runs",
                                  capture_output=True, text=True, timeout=300)
        assert serial[extra].exit_code == parallel.returncode == 0, parallel.stderr
        assert parallel.stdout == serial[extra].stdout and len(parallel.stdout) > 200, cluster


def test_the_same_tasks_run_on_a_scheduler_and_worker_started_here_a_failing_one_a_row(swept, dask_address,
                                                                                        tmp_path):
    folder, _, rows = swept
    (tmp_path / "broken.toml").write_text(BROKEN)
    run = subprocess.run([MJCA, "sweep", str(folder / "tiny.toml"), str(tmp_path / "broken.toml"),
                          "--set", "voxel_size=0.03", "--scheduler", dask_address,
                          "-o", str(tmp_path / "s.parquet"), "-q"], cwd=tmp_path, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "2 runs on 1 worker(s), 1 failed" in run.stdout
    assert "run 1 (broken) failed" in run.stderr and "q0" in run.stderr
    table = pq.read_table(tmp_path / "s.parquet").to_pylist()
    assert [r["scenario"] for r in table] == ["tiny", "broken"]
    assert table[0]["error"] is None and table[0]["frames"] == 10
    assert "robot.q0" in table[1]["error"] and table[1]["frames"] is None
    assert not list(tmp_path.glob("*.mcap"))  # no --keep: nothing left behind
    there = pd.DataFrame(table[:1])
    here = rows[rows["voxel_size"] == 0.03].reset_index(drop=True)
    for key in ("min_clearance_m", "min_distance_m", "perception_error_p95_m", "time_in_state_s.avoid"):
        assert np.allclose(there[key].astype(float), here[key], rtol=0, atol=1e-9, equal_nan=True), key


def test_an_interrupt_cancels_the_rest_and_keeps_the_finished_rows(tmp_path, dask_address):
    (tmp_path / "tiny.toml").write_text(TINY.replace("duration = 0.3", "duration = 0.1"))
    tasks = sweep_tasks([tmp_path / "tiny.toml"], [parse_setting("rho=0.2,0.25,0.3,0.35")], out_dir=tmp_path)
    result = SweepResult()

    def stop(done, total, row):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(tasks, scheduler=dask_address, progress=stop, result=result)
    assert result.total == 4 and len(result.rows) == 1 and not result.complete
    assert result.rows[0]["error"] is None and result.rows[0]["frames"] == 4


@pytest.mark.parametrize("spec, message", [
    ("nope=1,2", "'nope' is not a [pipeline] or [control] parameter"),
    ("rho", "expected NAME=V1,V2"),
    ("voxel_size=0.02,-1", "voxel_size must be > 0"),
    ("crop_lower=[-1,-1", "'[' without its ']'"),
    ("pipline.rho=0.3", "the prefix must be 'pipeline.' or 'control.'"),
    ("control.voxel_size=0.03", "'voxel_size' is not a [control] parameter"),
])
def test_a_bad_set_exits_2_with_one_line_naming_it(tmp_path, spec, message):
    (tmp_path / "tiny.toml").write_text(TINY)
    result = CliRunner().invoke(main, ["sweep", str(tmp_path / "tiny.toml"), "--set", spec,
                                       "-o", str(tmp_path / "r.csv")])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and spec.split("=")[0] in lines[0]
    assert not (tmp_path / "r.csv").exists()


def test_a_results_file_must_be_csv_or_parquet(tmp_path):
    result = CliRunner().invoke(main, ["sweep", "exp1", "-o", str(tmp_path / "r.json")])
    assert result.exit_code == 2 and ".csv or .parquet" in result.output


def test_values_parse_as_toml_with_vectors_words_and_none():
    s = parse_setting("crop_lower=[-1,-1,0.03], [-1, -1, 0.05]")
    assert s == Setting("crop_lower", "crop_lower", ("pipeline",), ((-1, -1, 0.03), (-1, -1, 0.05)))
    assert parse_setting("force_mode=all,nearest").values == ("all", "nearest")
    assert parse_setting("flying_pixels=true,false").values == (True, False)
    assert parse_setting("control.jerk_limit=none,500").values == (None, 500)
    assert parse_setting("rho=0.3").tables == ("pipeline", "control")
    assert parse_setting("control.rho=0.3").tables == ("control",)
    with pytest.raises(InputError, match="repeated"):
        parse_setting("rho=0.3,0.3")


def test_settings_make_every_combination_scenario_major_the_last_varying_fastest(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    (tmp_path / "other.toml").write_text(TINY.replace('name = "tiny"', 'name = "other"'))
    tasks = sweep_tasks([tmp_path / "tiny.toml", tmp_path / "other.toml"],
                        [parse_setting("rho=0.2,0.3"), parse_setting("voxel_size=0.02,0.03,0.04")], out_dir=tmp_path)
    got = [(t.scenario.name, t.scenario.pipeline.rho, t.scenario.pipeline.voxel_size) for t in tasks]
    expected = [(name, rho, voxel) for name in ("tiny", "other") for rho in (0.2, 0.3) for voxel in (0.02, 0.03, 0.04)]
    assert got == expected and [t.run for t in tasks] == list(range(12))
    assert tasks[4].settings == {"rho": 0.3, "voxel_size": 0.03}


def test_a_bare_rho_sets_both_tables_a_prefixed_one_only_its_own(tmp_path):
    from mjca.sim.loop import ClosedLoop

    (tmp_path / "tiny.toml").write_text(TINY)

    def rhos(spec):
        (task,) = sweep_tasks([tmp_path / "tiny.toml"], [parse_setting(spec)], out_dir=tmp_path)
        return task.scenario.pipeline.rho, ClosedLoop(task.scenario).control_params.rho

    assert rhos("rho=0.22") == (0.22, 0.22)  # as mjca filter --rho
    assert rhos("control.rho=0.22") == (0.30, 0.22)
    assert rhos("pipeline.rho=0.22") == (0.22, 0.30)
    (task,) = sweep_tasks([tmp_path / "tiny.toml"], [parse_setting("crop_lower=[-1,-1,0.05]")], out_dir=tmp_path)
    assert task.scenario.pipeline.crop_lower == (-1, -1, 0.05) and task.settings == {"crop_lower": "[-1, -1, 0.05]"}


def test_the_summary_figure_draws_the_worst_case_over_the_other_settings_per_scenario():
    from mjca.batch import summary_figure

    def row(scenario, rho, voxel, clearance, error=None):
        return {"scenario": scenario, "rho": rho, "voxel_size": voxel, "min_clearance_m": clearance, "error": error}

    rows = [row("a", 0.3, 0.02, 0.20), row("a", 0.3, 0.03, 0.10), row("a", 0.2, 0.02, 0.15), row("a", 0.2, 0.03, 0.17),
            row("b", 0.2, 0.02, 0.05), row("b", 0.3, 0.02, 0.01, error="RuntimeError: x"), row("b", 0.3, 0.03, 0.07)]
    fig = summary_figure(rows, ["rho", "voxel_size"])
    rho_ax, voxel_ax = fig.axes
    assert [line.get_label() for line in rho_ax.lines] == ["a", "b"]
    a, b = rho_ax.lines
    assert list(a.get_xdata()) == [0.2, 0.3] and list(a.get_ydata()) == [0.15, 0.10]
    assert list(b.get_ydata()) == [0.05, 0.07]  # the failed run is left out
    assert list(voxel_ax.lines[0].get_ydata()) == [0.15, 0.10] and rho_ax.get_xlabel() == "rho"
