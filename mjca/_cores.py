"""How many cores this process may run on, and how many threads are runnable now: one reading
of Linux's ``/proc/loadavg`` for the two places that decide on a second core per frame or per
run (the fast path's second thread, ``mjca.fastpath``; the simulator's frames process,
``mjca.sim._frames``). Elsewhere the 1-minute load average stands in.

Why the running count and not the load average: a run just finished by this very process
(``mjca demo``'s first scenario) must not count against the next, and a frame's hand-over to a
thread that must wait for a core costs more than it saves."""

from __future__ import annotations

import os

__all__ = ["usable_cores", "runnable_threads", "CoreWatch"]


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
