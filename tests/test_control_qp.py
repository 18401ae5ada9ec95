"""The QP escape (SPEC 10.5, ``mjca.control.avoidance``) and the approach speeds (SPEC 10.4,
``mjca.control.approach``), each against an independent oracle: scipy's SLSQP on the same QP,
finite differences of the skeleton for the dampers' rows, a scripted obstacle of known speed."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import minimize

from mjca import _control_kernels as kernels
from mjca.control import ControlParams, Controller, HoldTask
from mjca.control.approach import ApproachEstimator
from mjca.control.avoidance import EscapeQP, damper_points, velocity_box
from mjca.control.filters import joint_limits
from mjca.distance import skeleton_distance
from mjca.errors import InputError

from control_fixtures import numpy_damper_rows


HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])


def _cost(qd, s, qd_nom, qp: EscapeQP) -> float:
    eps, w1, w2 = qp.regularisation, qp.slack_linear, qp.slack_quadratic
    return 0.5 * np.sum((qd - qd_nom) ** 2) + 0.5 * eps * qd @ qd + w1 * s.sum() + 0.5 * w2 * s @ s


def _slsqp(qd_nom, a, b, lo, hi, qp: EscapeQP, slack: bool):
    """The same QP, from its equations, by scipy's SLSQP; without slack variables (hard
    dampers: the same answer where the dampers can be met, the slack's penalty being exact)."""
    nq, m = len(qd_nom), len(b)
    ns = m if slack else 0
    scale = 1.0 / qp.slack_linear if slack else 1.0  # the same minimiser; SLSQP's ftol is absolute

    def cost(x):
        return scale * _cost(x[:nq], x[nq:], qd_nom, qp)

    def grad(x):
        qd, s = x[:nq], x[nq:]
        return scale * np.concatenate([qd - qd_nom + qp.regularisation * qd, qp.slack_linear + qp.slack_quadratic * s])

    cons = {"type": "ineq", "fun": lambda x: a @ x[:nq] + (x[nq:] if slack else 0.0) - b,
            "jac": lambda x: np.hstack([a, np.eye(m)]) if slack else a}
    bounds = [(lo[i], hi[i]) for i in range(nq)] + [(0.0, None)] * ns
    start = np.clip(qd_nom, lo, hi)
    x0 = np.concatenate([start, np.maximum(b - a @ start, 0.0)[:ns]])
    res = minimize(cost, x0, jac=grad, bounds=bounds, constraints=[cons], method="SLSQP",
                   options={"ftol": 1e-13, "maxiter": 500})
    assert res.success, res.message
    return res.x[:nq], np.maximum(b - a @ res.x[:nq], 0.0)


@pytest.mark.parametrize("seed", range(12))
def test_qp_matches_slsqp_on_random_instances(seed):
    rng = np.random.default_rng(seed)
    nq, m = 7, int(rng.integers(1, 7))
    qp = EscapeQP(nq)
    qd_nom = rng.normal(0, 0.5, nq)
    a = rng.normal(0, 0.3, (m, nq))
    # every third instance cannot be met within the bounds: the slack takes the shortfall
    infeasible = seed % 3 == 0
    hi = rng.uniform(0.3, 2.0, nq)
    lo = -rng.uniform(0.3, 2.0, nq)
    inside = rng.uniform(lo, hi)  # feasible by construction, unless pushed beyond any reach
    b = a @ inside - rng.uniform(0.0, 0.1, m) + (3.0 if infeasible else 0.0)
    sol = qp.solve(qd_nom, a, b, lo, hi)
    qd_ref, s_ref = _slsqp(qd_nom, a, b, lo, hi, qp, slack=infeasible)
    assert sol.ok
    assert (sol.qd >= lo).all() and (sol.qd <= hi).all()
    np.testing.assert_allclose(sol.slack, np.maximum(b - a @ sol.qd, 0.0), atol=1e-12)
    if infeasible:
        assert sol.slack_total > 1e-3
        # SLSQP is the less accurate on this stiff objective: ours is no worse, and near
        assert _cost(sol.qd, sol.slack, qd_nom, qp) <= _cost(qd_ref, s_ref, qd_nom, qp) * (1 + 1e-9)
        np.testing.assert_allclose(sol.qd, qd_ref, atol=2e-3)
    else:
        assert sol.slack_total < 1e-7
        np.testing.assert_allclose(sol.qd, qd_ref, atol=1e-6)


