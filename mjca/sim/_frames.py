"""Where ``simulate`` makes its frames: each frame's depth image (rendered, noise applied), its
``sensor_msgs/msg/Image`` bytes and its ``FrameResult``, in the order taken.

- ``ThreadFrames``: in a thread beside the control steps (``overlap``), or at once in the
  caller's thread. The thread shares the GIL with the control steps: Open3D and the compiled
  kernels release it, the Python around them does not.
- ``ProcessFrames``: in a process of its own (``spawn``), which builds its own ``ClosedLoop``
  of the same scenario (the same robot model, renderer, noise generator seeded alike and
  pipeline) and makes the frames one after another as they are submitted: the same images and
  results (numpy arrays pickled are the same numbers), on the other core, with no GIL shared.
  The child ignores SIGINT (a Ctrl-C reaches the whole process group): the parent closes the
  file and then ends it.

Both hand out ``concurrent.futures.Future`` s of (image bytes, ``FrameResult``); on the way out
(a context manager) the frames submitted are finished.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

__all__ = ["ThreadFrames", "ProcessFrames", "process_frames_possible", "free_cores", "make_frame", "frames_process",
           "PROCESS_MIN_DURATION_S"]

CAMERA_FRAME = "kinect2_ir_optical_frame"
#: the frames process's pipeline threads a frame (``Pipeline``'s ``threads``)
PIPELINE_THREADS = 1
#: the frames process's threads casting a frame's rays (``SceneRenderer``'s ``nthreads``), at
#: most the cores it may use: the cast is most of a frame, and the parent waits for the frame
#: (``benchmarks/RESULTS.md``, "mjca simulate faster than real time on every bundled scenario")
CAST_THREADS = 2
#: ``simulate`` makes the frames in a child process (by default, where a core stands idle)
#: where a scenario lasts this long, s: shorter, the child's start (imports, its own set-up:
#: a few seconds of a core) outweighs what it saves.
PROCESS_MIN_DURATION_S = 2.0


def make_frame(loop, encoder, q: np.ndarray, t: float, stamp: float, clock: dict | None = None):
    """(image bytes, ``FrameResult``) of the frame taken at (q, t), ``stamp`` s, by ``loop``
    (a ``ClosedLoop``). ``clock``: where given (the fast path), this thread's CPU and wall
    seconds added per stage under ``"cpu"`` and ``"wall"`` (rendering, noise, encoding,
    pipeline; not for an oracle run)."""
    if clock is None or loop.oracle is not None:
        depth = loop.render(q, t)
        image = encoder.depth_image(stamp, CAMERA_FRAME, depth)
        if loop.oracle is not None:
            return image, loop.pipeline.process_points(loop.oracle.points(t), q, stamp)
        return image, loop.pipeline.process(depth, q, stamp)
    marks = [(time.thread_time(), time.perf_counter())]
    depth = loop.noisy(*_marked(loop.exact_images(q, t), marks))
    image = _marked(encoder.depth_image(stamp, CAMERA_FRAME, _marked(depth, marks)), marks)
    result = _marked(loop.pipeline.process(depth, q, stamp), marks)
    for k, stage in enumerate(("rendering", "noise", "encoding", "pipeline")):
        for i, kind in enumerate(("cpu", "wall")):
            totals = clock.setdefault(kind, {})
            totals[stage] = totals.get(stage, 0.0) + marks[k + 1][i] - marks[k][i]
    return image, result


def _marked(value, marks: list):
    marks.append((time.thread_time(), time.perf_counter()))
    return value


class ThreadFrames:
    """The frames made in one thread of their own, in the order submitted, with ``overlap``; at
    once in the caller's thread otherwise (an interrupt waits for at most a frame or two)."""

    def __init__(self, loop, overlap: bool):
        from ..io.ros2_write import Ros2Encoder

        self._loop = loop
        self._encoder = Ros2Encoder()  # the thread's own
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="mjca-frames") if overlap else None
        #: CPU seconds per stage of the frames made in this process: none here (the caller's
        #: own clocks see them); ``ProcessFrames`` fills it from its child
        self.stats: dict = {}
        if overlap and not loop.reference:
            # this thread and the main thread each keep a core: casting on every core would
            # only make them wait for each other
            loop._scene.nthreads = 1

    def __enter__(self) -> "ThreadFrames":
        return self

    def __exit__(self, *exc) -> bool:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        return False

    def wait_ready(self) -> None:
        """Nothing to wait for (``ProcessFrames.wait_ready``'s counterpart)."""

    def _frame(self, q, t, stamp):
        return make_frame(self._loop, self._encoder, q, t, stamp)

    def submit(self, q: np.ndarray, t: float, stamp: float) -> Future:
        """The future (image bytes, ``FrameResult``) of the frame taken at (q, t), ``stamp`` s."""
        if self._executor is not None:
            return self._executor.submit(self._frame, q, t, stamp)
        future: Future = Future()
        future.set_result(self._frame(q, t, stamp))  # an error is raised here and now
        return future


