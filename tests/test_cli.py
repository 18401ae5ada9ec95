import re

from click.testing import CliRunner

from mjca_cli.main import main


def test_demo_prints_the_distance():
    result = CliRunner().invoke(main, ["demo", "--gap", "0.15"])
    assert result.exit_code == 0, result.output
    found = re.search(r"minimum distance ([0-9.]+) m \(true ([0-9.]+) m\)", result.output)
    assert found, result.output
    assert abs(float(found.group(1)) - float(found.group(2))) < 0.01
    assert abs(float(found.group(2)) - 0.15) < 1e-9


def test_demo_bad_robot_exits_with_a_message():
    result = CliRunner().invoke(main, ["demo", "--robot", "no_such_robot"])
    assert result.exit_code == 1
    assert "no_such_robot" in result.output


def test_help_lists_commands():
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0 and "demo" in result.output