#: A QP of squeeze's (session 11: its 3rd proxsuite solve, m = 2) on which proxsuite at 1e-9 took
#: 3,683 iterations (36 ms): the velocity box 0.03-0.08 rad/s wide (one step's acceleration).
SLOW_QP = dict(
    qd_nom=[-0.004354611920488271, 0.007829410320846397, -0.018569473420339395, 0.003410170714295989,
            0.00030303875950183127, 0.0005963706833755184, -2.6772246049884594e-19],
    a=[[0.014321347406996785, -0.05684118543405965, -0.08109916880883014, -4.3657307256955836e-18, -0.0, -0.0, -0.0],
       [-0.05363746950632417, 0.0030182641575715666, -0.14489988553148908, -0.008983010066720956,
        0.004051670548578608, -0.0016383816677544355, 2.7677636121608414e-18]],
    b=[-0.0581376373965955, 0.0068092096452829765],
    lo=[-0.03417730596024748, -0.009085294839578689, -0.03128473671017113, -0.021449083883261406,
        -0.02968445415046529, -0.039379015759458215, -0.040000000000004476],
    hi=[0.025822694039759238, 0.02091470516042467, 0.008715263289833346, 0.02855091611674419,
        0.030315545849541426, 0.04062098424055074, 0.040000000000004476],
)


def test_a_slow_qp_ends_within_its_iterations_and_is_still_the_minimiser():
    """proxsuite's iterations are bounded (``MAX_ITERATIONS``), then one retry from no initial
    guess: the slow QP is answered within twice the bound, and its answer is SLSQP's on the
    same QP."""
    import proxsuite

    from mjca.control import avoidance

    qp = EscapeQP(7)
    args = [np.array(SLOW_QP[k], dtype=np.float64) for k in ("qd_nom", "a", "b", "lo", "hi")]
    sol = qp._solve_proxsuite(*args)
    solver = qp._qps[2]
    assert sol.ok and solver.settings.max_iter == avoidance.MAX_ITERATIONS
    assert solver.results.info.iter <= 2 * avoidance.MAX_ITERATIONS
    assert solver.settings.initial_guess == proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
    qd_ref, s_ref = _slsqp(*args, qp, slack=False)
    np.testing.assert_allclose(sol.qd, qd_ref, atol=1e-6)
    assert _cost(sol.qd, sol.slack, args[0], qp) <= _cost(qd_ref, s_ref, args[0], qp) + 1e-9


def test_a_qp_not_solved_within_its_iterations_is_no_answer(monkeypatch):
    """With too few iterations for either try, the answer is not ok (the controller stops):
    never the unconverged iterate."""
    from mjca.control import avoidance

    monkeypatch.setattr(avoidance, "MAX_ITERATIONS", 1)
    qp = EscapeQP(7)
    args = [np.array(SLOW_QP[k], dtype=np.float64) for k in ("qd_nom", "a", "b", "lo", "hi")]
    assert not qp._solve_proxsuite(*args).ok


def test_qp_without_dampers_is_the_box_projection():
    qp = EscapeQP(3, regularisation=0.0)
    sol = qp.solve(np.array([2.0, -3.0, 0.5]), np.empty((0, 3)), np.empty(0), -np.ones(3), np.ones(3))
    np.testing.assert_allclose(sol.qd, [1.0, -1.0, 0.5])


def test_velocity_box_hand_worked():
    q = np.array([0.0, 0.95, -0.95, 0.95])
    lower, upper = -np.ones(4), np.ones(4)
    vmax, acc = np.full(4, 2.0), np.full(4, 10.0)
    lo, hi = velocity_box(q, np.array([0.0, 1.5, 0.0, 0.6]), lower, upper, vmax, acc, 0.1, 0.1, 0.002)
    # joint 0: acceleration reach 0.02 rad/s each way
    np.testing.assert_allclose([lo[0], hi[0]], [-0.02, 0.02])
    # joint 1: 0.05 rad from its upper limit: at most min(2 * 0.5, v) with 0.1 v + v^2 / 20 = 0.05
    # (held 0.1 s, then braked at 10 rad/s^2): v = sqrt(2) - 1 = 0.4142 rad/s. Moving at 1.5 it
    # cannot get there in one step, and braking at once from 1.48 it would pass the limit
    # (1.48^2 / 20 > 0.05): the position limit wins
    np.testing.assert_allclose([lo[1], hi[1]], [np.sqrt(2) - 1, np.sqrt(2) - 1], rtol=0, atol=1e-15)
    # joint 2: 0.05 rad above its lower limit: down at most 0.4142 rad/s, up as the acceleration allows
    np.testing.assert_allclose([lo[2], hi[2]], [-0.02, 0.02])
    # joint 3: as joint 1 at 0.6 rad/s: braked at once from 0.58 it stops in 0.0168 rad, short of
    # the limit: the acceleration's reach wins (the hold's margin is given up for that step)
    np.testing.assert_allclose([lo[3], hi[3]], [0.58, 0.58], rtol=0, atol=1e-15)