def process_frames_possible() -> bool:
    """Whether this process may start a child: a daemonic one (a ``dask`` worker's) may not."""
    import multiprocessing

    return not multiprocessing.current_process().daemon


def free_cores(samples: int = 5, interval_s: float = 0.01) -> float:
    """About how many of the cores this process may run on stand idle now: their count less
    the other runnable threads (``mjca._cores.runnable_threads``, this thread's own taken off,
    the mean of ``samples`` reads ``interval_s`` apart). The count of now, not the load
    average: a run just finished by this very process (``mjca demo``'s first scenario) must
    not count against the next."""
    from .._cores import runnable_threads, usable_cores

    running = []
    for k in range(samples):
        if k:
            time.sleep(interval_s)
        r = runnable_threads()
        if r is None:
            return 0.0
        running.append(r - 1.0)
    return usable_cores() - sum(running) / len(running)


def frames_process(scenario, *, process: bool | None = None, overlap: bool = True, reference: bool = False,
                   oracle: bool = False) -> "ProcessFrames | None":
    """The ``ProcessFrames`` that ``simulate`` would start for ``scenario`` with these
    arguments (its own), started now, or None where it makes the frames in a thread: an
    oracle or reference run, no ``overlap``, a daemonic process (a ``dask`` worker), and with
    ``process`` None (the default), a scenario shorter than ``PROCESS_MIN_DURATION_S`` or no
    core standing idle (``free_cores``). Started before the caller's own heavy imports (this
    module needs none), the child's set-up runs beside them: hand it to ``simulate(...,
    frames=)``, which closes it."""
    if reference or oracle or not overlap or not process_frames_possible():
        return None
    if process is None:
        process = scenario.duration >= PROCESS_MIN_DURATION_S and free_cores() >= 1.0
    return ProcessFrames(scenario) if process else None


