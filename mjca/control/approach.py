"""Per-segment approach speeds of the obstacles and the predicted distance (SPEC 10.4).

A 30 Hz camera seen a frame late and an arm bounded in acceleration react 60-100 ms after an
obstacle moves. Each skeleton segment k gets its own estimate (never one global figure: in a
pincer one closing obstacle must not inflate the push on every segment):

    d_k(O, S)   the minimum envelope distance of the points O to segment k of the skeleton S
    v_raw_k     = -(d_k(O_new, S_prev) - d_k(O_prev, S_prev)) / (t_new - t_prev)
    v_k        <- v_k + beta (v_raw_k - v_k),   beta = 1 - exp(-(t_new - t_prev) / tau)

The new frame's points are measured against the *previous* frame's skeleton, so the arm's own
motion between the frames is not counted: v_k is the obstacle's speed towards segment k,
positive approaching (m/s). The predicted distance over the reaction time T_r is
``min_k(d_k - max(0, v_k) T_r)``, with d_k the new frame's per-segment distances.

A segment without points (or whose previous frame had none) has no speed (NaN, ``None`` in
``/mjca/distance``) and its filter restarts; a raw speed is clipped to ``max_speed`` so that
an obstacle coming into view (its nearest point jumping) does not read as a bullet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..distance import segment_minima

__all__ = ["ApproachEstimate", "ApproachEstimator", "frame_minima", "segment_distances", "segment_distances_many"]


def frame_minima(frame_result, points_base: np.ndarray | None = None):
    """The frame's per-segment distance for many skeletons at once: a function of (m, n+1, 3)
    skeletons, (n,) radii and an optional (n+1, 3) reference skeleton (for the pruning) that
    returns their (m, n) minimum envelope distances d_k, m. A ``FrameResult``'s own
    (``segment_minima``: its shadows, reaches and held points, issue 13: one distance
    everywhere); a frame with only a ``distance_at`` function: it, called once per segment and
    skeleton; else the distance of the (M, 3) points ``points_base`` (the frame's validated
    obstacles, base frame, m; None: none)."""
    minima = getattr(frame_result, "segment_minima", None)
    if callable(minima):
        return minima
    distance_at = getattr(frame_result, "distance_at", None)
    if callable(distance_at):
        def minima(skeletons, radii, reference=None):
            radii = np.asarray(radii, dtype=np.float64)
            return np.array([[distance_at(s[k:k + 2], radii[k:k + 1]).distance for k in range(len(radii))]
                             for s in np.asarray(skeletons, dtype=np.float64)], dtype=np.float64
                            ).reshape(-1, len(radii))
        return minima
    points = np.empty((0, 3)) if points_base is None else np.asarray(points_base, dtype=np.float64).reshape(-1, 3)

    def minima(skeletons, radii, reference=None):
        return segment_minima(points, skeletons, radii, reference=reference)
    return minima


def segment_distances(points_base: np.ndarray, skeleton: np.ndarray, radii: np.ndarray,
                      minima=None) -> np.ndarray:
    """(n,) minimum envelope distance d_k of the (M, 3) points to each of the n segments, m
    (inf for every segment when M = 0). skeleton: (n+1, 3) base frame, m; radii: (n,) m.

    ``minima``: the frame's own distance (``frame_minima``: its shadows, reaches and held
    points), so that the speeds are of the distance the pipeline measures (issue 13: one
    distance everywhere); None: the points'."""
    return segment_distances_many(points_base, np.asarray(skeleton, dtype=np.float64)[None], radii, minima)[0]


def segment_distances_many(points_base: np.ndarray, skeletons: np.ndarray, radii: np.ndarray,
                           minima=None) -> np.ndarray:
    """``segment_distances`` of each of the (m, n+1, 3) skeletons: (m, n), m (the first
    skeleton is the reference of the pruning, ``mjca.distance.segment_minima``)."""
    skeletons = np.asarray(skeletons, dtype=np.float64)
    if minima is not None:
        return np.asarray(minima(skeletons, radii), dtype=np.float64)
    return segment_minima(np.asarray(points_base, dtype=np.float64).reshape(-1, 3), skeletons, radii)