def test_damper_rows_are_the_distance_rate(panda):
    """a_j qd = d/dt |P_j - O_j| by finite differences of the skeleton (the envelope theorem)."""
    rng = np.random.default_rng(3)
    q = HOME.copy()
    skeleton = panda.skeleton_points(q)
    jac = panda.skeleton_jacobians(q)
    radii = np.asarray(panda.radii, dtype=np.float64)
    n = len(radii)
    segments = np.arange(n, dtype=np.int64)
    mid = 0.5 * (skeleton[:-1] + skeleton[1:])
    points = mid + rng.normal(0, 0.2, (n, 3))
    a, d = kernels.damper_rows(points, segments, skeleton, jac, radii)
    for j in range(n):
        np.testing.assert_allclose(d[j], skeleton_distance(points[j:j + 1], skeleton[j:j + 2], radii[j:j + 1]).distance,
                                   atol=1e-12)
    qd = rng.normal(0, 1, panda.nq)
    eps = 1e-7
    _, d_plus = kernels.damper_rows(points, segments, panda.skeleton_points(q + eps * qd), jac, radii)
    _, d_minus = kernels.damper_rows(points, segments, panda.skeleton_points(q - eps * qd), jac, radii)
    np.testing.assert_allclose(a @ qd, (d_plus - d_minus) / (2 * eps), rtol=1e-5, atol=1e-8)


def test_damper_points_one_per_obstacle():
    skeleton = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    radii = np.array([0.1])
    rng = np.random.default_rng(0)
    left = np.array([0.3, 0.0, 0.5]) + rng.normal(0, 0.01, (50, 3))
    right = np.array([-0.25, 0.0, 0.5]) + rng.normal(0, 0.01, (5, 3))
    far = np.array([[2.0, 0.0, 0.5]])
    pts, seg = damper_points(np.vstack([left, right, far]), skeleton, radii, 0.4, 4, 0.1)
    assert len(pts) == 2 and (seg == 0).all()  # the pincer's two sides, the far point left out
    assert {int(np.sign(p[0])) for p in pts} == {-1, 1}


def test_approach_speed_of_a_scripted_obstacle():
    """A sphere's near side closing on segment 0 at 0.9 m/s, another sphere still beside segment 1,
    the arm moving between frames: speeds per segment, the arm's own motion not counted."""
    radii = np.array([0.1, 0.1])
    est = ApproachEstimator(radii, time_constant=0.05, reaction_time=0.1)
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    speed, period = 0.9, 1.0 / 30.0
    for i in range(12):
        t = i * period
        shift = np.array([0.0, 0.03 * math.sin(5 * t), 0.0])  # the arm moves
        skeleton = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.5], [0.0, 0.5, 0.5]]) + shift
        centre = np.array([0.6 - speed * t, 0.0, 0.25])  # towards segment 0 along -x
        moving = centre + 0.05 * dirs
        still = np.array([0.0, 0.6, 0.7]) + 0.05 * dirs  # above segment 1, at rest
        e = est.update(np.vstack([moving, still]), skeleton, t)
        if i == 0:
            assert np.isnan(e.speeds).all()
    assert e.speeds[0] == pytest.approx(speed, rel=0.02)
    # segment 1's nearest points are the still sphere's: no approach
    assert abs(e.speeds[1]) < 0.02
    d = e.distances
    assert e.predicted_distance == pytest.approx(min(d[0] - max(e.speeds[0], 0) * 0.1, d[1] - max(e.speeds[1], 0) * 0.1))
    assert e.speeds_or_none()[0] == pytest.approx(e.speeds[0])
    # no points: no speed, the filter restarts
    e = est.update(np.empty((0, 3)), skeleton, 1.0)
    assert e.speeds_or_none() == [None, None] and e.predicted_distance == math.inf


