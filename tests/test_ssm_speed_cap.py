"""``ControlParams.ssm_speed_cap``'s compiled step (``mjca._ssm_kernels.speed_cap_box``) and the
public functions of ``mjca.control.ssm`` that call its laws' compiled bodies
(``separation_speed_cap``, ``opens_separation``, ``cone_rows``, ``cone_normals``) against numpy
oracles written here from the laws' statements, and its capped QP (the active-set
certificate, ``EscapeQP.solve``) against an independent solve of the same QP (proxsuite, set up
here from the QP's equations, to 1e-10)."""

from __future__ import annotations

import math

import numpy as np
import proxsuite
import pytest

from mjca import _ssm_kernels as sk
from mjca.control.avoidance import EscapeQP
from mjca.control.ssm import (CONE_ROWS, MAX_CONE_ANGLE, SeparationTerms, cone_normals, cone_rows, opens_separation,
                              protective_at_rest, separation_speed_cap)


def _at_rest(terms):
    """S_p,0 = v_h T_r + C + Z_d + Z_r, m."""
    return terms.human_speed * terms.reaction_time + terms.intrusion + terms.perception + terms.position


def _speed_cap(separation, terms, deceleration):
    """(n,) a_i (d - S_p,0) / v_h, rad/s, or None (d not finite, v_h <= 0, d <= S_p,0)."""
    if not math.isfinite(separation) or terms.human_speed <= 0.0:
        return None
    t_max = (separation - _at_rest(terms)) / terms.human_speed
    return None if not t_max > 0.0 else np.asarray(deceleration, dtype=np.float64) * t_max


def _cone_normals(normal, theta, count=CONE_ROWS):
    """(c, count, 3): n_i = cos(t) n + sin(t) (cos(phi_i) e_1 + sin(phi_i) e_2), tan(t) =
    tan(theta) / cos(pi / count), capped at MAX_CONE_ANGLE; e_1 = n x (the axis n is least
    along), e_2 = n x e_1."""
    normal = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    axis = np.eye(3)[np.argmin(np.abs(normal), axis=1)]
    e1 = np.cross(normal, axis)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normal, e1)
    tilt = np.minimum(np.arctan(np.tan(np.minimum(theta, MAX_CONE_ANGLE)) / math.cos(math.pi / count)),
                      MAX_CONE_ANGLE)
    phi = 2.0 * math.pi * np.arange(count) / count
    side = np.cos(phi)[None, :, None] * e1[:, None] + np.sin(phi)[None, :, None] * e2[:, None]
    return np.cos(tilt)[:, None, None] * normal[:, None] + np.sin(tilt)[:, None, None] * side


