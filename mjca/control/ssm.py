"""Speed and separation monitoring (ISO/TS 15066:2016, clause 5.5.4; SPEC 10.6): the protective
separation distance from its terms.

    S_p = v_h (T_r + T_s) + v_r T_r + B + C + Z_d + Z_r

v_h: the person's speed toward the robot (ISO 13855's 1.6 m/s, or the measured approach speed
where larger); T_r: the reaction time, from the moment the person is seen to the moment the
robot starts to stop (camera period + frame latency + processing + command latency); T_s and B:
the robot's stopping time and distance; v_r: the robot's speed toward the person at the closest
point; C: the intrusion distance (a body part reaching in before it is seen: the voxel size a
point can hide in); Z_d and Z_r: the perception's and the robot's position uncertainties.

The stop is the one mjca's controller makes: every joint decelerates along its own velocity at
a common rate that ends all of them together, each within its own deceleration limit, so that
T_s = max_i |qd_i| / a_i and the velocity of every robot point falls linearly to 0 (to first
order in the posture change): B = v_r T_s / 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["CLOSING_WEIGHT", "CONE_ROWS", "MAX_CONE_ANGLE", "OPENING_WEIGHT", "Monitoring", "SSMParams",
           "SeparationMonitor", "SeparationTerms", "closing_rows", "cone_normals", "cone_rows", "damper_approach_speeds",
           "normal_cones",
           "opens_separation", "predicted_closing_rows", "protective_at_rest", "protective_separation", "reaction_time",
           "separation_speed_cap",
           "speed_scale", "stop_step", "stopping"]

#: How many times a closing row's shortfall (``closing_rows``) costs in the QP escape what a
#: velocity damper's does (the rows are scaled by it). The QP's L1 slack penalty would be exact
#: (a row met wherever the acceleration box allows it) once the weight exceeds the row's Lagrange
#: multiplier in damper units, the dampers' shortfall one m/s of closing buys back: up to a
#: dozen dampers of a pincer, each through a gradient ratio of order 1. Measured on ``squeeze``:
#: at 100 the first rows stayed within 0.014 m/s; at 1000 (and 100 for ``OPENING_WEIGHT``)
#: proxsuite once failed to solve, and the run closed more.
CLOSING_WEIGHT = 100.0

#: The weight of ``closing_rows``' second rows (the opening margin): above a damper's, below
#: the first rows'.
OPENING_WEIGHT = 10.0

#: How many rows stand for a normal-uncertainty cone (``cone_normals``): the fewest whose
#: polygon of normals is a cone in 3-D (4: a square, each tilted by atan(sqrt(2) tan theta)).
CONE_ROWS = 4

#: rad: the widest tilt of a cone's rows (``cone_normals``). Rows tilted by 90 degrees or more
#: from the normal leave no velocity but zero that keeps them all (their dual cone is empty):
#: 80 degrees keeps a receding cone of at least 10 degrees half-angle.
MAX_CONE_ANGLE = math.radians(80.0)


@dataclass(frozen=True)
class SSMParams:
    """The terms of S_p that are parameters (ISO/TS 15066 5.5.4.2.3), SI units.

    Attributes:
        human_speed: v_h, m/s (ISO 13855's walking speed, 1.6; a measured approach speed that
            is larger replaces it).
        command_latency: s, from a command leaving mjca to the arm acting on it (the robot
            controller's cycle and bus; Franka's FCI runs at 1 kHz: 0.001 s plus a cycle).
        intrusion_distance: C, m; None: the pipeline's voxel size.
        perception_uncertainty: Z_d, m: how much farther the perceived distance may read than
            the truth (``mjca evaluate``'s perception_bias_max_m bounds it in simulation).
        position_uncertainty: Z_r, m: the arm's own position error (Panda: +-0.1 mm
            repeatability; the envelope's padding covers calibration).
    """

    human_speed: float = 1.6
    command_latency: float = 0.002
    intrusion_distance: float | None = None
    perception_uncertainty: float = 0.01
    position_uncertainty: float = 0.001

    def __post_init__(self) -> None:
        for name in ("human_speed", "command_latency", "perception_uncertainty", "position_uncertainty"):
            value = getattr(self, name)
            if isinstance(value, bool) or not math.isfinite(float(value)) or float(value) < 0:
                raise InputError(f"{name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        c = self.intrusion_distance
        if c is not None:
            if isinstance(c, bool) or not math.isfinite(float(c)) or float(c) < 0:
                raise InputError(f"intrusion_distance must be >= 0 (m) or None, got {c!r}")
            object.__setattr__(self, "intrusion_distance", float(c))


@dataclass(frozen=True)
class SeparationTerms:
    """S_p and its terms, m (and s), as ``protective_separation`` formed them."""

    protective_separation: float
    human: float          # v_h (T_r + T_s)
    robot: float          # v_r T_r
    stopping_distance: float  # B
    intrusion: float      # C
    perception: float     # Z_d
    position: float       # Z_r
    reaction_time: float  # T_r
    stopping_time: float  # T_s
    human_speed: float    # v_h used


def reaction_time(camera_period: float, latency: float, processing: float, command_latency: float) -> float:
    """T_r = camera period + frame latency + processing + command latency, s (each >= 0).

    The camera period counts because a person can move just after a frame was taken: the
    next one shows it a period later."""
    terms = {"camera_period": camera_period, "latency": latency, "processing": processing,
             "command_latency": command_latency}
    for name, value in terms.items():
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be finite and >= 0 (s), got {value!r}")
    return float(camera_period + latency + processing + command_latency)


def stopping(qd: np.ndarray, deceleration: np.ndarray, v_r: float) -> tuple[float, float]:
    """(T_s, B): the stopping time (s) and distance (m) of the robot point moving at ``v_r``
    (m/s, toward the person; <= 0 counts as 0) when every joint stops together within its own
    limit: T_s = max_i |qd_i| / a_i, B = max(v_r, 0) T_s / 2.

    Args:
        qd: (n,) joint velocities, rad/s. deceleration: (n,) per-joint limits, rad/s^2, > 0.
    """
    qd = np.asarray(qd, dtype=np.float64)
    a = np.asarray(deceleration, dtype=np.float64)
    if qd.shape != a.shape or qd.ndim != 1:
        raise ValueError(f"qd and deceleration must be (n,) vectors of one size, got {qd.shape} and {a.shape}")
    if not (np.isfinite(qd).all() and np.isfinite(a).all() and (a > 0).all()):
        raise ValueError(f"qd must be finite and deceleration finite and > 0, got {qd} and {a}")
    if not math.isfinite(v_r):
        raise ValueError(f"v_r must be finite, got {v_r!r}")
    t_s = float(np.max(np.abs(qd) / a)) if len(qd) else 0.0
    return t_s, max(float(v_r), 0.0) * t_s / 2.0


def protective_separation(params: SSMParams, *, reaction: float, stopping_time: float, stopping_distance: float,
                          v_r: float, intrusion: float, approach_speed: float | None = None) -> SeparationTerms:
    """S_p = v_h (T_r + T_s) + v_r T_r + B + C + Z_d + Z_r (ISO/TS 15066 5.5.4.2.3).

    Args:
        params: the parameter terms. reaction: T_r, s. stopping_time: T_s, s.
        stopping_distance: B, m. v_r: the robot's speed toward the person, m/s (<= 0: the
            robot moves away and its term is 0, as the standard's worst case allows no credit).
        intrusion: C where ``params.intrusion_distance`` is None (the voxel size), m.
        approach_speed: the measured speed of the person toward the robot, m/s; it replaces
            ``params.human_speed`` where larger (None or NaN: not measured).
    """
    for name, value in (("reaction", reaction), ("stopping_time", stopping_time),
                        ("stopping_distance", stopping_distance), ("intrusion", intrusion)):
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    v_h = params.human_speed
    if approach_speed is not None and math.isfinite(approach_speed):
        v_h = max(v_h, float(approach_speed))
    c = params.intrusion_distance if params.intrusion_distance is not None else float(intrusion)
    human = v_h * (reaction + stopping_time)
    robot = max(float(v_r), 0.0) * reaction
    total = human + robot + stopping_distance + c + params.perception_uncertainty + params.position_uncertainty
    return SeparationTerms(total, human, robot, float(stopping_distance), c, params.perception_uncertainty,
                           params.position_uncertainty, float(reaction), float(stopping_time), v_h)


def speed_scale(separation: float, protective: float, margin: float) -> float:
    """The task's time rate in [0, 1]: 0 at or below S_p, 1 at or above S_p + margin, linear
    between (separation, protective, margin in m; margin > 0; an infinite separation: 1).

    Why linear: it is continuous (no step of the task's speed as a frame arrives), monotone,
    and it reaches 0 exactly at S_p, where the standard wants the robot stopped, while a
    separation closing at the task's own speed v approaches S_p only exponentially (d' =
    -v (d - S_p) / margin): the task alone never drives the separation below S_p. The margin is
    a distance, not a time: the band the person covers in margin / v_h (0.31 s at 1.6 m/s for
    ``ControlParams.slowdown_margin``'s 0.5 m)."""
    if not (math.isfinite(margin) and margin > 0):
        raise ValueError(f"margin must be finite and > 0 (m), got {margin!r}")
    if math.isnan(separation) or not math.isfinite(protective):
        raise ValueError(f"separation must not be NaN and protective finite, got {separation!r}, {protective!r}")
    return float(min(max((separation - protective) / margin, 0.0), 1.0))


def stop_step(qd: np.ndarray, deceleration: np.ndarray, h: float) -> np.ndarray:
    """(n,) the joint velocities h s into the stop of ``stopping``: every joint decelerates
    along its own velocity at the common rate that ends all of them at T_s = max_i |qd_i| /
    a_i, so qd(h) = qd (1 - h / T_s), and 0 once T_s <= h. Joint i decelerates at |qd_i| / T_s
    <= a_i (its own limit; the stopping joint at exactly a_i); stepping it again gives the same
    straight ramp (T_s falls by h a step).

    Args:
        qd: (n,) rad/s. deceleration: (n,) rad/s^2, > 0. h: the step, s (> 0)."""
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"h must be finite and > 0 (s), got {h!r}")
    qd = np.asarray(qd, dtype=np.float64)
    t_s, _ = stopping(qd, deceleration, 0.0)
    if t_s <= h:
        return np.zeros_like(qd)
    return qd * (1.0 - h / t_s)


def closing_rows(a: np.ndarray, distance: np.ndarray, protective: float | None, band: float, gain: float,
                 opening: float = 0.0, tie: float = 0.0, weight: float = CLOSING_WEIGHT,
                 opening_weight: float = OPENING_WEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """The QP escape's rows of SSM's "no approach below S_p" (ISO/TS 15066 lets the robot move
    below S_p only away from the person): velocity dampers that allow no approach and demand
    no recession, on the separation (the smallest distance) and on S_p.

    With d_0 = min(min_j d_j, S_p), r_j = d_j - d_0 >= 0 and the share s_j = max(r_j - tie, 0)
    / (band - tie) in [0, 1), each damper j with r_j < band gets the row (weight ``weight``)

        a_j qd >= -gain s_j

    and each within ``tie`` of the closest (r_j <= tie) a second one (weight ``opening_weight``)

        a_j qd >= opening

    The closest point below S_p, and every point within ``tie`` of it (a perception error
    apart: any of them may be the true closest), may not approach its obstacle point at all
    (measured on ``squeeze``: without the tie, a small object seen 7 mm farther than a board it
    truly was nearer than was closed on at 0.03 m/s); a point farther than that approaches no
    faster than it could while staying clear of becoming the closest (so the closest point does
    not switch onto one already closing); above S_p the closest slows to 0 as it nears S_p +
    tie (the perception margin).
    Each bound is continuous in the distances (a point enters the band allowed ``gain``). The
    second row, ranked below the first, asks the tied points to recede at ``opening``
    (``ControlParams.opening_speed``, what the forces mode counts as opening): a margin for the
    perceived point and normal not being the true surface's (measured on ``squeeze``: with the
    first rows alone the true clearance closed at 0.012-0.017 m/s while the perceived one did
    not). Ranked below, so that where the tied points stand on both sides (a pincer) and no
    motion recedes from all, the QP gives up the margin, not the "no approach".

    Why rows and not a smaller ``stop_distance``: between two obstacles the dampers ask the
    segment to recede from both at once, which it cannot; their least-violation slack then
    trades one for the other and the escape closes on one obstacle at 0.05-0.13 m/s (measured
    on ``squeeze``, where S_p reached 0.25-0.56 m against the dampers' 0.20 m). The rows rank
    "do not close" above "recede at the damper's rate": they are scaled by their weight, so
    their slack costs that many times a damper's, and the QP meets them wherever the
    acceleration box allows (a hard row would leave the QP infeasible where it does not).
    qd = 0 meets every first row, so they never take an escape away, and the still-world test
    of "no escape" is the dampers' alone. Only the rows near the closest point: a far point's
    rows would compete for the few hundredths of a rad/s the acceleration box gives per step
    (measured: with rows at every damper below S_p the closest point closed at 0.04-0.08 m/s
    while the box served a far point's).

    Args:
        a: (m, n_q) the dampers' rows (the distance's rate per joint velocity, m/rad).
        distance: (m,) their distances, m. protective: S_p, m (None: ssm off, no rows).
        band: m, > tie. gain: the approach allowed at the band's edge, m/s. opening: the
            recession asked of the tied points, m/s (>= 0). tie: m, >= 0. weight,
            opening_weight: > 0.

    Returns:
        ((r, n_q) weighted rows, (r,) weighted bounds): the first rows, then the second.
    """
    from .._escape_kernels import closing_rows_into  # the law's one body, which the QP step's kernel calls

    a = np.ascontiguousarray(a, dtype=np.float64)
    nq = a.shape[1] if a.ndim == 2 else 0
    if protective is None or len(a) == 0:
        return np.empty((0, nq)), np.empty(0)
    distance = np.ascontiguousarray(distance, dtype=np.float64)
    rows, bounds = np.empty((2 * len(a), nq)), np.empty(2 * len(a))
    k = closing_rows_into(a, distance, float(protective), float(band), float(gain), float(opening), float(tie),
                          float(weight), float(opening_weight), rows, bounds)
    return rows[:k], bounds[:k]


def damper_approach_speeds(points: np.ndarray, segments: np.ndarray, skeleton: np.ndarray, radii: np.ndarray,
                           previous, dt: float, link: float, time_constant: float,
                           max_speed: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Each damper's obstacle's own approach speed (SPEC 10.4, per obstacle where
    ``mjca.control.approach`` is per segment): ((P,) m/s, positive approaching, NaN: none;
    (P,) the dampers' distances at ``skeleton``, m, for the next frame's ``previous``).

    A damper j (obstacle point O_j of segment k_j; ``escape.obstacle_damper_points``: one per
    obstacle and segment) is the obstacle of the previous frame's damper of the same segment
    nearest it, if nearer than ``link`` (the dampers' separation: two obstacles' dampers are
    farther apart). Both distances are taken on the previous frame's skeleton, so that the
    arm's motion between the frames is not counted (as ``approach``'s):

        v_raw_j = -(d_k(O_j, S_prev) - d_k(O_prev, S_prev)) / dt,  clipped to +-max_speed
        v_j     = v_prev + beta (v_raw_j - v_prev),  beta = 1 - exp(-dt / tau)  (v_prev NaN: v_raw_j)

    Why: the segment's speed is that of its nearest obstacle only; a second obstacle that
    approaches while the first is the nearest reads 0 (measured on ``pincer_board``: the sphere
    falling at 1 m/s beside the board, the segment's speed about 0 until the sphere was the
    nearest).

    Args:
        points: (P, 3) this frame's damper points, m; segments: (P,) theirs. skeleton: (n+1, 3)
            the arm's skeleton at this frame, m; radii: (n,) m. previous: the last frame's
            (points (Q, 3), segments (Q,), skeleton (n+1, 3), distances (Q,), speeds (Q,)), or
            None. dt: s since it (> 0). link, time_constant, max_speed: m, s, m/s (> 0).
    """
    from ..distance import project_onto_segments

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    segments = np.asarray(segments, dtype=np.int64)
    radii = np.asarray(radii, dtype=np.float64)
    rows = np.arange(len(points))
    distances = project_onto_segments(points, skeleton, radii).envelope_distance[rows, segments] if len(points) \
        else np.empty(0)
    speeds = np.full(len(points), np.nan)
    if previous is None or not len(points) or not (math.isfinite(dt) and dt > 0):
        return speeds, distances
    old_points, old_segments, old_skeleton, old_distances, old_speeds = previous
    if not len(old_points):
        return speeds, distances
    gap = np.linalg.norm(points[:, None] - old_points[None], axis=2)
    gap = np.where(segments[:, None] == old_segments[None], gap, np.inf)
    match = np.argmin(gap, axis=1)
    seen = gap[rows, match] < link
    if not seen.any():
        return speeds, distances
    against = project_onto_segments(points[seen], old_skeleton, radii).envelope_distance[
        np.arange(int(seen.sum())), segments[seen]]
    raw = np.clip(-(against - old_distances[match[seen]]) / dt, -max_speed, max_speed)
    old = old_speeds[match[seen]]
    beta = 1.0 - math.exp(-dt / time_constant)
    speeds[seen] = np.where(np.isfinite(old), old + beta * (raw - old), raw)
    return speeds, distances


def predicted_closing_rows(a: np.ndarray, distance: np.ndarray, approach: np.ndarray, horizon: float,
                           protective: float, band: float, gain: float, tie: float,
                           weight: float = CLOSING_WEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """``closing_rows``' first rows ("no approach", the band's allowance) on the distances
    predicted over ``horizon``, d_j - max(0, v_j) T (SPEC 10.4), where they are tighter than the
    rows on the distances as they are: the rows of the points that may become the closest
    within a reaction time because their obstacle approaches.

    Why: ``closing_rows`` lets a point up to the band farther than the closest be approached,
    as fast as it could be without becoming the closest by the arm's motion; an obstacle that
    itself approaches makes it the closest sooner, before the arm can brake (measured on
    ``pincer_board``: the arm receding from the board at 0.36 m/s was allowed 0.4 m/s toward
    a sphere 4 cm farther, falling at 1 m/s; the sphere became the closest 15 ms later, the arm
    closing on it at 0.42 m/s below S_p). On the predicted distances the sphere is tied with
    the closest T_r ahead, and approaching it is not allowed. Kept beside the rows as they are
    (the closest point now stays the closest now); each damper's bound is the larger of the two.

    In both (the rows as they are and ahead), a damper's band allowance gain s_j is less the
    speed at which its obstacle gains on the closest damper's, max(v_j - v_0, 0) (v_0 = 0 where
    S_p is below every distance: S_p does not move with the obstacles), never below 0: the
    bound is -max(gain s_j - max(v_j - v_0, 0), 0). Why: s_j is a velocity damper on r_j =
    d_j - d_0, which shrinks at the arm's approach plus v_j - v_0; counting only the arm's let
    the arm approach a point whose obstacle was itself becoming the closest (measured: on
    ``pincer`` the arm closed at 0.02 m/s below S_p, 0.006 s, now 0 s at 189 mm against 167;
    on ``pincer_board`` 0.044 -> 0.032 s at 110 mm against 107).

    Args:
        a: (c, n_q) the dampers' rows, m/rad. distance: (c,) their distances, m. approach:
            (c,) their obstacles' approach speeds, m/s (NaN: none; <= 0: not moving closer).
        horizon: T, s (>= 0). protective: S_p, m. band, gain, tie, weight: ``closing_rows``'.

    Returns:
        ((k, n_q) weighted rows, (k,) weighted bounds), k <= c: the dampers whose predicted
        bound is the larger (or the only one), in their order.
    """
    from .._ssm_kernels import predicted_rows_into  # the law's one body, which the QP step calls

    a = np.ascontiguousarray(a, dtype=np.float64)
    c, nq = a.shape
    distance = np.ascontiguousarray(distance, dtype=np.float64)
    approach = np.ascontiguousarray(approach, dtype=np.float64)
    if distance.shape != (c,) or approach.shape != (c,):
        raise ValueError(f"distance and approach must be ({c},), got {distance.shape} and {approach.shape}")
    if not (math.isfinite(horizon) and horizon >= 0):
        raise ValueError(f"horizon must be finite and >= 0 (s), got {horizon!r}")
    rows, bounds = np.empty((2 * c, nq)), np.empty(4 * c)
    k, _ = predicted_rows_into(a, distance, np.arange(c), approach, np.empty(0, dtype=np.int64), np.empty(0),
                               float(horizon), float(protective),
                               float(band), float(gain), float(tie), float(weight), np.zeros(nq), rows, bounds,
                               np.empty((2 * c, nq)), np.empty(3 * c))
    return rows[:k].copy(), bounds[:k].copy()


def normal_cones(points: np.ndarray, damper_points: np.ndarray, damper_segments: np.ndarray, skeleton: np.ndarray,
                 radii: np.ndarray, window: float, link: float, offsets: np.ndarray | None = None,
                 damper_index: np.ndarray | None = None) -> np.ndarray:
    """(m,) rad: each damper's normal-direction uncertainty, the half-angle theta_j of the cone
    of normals of its obstacle's points that may be the obstacle's true nearest point.

    The damper's normal n_j is the direction from its obstacle point O_j to the nearest point
    of its segment's axis. The perceived points are the visible side's; the true nearest point
    of the obstacle may be any of its points whose envelope distance to the segment is within
    ``window`` of d_j (the perception's error on each distance: ``closing_rows``' tie), and a
    row "no approach along n_j" does not keep the arm from closing on the surface there along
    its own normal (measured on ``squeeze``: 3-4 degrees between the nearest visible point's
    normal and the sphere's true one; along the surface at 1 m/s that closes at 0.02-0.07 m/s).
    theta_j is the largest angle between n_j and the normal of such a point q (from q to the
    nearest point of the same segment's axis) among the points of O_j's obstacle: the chain of
    points less than ``link`` apart that holds O_j (as ``escape.obstacle_damper_points`` groups
    them), chained among the points whose envelope distance is at most the largest d_j +
    ``window``.

    With ``offsets`` each point stands for its segment (shadow, reach: ``FrameResult.segments``,
    the dampers' own distance, ``ControlParams.damper_distance = "pipeline"``): a point's
    distance and normal are those of its segment's closest pair with the skeleton segment, and
    each damper names its segment by ``damper_index`` (its point, the segment's nearest at this
    skeleton, ``_control_kernels.damper_points_at``, is in general none of the seen points).

    Args:
        points: (M, 3) the frame's obstacle points, base frame, m (the damper points among them).
        damper_points: (m, 3) the dampers' obstacle points O_j, m; damper_segments: (m,) k_j.
        skeleton: (n+1, 3) m; radii: (n,) m. window: m, >= 0. link: m, > 0.
        offsets: (M, 3) each point's segment, m; None: the points themselves.
        damper_index: (m,) int, the index into ``points`` of each damper's point (or segment);
            None: found by position.

    Returns (m,) theta_j in [0, pi] (0 where O_j is not among ``points`` or has no neighbour in
    the window)."""
    from scipy.spatial import cKDTree

    from ..distance import project_onto_segments
    from .avoidance import point_chains

    if not (math.isfinite(window) and window >= 0 and math.isfinite(link) and link > 0):
        raise ValueError(f"window must be >= 0 and link > 0 (m), got {window!r}, {link!r}")
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    damper_points = np.asarray(damper_points, dtype=np.float64).reshape(-1, 3)
    damper_segments = np.asarray(damper_segments, dtype=np.int64)
    theta = np.zeros(len(damper_points))
    if len(points) == 0 or len(damper_points) == 0:
        return theta
    radii = np.asarray(radii, dtype=np.float64)
    own = project_onto_segments(damper_points, skeleton, radii)
    d_own = own.envelope_distance[np.arange(len(damper_points)), damper_segments]
    proj = project_onto_segments(points, skeleton, radii, offsets=offsets)
    near = np.flatnonzero(proj.envelope_distance.min(axis=1) <= d_own.max() + window)
    if near.size == 0:
        return theta
    label = point_chains(points[near], link)
    if damper_index is None:
        gap, where = cKDTree(points[near]).query(damper_points)
    else:  # each damper's own segment among the near ones (-1: not near)
        position = np.full(len(points), -1, dtype=np.int64)
        position[near] = np.arange(near.size)
        where = position[np.asarray(damper_index, dtype=np.int64)]
        gap = np.where(where >= 0, 0.0, np.inf)
    # every near point's unit normal to every segment, once (not once per damper)
    normals = proj.closest[near] - proj.obstacle[near]  # (N, n, 3)
    length = np.sqrt(np.add.reduce(normals * normals, axis=-1))  # as np.linalg.norm(axis=-1)
    usable = length > 1e-12
    normals = normals / np.where(usable, length, 1.0)[..., None]
    envelope = proj.envelope_distance[near]  # (N, n)
    rows = np.arange(len(damper_points))
    own_normal = own.closest[rows, damper_segments] - damper_points  # (m, 3)
    own_length = np.array([np.linalg.norm(v) for v in own_normal])
    found = (gap <= 1e-9) & (own_length >= 1e-12)  # O_j a point of this frame, with a normal
    if not found.any():
        return theta
    js = rows[found]
    ks = damper_segments[js]
    n_j = own_normal[js] / own_length[js, None]
    # (m', N): whether each near point is a candidate of damper j (its obstacle, within the window)
    chosen = ((label[None, :] == label[where[js]][:, None]) & (envelope[:, ks].T <= (d_own[js] + window)[:, None])
              & usable[:, ks].T)
    per_segment = [np.ascontiguousarray(normals[:, k]) for k in range(normals.shape[1])]
    cosine = np.array([per_segment[k] @ n for k, n in zip(ks, n_j)]).reshape(len(js), -1)  # (m', N)
    least = np.where(chosen, cosine, np.inf).min(axis=1)
    has = np.isfinite(least)
    theta[js[has]] = np.arccos(np.clip(least[has], -1.0, 1.0))  # arccos falls: the widest normal
    return theta


def cone_normals(normal: np.ndarray, theta: np.ndarray, count: int = CONE_ROWS) -> np.ndarray:
    """(c, count, 3) unit normals whose cone holds every direction within theta of ``normal``:
    n_i = cos(t) n + sin(t) (cos(phi_i) e_1 + sin(phi_i) e_2), phi_i = 2 pi i / count, with
    tan(t) = tan(theta) / cos(pi / count) (the polygon the n_i span at unit height then
    circumscribes the circle of radius tan(theta)), t capped at ``MAX_CONE_ANGLE``.

    Why: a velocity v with n_i^T v >= 0 for every i has m^T v >= 0 for every unit m within theta
    of n (m is a nonnegative combination of the n_i): a polyhedral inner approximation of "no
    approach along any normal of the cone", linear in v, so a QP row each.

    Args:
        normal: (c, 3) unit normals. theta: (c,) half-angles, rad, in [0, pi/2). count: >= 3."""
    from .._ssm_kernels import cone_normals_all  # the law's one body, which the speed cap's test calls

    normal = np.ascontiguousarray(normal, dtype=np.float64).reshape(-1, 3)
    theta = np.ascontiguousarray(theta, dtype=np.float64).reshape(-1)
    if count < 3:
        raise ValueError(f"count must be >= 3 (a cone in 3-D), got {count!r}")
    if theta.shape[0] != normal.shape[0] or not (np.isfinite(theta).all() and (theta >= 0).all()):
        raise ValueError(f"theta must be ({normal.shape[0]},) finite and >= 0, got {theta!r}")
    out = np.empty((len(normal), int(count), 3))
    cone_normals_all(normal, theta, int(count), MAX_CONE_ANGLE, out)
    return out


def cone_rows(points: np.ndarray, segments: np.ndarray, skeleton: np.ndarray, jacobians: np.ndarray,
              theta: np.ndarray, count: int = CONE_ROWS) -> np.ndarray:
    """(c, count, n_q) the rows n_i^T J_P of ``cone_normals`` around each damper's normal, m/rad:
    at the point P of segment k nearest the obstacle point O (sigma along the axis, J_P =
    (1 - sigma) J_k + sigma J_(k+1), the interpolation of ``damper_rows``), n = (P - O) / |P - O|.
    A point on the axis (|P - O| < 1e-12) gets zero rows (it constrains nothing).

    Args:
        points: (c, 3) m; segments: (c,); skeleton: (n+1, 3) m; jacobians: (n+1, 3, n_q) m/rad;
        theta: (c,) rad."""
    from .._ssm_kernels import cone_rows_all  # the law's one body, which the speed cap's test calls

    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    segments = np.ascontiguousarray(segments, dtype=np.int64).reshape(-1)
    theta = np.ascontiguousarray(theta, dtype=np.float64).reshape(-1)
    jacobians = np.ascontiguousarray(jacobians, dtype=np.float64)
    if count < 3 or segments.shape != (len(points),) or theta.shape != (len(points),):
        raise ValueError(f"count must be >= 3 and segments, theta ({len(points)},), got {count!r}, "
                         f"{segments.shape}, {theta.shape}")
    out = np.empty((len(points), int(count), jacobians.shape[2]))
    cone_rows_all(points, segments, np.ascontiguousarray(skeleton, dtype=np.float64), jacobians, theta, int(count),
                  MAX_CONE_ANGLE, out)
    return out


def protective_at_rest(terms: SeparationTerms) -> float:
    """S_p,0 = v_h T_r + C + Z_d + Z_r, m: S_p of a robot at rest (T_s = B = 0, v_r = 0) with the
    v_h, T_r, C, Z_d and Z_r of ``terms``. A robot point that does not approach (v_r <= 0) and
    moves at qd has S_p = S_p,0 + v_h T_s(qd)."""
    from .._ssm_kernels import at_rest  # the formula's one body, which the speed cap's test calls

    return float(at_rest(terms.human_speed, terms.reaction_time, terms.intrusion, terms.perception, terms.position))


def separation_speed_cap(separation: float, terms: SeparationTerms, deceleration: np.ndarray) -> np.ndarray | None:
    """(n,) rad/s: the joint speeds at which S_p does not exceed the separation, |qd_i| <=
    a_i T_max with T_max = (d - S_p,0) / v_h; None where none does (d <= S_p,0).

    S_p,0 = v_h T_r + C + Z_d + Z_r is S_p at rest (T_s = 0, v_r = 0, B = 0), with the v_h,
    T_r, C, Z_d, Z_r of ``terms``. Within the cap T_s = max_i |qd_i| / a_i <= T_max, so for a
    robot point that does not approach (v_r <= 0, as ``closing_rows`` asks below S_p)
    S_p = v_h (T_r + T_s) + C + Z_d + Z_r <= d: the separation is not below S_p, whatever the
    direction of the motion. This is the standard's speed scaling applied to the robot's own
    term: S_p grows with the robot's speed (v_h T_s is 0.16-0.3 m for an escape at 1-2 rad/s),
    so a fast motion between obstacles that the arm could stand still beside puts the arm below
    S_p by itself (measured on ``squeeze``: the obstacles still 0.18 m away, S_p at rest 0.141
    m, the escape's least violation at the joints' velocity limits, S_p 0.2-0.33 m).

    Args:
        separation: d, m. terms: this step's ``protective_separation``. deceleration: (n,) a_i,
            rad/s^2, > 0."""
    from .._ssm_kernels import cap_time  # the law's one body, which the speed cap's test calls

    t_max = cap_time(float(separation), terms.human_speed, terms.reaction_time, terms.intrusion, terms.perception,
                     terms.position)
    if math.isnan(t_max):
        return None
    return np.asarray(deceleration, dtype=np.float64) * t_max


def opens_separation(a: np.ndarray, distance: np.ndarray, protective: float, tie: float, opening: float,
                     qd: np.ndarray, cones=None) -> bool:
    """Whether qd opens the separation: every damper within ``tie`` of the closest (``closing_rows``'
    tied points, d_j - min(min_k d_k, S_p) <= tie) recedes at least ``opening`` m/s, a_j qd >=
    opening, and, where ``cones`` is given, along every normal of its normal-uncertainty cone
    (``cone_rows``: c_ji qd >= opening for each i; a zero row, no cone, counts as met; a damper
    with theta 0 has none). True without dampers.

    Args:
        a: (m, n_q) the dampers' rows, m/rad; distance: (m,) m; protective: S_p, m; tie: m;
            opening: m/s; qd: (n_q,) rad/s. cones: None, or (points (m, 3) m, segments (m,),
            skeleton (n+1, 3) m, jacobians (n+1, 3, n_q) m/rad, theta (m,) rad): each damper's
            obstacle point and cone (``cone_rows``' arguments), read only where the tied
            dampers' own rows open."""
    from .. import _ssm_kernels  # the law's one body, which the speed cap's test calls

    distance = np.ascontiguousarray(distance, dtype=np.float64).reshape(-1)
    m = len(distance)
    if m == 0:
        return True
    qd = np.ascontiguousarray(qd, dtype=np.float64)
    a = np.ascontiguousarray(a, dtype=np.float64).reshape(m, len(qd))
    if cones is None:
        nq = len(qd)
        points, segments, theta = np.zeros((m, 3)), np.zeros(m, dtype=np.int64), np.zeros(m)
        skeleton, jacobians = np.zeros((2, 3)), np.zeros((2, 3, nq))
    else:
        points, segments, skeleton, jacobians, theta = cones
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(m, 3)
        segments = np.ascontiguousarray(segments, dtype=np.int64).reshape(m)
        skeleton = np.ascontiguousarray(skeleton, dtype=np.float64)
        jacobians = np.ascontiguousarray(jacobians, dtype=np.float64)
        theta = np.ascontiguousarray(theta, dtype=np.float64).reshape(m)
    return bool(_ssm_kernels.opens_separation(a, distance, float(protective), float(tie), float(opening), qd,
                                              cones is not None, points, segments, skeleton, jacobians, theta,
                                              CONE_ROWS, MAX_CONE_ANGLE))


@dataclass(frozen=True)
class Monitoring:
    """One control step's speed and separation monitoring (``SeparationMonitor.step``).

    Attributes:
        separation: the held minimum distance, m (inf without obstacles).
        terms: S_p and its terms. robot_speed: v_r, m/s (negative: away).
        rate: the task's time rate, ``speed_scale``. below: separation < S_p.
        clear: separation >= S_p + hysteresis (a protective stop may be left).
    """

    separation: float
    terms: SeparationTerms
    robot_speed: float
    rate: float
    below: bool
    clear: bool


class SeparationMonitor:
    """A controller's S_p at every step (SPEC 10.6), from the held frame's nearest obstacle point.

    Args:
        params: the ``ControlParams`` (their ``ssm_params()``, ``slowdown_margin``,
            ``hysteresis``, ``opening_speed``).
        deceleration: (n_q,) the per-joint deceleration limits, rad/s^2 (the controller's
            acceleration limits).
        radii: (n,) the envelope radii, m. voxel_size: C where ``intrusion_distance`` is None, m.
        rows: ``mjca._control_kernels.damper_rows`` (the distance's rate per joint velocity at
            a point: (m, 3) points, (m,) segments, skeleton, Jacobians, radii -> ((m, n_q), (m,))).

    A step's arithmetic (v_r, ``stopping``, ``protective_separation``, ``speed_scale``) is
    compiled (``mjca._control_kernels.monitor_numbers``, held to those functions by the tests);
    ``Controller`` runs it inside its step's first kernel and builds the ``Monitoring`` only
    when it is read (``monitoring_of``).
    """

    def __init__(self, params, deceleration: np.ndarray, radii: np.ndarray, voxel_size: float, rows):
        if not (math.isfinite(voxel_size) and voxel_size >= 0):
            raise InputError(f"voxel_size must be a finite number >= 0 (m), got {voxel_size!r}")
        from .. import _control_kernels  # numba, loaded with the first Controller

        self.params = params
        self._terms = params.ssm_params()
        self._deceleration = np.ascontiguousarray(deceleration, dtype=np.float64)
        self._radii = np.ascontiguousarray(radii, dtype=np.float64)
        self._voxel_size = float(voxel_size)
        self._rows = rows
        self._kernel = _control_kernels.monitor_numbers
        terms = self._terms
        intrusion = terms.intrusion_distance if terms.intrusion_distance is not None else self._voxel_size
        #: ``monitor_numbers``' numbers (``SSM_NUMBERS``): the separation and T_r are the step's
        self.numbers = np.array([0.0, 0.0, terms.human_speed, intrusion, terms.perception_uncertainty,
                                 terms.position_uncertainty, float(params.slowdown_margin),
                                 float(params.hysteresis)])
        self.out = np.zeros(len(_control_kernels.SSM_OUT))  # the last step's numbers (``SSM_OUT``)
        self.row = np.zeros(len(self._deceleration))  # the held point's damper row at the last step
        self._no_speeds = np.empty(0)
        self.forget()

    def forget(self) -> None:
        """No nearest obstacle point (v_r 0; nothing can show avoidance opening the separation)."""
        self._point = np.empty((0, 3))
        self._segment = np.empty(0, dtype=np.int64)

    def take(self, distance_result, distance: float) -> None:
        """Hold a frame's nearest obstacle point and segment (a ``DistanceResult``'s
        ``obstacle_point`` and ``segment``; anything else, or a non-finite distance: none)."""
        point = getattr(distance_result, "obstacle_point", None)
        segment = int(getattr(distance_result, "segment", -1))
        if point is None or not math.isfinite(distance) or not 0 <= segment < len(self._radii):
            self.forget()
            return
        point = np.asarray(point, dtype=np.float64).reshape(1, 3)
        if not np.isfinite(point).all():
            self.forget()
            return
        self._point, self._segment = point.copy(), np.array([segment], dtype=np.int64)

    @property
    def held(self) -> bool:
        """Whether a nearest obstacle point is held."""
        return len(self._segment) > 0

    def _away(self, skeleton, jacobians, qd: np.ndarray) -> float:
        """The speed of the closest robot point away from the held obstacle point at qd, m/s:
        n^T J_P qd, n from the obstacle point to the point of the held segment nearest it."""
        rows, _ = self._rows(self._point, self._segment, skeleton, jacobians, self._radii)
        return float(rows[0] @ qd)

    def step(self, separation: float, skeleton, jacobians, qd: np.ndarray, reaction: float,
             approach_speeds: np.ndarray | None) -> Monitoring:
        """S_p at this step from the last command qd (n_q,) rad/s, the reaction time T_r (s) and
        the frame's per-segment approach speeds (m/s, NaN: none; None: not measured).

        v_r is the speed of the closest robot point (on the held frame's nearest segment, at
        the current posture, nearest the held obstacle point) toward that point; v_h the
        nearest segment's measured approach speed where larger than ``human_speed``."""
        if not (math.isfinite(reaction) and reaction >= 0):
            raise ValueError(f"reaction must be finite and >= 0, got {reaction!r}")
        qd = np.ascontiguousarray(qd, dtype=np.float64)
        if qd.shape != self._deceleration.shape or not np.isfinite(qd).all():
            raise ValueError(f"qd must be {self._deceleration.shape} finite values, got {qd}")
        speeds = self._no_speeds if approach_speeds is None else np.ascontiguousarray(approach_speeds,
                                                                                         dtype=np.float64)
        self.numbers[0], self.numbers[1] = separation, reaction
        self._kernel(self._point, self._segment, np.ascontiguousarray(skeleton, dtype=np.float64),
                     np.ascontiguousarray(jacobians, dtype=np.float64), self._radii, qd, self._deceleration, speeds,
                     self.numbers, self.out, self.row)
        return self.monitoring_of(self.out.tolist(), float(separation))

    def monitoring_of(self, values, separation: float) -> Monitoring:
        """The ``Monitoring`` of a step's numbers (``monitor_numbers``' ``out`` as a list) at
        the separation it was given, m."""
        v_r, v_h, t_s, b, s_p, human, robot, c, rate, below, clear, reaction = values
        if math.isnan(separation) or not math.isfinite(s_p):
            speed_scale(separation, s_p, self.params.slowdown_margin)  # raises, naming the value
        terms = SeparationTerms(s_p, human, robot, b, c, self._terms.perception_uncertainty,
                                self._terms.position_uncertainty, reaction, t_s, v_h)
        return Monitoring(separation, terms, v_r, rate, below > 0.0, clear > 0.0)

    def opening(self, skeleton, jacobians, qd: np.ndarray, monitoring: Monitoring) -> bool:
        """Whether the command qd opens the separation: the closest robot point moves away from
        the obstacle point at least ``opening_speed``, or faster away than at the last command
        (an escape still gathering speed within the acceleration limits). False without a
        held nearest point."""
        if not len(self._segment):
            return False
        away = self._away(skeleton, jacobians, qd)
        return away >= self.params.opening_speed or away > -monitoring.robot_speed + 1e-9
