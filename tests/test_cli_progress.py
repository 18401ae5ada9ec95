"""Progress of the long commands on stderr: a bar on a terminal (a pseudo-terminal here), plain
lines through a pipe, nothing with --quiet; stdout keeps only the command's own output."""

from __future__ import annotations

import fcntl
import io
import json
import os
import pty
import re
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from mjca_cli._progress import Progress
from mjca_cli.main import main
from test_cli import TINY

MJCA = str(Path(sys.executable).parent / "mjca")
# 0.6 s at 30 Hz: 19 frames
SCENARIO = TINY.replace("duration = 0.3", "duration = 0.6")
LINE = re.compile(r"^simulate tiny: (\d+)/19 frames \((\d+) %\), [0-9.]+ frames/s, elapsed \d\d:\d\d, ETA (\d\d:\d\d|\?)$")


def _env(**extra) -> dict:
    return dict(os.environ, MJCA_PROGRESS_INTERVAL="0.05", **extra)


@pytest.fixture(scope="module")
def piped(tmp_path_factory):
    """``mjca simulate`` with stderr to a pipe, a line every 0.05 s."""
    folder = tmp_path_factory.mktemp("progress")
    (folder / "tiny.toml").write_text(SCENARIO)
    run = subprocess.run([MJCA, "simulate", "tiny.toml", "-o", "tiny.mcap"], cwd=folder, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return folder, run


def test_through_a_pipe_simulate_prints_plain_lines_on_stderr(piped):
    _, run = piped
    assert run.stdout.startswith("tiny.mcap: 19 frames, 301 control steps")  # stdout: the summary only
    assert "\r" not in run.stderr and "|" not in run.stderr  # no bar drawn into a pipe
    lines = [line for line in run.stderr.splitlines() if line.startswith("simulate tiny")]
    counts = []
    for line in lines[:-1]:
        found = LINE.match(line)
        assert found, line
        counts.append(int(found.group(1)))
        assert int(found.group(2)) == round(100 * counts[-1] / 19)
    assert len(counts) >= 3 and counts == sorted(counts) and counts[-1] > counts[0]
    assert re.fullmatch(r"simulate tiny: 19/19 frames \(100 %\) in \d\d:\d\d, [0-9.]+ frames/s", lines[-1])


def test_through_a_pipe_filter_and_evaluate_of_many_files(piped):
    folder, _ = piped
    run = subprocess.run([MJCA, "filter", "tiny.mcap", "-o", "tiny.mjca.mcap"], cwd=folder, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    lines = [line for line in run.stderr.splitlines() if line.startswith("filter tiny.mcap")]
    assert lines and re.fullmatch(r"filter tiny\.mcap: 19/19 frames \(100 %\) in \d\d:\d\d, [0-9.]+ frames/s", lines[-1])
    run = subprocess.run([MJCA, "evaluate", "tiny.mcap", "tiny.mjca.mcap", "--json"], cwd=folder, env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert [f["frames"] for f in json.loads(run.stdout)] == [19, 19]  # stdout stays JSON
    assert re.search(r"^evaluate: 2/2 files \(100 %\) in \d\d:\d\d", run.stderr, re.M), run.stderr


def _through_a_terminal(folder: Path, *args: str) -> tuple[int, str, str]:
    """Run mjca with stderr on a pseudo-terminal (80 x 24), stdout on a pipe."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    process = subprocess.Popen([MJCA, *args], cwd=folder, env=_env(), stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the other end closed (EIO on Linux)
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    out, _ = process.communicate(timeout=300)
    return process.returncode, out.decode(), b"".join(chunks).decode(errors="replace")


def test_on_a_terminal_simulate_draws_a_bar(piped):
    folder, _ = piped
    code, out, err = _through_a_terminal(folder, "simulate", "tiny.toml", "-o", "bar.mcap")
    assert code == 0, err
    assert out.startswith("bar.mcap: 19 frames")
    frames = [f for f in err.replace("\r\n", "\n").replace("\r", "\n").split("\n") if f.startswith("simulate tiny")]
    assert len(frames) >= 2, err
    # tqdm's bar: percentage, bar, done/total, elapsed<remaining, rate
    bar = re.compile(r"simulate tiny: +(\d+)%\|.*\| *(\d+)/19 \[\d\d:\d\d<(\d\d:\d\d|\?), +([0-9.]+|\?) frames/s\]")
    done = [int(bar.search(f).group(2)) for f in frames if bar.search(f)]
    assert done and done[-1] == 19 and done == sorted(done), frames
    assert "ETA" not in err  # a terminal gets the bar, not the plain lines


def test_quiet_through_a_pipe(tmp_path, monkeypatch):
    (tmp_path / "tiny.toml").write_text(TINY)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MJCA_PROGRESS_INTERVAL", "0")
    result = CliRunner().invoke(main, ["simulate", "tiny.toml", "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.stderr == "" and "tiny.mcap: 10 frames" in result.stdout
    loud = CliRunner().invoke(main, ["simulate", "tiny.toml", "-o", "loud.mcap"])
    assert loud.exit_code == 0 and "simulate tiny: 10/10 frames (100 %) in" in loud.stderr
    # one file: no progress for evaluate; several: a line
    one = CliRunner().invoke(main, ["evaluate", "tiny.mcap"])
    assert one.exit_code == 0 and "evaluate:" not in one.stderr
    two = CliRunner().invoke(main, ["evaluate", "tiny.mcap", "loud.mcap", "--quiet"])
    assert two.exit_code == 0 and "evaluate:" not in two.stderr


def test_progress_lines_every_interval_and_rate_against_a_clock():
    stream = io.StringIO()
    progress = Progress("frames", stream=stream, terminal=False, interval=0.05)
    progress.stage("work", 10)
    progress.update(0)
    start = time.perf_counter()
    for i in range(1, 11):
        time.sleep(0.02)
        progress.update(i)
    elapsed = time.perf_counter() - start
    progress.close()
    lines = stream.getvalue().splitlines()
    # about one line per 0.05 s of the 0.2 s, and the stage's last line
    assert 2 <= len(lines) - 1 <= 5, lines
    final = re.fullmatch(r"work: 10/10 frames \(100 %\) in 00:00, ([0-9.]+) frames/s", lines[-1])
    assert final and abs(float(final.group(1)) - 10 / elapsed) < 0.25 * 10 / elapsed
    eta = re.search(r"(\d+)/10 frames .* ETA 00:0(\d)", lines[0])
    assert eta  # a few tenths of a second left: 00:00 or 00:01
    quiet = io.StringIO()
    silent = Progress("frames", stream=quiet, terminal=True, quiet=True)  # --quiet on a terminal
    silent.stage("work", 3)
    silent.update(3)
    silent.close()
    assert quiet.getvalue() == ""
