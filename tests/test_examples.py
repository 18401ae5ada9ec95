"""The live-loop example runs as written, avoids and returns."""

import re
import subprocess
import sys
from pathlib import Path


def test_live_loop_example():
    script = Path(__file__).parents[1] / "examples" / "live_loop.py"
    out = subprocess.run([sys.executable, str(script), "4"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    states = re.findall(r"state (\w+)", out.stdout)
    assert states[:3] == ["task", "avoid", "return"], out.stdout
    error_mm = float(re.search(r"end-effector ([0-9.]+) mm from its target", out.stdout).group(1))
    assert error_mm < 1.0 and "1 avoidance entry" in out.stdout