def _cone_rows(points, segments, skeleton, jacobians, theta, count=CONE_ROWS):
    """(c, count, n_q): the rows n_i^T J_P around n = (P - O) / |P - O| (P: the axis point
    nearest O, J_P interpolated along the segment), zero where O is on the axis."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    segments = np.asarray(segments, dtype=np.int64)
    start, end = skeleton[segments], skeleton[segments + 1]
    axis = end - start
    length2 = np.einsum("ij,ij->i", axis, axis)
    sigma = np.clip(np.einsum("ij,ij->i", points - start, axis) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    sigma = np.where(length2 > 0, sigma, 0.0)
    normal = start + sigma[:, None] * axis - points
    norm = np.linalg.norm(normal, axis=1)
    ok = norm >= 1e-12
    normal = np.where(ok[:, None], normal / np.where(ok, norm, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
    jac = (1.0 - sigma)[:, None, None] * jacobians[segments] + sigma[:, None, None] * jacobians[segments + 1]
    rows = np.einsum("cki,cin->ckn", _cone_normals(normal, theta, count), jac)
    return np.where(ok[:, None, None], rows, 0.0)


def _opens(a, distance, protective, tie, opening, qd, cones=None):
    """Every damper within tie of min(min d, S_p) recedes >= opening, and along each nonzero
    row of its cone (``cones(tied)``: (t, count, n_q), asked only once the own rows open)."""
    distance = np.asarray(distance, dtype=np.float64)
    if len(distance) == 0:
        return True
    tied = np.flatnonzero(distance - min(float(distance.min()), float(protective)) <= tie)
    if not np.all(np.asarray(a, dtype=np.float64)[tied] @ qd >= opening):
        return False
    if cones is None:
        return True
    rows = np.asarray(cones(tied), dtype=np.float64).reshape(-1, len(qd))
    rows = rows[np.abs(rows).sum(axis=1) > 0.0]
    return bool(np.all(rows @ qd >= opening))


def _reference(qd, arm, a, distance, active, points, segments, speeds, skeleton, jacobians, deceleration, theta,
               numbers, lo, hi):
    """What ``speed_cap_box`` computes, from the numpy oracles: (code, box or None)."""
    d, s_p, v_h, t_r, c, z_d, z_r, tie, opening = numbers[:9]
    terms = SeparationTerms(s_p, 0.0, 0.0, 0.0, c, z_d, z_r, t_r, 0.0, v_h)
    cap = _speed_cap(d, terms, deceleration)
    if cap is None or not np.any(np.abs(qd) > cap):
        return sk.KEEP, None
    own = active < len(points)
    v = speeds[segments[active[own]]] if len(speeds) else np.empty(0)
    v = v[np.isfinite(v)]
    if len(v) and not v.max() * t_r <= z_d:  # an obstacle approaches: never slowed
        return sk.KEEP, None
    s_p_qd = max(s_p, _at_rest(terms) + v_h * float(np.max(np.abs(qd) / deceleration)))

    def cones(tied):
        rows = np.zeros((len(tied), CONE_ROWS, len(qd)))
        for r, j in enumerate(active[tied]):
            if j < len(points) and theta[j] > 0.0:
                rows[r] = _cone_rows(points[j:j + 1], segments[j:j + 1], skeleton, jacobians, theta[j:j + 1])[0]
        return rows

    if _opens(a, distance, s_p_qd, tie, opening, qd, cones) and (
            arm is None or _opens(a, distance, s_p_qd, tie, opening, arm, cones)):
        return sk.KEEP, None
    return sk.CAPPED, (np.maximum(lo, np.minimum(-cap, hi)), np.minimum(hi, np.maximum(cap, lo)))


def _instance(rng, nq=7, n=7):
    """A random step: a skeleton and Jacobians, damper points with cones, active dampers (a
    payload's among them), their rows, distances about S_p, approach speeds, a command."""
    skeleton = np.cumsum(rng.normal(0.0, 0.15, (n + 1, 3)), axis=0)
    if rng.random() < 0.2:
        skeleton[3] = skeleton[2]  # a zero-length segment
    jacobians = rng.normal(0.0, 0.3, (n + 1, 3, nq))
    jacobians[0] = 0.0  # the base does not move: its rows are zero
    p = int(rng.integers(1, 6))
    segments = rng.integers(0, n, p)
    points = skeleton[segments] + rng.normal(0.0, 0.1, (p, 3))
    if rng.random() < 0.2:
        points[0] = skeleton[segments[0]]  # a point on the axis: no cone rows
    theta = np.where(rng.random(p) < 0.3, 0.0, rng.uniform(0.0, 1.6, p))
    active = np.arange(p + int(rng.integers(0, 2)))  # the last: a payload's damper
    rng.shuffle(active)
    active = active[:int(rng.integers(1, len(active) + 1))]
    c = len(active)
    qd = rng.normal(0.0, 0.8, nq)
    arm = None if rng.random() < 0.3 else qd + rng.normal(0.0, 0.05, nq)
    a = rng.normal(0.0, 0.3, (c, nq))
    # most tied rows recede at qd (their cones then decide), a few approach
    a *= np.where(a @ qd < 0.0, -1.0, 1.0)[:, None] * np.where(rng.random(c) < 0.15, -1.0, 1.0)[:, None]
    deceleration = rng.uniform(5.0, 20.0, nq)
    v_h, t_r, big_c, z_d, z_r = 1.6, rng.uniform(0.03, 0.1), 0.02, 0.01, 0.001
    at_rest = v_h * t_r + big_c + z_d + z_r
    d = at_rest + rng.choice([-0.01, 1.0]) * rng.uniform(0.0, 0.1)  # sometimes below S_p at rest
    distance = d + rng.uniform(0.0, 0.05, c)
    distance[0] = d
    speeds = np.where(rng.random(n) < 0.3, np.nan, rng.uniform(-0.5, 0.5, n)) if rng.random() < 0.6 else np.empty(0)
    numbers = np.array([d, at_rest + rng.uniform(0.0, 0.2), v_h, t_r, big_c, z_d, z_r, 0.02,
                        rng.choice([0.0, 0.01]), CONE_ROWS, MAX_CONE_ANGLE])
    lo = -rng.uniform(0.0, 2.0, nq)
    hi = lo + rng.uniform(0.0, 3.0, nq)
    return (qd, arm, a, distance, active, points, segments, speeds, skeleton, jacobians, deceleration, theta,
            numbers, lo, hi)


def test_speed_cap_box_is_the_numpy_functions_on_random_steps():
    """300 random steps: the kernel's answer and box are the numpy composition's; without the
    cones it asks for them only where the tied dampers' own rows open at qd, and otherwise
    answers as with them. Every branch is taken."""
    rng = np.random.default_rng(17)
    seen = {sk.KEEP: 0, sk.CAPPED: 0, sk.CONES_NEEDED: 0}
    for _ in range(300):
        (qd, arm, a, distance, active, points, segments, speeds, skeleton, jacobians, deceleration, theta, numbers,
         lo, hi) = _instance(rng)
        code, box_ref = _reference(qd, arm, a, distance, active, points, segments, speeds, skeleton, jacobians,
                                   deceleration, theta, numbers, lo, hi)
        args = (qd, np.zeros_like(qd) if arm is None else arm, arm is not None, a, distance, active, points,
                segments, speeds, skeleton, jacobians, deceleration)
        box = np.full((2, len(qd)), np.nan)
        assert sk.speed_cap_box(*args, theta, True, numbers, lo, hi, box) == code
        seen[code] += 1
        if code == sk.CAPPED:
            np.testing.assert_array_equal(box, np.vstack(box_ref))
            assert (box[0] <= box[1]).all()
        lazy = sk.speed_cap_box(*args, np.zeros(0), False, numbers, lo, hi, np.zeros((2, len(qd))))
        seen[sk.CONES_NEEDED] += lazy == sk.CONES_NEEDED
        assert lazy in (code, sk.CONES_NEEDED)
        if lazy == sk.CONES_NEEDED:  # the tied dampers' own rows opened at qd: only cones can say no
            assert _reference(qd, None, a, distance, active, points, segments, speeds, skeleton, jacobians,
                              deceleration, np.zeros_like(theta), numbers, lo, hi)[0] == sk.KEEP
    assert min(seen.values()) >= 20, seen


def test_cone_speeds_are_cone_rows_times_qd():
    """The kernel's cone rates are the oracle's cone rows times qd; its zero rows (a point on
    the axis, a base that does not move) are NaN (met)."""
    rng = np.random.default_rng(3)
    for _ in range(100):
        (qd, _, _, _, _, points, segments, _, skeleton, jacobians, _, theta, _, _, _) = _instance(rng)
        for j in range(len(points)):
            rows = _cone_rows(points[j:j + 1], segments[j:j + 1], skeleton, jacobians, theta[j:j + 1])[0]
            out = np.empty(CONE_ROWS)
            sk.cone_speeds(points[j], int(segments[j]), skeleton, jacobians, float(theta[j]), CONE_ROWS,
                           MAX_CONE_ANGLE, qd, out)
            zero = np.abs(rows).sum(axis=1) == 0.0
            assert np.isnan(out[zero]).all()
            np.testing.assert_allclose(out[~zero], rows[~zero] @ qd, rtol=1e-12, atol=1e-14)


def test_the_public_functions_are_the_oracles_on_random_steps():
    """``separation_speed_cap``, ``protective_at_rest``, ``cone_normals``, ``cone_rows`` and
    ``opens_separation`` (which call the compiled bodies) give the numpy oracles' answers on
    random steps, the cones included (each damper's own point; a theta of 0: none); both
    answers of ``opens_separation`` are seen."""
    rng = np.random.default_rng(29)
    seen = {True: 0, False: 0}
    for _ in range(200):
        (qd, _, a, distance, active, points, segments, _, skeleton, jacobians, deceleration, theta, numbers,
         _, _) = _instance(rng)
        d, s_p, v_h, t_r, c, z_d, z_r, tie, opening = numbers[:9]
        terms = SeparationTerms(s_p, 0.0, 0.0, 0.0, c, z_d, z_r, t_r, 0.0, v_h)
        assert protective_at_rest(terms) == pytest.approx(_at_rest(terms), rel=1e-15)
        cap, ref = separation_speed_cap(d, terms, deceleration), _speed_cap(d, terms, deceleration)
        assert (cap is None) == (ref is None)
        if cap is not None:
            np.testing.assert_allclose(cap, ref, rtol=1e-14)
        own = active[active < len(points)]
        np.testing.assert_allclose(cone_rows(points[own], segments[own], skeleton, jacobians, theta[own]),
                                   _cone_rows(points[own], segments[own], skeleton, jacobians, theta[own]),
                                   rtol=1e-12, atol=1e-14)
        normal = rng.normal(size=(3, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        half = rng.uniform(0.0, 1.6, 3)
        np.testing.assert_allclose(cone_normals(normal, half), _cone_normals(normal, half), rtol=1e-12, atol=1e-14)
        a, distance = a[:len(own)], distance[:len(own)]
        geometry = (points[own], segments[own], skeleton, jacobians, theta[own])

        def cones(tied):  # (a theta of 0: no cone, zero rows)
            rows = _cone_rows(points[own][tied], segments[own][tied], skeleton, jacobians, theta[own][tied])
            return np.where((theta[own][tied] > 0.0)[:, None, None], rows, 0.0)

        for protective in (s_p, d - 0.05):
            answer = opens_separation(a, distance, protective, tie, opening, qd, geometry)
            assert answer == _opens(a, distance, protective, tie, opening, qd, cones)
            assert opens_separation(a, distance, protective, tie, opening, qd) == \
                _opens(a, distance, protective, tie, opening, qd)
            seen[answer] += 1
    assert min(seen.values()) >= 20, seen


def _independent(qd_nom, a, b, lo, hi, qp: EscapeQP):
    """The QP of ``mjca.control.avoidance`` from its equations, over x = (qd, s), by proxsuite
    to 1e-10 (its own formulation here: inequality rows [a I] x >= b, the box, s >= 0)."""
    nq, m = len(qd_nom), len(b)
    hessian = np.diag(np.concatenate([np.full(nq, 1.0 + qp.regularisation), np.full(m, qp.slack_quadratic)]))
    gradient = np.concatenate([-qd_nom, np.full(m, qp.slack_linear)])
    rows = np.vstack([np.hstack([a, np.eye(m)]), np.eye(nq + m)])
    lower = np.concatenate([b, lo, np.zeros(m)])
    upper = np.concatenate([np.full(m, 1e20), hi, np.full(m, 1e20)])
    solver = proxsuite.proxqp.dense.QP(nq + m, 0, len(lower))
    solver.settings.eps_abs = 1e-10
    solver.settings.max_iter = 100000
    solver.settings.eps_rel = 0.0
    solver.init(hessian, gradient, None, None, rows, lower, upper)
    solver.solve()
    assert solver.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    return np.asarray(solver.results.x[:nq])


@pytest.mark.parametrize("seed", range(3))
def test_the_capped_qp_is_the_minimiser_on_random_capped_instances(seed):
    """Sequences of random capped steps (the dampers and the command drifting a little, the
    box capped by ``speed_cap_box``'s rule, some steps' dampers beyond reach: slack), solved as
    the controller's capped solve does (its own ``EscapeQP``, whose recent active sets are
    certified): each answer is the independent solve's, and most came from the certificate."""
    rng = np.random.default_rng(seed)
    nq, m = 7, int(rng.integers(2, 6))
    qp = EscapeQP(nq)
    kernels, how = qp._kernels, []

    class Counting:  # the shortcut's answers: -1 proxsuite, -2 the box projection, >= 0 certified
        def __getattr__(self, name):
            return getattr(kernels, name)

        def qp_shortcut(self, *args):
            out = kernels.qp_shortcut(*args)
            how.append(int(out[2]))
            return out

    qp._kernels = Counting()
    a0, da = rng.normal(0.0, 0.3, (m, nq)), rng.normal(0.0, 0.3, (m, nq))
    qd0, dq = rng.normal(0.0, 0.8, nq), rng.normal(0.0, 0.3, nq)
    cap0, margin = rng.uniform(0.05, 0.6, nq), rng.uniform(-0.02, 0.02, m)
    lo, hi = 0.5 * qd0 - 0.05, 0.5 * qd0 + 0.05  # the step's acceleration box
    for step in range(40):
        a = a0 + 0.002 * step * da
        qd_nom = qd0 + 0.002 * step * dq
        cap = cap0 * (1.0 - 0.005 * step)
        lo_c, hi_c = np.maximum(lo, np.minimum(-cap, hi)), np.minimum(hi, np.maximum(cap, lo))
        b = a @ np.clip(qd_nom, lo_c, hi_c) + margin + (0.2 if step % 10 == 9 else 0.0)
        sol = qp.solve(qd_nom, a, b, lo_c, hi_c)
        assert sol.ok
        assert (sol.qd >= lo_c).all() and (sol.qd <= hi_c).all()
        np.testing.assert_allclose(sol.qd, _independent(qd_nom, a, b, lo_c, hi_c, qp), atol=1e-7)
        np.testing.assert_allclose(sol.slack, np.maximum(b - a @ sol.qd, 0.0), atol=1e-12)
    assert sum(h >= 0 for h in how) >= 20 and -1 in how, how


def test_warm_up_ssm_loads_the_kernels_without_touching_a_step(panda):
    """``QPEscape.warm_up_ssm`` (for ``Controller._warm_up``) gives each kernel a compiled
    signature and leaves the controller's state as it was (no frame, no command)."""
    from mjca.control import ControlParams, Controller, HoldTask

    from control_fixtures import HOME

    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams())
    ctl.warm_up_ssm()
    assert sk.speed_cap_box.signatures and sk.predicted_rows_into.signatures
    assert ctl._frame_stamp is None and not np.any(ctl._qd)
