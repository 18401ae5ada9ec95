"""The QP step's second round of speed-ups holds the answers of the code before them (issue 16,
SPEC 10.5): ``EscapeQP.solve``'s active-set certificate (a recent answer's active set, solved
exactly and kept where the KKT conditions hold) against the QP solved the way it was (the box
projection or proxsuite, a fresh ``EscapeQP`` each time) and against scipy's SLSQP, on the
recorded instances of ``tests/data/qp_instances.npz`` and on random ones; the compiled escape
bookkeeping (``mjca._escape_kernels.escape_rows``) against a numpy restatement of the
controller's code before it."""

from __future__ import annotations

import numpy as np
import pytest
from test_control_qp import _cost, _slsqp
from test_control_qp_speedups import _recorded

from mjca import _control_kernels, _escape_kernels as kernels
from mjca.control.avoidance import EscapeQP, velocity_box
from mjca.control.qp_escape import ESCAPE_RATE


def _counting(qp: EscapeQP) -> list:
    """Count proxsuite's solves (its QP object is fetched once per solve)."""
    calls, build = [0], qp._qp

    def counted(m):
        calls[0] += 1
        return build(m)

    qp._qp = counted
    return calls


def _perturbed(instance, rng, size=1e-4):
    """The instance a step later: the same dampers, a little moved (a joint that moves no
    damper point, a zero column of a, stays one: against slack's multipliers of w1 = 1e4 a
    1e-4 there would be a force of 1)."""
    qd_nom, a, b, lo, hi = instance
    return (qd_nom + rng.normal(0, size, qd_nom.shape), a * (1.0 + rng.normal(0, size, a.shape)),
            b + rng.normal(0, size, b.shape), lo, hi)


def test_recorded_instances_certified_give_the_previous_command():
    """Each recorded instance where a damper binds, solved once (proxsuite: its active set
    remembered), then again and perturbed (certified): the command of a fresh EscapeQP (the
    code before the certificate) to 1e-9, proxsuite not called."""
    rng = np.random.default_rng(7)
    certified = 0
    for instance in _recorded():
        qd_nom, a, b, lo, hi = instance
        if (a @ np.clip(qd_nom / 1.001, lo, hi) >= b).all():
            continue  # the box projection's instances: no certificate asked
        qp = EscapeQP(7)
        calls = _counting(qp)
        first = qp.solve(*instance)
        assert calls[0] == 1 and first.ok
        for case in (instance, _perturbed(instance, rng)):
            before = calls[0]
            sol = qp.solve(*case)
            previous = EscapeQP(7).solve(*case)
            assert sol.ok and previous.ok
            np.testing.assert_allclose(sol.qd, previous.qd, rtol=0, atol=1e-9)
            np.testing.assert_allclose(sol.slack, np.maximum(case[2] - case[1] @ sol.qd, 0.0), atol=1e-12)
            assert (sol.qd >= case[3]).all() and (sol.qd <= case[4]).all()
            certified += calls[0] == before
    assert certified >= 45  # of 50: the certificate, not proxsuite, answered


@pytest.mark.parametrize("seed", range(8))
def test_random_instances_certified_match_proxsuite_and_slsqp(seed):
    """A random instance with binding dampers (every third beyond reach: slack), then a walk of
    small moves of it: every command is the previous code's (proxsuite to its eps_abs of 1e-9,
    which leaves qd up to 7e-8 from the minimiser on these: seed 1, against proxsuite run to
    1e-13), never of a higher cost than it (the minimiser's), and SLSQP's (hard dampers where
    they can be met) to 1e-6."""
    rng = np.random.default_rng(300 + seed)
    nq, m = 7, int(rng.integers(2, 9))
    hi, lo = rng.uniform(0.3, 2.0, nq), -rng.uniform(0.3, 2.0, nq)
    a = rng.normal(0, 0.3, (m, nq))
    qd_nom = rng.normal(0, 0.8, nq)
    infeasible = seed % 3 == 0
    b = a @ rng.uniform(lo, hi) + rng.uniform(0.05, 0.3, m) + (3.0 if infeasible else 0.0)
    qp = EscapeQP(nq)
    calls = _counting(qp)
    instance, certified = (qd_nom, a, b, lo, hi), 0
    for _ in range(6):
        before = calls[0]
        sol = qp.solve(*instance)
        certified += calls[0] == before
        previous = EscapeQP(nq).solve(*instance)
        assert sol.ok
        np.testing.assert_allclose(sol.qd, previous.qd, rtol=0, atol=1e-7)
        cost, cost_previous = (_cost(x.qd, x.slack, instance[0], qp) for x in (sol, previous))
        assert cost <= cost_previous * (1 + 1e-14) + 1e-12  # to rounding (costs up to 2e4)
        if not infeasible and sol.slack_total < 1e-9:  # met: the hard dampers' SLSQP
            reference, _ = _slsqp(*instance, qp, slack=False)
            np.testing.assert_allclose(sol.qd, reference, atol=1e-6)
        instance = _perturbed(instance, rng)
    assert certified >= 3


