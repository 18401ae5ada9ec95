"""One error tree (mjca.errors) and how the CLI ends on each kind: exit code and its one line."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from click.testing import CliRunner

import mjca
import mjca.evaluate
import mjca.session
from mjca.errors import InputError, MjcaError, OutputPathError, RecordingError
from mjca_cli.main import main
from recording_fixtures import PANDA_LIMITS, ros_scene, write_bag

ROBOT_TOML = Path(mjca.__file__).parent.parent / "data" / "robots" / "panda.toml"


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def error_lines(result) -> list[str]:
    return [line for line in result.stderr.splitlines() if line.startswith("Error:")]


def assert_one_line(result, code: int, *words: str) -> str:
    """Exit ``code``, exactly one ``Error:`` line holding ``words``, no traceback."""
    assert result.exit_code == code, result.output
    assert "Traceback" not in result.output, result.output
    lines = error_lines(result)
    assert len(lines) == 1, result.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """A small ROS 2 recording (rosbags, numpy depth patterns) mjca filter takes."""
    return write_bag(tmp_path_factory.mktemp("errors") / "rec", ros_scene(n_images=3, state_range=PANDA_LIMITS).messages)


# -- the tree ----------------------------------------------------------------------------------


def test_the_tree():
    assert issubclass(InputError, MjcaError) and issubclass(InputError, ValueError)
    assert issubclass(RecordingError, InputError) and issubclass(OutputPathError, InputError)
    assert not issubclass(MjcaError, ValueError)
    assert (mjca.MjcaError, mjca.InputError, mjca.RecordingError, mjca.OutputPathError) == (
        MjcaError, InputError, RecordingError, OutputPathError)
    assert mjca.io.RecordingError is RecordingError and mjca.io.OutputPathError is OutputPathError


@pytest.mark.parametrize(
    "make",
    [
        lambda: mjca.PipelineParams(voxel_size=-0.01),
        lambda: mjca.PipelineParams(voxel_anchor="middle"),
        lambda: mjca.CameraIntrinsics(width=512, height=424, fx=-1.0, fy=365.0, cx=256.0, cy=212.0),
        lambda: mjca.Robot.load("no_such_robot"),
        lambda: mjca.sim.scenario.load_scenario("no_such_scenario"),
    ],
    ids=["parameter", "parameter choice", "intrinsics", "robot", "scenario"],
)
def test_input_checks_raise_input_errors(make):
    import mjca.sim.scenario  # noqa: F401

    with pytest.raises(InputError):
        make()


# -- exit codes and lines, per class ------------------------------------------------------------


def test_input_error_exits_2_with_its_line(tmp_path, bag):
    config = tmp_path / "params.toml"
    config.write_text("[pipeline]\nvoxel_sise = 0.03\n")
    line = assert_one_line(invoke("filter", bag, "-o", tmp_path / "o.mcap", "--config", config), 2,
                           str(config), "voxel_sise")
    assert not (tmp_path / "o.mcap").exists(), line


def test_recording_error_exits_2_with_its_line(tmp_path):
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("not a recording")
    assert_one_line(invoke("info", not_mcap), 2, str(not_mcap))
    assert_one_line(invoke("evaluate", not_mcap), 2, str(not_mcap))


def test_output_path_error_exits_2_with_its_line(tmp_path, bag):
    missing = tmp_path / "no_such_folder" / "out.mcap"
    assert_one_line(invoke("filter", bag, "-o", missing, "--robot-meshes", "none"), 2, "no_such_folder",
                    "does not exist")
    assert_one_line(invoke("simulate", "exp1", "-o", missing), 2, "no_such_folder")


def test_other_mjca_error_exits_1_with_its_line(tmp_path, bag, monkeypatch):
    def fail(*args, **kwargs):
        raise MjcaError("the session store is locked")

    monkeypatch.setattr(mjca.evaluate, "evaluate_file", fail)
    line = assert_one_line(invoke("evaluate", bag), 1, "the session store is locked")
    assert "--debug" not in line


# -- internal errors ------------------------------------------------------------------------


@pytest.mark.parametrize("kind", [ValueError, RuntimeError, KeyError])
def test_internal_error_exits_1_one_line_no_traceback(bag, monkeypatch, kind):
    """An internal ValueError is no longer taken for bad input (exit 2)."""

    def fail(*args, **kwargs):
        raise kind("unexpected shape (3,)")

    monkeypatch.setattr(mjca.evaluate, "evaluate_file", fail)
    result = invoke("evaluate", bag)
    line = assert_one_line(result, 1, "internal error", kind.__name__, "unexpected shape (3,)")
    assert "run with --debug for the traceback" in result.stderr.split(line, 1)[1]

    debug = invoke("--debug", "evaluate", bag)
    assert debug.exit_code == 1, debug.output
    assert "Traceback (most recent call last)" in debug.stderr and "in fail" in debug.stderr
    assert len(error_lines(debug)) == 1 and "run with --debug" not in debug.stderr


def test_internal_error_while_filtering_keeps_the_frames_done(tmp_path, bag, monkeypatch):
    real = mjca.Pipeline.process
    calls = [0]

    def process(self, *args, **kwargs):
        calls[0] += 1
        if calls[0] == 3:
            raise ZeroDivisionError("float division by zero")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(mjca.Pipeline, "process", process)
    out = tmp_path / "o.mcap"
    result = invoke("filter", bag, "-o", out, "--robot-meshes", "none")
    line = assert_one_line(result, 1, "processing failed after 2 frames", "ZeroDivisionError", str(out))
    assert "run with --debug for the traceback" in result.stderr.split(line, 1)[1]
    assert mjca.evaluate.read_metadata(out)["complete"] == "false"

    calls[0] = 0
    result = invoke("--debug", "filter", bag, "-o", out, "--robot-meshes", "none")
    assert result.exit_code == 1 and "Traceback (most recent call last)" in result.stderr
    assert "ZeroDivisionError: float division by zero" in result.stderr


def test_debug_is_a_global_option_shown_in_help():
    result = invoke("--help")
    assert result.exit_code == 0 and "--debug" in result.output
    assert invoke("--debug", "--help").exit_code == 0


# -- unknown keys ---------------------------------------------------------------------------


def _robot_toml(tmp_path: Path, extra: str) -> Path:
    text = ROBOT_TOML.read_text()
    if extra.startswith("[limits]"):  # the bundled file has its own [limits]: the extra one replaces it
        head, _, rest = text.partition("[limits]\n")
        rest = rest[rest.find("\n[") + 1:] if "\n[" in rest else ""
        text = head + rest
    text += "\n" + extra
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "extra, key",
    [
        ("[limitz]\nvelocity = [1.0]\n", "'limitz'"),
        ("[limits]\nsnap = [1.0]\n", "'snap' in [limits]"),
        ("[skeleton.extra]\nx = 1\n", "'extra' in [skeleton]"),
        ("[urdf.more]\n", "'more' in [urdf]"),
    ],
)
def test_unknown_keys_in_a_robot_toml_name_the_key_and_the_file(tmp_path, extra, key):
    path = _robot_toml(tmp_path, extra)
    with pytest.raises(InputError) as info:
        mjca.RobotConfig.from_toml(path)
    assert str(path) in str(info.value) and key in str(info.value)


def test_the_limits_table_is_known(tmp_path):
    path = _robot_toml(tmp_path, "[limits]\nacceleration = [7.5, 7.5, 7.5, 7.5, 9, 9, 9]\n"
                                 "jerk = [1000.0, 1000, 1000, 1000, 1000, 1000, 1000]\nvelocity = [2.0, 2, 2, 2, 2, 2, 2.5]\n")
    config = mjca.RobotConfig.from_toml(path)
    assert config.name == "panda"
    assert config.limits["acceleration"] == (7.5, 7.5, 7.5, 7.5, 9.0, 9.0, 9.0)
    assert config.limits["velocity"][-1] == 2.5


SCENARIO = """
name = "tiny"
duration = 0.3
[robot]
config = "panda"
[camera]
position = [1.8, 0.0, 0.9]
look_at = [0.4, 0.0, 0.4]
noise = "none"
[task]
type = "hold"
"""


@pytest.mark.parametrize(
    "text, key",
    [
        (SCENARIO + "colour = 3\n", "'colour'"),
        (SCENARIO.replace('noise = "none"', 'noise = "none"\nfov = 70'), "'fov' in [camera]"),
        (SCENARIO.replace('type = "hold"', 'type = "hold"\nspeed = 2'), "'speed' in [task]"),
        (SCENARIO + "[scene]\nfloor = true\nceiling = true\n", "'ceiling' in [scene]"),
        (SCENARIO + "[sim]\ncontrol_rate = 500.0\ndt = 0.002\n", "'dt' in [sim]"),
        (SCENARIO.replace('config = "panda"', 'config = "panda"\nmodel = "x"'), "'model' in [robot]"),
        (SCENARIO + "[[obstacles]]\nshape = \"sphere\"\nradius = 0.05\npath = [[0.0, 0.4, 0.0, 0.4]]\nmass = 1\n",
         "'mass'"),
    ],
)
def test_unknown_keys_in_a_scenario_name_the_key_and_the_file(tmp_path, text, key):
    from mjca.sim.scenario import load_scenario

    path = tmp_path / "scene.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_scenario(path)
    assert str(path) in str(info.value) and key in str(info.value)
    assert_one_line(invoke("simulate", path, "-o", tmp_path / "x.mcap"), 2, str(path), key)


def test_unknown_keys_in_a_parameter_toml_name_the_key_and_the_file(tmp_path):
    path = tmp_path / "params.toml"
    path.write_text("voxel_size = 0.03\nrho_max = 0.4\n")
    with pytest.raises(InputError) as info:
        mjca.PipelineParams.from_toml(path)
    assert str(path) in str(info.value) and "rho_max" in str(info.value)


def test_a_parameter_file_that_is_not_text_is_an_input_error(tmp_path):
    path = tmp_path / "params.toml"
    path.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(InputError, match="not a text file"):
        mjca.PipelineParams.from_toml(path)


def test_every_check_of_the_robot_toml_names_its_file(tmp_path):
    text = ROBOT_TOML.read_text().replace("radii = [0.10, 0.10, 0.09]", "radii = [0.10, 0.10]")
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=str(path).replace(".", r"\.") + ".*skeleton.radii"):
        mjca.RobotConfig.from_toml(path)
    assert dataclasses.is_dataclass(mjca.RobotConfig)
