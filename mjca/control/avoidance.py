"""The QP escape of SPEC 10.5 (``ControlParams.avoidance = "qp"``): velocity dampers over joint
velocities, solved by proxsuite (the Pinocchio team's dense QP solver).

Per obstacle and segment pair j (segment k(j), obstacle point O_j held from the last frame),
at every control step, on the current skeleton A = J_k, B = J_k+1 and its Jacobians:

    sigma_j = clamp((O_j - A) . (B - A) / |B - A|^2, 0, 1),  P_j = A + sigma_j (B - A)
    d_j     = |P_j - O_j| - R_k  -  max(0, v_k) (t - t_frame)     (the obstacle moved on since)
    n_j     = (P_j - O_j) / |P_j - O_j|,  J_j = (1 - sigma_j) J_A + sigma_j J_B
    a_j qd  = n_j^T J_j qd     (the rate of |P_j - O_j| by the robot's motion: at the closest
                                point the derivative through sigma vanishes, the envelope theorem)

and one velocity damper for each pair with d_j < d_i (Faverjon and Tournassoud 1987; NEO,
Haviland and Corke 2021), the obstacle's approach speed v_k (``mjca.control.approach``)
counted in the distance's rate:

    a_j qd - max(0, v_k)  >=  -xi (d_j - d_s) / (d_i - d_s)

The QP over x = (qd, s), s >= 0 one slack per damper:

    min  1/2 |qd - qd_nom|^2 + 1/2 eps |qd|^2 + w1 sum(s) + 1/2 w2 |s|^2
    s.t. a_j qd + s_j >= b_j = max(0, v_k) - xi (d_j - d_s) / (d_i - d_s)
         lo <= qd <= hi

qd_nom is the task's velocity command (the admittance controller without repulsion); lo and hi
are each joint's velocity and position limits intersected with what its acceleration limit
allows in one step from the last command (``velocity_box``), so the QP's answer is the command
itself: nothing after the QP changes it, and no damper it satisfies is broken afterwards. The
QP's minimum-norm change reaches the escapes that need the null space or another posture: it
never cancels two opposite obstacles, it opens every damper at once or spends slack.

A slack in use (sum(s) > ``SLACK_TOLERANCE``) means that the dampers cannot all be met within
the bounds. Where a second solve without the acceleration box and without the obstacles'
approach speeds (a still world, joint velocities within their limits) needs slack as well,
no escape exists at all: the controller stops (``Command.reason`` says so). Otherwise the first
solve's answer stands: the fastest escape the acceleration allows, its shortfall as small as
the slack's penalty makes it.

Speed: most steps with active dampers need no solver. Without the dampers the QP is separable,
its minimiser the box projection clip(qd_nom / (1 + eps), lo, hi) with s = 0; where that meets
every damper it is the whole QP's minimiser too (``EscapeQP.solve``). Where a damper binds, a
step's QP is mostly the last step's a little moved, with the same active set (which bounds hold
with equality, which dampers bind, which spend slack): ``EscapeQP.solve`` solves the QP on each
of the last few active sets it has seen (an equality-constrained QP: one small linear system,
``mjca._escape_kernels.certified_qp``) and keeps the first whose KKT conditions hold (every
multiplier of the right sign, every constraint met, to rounding): the cost being strictly
convex, that is the minimiser itself, not an approximation. proxsuite is called only where none
holds (a new damper, one released, a joint reaching a bound): 72 of 1500 steps in the
benchmark's ``inside`` case, where every step's dampers bind. Its answer's active set is the
next guess. proxsuite's dense solver starts from its equality-constrained guess, as before:
15-25 iterations of 10-30 us each on the project's machines. (Warm-starting it from the last
step's result took 7 iterations but once reported "solved" 0.025 rad/s away from the optimum on
recorded instances, so it is not used.) The certified answers are the exact minimiser where
proxsuite's are to its eps_abs of 1e-9: within 8.6e-10 rad/s of the previous code's on the
recorded instances, and nearer than it to proxsuite run to 1e-13 on random ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..distance import project_onto_segments

__all__ = ["EscapeQP", "QPSolution", "damper_points", "point_chains", "separated_nearest", "velocity_box",
           "SLACK_TOLERANCE"]

#: m/s: a total slack above this means a damper could not be met.
SLACK_TOLERANCE = 1e-4
#: How many recent active sets ``EscapeQP.solve`` tries (per damper count) before proxsuite.
GUESSES = 4
#: The KKT certificate's tolerances: rad/s and m/s on the bounds and dampers not imposed
#: (rounding in a qd - b is about 1e-15), and on the multipliers (up to w1 = 1e4: rounding
#: about 1e-12). A condition missed by this much moves the minimiser about as far, below
#: proxsuite's own eps_abs of 1e-9.
CERTIFY_PRIMAL, CERTIFY_DUAL = 1e-12, 1e-10
#: rad/s, m/s: how near a bound or a damper's equality proxsuite's answer (to eps_abs) counts
#: as at it, for the next guess (a wrong guess only fails its certificate).
ACTIVE_DELTA = 1e-7
#: proxsuite's iterations a solve may take; where they run out, it tries once more from no
#: initial guess (its default: the equality-constrained one), to the same tolerance. Why: a step
#: must end within a few ms, every step. Measured on the QPs proxsuite solved in squeeze, pincer,
#: intruder, pincer_board and elbow_behind (8 s each, session 11): 99th percentiles 24-57
#: iterations, the largest that converged 61, at 20-45 us an iteration; and two outliers in
#: squeeze: one converged after 3,683 (36 ms; from no initial guess in 66, to the same answer),
#: one never did (10,025, 293 ms: its answer was a stop anyway). With 200, a step's slowest
#: solve is about 9 ms, retry included; an answer found in neither try is a stop.
MAX_ITERATIONS = 200


def damper_points(
    points_base: np.ndarray, skeleton: np.ndarray, radii: np.ndarray, reach: float, per_segment: int,
    separation: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The obstacle points that get a damper: per segment, up to ``per_segment`` points nearer
    than ``reach`` (envelope distance, m), nearest first, each at least ``separation`` (m)
    from those taken before it for that segment (one per obstacle, not one per point).

    Args:
        points_base: (M, 3) obstacle points, base frame, m. skeleton: (n+1, 3), m; radii: (n,) m.

    Returns:
        ((m, 3) points, (m,) their segments k), m <= n * per_segment.
    """
    points = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64)
    if len(points) == 0:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64)
    envelope = project_onto_segments(points, skeleton, radii).envelope_distance  # (M, n)
    chosen = [separated_nearest(points, envelope[:, k], reach, per_segment, separation) for k in range(len(radii))]
    segments = np.concatenate([np.full(len(c), k, dtype=np.int64) for k, c in enumerate(chosen)])
    return points[np.concatenate(chosen)].reshape(-1, 3), segments