def test_approach_params_are_checked():
    with pytest.raises(InputError, match="avoidance"):
        ControlParams(avoidance="magic")
    with pytest.raises(InputError, match="stop_distance"):
        ControlParams(stop_distance=0.4, influence_distance=0.3)
    with pytest.raises(ValueError, match="time_constant"):
        ApproachEstimator([0.1], time_constant=0.0, reaction_time=0.1)


def _frame(panda, q, points, stamp):
    skeleton = panda.skeleton_points(q)
    n = len(skeleton)
    return SimpleNamespace(
        stamp=stamp, q=q, skeleton=skeleton, obstacles=points,
        distance=skeleton_distance(points, skeleton, panda.radii),
        forces=np.zeros((n, 3)),
    )


def test_nothing_after_the_qp_breaks_a_damper(panda):
    """Closed loop, q integrated exactly: an obstacle closing on the forearm at 1 m/s. Every
    command meets every damper (recomputed here in numpy from the skeleton's Jacobians) up to the
    solver's tolerance, or reports the shortfall as slack; and stays within the velocity limits
    and the acceleration's one-step reach."""
    params = ControlParams(avoidance="qp")
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), params)
    lim = joint_limits(panda, params)
    dt, period = params.dt, 1.0 / 30.0
    skeleton0 = panda.skeleton_points(q)
    target = 0.5 * (skeleton0[1] + skeleton0[2])
    start = target + np.array([0.0, 0.6, 0.0])
    rng = np.random.default_rng(2)
    blob = 0.03 * rng.normal(size=(40, 3))
    qd_prev = np.zeros(panda.nq)
    checked = 0
    for i in range(int(0.8 / dt)):
        t = i * dt
        if i % int(round(period / dt)) == 0:
            centre = start + (target - start) * min(1.0, t / 0.6)
            ctl.update(_frame(panda, q, centre + blob, t), t)
        cmd = ctl.step(t, q)
        assert np.isfinite(cmd.qd).all()
        if cmd.state == "stopped":
            qd_prev = np.zeros(panda.nq)
            continue
        assert (np.abs(cmd.qd) <= lim.velocity + 1e-12).all()
        assert (np.abs(cmd.qd - qd_prev) <= lim.acceleration * dt + 1e-9).all()
        # the dampers, from their equations
        p = params
        for row, d, v in numpy_damper_rows(panda, ctl, q, t):
            if d >= p.influence_distance:
                continue
            b = v - p.damper_gain * (d - p.stop_distance) / (p.influence_distance - p.stop_distance)
            assert row @ cmd.qd >= b - 1e-6 - cmd.slack
            checked += 1
        qd_prev = cmd.qd.copy()
        q = q + cmd.qd * dt
    assert checked > 100 and ctl.avoid_entries >= 1


def test_qp_short_case_walking_speed(tmp_path):
    """CI's short case of the QP mode: `walk` (a hand at 1.6 m/s onto the robot's hand, which it
    would hit standing still) to the end of the hand's stay: no collision, >= 0.05 m of true
    clearance, finite commands; /mjca/distance carries each segment's approach speed (the hand's
    1.6 m/s read within the filter) and a predicted distance below the seen one."""
    import dataclasses

    from mjca.evaluate import evaluate_file, read_json_topic
    from mjca.sim.loop import simulate
    from mjca.sim.scenario import load_scenario

    scenario = dataclasses.replace(load_scenario("walk"), duration=1.9)
    out = tmp_path / "walk.mcap"
    simulate(scenario, out)
    f = evaluate_file(out)
    assert f.static_clearance_m <= -0.02  # a still arm would be hit
    assert f.collision is False and f.min_clearance_m >= 0.05
    _, commands = read_json_topic(out, "/mjca/joint_command")
    assert all(np.isfinite(c["velocity"]).all() for c in commands)
    _, frames = read_json_topic(out, "/mjca/distance")
    speeds = [max((v for v in m["approach_speed_mps"] if v is not None), default=None) for m in frames]
    assert max(v for v in speeds if v is not None) >= 1.2
    for m in frames:
        assert len(m["approach_speed_mps"]) == 3
        if m["predicted_distance_m"] is not None:
            # the plain per-segment distances, never above the seen one by more than the
            # pipeline's own distance may lie below them (an occlusion-aware one)
            assert m["predicted_distance_m"] <= m["min_distance_m"] + 0.06


