import json
import re

from click.testing import CliRunner

from mjca_cli.main import main

TINY = """
name = "tiny"
duration = 0.3
seed = 0
[robot]
config = "panda"
[camera]
position = [1.8, 0.0, 0.9]
look_at = [0.4, 0.0, 0.4]
noise = "none"
[task]
type = "hold"
[[obstacles]]
shape = "sphere"
radius = 0.05
path = [[0.0, 0.46, 0.35, 0.45]]
"""


def test_simulate_writes_a_session_that_evaluate_scores(tmp_path, monkeypatch):
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    result = runner.invoke(main, ["simulate", str(scenario)])  # -> ./tiny.mcap
    assert result.exit_code == 0, result.output
    assert (tmp_path / "tiny.mcap").is_file()
    assert "tiny.mcap: 10 frames, 151 control steps" in result.output
    found = re.search(r"closest true clearance ([0-9.]+) m", result.output)
    # a 5 cm sphere 0.35 m beside the hand, whose capsule has radius 0.09
    assert found and abs(float(found.group(1)) - (0.35 - 0.09 - 0.05)) < 0.01
    scored = runner.invoke(main, ["evaluate", "tiny.mcap", "--json"])
    assert scored.exit_code == 0, scored.output
    figures = json.loads(scored.output)
    assert figures["frames"] == 10 and figures["collision"] is False


def test_simulate_takes_a_config_and_the_filter_options_over_the_scenarios_tables(tmp_path):
    from mjca.evaluate import read_metadata

    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY.replace("duration = 0.3", "duration = 0.1")
                        + "[pipeline]\nvoxel_size = 0.03\nv_max = 40.0\n[control]\njoint_damping = 25.0\n")
    config = tmp_path / "params.toml"
    config.write_text("[pipeline]\nv_max = 50.0\nrho = 0.25\n[control]\nposture_gain = 50.0\n")
    out = tmp_path / "o.mcap"
    result = CliRunner().invoke(main, ["simulate", str(scenario), "-o", str(out), "--config", str(config),
                                       "--alpha", "5", "--control-rate", "250"])
    assert result.exit_code == 0, result.output
    meta = read_metadata(out)
    # the scenario's tables, then the file, then the options
    assert json.loads(meta["pipeline.voxel_size"]) == 0.03  # the scenario's
    assert json.loads(meta["pipeline.v_max"]) == 50.0  # the config's over the scenario's
    assert json.loads(meta["pipeline.alpha"]) == 5.0  # the option
    assert json.loads(meta["control.joint_damping"]) == 25.0 and json.loads(meta["control.posture_gain"]) == 50.0
    assert json.loads(meta["control.rho"]) == 0.25 == json.loads(meta["pipeline.rho"])  # rho for both
    assert json.loads(meta["control.control_rate"]) == 250.0 and "26 control steps" in result.output
    config.write_text("[control]\nno_such_gain = 1.0\n")
    result = CliRunner().invoke(main, ["simulate", str(scenario), "-o", str(out), "--config", str(config)])
    assert result.exit_code == 2 and "no_such_gain" in result.output and "params.toml" in result.output


def test_simulate_duration_shortens_the_scenario_and_rejects_bad_values(tmp_path):
    from mjca.evaluate import read_json_topic

    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)  # 0.3 s: 151 control steps at 500 Hz
    out = tmp_path / "short.mcap"
    result = CliRunner().invoke(main, ["simulate", str(scenario), "-o", str(out), "--duration", "0.1", "-q"])
    assert result.exit_code == 0, result.output
    assert "51 control steps" in result.output  # 0.1 s at 500 Hz, both ends
    stamps, _ = read_json_topic(out, "/sim/clearance")
    assert len(stamps) == 51 and max(stamps) - min(stamps) <= 0.1 + 1e-9
    for bad in ("0", "-1", "nan", "0.5"):  # 0.5: longer than the scenario's own 0.3 s
        result = CliRunner().invoke(main, ["simulate", str(scenario), "-o", str(tmp_path / "x.mcap"),
                                           "--duration", bad])
        assert result.exit_code == 2 and "--duration" in result.output, (bad, result.output)
    assert not (tmp_path / "x.mcap").exists()