def separated_nearest(points: np.ndarray, distance: np.ndarray, reach: float, count: int, separation: float,
                      taken=()) -> np.ndarray:
    """Indices of up to ``count`` of (M, 3) ``points`` (m), nearest first by (M,) ``distance``
    (m), each nearer than ``reach`` and at least ``separation`` (m) from every point chosen
    before it, ``taken`` (indices already chosen, kept first) included: the dampers' points
    (one per obstacle, not one per point). Returns (c,) int64, c <= max(count, len(taken))."""
    free = np.where(distance < reach, distance, np.inf)
    chosen = [int(i) for i in taken]
    sep2 = separation * separation
    for i in chosen:
        offset = points - points[i]
        free[np.einsum("ij,ij->i", offset, offset) < sep2] = np.inf
    while len(chosen) < count:
        i = int(np.argmin(free)) if len(free) else 0
        if len(free) == 0 or not math.isfinite(free[i]):
            break
        chosen.append(i)
        offset = points - points[i]
        free[np.einsum("ij,ij->i", offset, offset) < sep2] = np.inf
    return np.array(chosen, dtype=np.int64)


def point_chains(points: np.ndarray, link: float) -> np.ndarray:
    """(N,) int64: each of the (N, 3) points' (m) chain, the least index among the points it is
    chained to, where two points are chained when a path of points, each within ``link`` (m,
    > 0) of the next, joins them: the connected components of the points' ``link`` graph, what
    the controller calls one obstacle (``escape.obstacle_damper_points``, ``ssm.normal_cones``).
    Compiled on a grid (``mjca._kernels.neighbours.chain_labels``) without listing the pairs: a
    dense obstacle has dozens within ``link`` of each point, and scipy's ``query_pairs`` and
    ``connected_components`` took 6 ms for 713 points (37,498 pairs) of squeeze's sphere."""
    from .._kernels.neighbours import chain_labels

    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if not (math.isfinite(link) and link > 0):
        raise ValueError(f"link must be > 0 (m), got {link!r}")
    if not np.isfinite(pts).all():
        raise ValueError("points must be finite")
    labels = np.empty(len(pts), dtype=np.int64)
    chain_labels(pts, float(link), labels)
    return labels