def test_a_pincer_without_a_first_order_escape_is_left_by_the_look_ahead(panda):
    """Two obstacle points either side of the forearm, both within d_s: their dampers want
    opposite motions, which no joint velocity meets (slack), but a finite move across the
    pincer's plane opens both (mjca.control.escape). The arm is not stopped, and 0.3 s of
    steps in a still world (the frame renewed at 30 Hz, q integrated exactly) take the
    forearm from 0.05 m to more than 0.08 m of both."""
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams())
    skeleton = panda.skeleton_points(q)
    mid = 0.5 * (skeleton[1] + skeleton[2])
    axis = (skeleton[2] - skeleton[1]) / np.linalg.norm(skeleton[2] - skeleton[1])
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    gap = panda.radii[1] + 0.05  # 0.05 m from the envelope on each side, below d_s = 0.20
    points = np.array([mid + gap * side, mid - gap * side])
    dt = 0.002
    for i in range(150):
        t = i * dt
        if i % 16 == 0:
            ctl.update(_frame(panda, q, points, t), t)
        cmd = ctl.step(t, q)
        assert cmd.state == "avoid" and np.isfinite(cmd.qd).all()
        if i == 0:
            assert cmd.slack > 1e-3 and cmd.dampers >= 2  # no velocity meets both dampers
        q = q + cmd.qd * dt
    assert skeleton_distance(points, panda.skeleton_points(q), panda.radii).distance > 0.08


@pytest.mark.parametrize("stop", [True, False])
def test_no_escape_stops_or_keeps_the_least_violation(panda, stop):
    """Every segment in a closed tube of obstacle points 0.05 m from its envelope (the capsules
    inflated, their points 2 cm apart): every move, of any length, brings some point nearer.
    The arm stops (reason "no escape"), or, with ``no_escape_stop`` off, moves with the QP's
    least violation, its shortfall in ``slack``."""
    from mjca.sim.oracle import surface_points
    from mjca.sim.scenario import ObstacleSpec

    params = ControlParams(no_escape_stop=stop, ssm=False)  # the QP's own verdict (SSM: below)
    q = HOME.copy()
    skeleton = panda.skeleton_points(q)
    tubes = []
    for k, radius in enumerate(panda.radii):
        a, b = skeleton[k], skeleton[k + 1]
        length = float(np.linalg.norm(b - a))
        tube = ObstacleSpec("capsule", np.zeros((1, 4)), radius=radius + 0.05, length=length, axis=(b - a) / length)
        tubes.append(surface_points(tube, 0.02) + 0.5 * (a + b))
    points = np.vstack(tubes)
    # the points of one tube inside another's: out (each point 0.05 m from the envelope)
    from mjca.distance import project_onto_segments

    envelope = project_onto_segments(points, skeleton, panda.radii).envelope_distance.min(axis=1)
    points = points[envelope >= 0.05 - 1e-9]
    ctl = Controller(panda, HoldTask(panda.end_effector(q)), params)
    ctl.update(_frame(panda, q, points, 0.0), 0.0)
    cmd = ctl.step(0.0, q)
    if stop:
        assert cmd.state == "stopped" and cmd.reason.startswith("no escape") and not cmd.qd.any()
        # with SSM on (the default), 0.05 m is below S_p: the same verdict is the protective stop
        ssm_ctl = Controller(panda, HoldTask(panda.end_effector(q)), ControlParams())
        ssm_ctl.update(_frame(panda, q, points, 0.0), 0.0)
        ssm_cmd = ssm_ctl.step(0.0, q)
        assert ssm_cmd.state == "protective_stop" and not ssm_cmd.qd.any()
    else:
        assert cmd.state == "avoid" and cmd.slack > 1e-3 and cmd.dampers >= 2
        assert np.isfinite(cmd.qd).all()


def _closed_tube(panda, q, gap=0.05):
    """Obstacle points gap m from every capsule of the envelope at q (the capsules inflated,
    their points 2 cm apart): every move, of any length, brings some point nearer."""
    from mjca.distance import project_onto_segments
    from mjca.sim.oracle import surface_points
    from mjca.sim.scenario import ObstacleSpec

    skeleton = panda.skeleton_points(q)
    tubes = []
    for k, radius in enumerate(panda.radii):
        a, b = skeleton[k], skeleton[k + 1]
        length = float(np.linalg.norm(b - a))
        tube = ObstacleSpec("capsule", np.zeros((1, 4)), radius=radius + gap, length=length, axis=(b - a) / length)
        tubes.append(surface_points(tube, 0.02) + 0.5 * (a + b))
    points = np.vstack(tubes)
    envelope = project_onto_segments(points, skeleton, panda.radii).envelope_distance.min(axis=1)
    return points[envelope >= gap - 1e-9]