def test_a_wrong_active_set_is_not_certified():
    """The certificate accepts only the minimiser: every code but the true active set's, on a
    small instance (2 joints, 1 damper), fails its KKT conditions."""
    qd_nom, a, b = np.array([1.0, 0.0]), np.array([[-1.0, 1.0]]), np.array([0.5])
    lo, hi = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    eps, w1, w2 = 1e-3, 1e4, 1e2
    # hand-worked: the damper binds, qd = qd_nom/(1+eps) + t (-1, 1)/2 on -qd0 + qd1 = 0.5
    x0 = qd_nom / (1 + eps)
    shift = (0.5 - (a[0] @ x0)) / 2.0
    expected = x0 + shift * np.array([-1.0, 1.0])
    hits = []
    for j0 in (-1, 0, 1):
        for j1 in (-1, 0, 1):
            for d in (0, 1, 2):
                code = np.array([[j0, j1, d]], dtype=np.int64)
                qd, row = kernels.certified_qp(qd_nom, a, b, lo, hi, eps, w1, w2, code, 1, 1e-12, 1e-10)
                if row == 0:
                    hits.append((j0, j1, d))
                    np.testing.assert_allclose(qd, expected, atol=1e-14)
    assert hits == [(0, 0, 1)]


def _escape_numpy(q, qd_previous, bounds, margin, hold, h, points, segments, skeleton, jacobians, radii, speeds,
                  age, influence, stop, gain, floor_height, floor_influence, floor_stop, qd_nom, acceleration,
                  brake_time, ssm_reach=-np.inf):
    """The controller's escape bookkeeping as it was written in numpy (before
    ``escape_rows``): the boxes, the floor's rows, the active dampers and the pincer test."""
    lo, hi = velocity_box(q, qd_previous, bounds[0], bounds[1], bounds[2], bounds[3], margin, hold, h)
    lo_v, hi_v = velocity_box(q, qd_previous, bounds[0], bounds[1], bounds[2], np.full(len(q), np.inf), margin,
                              hold, h)
    r = np.maximum(np.concatenate([radii[:1], radii]), np.concatenate([radii, radii[-1:]]))
    d = skeleton[:, 2] - r - floor_height
    rows = np.flatnonzero(d < floor_influence)
    rows = rows[rows >= 1]
    a_floor = jacobians[rows, 2, :]
    b_floor = -gain * (d[rows] - floor_stop) / (floor_influence - floor_stop)
    a, geometric = _control_kernels.damper_rows(points, segments, skeleton, jacobians, radii)
    speed = np.zeros(len(segments))
    if len(speeds):
        v = speeds[segments]
        speed = np.where(np.isfinite(v), np.maximum(v, 0.0), 0.0)
    distance = geometric - speed * age
    band = influence - stop
    linear = gain * (distance - stop) / band
    if brake_time >= 0:  # the braking damper: sqrt(2 |a| a_max (d - d_s)), and its reach
        braking = np.sqrt(2.0 * (np.abs(a) @ acceleration) * np.maximum(distance - stop, 0.0))
        beyond = (distance - speed * brake_time < influence) & (speed - a @ qd_nom > braking)
        active = ((distance < influence) | beyond) & (np.abs(a).sum(axis=1) > 1e-9)
        rate = np.where(distance >= influence, np.minimum(linear, braking), linear)
    else:
        active = (distance < influence) & (np.abs(a).sum(axis=1) > 1e-9)
        rate = linear
    # beyond d_i within ``ssm_reach``: active for the closing rows, its bound without the speed
    monitored = (distance < ssm_reach) & ~active & (np.abs(a).sum(axis=1) > 1e-9)
    active = active | monitored
    b = np.where(monitored, 0.0, speed)[active] - rate[active]
    b_still = np.minimum(-gain * (geometric[active] - stop) / band, ESCAPE_RATE)
    pincer = False
    for k in np.unique(segments):
        on = np.flatnonzero(segments == k)
        if len(on) < 2:
            continue
        start, axis = skeleton[k], skeleton[k + 1] - skeleton[k]
        sigma = np.clip((points[on] - start) @ axis / max(float(axis @ axis), 1e-12), 0.0, 1.0)
        normal = start + sigma[:, None] * axis - points[on]
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        pincer = pincer or bool(((normal @ normal.T) < 0.0).any())
    return (lo, hi, lo_v, hi_v, np.vstack([a[active], a_floor]), np.concatenate([b, b_floor]),
            np.concatenate([b_still, np.minimum(b_floor, ESCAPE_RATE)]), np.flatnonzero(active), len(rows), pincer,
            distance[active])