def velocity_box(q, qd_previous, lower, upper, vmax, acceleration, margin: float, hold_time: float, h: float):
    """Per-joint bounds (lo, hi) on the next command, (n_q,) rad/s each.

    The velocity and position limits of ``filters.limit_joint_velocity`` (each joint within
    its velocity limit, braking within ``margin`` rad of a position limit and, held for
    ``hold_time`` then braked at its acceleration limit, never reaching it), intersected with
    qd_previous +- acceleration h (what the acceleration limit allows in one step of h s).
    Where the two do not meet (a joint moving fast towards its position limit), the bound is
    the acceleration's nearest reach if from it the joint can still stop short of the limit
    braking at once (v^2 <= 2 a s), else the nearest point of the limits' interval. Per joint i,
    with s_up = max(upper - q, 0), s_down = max(q - lower, 0), T = hold_time, a = acceleration
    and stop(s) = 2 s / (sqrt(T^2 + 2 s / a) + T) (s / T where a is inf):

        hi_v = min(vmax min(s_up / margin, 1), stop(s_up), vmax)
        lo_v = -min(vmax min(s_down / margin, 1), stop(s_down), vmax)
        lo = max(lo_v, qd_previous - acceleration h),  hi = min(hi_v, qd_previous + acceleration h)

    Computed by the compiled ``mjca._control_kernels.velocity_box`` (a step's numpy calls cost
    more than the arithmetic). Args are (n_q,) arrays (rad, rad/s, rad/s^2; acceleration may be
    inf: no acceleration bound), margin rad, hold_time and h s.
    """
    from .. import _control_kernels  # numba, loaded with the first Controller

    def vector(value):
        return np.ascontiguousarray(value, dtype=np.float64)

    return _control_kernels.velocity_box(
        vector(q), vector(qd_previous), vector(lower), vector(upper), vector(vmax), vector(acceleration),
        float(margin), float(hold_time), float(h),
    )


@dataclass(slots=True)
class QPSolution:
    """The QP's answer. qd: (n_q,) rad/s; slack: (m,) m/s; ok: the solver converged. Read-only
    by convention (slots, not frozen: a control step builds two or three)."""

    qd: np.ndarray
    slack: np.ndarray
    ok: bool

    @property
    def slack_total(self) -> float:
        return float(self.slack.sum()) if len(self.slack) else 0.0


