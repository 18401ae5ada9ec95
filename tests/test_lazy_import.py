"""``import mjca`` loads the public names on first use (PEP 562): ``mjca --help`` and
``mjca evaluate`` do not pay for Open3D and the kernels they never touch."""

import subprocess
import sys

import pytest

import mjca


def _fresh(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_importing_mjca_or_the_cli_loads_no_open3d():
    out = _fresh("import sys, mjca, mjca_cli.main; print('open3d' in sys.modules, 'pinocchio' in sys.modules)")
    assert out == "False False"


def test_every_public_name_is_the_object_of_its_module():
    import mjca.control
    import mjca.pipeline
    import mjca.robot

    assert mjca.Pipeline is mjca.pipeline.Pipeline and mjca.Robot is mjca.robot.Robot
    assert mjca.Controller is mjca.control.Controller
    for name in mjca.__all__:
        assert getattr(mjca, name) is not None, name
    assert set(mjca.__all__) <= set(dir(mjca))


def test_a_subpackage_loads_on_use_and_an_unknown_name_is_an_attribute_error():
    assert _fresh("import mjca; print(mjca.sim.__name__, mjca.evaluate.__name__)") == "mjca.sim mjca.evaluate"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mjca.nope  # noqa: B018
    assert _fresh("from mjca import *; print(Pipeline.__module__, look_at.__module__)") == \
        "mjca.pipeline mjca.transforms"
