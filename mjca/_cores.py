"""How many cores this process may run on, and how many threads are runnable now: one reading
of Linux's ``/proc/loadavg`` for the two places that decide on a second core per frame or per
run (the fast path's second thread, ``mjca.fastpath``; the simulator's frames process,
``mjca.sim._frames``). Elsewhere the 1-minute load average stands in.

Why the running count and not the load average: a run just finished by this very process
(``mjca demo``'s first scenario) must not count against the next, and a frame's hand-over to a
thread that must wait for a core costs more than it saves. Where a core is idle, whether a
second thread pays is measured on the frames themselves (``ThreadChoice``)."""

from __future__ import annotations

import math
import os
import statistics
from collections import deque

__all__ = ["usable_cores", "runnable_threads", "CoreWatch", "ThreadChoice"]


def usable_cores() -> int:
    """The cores this process may run on (its affinity; ``os.cpu_count`` off Linux)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def runnable_threads(fd: int | None = None) -> float | None:
    """Threads runnable now on the machine, the caller's included: ``/proc/loadavg``'s running
    count (through ``fd`` if given, an open descriptor of it: about 10 us), else the 1-minute
    load average plus the caller; None where neither can be read."""
    try:
        if fd is not None:
            text = os.pread(fd, 128, 0)
        else:
            with open("/proc/loadavg", "rb") as f:
                text = f.read()
        return float(text.split()[3].split(b"/")[0])
    except (OSError, ValueError, IndexError):
        try:
            return os.getloadavg()[0] + 1.0
        except OSError:
            return None


class CoreWatch:
    """Whether a core this process may run on stands idle now beside the calling thread
    (fewer threads runnable than cores), read through a descriptor of ``/proc/loadavg`` held
    open."""

    def __init__(self):
        self.cores = usable_cores()
        try:
            self._fd = os.open("/proc/loadavg", os.O_RDONLY)
        except OSError:
            self._fd = None

    def idle(self) -> bool:
        running = runnable_threads(self._fd)
        return running is not None and running < self.cores

    def __del__(self):
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None


class ThreadChoice:
    """One thread or two for the next frame: the count whose recent frames were faster.

    A second thread pays only where handing work to it costs less than it saves, which the
    machine decides, not the code: on this project's 2-core virtual machines two threads took
    23-29 % off a frame when frames came back to back (``mjca filter``), and added 5-15 % when
    they came at a camera's 30 Hz, where the second core sleeps between frames and is slow to
    wake (``benchmarks/camera_rate.py``; RESULTS.md, "One thread or two, at a camera's rate").
    So each count keeps
    the times of its last ``window`` frames, and the one with the lower median runs; every
    ``explore_every``-th frame the other runs, so that its times stay current. Until both have
    ``window // 2`` times the two alternate. A frame that finds no core idle runs on one thread
    (``CoreWatch``) and is not counted: its time says how busy the machine was, not how well
    one thread does. The frames' results do not depend on the choice.
    """

    def __init__(self, window: int = 8, explore_every: int = 16):
        if window < 2 or explore_every < 2:
            raise ValueError(f"window and explore_every must be >= 2, got {window!r}, {explore_every!r}")
        self.times = {1: deque(maxlen=window), 2: deque(maxlen=window)}
        self.explore_every = explore_every
        self.frames = 0
        self._counted = False

    def pick(self, idle: bool) -> int:
        """The thread count for the next frame (1 or 2); ``idle``: a core stands idle now."""
        self._counted = bool(idle)
        if not idle:
            return 1
        self.frames += 1
        warm = self.times[1].maxlen // 2
        if len(self.times[1]) < warm or len(self.times[2]) < warm:
            return 1 if len(self.times[1]) <= len(self.times[2]) else 2
        # statistics' median of 8 floats: about 1 us, numpy's 35 us (twice a frame, in its hot path)
        best = 1 if statistics.median(self.times[1]) <= statistics.median(self.times[2]) else 2
        return 3 - best if self.frames % self.explore_every == 0 else best

    def record(self, threads: int, seconds: float) -> None:
        """The wall time of the frame just picked for (``threads``: the count it ran on), s (not counted where it found no idle core)."""
        if self._counted and threads in self.times and math.isfinite(seconds):
            self.times[threads].append(float(seconds))
        self._counted = False
