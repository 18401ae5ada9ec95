"""The QP step's speed-ups hold the answers of the present formulation (issue 16, SPEC 10.5):
``EscapeQP.solve``'s shortcut (no damper binds: the box projection) against the QP built from
its equations and solved by proxsuite every time, on random instances and on instances recorded
from the walk, pincer, squeeze and above scenarios (``tests/data/qp_instances.npz``: the QP's
inputs only, 15 where the nominal command meets every damper, 25 where one binds); the compiled
``velocity_box`` against a numpy restatement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mjca.control.avoidance import EscapeQP, velocity_box

DATA = Path(__file__).parent / "data" / "qp_instances.npz"


def _reference(qd_nom, a, b, lo, hi, qp: EscapeQP) -> np.ndarray:
    """The QP of ``mjca.control.avoidance`` from its equations, proxsuite every time."""
    import proxsuite

    nq, m = len(qd_nom), len(b)
    n = nq + m
    hessian = np.diag(np.concatenate([np.full(nq, 1.0 + qp.regularisation), np.full(m, qp.slack_quadratic)]))
    gradient = np.concatenate([-qd_nom, np.full(m, qp.slack_linear)])
    solver = proxsuite.proxqp.dense.QP(n, 0, m, True)
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 0.0
    solver.settings.verbose = False
    solver.init(hessian, gradient, None, None, np.hstack([a, np.eye(m)]), b, np.full(m, 1e20),
                np.concatenate([lo, np.zeros(m)]), np.concatenate([hi, np.full(m, 1e20)]))
    solver.solve()
    assert solver.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    return np.clip(np.array(solver.results.x[:nq]), lo, hi)


def _recorded():
    d = np.load(DATA)
    offsets = np.concatenate([[0], np.cumsum(d["m"])])
    return [(d["qd_nom"][i], d["a"][offsets[i]:offsets[i + 1]], d["b"][offsets[i]:offsets[i + 1]], d["lo"][i],
             d["hi"][i]) for i in range(len(d["m"]))]


def test_recorded_instances_give_the_formulations_command():
    qp = EscapeQP(7)
    instances = _recorded()
    met = 0
    for qd_nom, a, b, lo, hi in instances:
        nominal = np.clip(qd_nom / (1.0 + qp.regularisation), lo, hi)
        met += bool((a @ nominal >= b).all())
        sol = qp.solve(qd_nom, a, b, lo, hi)
        assert sol.ok
        np.testing.assert_allclose(sol.qd, _reference(qd_nom, a, b, lo, hi, qp), atol=1e-6)
        np.testing.assert_allclose(sol.slack, np.maximum(b - a @ sol.qd, 0.0), atol=1e-12)
    assert met == 15 and len(instances) == 40  # both branches are exercised


@pytest.mark.parametrize("seed", range(16))
def test_random_instances_give_the_formulations_command(seed):
    """Half the instances have dampers the box projection meets (the shortcut), half one it
    breaks (proxsuite); the command is the QP's either way."""
    rng = np.random.default_rng(100 + seed)
    nq, m = 7, int(rng.integers(1, 9))
    qp = EscapeQP(nq)
    qd_nom = rng.normal(0, 0.5, nq)
    hi = rng.uniform(0.05, 2.0, nq)
    lo = -rng.uniform(0.05, 2.0, nq)
    a = rng.normal(0, 0.3, (m, nq))
    nominal = np.clip(qd_nom / (1.0 + qp.regularisation), lo, hi)
    margin = rng.uniform(0.0, 0.2, m)
    b = a @ nominal - margin
    if seed % 2:
        b[0] += margin[0] + rng.uniform(0.01, 0.5)  # the first damper binds
    sol = qp.solve(qd_nom, a, b, lo, hi)
    assert sol.ok
    np.testing.assert_allclose(sol.qd, _reference(qd_nom, a, b, lo, hi, qp), atol=1e-6)
    if seed % 2 == 0:
        np.testing.assert_array_equal(sol.qd, nominal)
        assert sol.slack_total == 0.0


def _velocity_box_numpy(q, qd_previous, lower, upper, vmax, acceleration, margin, hold_time, h):
    """The box written out: the position limits' speeds (the margin's ramp, and held for
    hold_time then braked at the acceleration limit, v T + v^2 / 2a <= s), the acceleration's
    reach; where they do not meet, the reach's nearest speed if braking at once from it stops
    short of the limit (v^2 <= 2 a s), else the limits' nearest speed."""
    up = np.maximum(upper - q, 0.0)
    down = np.maximum(q - lower, 0.0)
    with np.errstate(invalid="ignore"):  # inf acceleration: the hold alone, s / hold_time
        def stop(s):
            return np.where(np.isinf(acceleration), s / hold_time,
                            acceleration * (np.sqrt(hold_time**2 + 2.0 * s / acceleration) - hold_time))

        hi_v = np.minimum(np.minimum(vmax * np.minimum(up / margin, 1.0), stop(up)), vmax)
        lo_v = -np.minimum(np.minimum(vmax * np.minimum(down / margin, 1.0), stop(down)), vmax)
    reach_lo, reach_hi = qd_previous - acceleration * h, qd_previous + acceleration * h
    lo = np.maximum(lo_v, reach_lo)
    hi = np.minimum(hi_v, reach_hi)
    empty = lo > hi
    near = np.where(reach_hi < lo_v, reach_hi, reach_lo)
    with np.errstate(invalid="ignore"):  # (inf x 0 at a limit: nan, not stoppable, as the kernel's)
        stoppable = (near >= -np.minimum(np.sqrt(2 * acceleration * down), vmax)) & (
            near <= np.minimum(np.sqrt(2 * acceleration * up), vmax))
    point = np.where(stoppable, near, np.clip(qd_previous, lo_v, hi_v))
    return np.where(empty, point, lo), np.where(empty, point, hi)


@pytest.mark.parametrize("seed", range(6))
def test_compiled_velocity_box_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    n = 7
    lower, upper = -rng.uniform(1.0, 3.0, n), rng.uniform(1.0, 3.0, n)
    q = rng.uniform(lower - 0.1, upper + 0.1)  # some past a limit
    q[:2] = [upper[0] - 0.01, lower[1] + 0.02]  # inside the braking margin
    qd_previous = rng.normal(0, 1.5, n)  # some moving fast towards a limit: an empty intersection
    vmax = rng.uniform(1.0, 2.6, n)
    acceleration = rng.uniform(5.0, 20.0, n)
    if seed % 3 == 0:
        acceleration[:] = np.inf  # the still world's box: no acceleration bound
    args = (q, qd_previous, lower, upper, vmax, acceleration, 0.1, 0.1, 0.002)
    lo, hi = velocity_box(*args)
    lo_ref, hi_ref = _velocity_box_numpy(*args)
    np.testing.assert_allclose(lo, lo_ref, rtol=0, atol=1e-13)  # (the kernel's stable form of the braking)
    np.testing.assert_allclose(hi, hi_ref, rtol=0, atol=1e-13)
    assert (lo <= hi).all()