def test_simulate_help_names_every_bundled_scenario():
    from pathlib import Path

    import mjca

    folder = Path(mjca.__file__).resolve().parent.parent / "data" / "scenarios"
    names = sorted(p.stem for p in folder.glob("*.toml"))
    assert "carry_box" in names and len(names) >= 14
    result = CliRunner().invoke(main, ["simulate", "--help"])
    assert result.exit_code == 0
    text = " ".join(result.output.split())  # help is re-wrapped
    assert "bundled name (" + ", ".join(names) + ")" in text


def test_simulate_bad_scenario_exits_2(tmp_path):
    result = CliRunner().invoke(main, ["simulate", "no_such_scenario"])
    assert result.exit_code == 2
    assert "no_such_scenario" in result.output
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.replace('shape = "sphere"', 'shape = "cone"'))
    result = CliRunner().invoke(main, ["simulate", str(bad), "-o", str(tmp_path / "x.mcap")])
    assert result.exit_code == 2 and "shape" in result.output
    result = CliRunner().invoke(main, ["simulate", "exp1", "-o", str(tmp_path / "missing" / "x.mcap")])
    assert result.exit_code == 2 and "missing" in result.output
    # each error names the scenario file and the key
    for text, words in [
        (TINY.replace("duration = 0.3", "duration = -1"), ["bad.toml: duration must be > 0"]),
        (TINY.replace("[robot]\n", "[robot]\nq0 = [0.0, -0.3]\n"), ["bad.toml: robot.q0", "7"]),
        (TINY.replace("look_at = [0.4, 0.0, 0.4]", "look_at = [1.8, 0.0, 0.9]"), ["bad.toml: look_at", "coincide"]),
    ]:
        bad.write_text(text)
        result = CliRunner().invoke(main, ["simulate", str(bad), "-o", str(tmp_path / "x.mcap")])
        assert result.exit_code == 2 and "Traceback" not in result.output, result.output
        for word in words:
            assert word in result.output, (word, result.output)


def test_help_lists_commands():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0
    for command in ("demo", "simulate", "filter", "replay", "evaluate", "info"):
        assert command in result.output


def test_demo_on_one_short_scenario_simulates_filters_scores_and_plots(tmp_path):
    from mjca.evaluate import read_json_topic

    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY)
    out = tmp_path / "demo"
    result = CliRunner().invoke(main, ["demo", "--scenario", str(scenario), "-o", str(out)])
    assert result.exit_code == 0, result.output
    simulated, filtered = out / "tiny.mcap", out / "tiny.mjca.mcap"
    assert simulated.is_file() and filtered.is_file()
    for name in ("distance.png", "trajectory.png", "forces.png", "commands.png"):
        assert (out / "tiny-plots" / name).read_bytes()[:4] == b"\x89PNG", name
    cells = [re.split(r"\s{2,}", line.strip()) for line in result.stdout.splitlines() if line[:1] not in ("", "-")]
    rows = {row[0]: row[1] for row in cells if len(row) == 2}
    # a 5 cm sphere 0.35 m beside the hand, whose capsule has radius 0.09 (no paper figure: not exp1/exp2)
    clearance = re.fullmatch(r"([0-9.]+) m", rows["closest true clearance"])
    assert clearance and abs(float(clearance.group(1)) - (0.35 - 0.09 - 0.05)) < 0.01
    assert rows["collision"] == "no" and "paper" not in result.stdout.split("figure", 1)[1]
    # the filter, run on the recording, saw what the closed loop saw: frame by frame
    t_loop, loop = read_json_topic(simulated, "/mjca/distance")
    t_filt, filt = read_json_topic(filtered, "/mjca/distance")
    assert len(filt) == len(loop) == 10
    worst = max(abs(a["min_distance_m"] - b["min_distance_m"]) for a, b in zip(loop, filt))
    assert rows["filter replay |d difference|"] == f"{worst:.9f} m" and worst < 1e-9
    # progress on stderr (not a terminal here: a line as each stage ends), the table on stdout
    assert re.search(r"^simulate tiny: 10/10 frames \(100 %\) in ", result.stderr, re.M), result.stderr
    assert re.search(r"^filter tiny: 10/10 frames \(100 %\) in ", result.stderr, re.M), result.stderr
    assert "frames/s" not in result.stdout
