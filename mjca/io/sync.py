"""Joint states buffered and interpolated to the stamps of depth images (a recording's frames).

A ``JointStateBuffer`` keeps the joint states of a time window, sorted by stamp (states may
arrive a little out of order), and gives the state at an image's stamp: linearly interpolated
between the states either side of it when both are within ``max_age_ns`` of it (a state at
exactly the stamp is used as is), otherwise None: the frame is skipped, never guessed. Memory
stays bounded however long the recording: states older than ``window_ns`` before the newest one
are dropped (in batches, so that dropping costs little), and never more than ``max_states``
are kept.

``reorder_by_stamp`` puts frames that come out of header-stamp order (their log times out of
order, a camera driver's queue) back in stamp order, within a bounded window.
"""

from __future__ import annotations

import bisect
import heapq
from typing import Any, Iterator

import numpy as np

__all__ = ["JointStateBuffer", "REORDER_MAX_FRAMES", "reorder_by_stamp"]

#: Frames held back at most by ``reorder_by_stamp``, whatever the window (memory stays bounded).
REORDER_MAX_FRAMES = 256


class reorder_by_stamp:  # noqa: N801 -- used as a function that returns an iterator
    """``frames`` (objects with ``stamp_ns`` and ``index``) in header-stamp order: each is held
    back until a frame stamped ``window_ns`` later has come, or ``max_frames`` are held. A frame
    later than that (more than the window out of order) comes where it is, and the caller sees
    its stamp go back. ``window_ns`` 0 changes nothing. ``held``: frames held back now;
    ``close()`` closes ``frames``."""

    def __init__(self, frames: Iterator[Any], window_ns: int, max_frames: int = REORDER_MAX_FRAMES):
        if window_ns < 0 or max_frames < 1:
            raise ValueError(f"window_ns must be >= 0 and max_frames >= 1, got {window_ns}, {max_frames}")
        self._frames = frames
        self._source = iter(frames)
        self.window_ns = int(window_ns)
        self.max_frames = int(max_frames)
        self._heap: list[tuple[int, int, Any]] = []
        self._newest: int | None = None
        self._ended = False

    @property
    def held(self) -> int:
        return len(self._heap)

    def __iter__(self) -> "reorder_by_stamp":
        return self

    def __next__(self) -> Any:
        heap = self._heap
        while not self._ended:
            if heap and (heap[0][0] <= self._newest - self.window_ns or len(heap) > self.max_frames):
                return heapq.heappop(heap)[2]
            try:
                frame = next(self._source)
            except StopIteration:
                self._ended = True
                break
            if self.window_ns == 0 and not heap:
                return frame
            heapq.heappush(heap, (frame.stamp_ns, frame.index, frame))
            self._newest = frame.stamp_ns if self._newest is None else max(self._newest, frame.stamp_ns)
        if heap:
            return heapq.heappop(heap)[2]
        raise StopIteration

    def close(self) -> None:
        self._heap.clear()
        close = getattr(self._frames, "close", None)
        if close is not None:
            close()


class JointStateBuffer:
    """Joint states by stamp (ns), for interpolation at image stamps.

    Args:
        max_age_ns: the states either side of a stamp must be this close to it, ns.
        window_ns: states this much older than the newest one may be dropped, ns.
        max_states: never more states than this are kept.
    """

    #: states dropped at once, at the least (fewer, rarer list copies)
    TRIM_BATCH = 256

    def __init__(self, max_age_ns: int, window_ns: int, max_states: int = 200_000):
        if max_age_ns < 0 or window_ns < 0 or max_states < 1:
            raise ValueError(
                f"max_age_ns and window_ns must be >= 0 and max_states >= 1, got {max_age_ns}, {window_ns}, "
                f"{max_states}"
            )
        self.max_age_ns = int(max_age_ns)
        self.window_ns = int(window_ns)
        self.max_states = int(max_states)
        self._t: list[int] = []
        self._q: list[np.ndarray] = []
        self._v: list[np.ndarray | None] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest_ns(self) -> int | None:
        """The newest state's stamp, ns (None when empty)."""
        return self._t[-1] if self._t else None

    def add(self, stamp_ns: int, q: np.ndarray, qd: np.ndarray | None = None) -> None:
        """Keep the state ``q`` (n,) rad and ``qd`` (n,) rad/s or None at ``stamp_ns``. A state at a
        stamp already held goes after the one held, which ``at`` keeps giving."""
        t = self._t
        at = bisect.bisect_right(t, stamp_ns)
        t.insert(at, stamp_ns)
        self._q.insert(at, q)
        self._v.insert(at, qd)
        cut = bisect.bisect_left(t, t[-1] - self.window_ns)
        cut = max(cut, len(t) - self.max_states)
        if cut > self.TRIM_BATCH or (cut > 0 and len(t) > self.max_states):
            del t[:cut], self._q[:cut], self._v[:cut]

    def at(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray | None] | None:
        """(q, qd) at ``stamp_ns`` (copies; qd None unless both states hold velocities), or None
        when no state is at the stamp and the two either side are not both within ``max_age_ns``."""
        t = self._t
        j = bisect.bisect_left(t, stamp_ns)
        if j < len(t) and t[j] == stamp_ns:
            v = self._v[j]
            return self._q[j].copy(), None if v is None else v.copy()
        if j == 0 or j == len(t) or stamp_ns - t[j - 1] > self.max_age_ns or t[j] - stamp_ns > self.max_age_ns:
            return None
        t0, t1 = t[j - 1], t[j]
        w = (stamp_ns - t0) / (t1 - t0)
        q0, q1 = self._q[j - 1], self._q[j]
        q = q0 + w * (q1 - q0)
        v0, v1 = self._v[j - 1], self._v[j]
        qd = None if v0 is None or v1 is None else v0 + w * (v1 - v0)
        return q, qd
