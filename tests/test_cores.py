"""``mjca._cores``: the one reading of /proc/loadavg's running count behind the fast path's
second thread and the simulator's frames process (hand-written loadavg lines as the oracle)."""

import os

import numpy as np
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


def test_thread_choice_runs_the_count_whose_recent_frames_were_faster():
    """``ThreadChoice``: the counts alternate until each has half a window of times; then the
    one with the lower median runs and every ``explore_every``-th frame the other; when the
    times turn (two threads getting slower, as where the second core sleeps between a camera's
    frames), the choice follows within a window; a frame without an idle core runs on one
    thread and its time is not counted."""
    choice = _cores.ThreadChoice(window=8, explore_every=4)
    times = {1: 0.004, 2: 0.002}
    picks = []
    for _ in range(40):
        threads = choice.pick(True)
        picks.append(threads)
        choice.record(threads, times[threads])
    assert picks[:8] == [1, 2, 1, 2, 1, 2, 1, 2]  # four of each before choosing
    later = picks[8:]
    assert later.count(1) == sum(1 for f in range(9, 41) if f % 4 == 0)  # the exploring frames only
    assert all(t == 1 for f, t in zip(range(9, 41), later) if f % 4 == 0)
    times = {1: 0.004, 2: 0.006}  # two threads now the slower
    for _ in range(40):
        threads = choice.pick(True)
        picks.append(threads)
        choice.record(threads, times[threads])
    assert picks[-16:].count(2) == 4 and picks[-16:].count(1) == 12
    before = {k: list(v) for k, v in choice.times.items()}
    assert choice.pick(False) == 1  # no idle core: one thread, not counted
    choice.record(1, 1.0)
    assert {k: list(v) for k, v in choice.times.items()} == before
    choice.record(2, float("nan"))  # nothing picked since: ignored
    assert {k: list(v) for k, v in choice.times.items()} == before
    with pytest.raises(ValueError, match="window"):
        _cores.ThreadChoice(window=1)


def test_default_pipeline_learns_its_thread_count_and_keeps_its_results(panda):
    """A default ``Pipeline`` (threads=None) on two cores times its frames per thread count and
    runs the faster; whatever it picks, each frame's result is the one-thread pipeline's."""
    import mjca
    from mjca.camera import CameraIntrinsics

    if _cores.usable_cores() < 2:
        pytest.skip("one core: the default never runs a second thread")
    intr = CameraIntrinsics(96, 80, 70.0, 70.0, 47.5, 39.5)
    T = mjca.look_at((1.8, 0.0, 0.9), (0.4, 0.0, 0.4))
    default = mjca.Pipeline(panda, intr, T, mjca.PipelineParams())
    one = mjca.Pipeline(panda, intr, T, mjca.PipelineParams(), threads=1)
    rng = np.random.default_rng(3)
    for i in range(24):
        depth = np.full((80, 96), 1500, np.uint16)
        depth[20 + i % 7: 50, 30: 60 + i % 5] = 900 + rng.integers(0, 30, (30 - i % 7, 30 + i % 5))
        a, b = default.process(depth, panda.home), one.process(depth, panda.home)
        assert a.counts == b.counts
        np.testing.assert_array_equal(a.obstacles, b.obstacles)
        assert a.distance.distance == b.distance.distance
    choice = default._fast.thread_choice
    if choice.frames >= 8:  # frames with a core idle: both counts tried and timed (the frames' ends recorded)
        assert len(choice.times[1]) >= 4 and len(choice.times[2]) >= 4
