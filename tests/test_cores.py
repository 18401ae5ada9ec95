"""``mjca._cores``: the one reading of /proc/loadavg's running count behind the fast path's
second thread and the simulator's frames process (hand-written loadavg lines as the oracle)."""

import os

import pytest

from mjca import _cores
from mjca.sim import _frames


def _fd_of(tmp_path, text: str) -> int:
    path = tmp_path / "loadavg"
    path.write_text(text)
    return os.open(path, os.O_RDONLY)


def test_usable_cores_is_the_affinity():
    assert _cores.usable_cores() == len(os.sched_getaffinity(0))


def test_runnable_threads_reads_the_running_count(tmp_path):
    fd = _fd_of(tmp_path, "0.52 0.58 0.59 3/456 78901\n")
    try:
        assert _cores.runnable_threads(fd) == 3.0
    finally:
        os.close(fd)


def test_runnable_threads_falls_back_to_the_load_average(tmp_path, monkeypatch):
    monkeypatch.setattr(os, "getloadavg", lambda: (1.5, 1.0, 0.5))
    fd = _fd_of(tmp_path, "garbled\n")
    try:
        assert _cores.runnable_threads(fd) == pytest.approx(2.5)
    finally:
        os.close(fd)

    def no_load():
        raise OSError("no load average here")

    monkeypatch.setattr(os, "getloadavg", no_load)
    fd = _fd_of(tmp_path, "garbled\n")
    try:
        assert _cores.runnable_threads(fd) is None
    finally:
        os.close(fd)


@pytest.mark.parametrize(("running", "cores", "idle"), [(1, 2, True), (2, 2, False), (5, 2, False), (3, 4, True)])
def test_core_watch_idle_when_fewer_runnable_than_cores(tmp_path, running, cores, idle):
    watch = _cores.CoreWatch()
    os.close(watch._fd)
    watch._fd = _fd_of(tmp_path, f"0.10 0.20 0.30 {running}/300 4242\n")
    watch.cores = cores
    assert watch.idle() is idle


def test_free_cores_takes_this_thread_off(monkeypatch):
    reads = iter([3.0, 2.0, 2.0, 3.0])
    monkeypatch.setattr(_cores, "runnable_threads", lambda fd=None: next(reads))
    monkeypatch.setattr(_cores, "usable_cores", lambda: 4)
    # the others runnable: 2, 1, 1, 2 -> mean 1.5 of 4 cores
    assert _frames.free_cores(samples=4, interval_s=0.0) == pytest.approx(2.5)
    monkeypatch.setattr(_cores, "runnable_threads", lambda fd=None: None)
    assert _frames.free_cores(samples=2, interval_s=0.0) == 0.0