@pytest.mark.parametrize("reason", ["no escape: the dampers need 0.01 m/s of slack in a still world",
                                    "the escape QP found no solution"])
def test_a_stop_without_an_escape_brakes_within_the_limits(panda, reason):
    """The arm moving at its pace is closed in by a tube of points, and the escape has no
    answer at that step (no escape, or the solver failed; set here at the escape's call, which
    the step makes as the first solve needs slack): the command is "stopped" with the reason,
    braking from the last command within every joint's deceleration limit (a zero command at
    once is more than the limit allows from this speed), and the steps after it go on from it
    within the same limit until the arm is still."""
    params = ControlParams(ssm=False)
    q = HOME.copy()
    ctl = Controller(panda, HoldTask(panda.end_effector(q) + np.array([0.15, 0.1, -0.1])), params)
    far = np.array([[5.0, 5.0, 5.0]])
    dt, t = params.dt, 0.0
    limits = joint_limits(panda, params)
    for i in range(150):  # under way (the return to the hold point first): the hand speeds up
        t = i * dt
        if i % 16 == 0:
            ctl.update(_frame(panda, q, far, t), t)
        cmd = ctl.step(t, q)
        q = q + cmd.qd * dt
    previous = cmd.qd.copy()
    assert cmd.state in ("task", "return") and (np.abs(previous) > limits.acceleration * dt * 2).any()
    t += dt
    tube = _closed_tube(panda, q)
    ctl.update(_frame(panda, q, tube, t), t)
    asked = []
    ctl._escape = lambda *args, **kwargs: asked.append(1) or reason
    cmd = ctl.step(t, q)
    assert asked and cmd.state == "stopped" and cmd.reason == reason
    assert np.isfinite(cmd.qd).all() and cmd.qd.any()  # braking, not zero at once
    assert np.all(np.abs(cmd.qd - previous) <= limits.acceleration * dt * (1 + 1e-9))
    np.testing.assert_allclose(cmd.qdd, (cmd.qd - previous) / dt, atol=1e-9)
    assert float(np.abs(cmd.qd).max()) < float(np.abs(previous).max())
    for k in range(1, 200):
        previous = cmd.qd.copy()
        q = q + cmd.qd * dt
        t += dt
        if k % 16 == 0:  # the tube, seen frame after frame
            ctl.update(_frame(panda, q, tube, t), t)
        cmd = ctl.step(t, q)
        assert cmd.state == "stopped" and np.isfinite(cmd.qd).all()
        assert np.all(np.abs(cmd.qd - previous) <= limits.acceleration * dt * (1 + 1e-9))
        if not cmd.qd.any():
            break
    assert not cmd.qd.any()  # still within 0.4 s


def test_the_floor_damper_keeps_every_capsule_above_the_floor(panda):
    """A hold target 0.6 m below the floor (the base's plane, z = 0), nothing else in view:
    the task pulls the hand down, the floor's dampers stop it. Every capsule's lowest point
    (an end of its axis minus its radius, computed here from the skeleton) stays above
    floor_stop_distance less 5 mm; without the floor (floor_height None) the hand goes below
    z = 0."""
    far = np.array([[5.0, 5.0, 5.0]])  # one point far away: a frame that sees nothing near

    def run(params):
        q = HOME.copy()
        ctl = Controller(panda, HoldTask(panda.end_effector(q) - np.array([0.0, 0.0, 0.6])), params)
        lowest, dt = np.inf, params.dt
        for i in range(1500):
            t = i * dt
            if i % 16 == 0:
                ctl.update(_frame(panda, q, far, t), t)
            cmd = ctl.step(t, q)
            assert np.isfinite(cmd.qd).all()
            skeleton = panda.skeleton_points(q)
            q = q + cmd.qd * dt
            bottoms = np.minimum(skeleton[:-1, 2], skeleton[1:, 2]) - np.asarray(panda.radii)
            lowest = min(lowest, float(bottoms.min()))
        return lowest

    p = ControlParams()
    assert run(p) >= p.floor_stop_distance - 0.005
    assert run(ControlParams(floor_height=None)) < 0.0