def _child(conn, scenario) -> None:
    """The frames process: a ``ClosedLoop`` of ``scenario``, then ("ready", None) sent; each
    (q, t, stamp) received is answered ("ok", (image, result)) or ("error", exception); None
    ends it, answered ("stats", CPU seconds per stage)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C, then ends this
    imports = time.process_time()  # spawn's: the modules of this one's arguments
    c0 = time.process_time()
    try:
        from .._cores import usable_cores
        from ..io.ros2_write import Ros2Encoder
        from .loop import ClosedLoop

        # the pipeline on one thread: the parent's control steps and the noise's draws keep the other core
        loop = ClosedLoop(scenario, frames_only=True, pipeline_threads=PIPELINE_THREADS)
        loop._scene.nthreads = min(CAST_THREADS, usable_cores())
        encoder = Ros2Encoder()
    except BaseException as exc:  # noqa: BLE001 -- the parent raises it at each frame
        failed = exc
    else:
        failed = None
    clock = {"imports": imports, "setup": time.process_time() - c0, "idle": 0.0}
    _send(conn, ("ready", None))  # (a failed set-up too: its error answers each frame)
    first = True
    while True:
        w0 = time.perf_counter()
        try:
            message = conn.recv()
        except EOFError:  # the parent is gone
            return
        if not first:  # waiting for the next frame's submission (the first: the parent's set-up)
            clock["idle"] += time.perf_counter() - w0
        first = False
        if message is None:
            clock["process"] = time.process_time() - c0
            _send(conn, ("stats", clock))
            return
        if failed is not None:
            _send(conn, ("error", failed))
            continue
        try:
            _send(conn, ("ok", make_frame(loop, encoder, *message, clock=clock)))
        except BaseException as exc:  # noqa: BLE001 -- raised by the parent at the frame's arrival
            _send(conn, ("error", exc))


def _send(conn, message) -> None:
    try:
        conn.send(message)
    except (BrokenPipeError, EOFError, OSError):
        pass  # the parent is gone
    except Exception as exc:  # noqa: BLE001 -- an exception that does not pickle
        conn.send(("error", RuntimeError(f"the frames process failed: {exc!r}")))


def _start(process) -> None:
    """Start ``process`` with SIGINT ignored, which it inherits (an ignored signal stays
    ignored across ``exec``, and Python then installs no handler of its own): a Ctrl-C during
    its imports would otherwise print its traceback and kill it. The caller's handler is back
    at once (a Ctrl-C in those milliseconds is lost); from a thread other than the main one,
    where handlers cannot be set, the child is started as it is."""
    import signal

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is None:
        process.start()  # handlers are the main thread's; None: one set outside Python, kept
        return
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        process.start()
    finally:
        signal.signal(signal.SIGINT, before)


class ProcessFrames:
    """The frames made in a child process (see the module), in the order submitted.

    Args:
        scenario: the ``Scenario`` (pickled to the child, which builds its own ``ClosedLoop``).

    The child starts at once, so that its set-up runs beside the caller's. ``stats`` holds,
    once closed, the child's CPU seconds: ``imports`` (before its set-up), ``setup`` (its
    ``ClosedLoop``), ``process`` (all after the imports), per stage its CPU and wall seconds
    (``cpu``, ``wall``: rendering, noise, encoding, pipeline), and ``idle``: the wall seconds
    it waited for a frame to be submitted (after the first): ``benchmarks/simulation.py``.
    """

    def __init__(self, scenario):
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        self.scenario = scenario
        self._conn, child_conn = context.Pipe()
        self._process = context.Process(target=_child, args=(child_conn, scenario), name="mjca-frames",
                                        daemon=True)
        _start(self._process)
        child_conn.close()
        self._futures: deque[Future] = deque()
        self._lock = threading.Lock()
        self._closed = False
        self._ready = threading.Event()
        self.stats: dict = {}
        self._receiver = threading.Thread(target=self._receive, name="mjca-frames-receiver", daemon=True)
        self._receiver.start()

    def __enter__(self) -> "ProcessFrames":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def wait_ready(self) -> None:
        """Wait until the child's set-up is done (or the child ended). Its imports and
        ``ClosedLoop`` take about twice the caller's set-up (3.7 s of CPU against 1.7 s, exp1):
        a loop begun beside them shares the cores with them, then waits at its first frame."""
        self._ready.wait()

    def submit(self, q: np.ndarray, t: float, stamp: float) -> Future:
        """The future (image bytes, ``FrameResult``) of the frame taken at (q, t), ``stamp`` s."""
        future: Future = Future()
        with self._lock:
            if self._closed:
                raise RuntimeError("the frames process is closed")
            self._futures.append(future)
            try:
                self._conn.send((np.array(q, dtype=np.float64), float(t), float(stamp)))
            except (BrokenPipeError, OSError) as exc:
                self._futures.pop()
                raise RuntimeError(f"the frames process ended (exit code {self._process.exitcode})") from exc
        return future

    def _receive(self) -> None:
        while True:
            try:
                kind, value = self._conn.recv()
            except (EOFError, OSError):
                break
            if kind == "stats":
                self.stats = value
                break
            if kind == "ready":
                self._ready.set()
                continue
            with self._lock:
                future = self._futures.popleft() if self._futures else None
            if future is None:
                continue
            if kind == "ok":
                future.set_result(value)
            else:
                future.set_exception(value)
        # the child ended: the frames not answered never will be
        self._ready.set()
        with self._lock:
            left, self._futures = list(self._futures), deque()
        for future in left:
            future.set_exception(RuntimeError(f"the frames process ended (exit code {self._process.exitcode})"))

    def close(self) -> None:
        """Finish the frames submitted, end the child (safe to call twice)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        self._receiver.join()
        self._process.join(timeout=30.0)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join()
        self._conn.close()
