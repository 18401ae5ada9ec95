"""Progress of the long commands (``simulate``, ``filter``, ``demo``, ``evaluate`` of many files).

Always on stderr (stdout may carry ``--json``): on a terminal a ``tqdm`` bar (done / total,
rate, elapsed < remaining); otherwise (a log, a pipe, CI) a plain line every few seconds
(``MJCA_PROGRESS_INTERVAL`` seconds, 5 by default) and one when a stage ends; nothing with
``--quiet``. The library only calls back (``progress=``); this module draws.
"""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO

import click

__all__ = ["Progress", "quiet_option", "DEFAULT_INTERVAL"]

DEFAULT_INTERVAL = 5.0


def quiet_option(func):
    """``-q/--quiet``: no progress on stderr (warnings and errors still are)."""
    return click.option("-q", "--quiet", is_flag=True, help="No progress bar or progress lines on stderr.")(func)


def _interval() -> float:
    text = os.environ.get("MJCA_PROGRESS_INTERVAL", "")
    try:
        value = float(text)
    except ValueError:
        return DEFAULT_INTERVAL
    return value if value >= 0 else DEFAULT_INTERVAL


def _duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    m, s = divmod(seconds, 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _terminal_size(stream) -> tuple[int, int]:
    try:
        size = os.get_terminal_size(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return 0, 0
    return size.columns, size.lines


class Progress:
    """One command's progress, stage after stage (``demo`` has several).

    Args:
        unit: what is counted ("frames", "files"). quiet: draw nothing.
        stream: where to draw (stderr). terminal: bar or lines (default: ``stream.isatty()``).
        interval: seconds between plain lines (default ``MJCA_PROGRESS_INTERVAL`` or 5).
    """

    def __init__(self, unit: str = "frames", *, quiet: bool = False, stream: TextIO | None = None,
                 terminal: bool | None = None, interval: float | None = None):
        self.unit = unit
        self.quiet = bool(quiet)
        self.stream = stream if stream is not None else sys.stderr
        if terminal is None:
            try:
                terminal = self.stream.isatty()
            except (AttributeError, ValueError):
                terminal = False
        self.terminal = bool(terminal)
        self.interval = _interval() if interval is None else float(interval)
        self.label: str | None = None
        self.total = 0
        self.done = 0
        self._bar = None
        self._started = 0.0
        self._last_line = 0.0
        self._counting = False

    # -- stages ------------------------------------------------------------------------------

    def stage(self, label: str, total: int) -> None:
        """Start counting ``total`` units of a new stage (closing the one before)."""
        self.close()
        self.label, self.total, self.done = label, max(0, int(total)), 0
        self._started = self._last_line = time.perf_counter()
        self._counting = False
        if self.quiet:
            return
        if self.terminal:
            from tqdm import tqdm

            columns, rows = _terminal_size(self.stream)
            # a terminal that reports no size (0 rows: tqdm would hide the bar) gets 80 x 24
            self._bar = tqdm(total=self.total, desc=label, unit=f" {self.unit}", file=self.stream,
                             dynamic_ncols=columns > 0 and rows > 0, ncols=None if columns > 0 else 80,
                             nrows=None if rows > 0 else 24, leave=True, mininterval=0.2)

    def update(self, done: int, total: int | None = None) -> None:
        """``done`` units of the stage so far (a count, not an increment)."""
        if self.label is None:
            return
        if total is not None and int(total) != self.total:
            self.total = max(0, int(total))
            if self._bar is not None:
                self._bar.total = self.total
        done = max(0, min(int(done), self.total) if self.total else int(done))
        if not self._counting:  # the rate counts from the first report (set-up before it is not work)
            self._counting = True
            self._started = self._last_line = time.perf_counter()
            if self._bar is not None:
                self._bar.reset(total=self.total)
        if done < self.done:
            return
        step, self.done = done - self.done, done
        if self.quiet:
            return
        if self._bar is not None:
            if step:
                self._bar.update(step)
            return
        now = time.perf_counter()
        if now - self._last_line >= self.interval:
            self._last_line = now
            self._line(now)

    def close(self) -> None:
        """End the stage: the bar stays on screen; a plain stream gets the stage's last line."""
        if self.label is None:
            return
        if not self.quiet:
            if self._bar is not None:
                self._bar.close()
            else:
                self._line(time.perf_counter(), final=True)
        self._bar = None
        self.label = None

    def __enter__(self) -> Progress:  # noqa: PYI034 -- not meant to be subclassed
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -- plain lines -------------------------------------------------------------------------

    def _line(self, now: float, final: bool = False) -> None:
        elapsed = now - self._started
        rate = self.done / elapsed if elapsed > 0 else 0.0
        count = f"{self.done}/{self.total} {self.unit}" if self.total else f"{self.done} {self.unit}"
        percent = f" ({100.0 * self.done / self.total:.0f} %)" if self.total else ""
        if final:
            text = f"{self.label}: {count}{percent} in {_duration(elapsed)}, {rate:.1f} {self.unit}/s"
        else:
            eta = _duration((self.total - self.done) / rate) if rate > 0 and self.total else "?"
            text = f"{self.label}: {count}{percent}, {rate:.1f} {self.unit}/s, elapsed {_duration(elapsed)}, ETA {eta}"
        print(text, file=self.stream, flush=True)
