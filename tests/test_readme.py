"""The README's API tour runs as written."""

import re
from pathlib import Path


def test_readme_api_tour_runs(capsys):
    text = (Path(__file__).parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python block"
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})
    assert "m from segment" in capsys.readouterr().out
