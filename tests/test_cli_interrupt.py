"""Ctrl-C handling of the long commands (``cli/_interrupt.py``), in this process."""

from __future__ import annotations

import os
import signal
import time

import pytest
from click.testing import CliRunner

from mjca.evaluate import read_metadata
from mjca_cli._interrupt import StopRequest, is_interrupt
from mjca_cli.main import main
from test_cli import TINY


def _deliver_sigint() -> None:
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.01)  # Python runs the handler in this (main) thread at its next check


def _raised_while_handling(first: BaseException, second: BaseException, *, suppress: bool = False):
    try:
        try:
            raise first
        except BaseException:
            if suppress:
                raise second from None
            raise second
    except BaseException as exc:  # noqa: BLE001 -- the chained exception is the result
        return exc


def test_is_interrupt_follows_the_chain_a_traceback_shows():
    assert is_interrupt(KeyboardInterrupt())
    assert not is_interrupt(RuntimeError("boom"))
    caused = SystemError("returned a result with an exception set")
    caused.__cause__ = KeyboardInterrupt()
    assert is_interrupt(caused)
    assert is_interrupt(_raised_while_handling(KeyboardInterrupt(), OSError("while closing")))
    # ``from None`` says the new error stands on its own
    assert not is_interrupt(_raised_while_handling(KeyboardInterrupt(), ValueError("bad"), suppress=True))
    assert not is_interrupt(_raised_while_handling(ValueError("bad"), RuntimeError("worse")))
    looped = RuntimeError("a")
    looped.__context__ = RuntimeError("b")
    looped.__context__.__context__ = looped  # a cycle ends the walk
    assert not is_interrupt(looped)


def test_the_first_sigint_waits_for_check_the_second_raises_at_once():
    before = signal.getsignal(signal.SIGINT)
    with StopRequest() as stop:
        stop.check()  # nothing asked yet
        _deliver_sigint()
        assert stop.requested
        with pytest.raises(KeyboardInterrupt):
            stop.check()
        with pytest.raises(KeyboardInterrupt):
            _deliver_sigint()
    assert signal.getsignal(signal.SIGINT) is before


def test_sigint_stops_a_simulation_at_its_next_progress_report(tmp_path, monkeypatch):
    import mjca.sim.loop

    scenario = tmp_path / "tiny.toml"
    scenario.write_text(TINY.replace("duration = 0.3", "duration = 3.0"))
    rendered = [0]
    render = mjca.sim.loop.ClosedLoop.render

    def signalling(self, *args, **kwargs):
        rendered[0] += 1
        if rendered[0] == 5:
            _deliver_sigint()
        return render(self, *args, **kwargs)

    monkeypatch.setattr(mjca.sim.loop.ClosedLoop, "render", signalling)
    # the frames made in this process (the patched render): on a machine with a core idle the
    # default would make them in a child process, where the patch does not reach
    monkeypatch.setattr(mjca.sim._frames, "free_cores", lambda *args, **kwargs: 0.0)
    out = tmp_path / "tiny.mcap"
    result = CliRunner().invoke(main, ["simulate", str(scenario), "-o", str(out)])
    assert result.exit_code == 130, result.output
    assert "Traceback" not in result.output and f"interrupted: the steps simulated so far are in {out}" in result.output
    meta = read_metadata(out)
    assert meta["complete"] == "false"
    # the frame under way was finished and recorded; the run stopped well before its 91 frames
    assert 5 <= rendered[0] < 91
    assert int(meta["frames"]) == rendered[0]