@pytest.mark.parametrize("seed", range(6))
def test_compiled_escape_rows_match_the_numpy_code(seed, panda):
    rng = np.random.default_rng(40 + seed)
    q = rng.uniform(panda.lower, panda.upper)
    skeleton, jacobians, _ = panda.dynamics(q)
    radii = np.ascontiguousarray(panda.radii, dtype=np.float64)
    n = len(radii)
    m = int(rng.integers(0, 10))
    segments = rng.integers(0, n, m).astype(np.int64)
    sigma = rng.uniform(0, 1, (m, 1))
    points = skeleton[segments] + sigma * (skeleton[segments + 1] - skeleton[segments]) + rng.normal(0, 0.2, (m, 3))
    if m > 2:
        points[1] = 2 * skeleton[segments[1]] - points[1]  # some on opposite sides
        segments[2] = segments[1]
    speeds = rng.normal(0.2, 0.4, n) if seed % 2 else np.empty(0)
    if seed % 2:
        speeds[0] = np.nan
    bounds = np.ascontiguousarray(np.stack([panda.lower, panda.upper, np.full(7, 2.0), np.full(7, 10.0),
                                            np.full(7, 5000.0)]))
    qd_previous = rng.normal(0, 0.5, 7)
    floor_height = float(rng.uniform(-0.1, 0.5))
    args = dict(margin=0.1, hold=0.1, h=0.002, age=float(rng.uniform(0, 0.03)), influence=0.3, stop=0.1, gain=1.2,
                floor_influence=0.15, floor_stop=0.05)
    qd_nom = rng.normal(0, 0.5, 7)
    acceleration = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    brake_time = -1.0 if seed % 3 == 0 else float(rng.uniform(0.03, 0.1))
    ssm_reach = -np.inf if seed % 2 else float(rng.uniform(0.3, 0.6))  # beyond d_i = 0.3 where given
    expected = _escape_numpy(q, qd_previous, bounds, args["margin"], args["hold"], args["h"], points, segments,
                             skeleton, jacobians, radii, speeds, args["age"], args["influence"], args["stop"],
                             args["gain"], floor_height, args["floor_influence"], args["floor_stop"], qd_nom,
                             acceleration, brake_time, ssm_reach)
    r = np.maximum(np.concatenate([radii[:1], radii]), np.concatenate([radii, radii[-1:]]))
    got = kernels.escape_rows(
        q, qd_previous, bounds, np.full(7, np.inf), args["margin"], args["hold"], args["h"], points, segments,
        skeleton, jacobians, radii, np.empty((0, 7)), np.empty(0), np.empty(0, dtype=np.int64), speeds, args["age"],
        args["influence"], args["stop"], args["influence"] - args["stop"], args["gain"], ESCAPE_RATE, True, r,
        floor_height, args["floor_influence"], args["floor_stop"], args["floor_influence"] - args["floor_stop"],
        qd_nom, acceleration, brake_time, ssm_reach, np.zeros(7),
    )
    for e, g in zip(expected, got):
        np.testing.assert_allclose(g, e, rtol=0, atol=1e-12)  # the kernel's sums in its own order