class EscapeQP:
    """The QP of the module docstring, solved with proxsuite's dense ProxQP.

    Args:
        nq: joints. regularisation: eps (dimensionless). slack_linear, slack_quadratic: w1
            (s/m... per m/s of slack) and w2, the slack's penalties (large: slack is the
            last resort).
        eps_abs: the solver's absolute tolerance.
    """

    def __init__(self, nq: int, regularisation: float = 1e-3, slack_linear: float = 1e4,
                 slack_quadratic: float = 1e2, eps_abs: float = 1e-9):
        import proxsuite  # the QP's solver; imported here so that the forces mode needs none

        from .. import _escape_kernels  # numba, loaded with the first Controller

        self._proxsuite = proxsuite
        self._kernels = _escape_kernels
        self.nq = int(nq)
        self.regularisation = float(regularisation)
        self.slack_linear = float(slack_linear)
        self.slack_quadratic = float(slack_quadratic)
        self.eps_abs = float(eps_abs)
        self._qps: dict[int, object] = {}
        self._matrices: dict[int, tuple] = {}
        # per damper count m: the last GUESSES distinct active sets proxsuite's (or a certified)
        # answer had, most recent first: codes[m] (GUESSES, n_q + capacity), its first n_q + m
        # columns used, and how many rows of it are filled, filled[m]. One array for every m,
        # so that the control step's kernel (``_escape_kernels.control_step``) reads and
        # reorders them as ``solve`` does
        self.codes = np.zeros((0, GUESSES, self.nq), dtype=np.int64)
        self.filled = np.zeros(0, dtype=np.int64)
        self.reserve(8)
        #: ``qp_shortcut``'s numbers: eps, w1, w2, the certificate's tolerances
        self.numbers = np.array([self.regularisation, self.slack_linear, self.slack_quadratic, CERTIFY_PRIMAL,
                                 CERTIFY_DUAL])

    def reserve(self, rows: int) -> None:
        """Room for the active sets of up to ``rows`` dampers (kept: the arrays grow)."""
        if rows < len(self.filled):
            return
        capacity = max(rows + 1, 2 * len(self.filled))
        codes = np.zeros((capacity, GUESSES, self.nq + capacity), dtype=np.int64)
        old = self.codes
        codes[:old.shape[0], :, :old.shape[2]] = old
        filled = np.zeros(capacity, dtype=np.int64)
        filled[:len(self.filled)] = self.filled
        self.codes, self.filled = codes, filled

    def _qp(self, m: int):
        qp = self._qps.get(m)
        if qp is None:
            dense = self._proxsuite.proxqp.dense
            qp = dense.QP(self.nq + m, 0, m, True)  # box constraints on (qd, s)
            qp.settings.eps_abs = self.eps_abs
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = MAX_ITERATIONS
            qp.settings.verbose = False
            qp.settings.initial_guess = self._proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
            self._qps[m] = qp
        return qp

    def solve(self, qd_nom: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> QPSolution:
        """min 1/2 |qd - qd_nom|^2 + 1/2 eps |qd|^2 + w1 sum s + 1/2 w2 |s|^2 subject to
        a qd + s >= b, s >= 0, lo <= qd <= hi. qd_nom, lo, hi: (n_q,); a: (m, n_q); b: (m,).

        Without the dampers the QP is separable: its minimiser is the box projection
        x0 = clip(qd_nom / (1 + eps), lo, hi) with s = 0. Where x0 meets every damper
        (a x0 >= b), (x0, 0) is feasible for the whole QP, and the whole QP's cost is never
        below the relaxed one's (the slack terms are >= 0), so x0 is the QP's minimiser (unique:
        the cost is strictly convex); proxsuite is called only when a damper binds."""
        nq = self.nq
        qd_nom = np.ascontiguousarray(qd_nom, dtype=np.float64)
        a = np.ascontiguousarray(a, dtype=np.float64).reshape(-1, nq)
        b = np.ascontiguousarray(b, dtype=np.float64)
        lo = np.ascontiguousarray(lo, dtype=np.float64)
        hi = np.ascontiguousarray(hi, dtype=np.float64)
        m = a.shape[0]
        if b.shape != (m,) or qd_nom.shape != (nq,) or lo.shape != (nq,) or hi.shape != (nq,):
            raise ValueError(f"solve needs qd_nom, lo, hi of shape ({nq},) and b of shape ({m},) for a of shape "
                             f"{a.shape}, got {qd_nom.shape}, {lo.shape}, {hi.shape} and {b.shape}")
        return self._solve(qd_nom, a, b, lo, hi)

    def _solve(self, qd_nom: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> QPSolution:
        """``solve`` of float64, C-contiguous arrays of the right shapes (the controller's).

        Before proxsuite (``mjca._escape_kernels.qp_shortcut``): the box projection (its
        proof above), then the last ``GUESSES`` active sets of the answers for m dampers, each
        solved exactly on its active set and kept where the KKT conditions hold (the cost is
        strictly convex: then it is the one minimiser, to ``CERTIFY_PRIMAL`` and
        ``CERTIFY_DUAL``). A step's dampers move little from the last step's, so its active set
        mostly stays; proxsuite is called only where none holds."""
        m = b.shape[0]
        if m >= len(self.filled):
            self.reserve(m)
        codes = self.codes[m]
        qd, slack, row = self._kernels.qp_shortcut(qd_nom, a, b, lo, hi, self.regularisation, self.slack_linear,
                                                   self.slack_quadratic, codes, self.filled[m], CERTIFY_PRIMAL,
                                                   CERTIFY_DUAL)
        if row == -2:  # no damper binds (or none at all): the box projection is the QP's answer
            return QPSolution(qd, slack, True)
        if row >= 0:  # a recent active set's KKT conditions hold: the QP's minimiser
            if row:
                codes[[0, row]] = codes[[row, 0]]
            return QPSolution(qd, slack, True)
        return self._solve_proxsuite(qd_nom, a, b, lo, hi)

    def _solve_proxsuite(self, qd_nom: np.ndarray, a: np.ndarray, b: np.ndarray, lo: np.ndarray,
                         hi: np.ndarray) -> QPSolution:
        """``_solve`` by proxsuite, for a QP whose shortcut (``qp_shortcut``) found no answer
        (the control step's kernel tried it); its answer's active set becomes the first guess."""
        nq, m = self.nq, b.shape[0]
        if m >= len(self.filled):
            self.reserve(m)
        hessian, c, upper, box_lo, box_hi, gradient = self._arrays(m)
        gradient[:nq] = -qd_nom
        c[:, :nq] = a
        box_lo[:nq] = lo
        box_hi[:nq] = hi
        qp = self._qp(m)
        qp.init(hessian, gradient, None, None, c, b, upper, box_lo, box_hi)
        qp.solve()
        outcome = self._proxsuite.proxqp.QPSolverOutput
        if qp.results.info.status == outcome.PROXQP_MAX_ITER_REACHED:
            # its iterations ran out (``MAX_ITERATIONS``): once more, from no initial guess
            guess = self._proxsuite.proxqp.InitialGuess
            qp.settings.initial_guess = guess.NO_INITIAL_GUESS
            try:
                qp.init(hessian, gradient, None, None, c, b, upper, box_lo, box_hi)
                qp.solve()
            finally:
                qp.settings.initial_guess = guess.EQUALITY_CONSTRAINED_INITIAL_GUESS
        x = np.array(qp.results.x)
        status = qp.results.info.status
        ok = status == outcome.PROXQP_SOLVED and bool(np.isfinite(x).all())
        qd = np.clip(x[:nq], lo, hi)  # the box to the last bit (the solver meets it to eps_abs)
        # the slack the command really needs: each damper's shortfall at the qd that is sent
        slack = np.maximum(b - a @ qd, 0.0)
        if ok:  # its active set: the next steps' first guess
            self._remember(m, self._kernels.active_set(qd, a, b, lo, hi, ACTIVE_DELTA))
        return QPSolution(qd, slack, ok)

    def _remember(self, m: int, code: np.ndarray) -> None:
        """Put active set ``code`` ((n_q + m,)) first among the guesses for m dampers (once: a
        repeat moves up)."""
        codes, n, width = self.codes[m], int(self.filled[m]), len(code)
        same = np.flatnonzero((codes[:n, :width] == code).all(axis=1))
        last = same[0] if len(same) else min(n, len(codes) - 1)
        codes[1:last + 1] = codes[:last].copy()
        codes[0, :width] = code
        self.filled[m] = max(n, last + 1)

    def _arrays(self, m: int):
        """The QP's matrices for m dampers, built once (the parts that change are overwritten):
        (hessian, c = [a I], c's upper bound, the box's lower and upper bounds, gradient)."""
        arrays = self._matrices.get(m)
        if arrays is None:
            nq, n = self.nq, self.nq + m
            hessian = np.zeros((n, n))
            hessian[np.arange(nq), np.arange(nq)] = 1.0 + self.regularisation
            hessian[np.arange(nq, n), np.arange(nq, n)] = self.slack_quadratic
            c = np.hstack([np.zeros((m, nq)), np.eye(m)])
            gradient = np.concatenate([np.zeros(nq), np.full(m, self.slack_linear)])
            box_lo = np.zeros(n)
            box_hi = np.full(n, 1e20)
            arrays = (hessian, c, np.full(m, 1e20), box_lo, box_hi, gradient)
            self._matrices[m] = arrays
        return arrays