@dataclass(frozen=True)
class ApproachEstimate:
    """One frame's approach figures.

    Attributes:
        stamp: the frame's time, s.
        distances: (n,) per-segment minimum envelope distance d_k, m (inf without points).
        speeds: (n,) filtered approach speed v_k, m/s, positive approaching (NaN: none).
        predicted_distance: min_k(d_k - max(0, v_k) T_r), m (inf without points).
        reaction_time: T_r, s.
    """

    stamp: float
    distances: np.ndarray
    speeds: np.ndarray
    predicted_distance: float
    reaction_time: float

    def speeds_or_none(self) -> list[float | None]:
        """The speeds as JSON values: None where a segment has none."""
        return [float(v) if math.isfinite(v) else None for v in self.speeds]


class ApproachEstimator:
    """Filters each segment's approach speed across frames (module docstring).

    Args:
        radii: (n,) the segments' envelope radii, m.
        time_constant: tau of the first-order filter, s (> 0).
        reaction_time: T_r of the prediction, s (>= 0).
        max_speed: the bound on a raw speed, m/s (> 0).
    """

    def __init__(self, radii, time_constant: float, reaction_time: float, max_speed: float = 3.0):
        for name, value, low in (("time_constant", time_constant, 0.0), ("max_speed", max_speed, 0.0)):
            if not (math.isfinite(value) and value > low):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(reaction_time) and reaction_time >= 0.0):
            raise ValueError(f"reaction_time must be a finite number >= 0, got {reaction_time!r}")
        self.radii = np.asarray(radii, dtype=np.float64)
        self.time_constant = float(time_constant)
        self.reaction_time = float(reaction_time)
        self.max_speed = float(max_speed)
        self.reset()

    def reset(self) -> None:
        """Forget every frame (the next one has no speed)."""
        n = len(self.radii)
        self._stamp: float | None = None
        self._skeleton: np.ndarray | None = None
        self._distances = np.full(n, np.inf)
        self._speeds = np.full(n, np.nan)

    def update(self, points_base: np.ndarray, skeleton: np.ndarray, stamp: float,
               minima=None) -> ApproachEstimate:
        """Take a frame: its (M, 3) obstacle points and (n+1, 3) skeleton (base frame, m) at
        ``stamp`` (s, after the previous frame's; an older or equal stamp restarts the filter);
        ``minima``: the frame's distance (``frame_minima``; None: the points')."""
        skeleton = np.asarray(skeleton, dtype=np.float64)
        speeds = np.full(len(self.radii), np.nan)
        if self._stamp is not None and stamp > self._stamp:
            dt = stamp - self._stamp
            # both skeletons in one call, the new one the reference of its pruning
            distances, against_previous = segment_distances_many(points_base, np.stack([skeleton, self._skeleton]),
                                                                 self.radii, minima)
            seen = np.isfinite(against_previous) & np.isfinite(self._distances)
            change = np.where(seen, against_previous - np.where(seen, self._distances, 0.0), 0.0)
            raw = np.clip(-change / dt, -self.max_speed, self.max_speed)
            beta = 1.0 - math.exp(-dt / self.time_constant)
            old = self._speeds
            # a segment seen in both frames: filtered; seen for the first time: the raw speed
            filtered = np.where(np.isfinite(old), old + beta * (raw - old), raw)
            speeds = np.where(seen, filtered, np.nan)
        else:
            distances = segment_distances(points_base, skeleton, self.radii, minima)
        self._stamp = float(stamp)
        self._skeleton = skeleton.copy()
        self._distances = distances
        self._speeds = speeds
        return self.estimate(stamp, distances, speeds)

    def estimate(self, stamp: float, distances: np.ndarray, speeds: np.ndarray) -> ApproachEstimate:
        closing = np.where(np.isfinite(speeds), np.maximum(speeds, 0.0), 0.0)
        predicted = distances - closing * self.reaction_time
        return ApproachEstimate(
            float(stamp), distances.copy(), speeds.copy(), float(predicted.min()) if len(predicted) else math.inf,
            self.reaction_time,
        )
