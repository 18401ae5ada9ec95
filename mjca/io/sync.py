"""Joint states buffered and interpolated to the stamps of depth images (a recording's frames).

A ``JointStateBuffer`` keeps the joint states of a time window, sorted by stamp (states may
arrive a little out of order), and gives the state at an image's stamp: linearly interpolated
between the states either side of it when both are within ``max_age_ns`` of it (a state at
exactly the stamp is used as is), otherwise None: the frame is skipped, never guessed. Memory
stays bounded however long the recording: states older than ``window_ns`` before the newest one
are dropped (in batches, so that dropping costs little), and never more than ``max_states``
are kept.
"""

from __future__ import annotations

import bisect

import numpy as np

__all__ = ["JointStateBuffer"]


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
