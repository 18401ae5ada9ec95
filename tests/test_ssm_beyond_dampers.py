"""The QP mode below S_p with no obstacle damper active (the obstacle beyond the dampers'
influence distance d_i, so no closing row and no speed cap acts): a command that closes on the
held nearest point is a protective stop (``Controller._control``). Found by
``benchmarks/scenario_family.py --seed 1 --bystander 0.4``: a return closed on a person standing
0.46-0.48 m away at up to 0.19 m/s while below S_p. The oracle of "closing" is the brute-force
clearance of the skeleton's capsules to the obstacle points, differentiated along the command."""

import numpy as np

from mjca.control import ControlParams, Controller, HoldTask
from mjca.distance import skeleton_distance

from control_fixtures import HOME, scripted_frame


def _clearance(panda, q, points):
    return skeleton_distance(points, panda.skeleton_points(q), panda.radii).distance


def _closing(panda, q, qd, points):
    """m/s: the clearance's rate of decrease along qd (finite differences)."""
    return -(_clearance(panda, q + 1e-6 * qd, points) - _clearance(panda, q, points)) / 1e-6


def _run(panda, side: float, beyond: bool = False):
    """The hand moving to a hold target 0.25 m ahead (+x: side +1) or behind (side -1) with
    nothing near for 0.3 s; then a blob appears 0.42 m ahead of the hand's envelope: beyond d_i
    (0.35 m) but below S_p (a human speed of 3 m/s and a command latency of 0.1 s: S_p about
    0.43 m at rest, more as the arm moves). Frames at 30 Hz, q integrated exactly. Returns the commands of the second
    part, their configurations, the blob and the parameters."""
    q = HOME.copy()
    hand = panda.end_effector(q)
    ahead = np.array([1.0, 0.0, 0.0])
    params = ControlParams(avoidance="qp", human_speed=3.0, command_latency=0.1, ssm_beyond_dampers=beyond)
    ctl = Controller(panda, HoldTask(hand + side * 0.25 * ahead), params)
    far = hand + np.array([0.0, 0.0, 2.0])
    rng = np.random.default_rng(2)
    commands, qs, blob = [], [], None
    for i in range(300):
        t = 0.002 * i
        if i % 16 == 0:
            if i >= 150 and blob is None:  # placed from the hand where the arm is now
                hand_now = panda.end_effector(q)
                blob = hand_now + (0.42 + panda.radii[-1]) * ahead + 0.005 * rng.normal(size=(30, 3))
            points = far + 0.005 * rng.normal(size=(30, 3)) if blob is None else blob
            ctl.update(scripted_frame(panda, q, points, t), t)
        cmd = ctl.step(t, q)
        assert np.isfinite(cmd.qd).all()
        if blob is not None:
            commands.append(cmd)
            qs.append(q.copy())
        q = q + 0.002 * cmd.qd
    return commands, qs, blob, params


def test_below_s_p_beyond_the_dampers_an_approach_is_stopped(panda):
    commands, qs, blob, params = _run(panda, side=1.0, beyond=False)
    clearance = np.array([_clearance(panda, q, blob) for q in qs])
    assert clearance.min() > params.influence_distance  # no obstacle damper could act
    assert all(c.protective_separation is not None and d < c.protective_separation
               for c, d in zip(commands, clearance))  # below S_p throughout
    closing = np.array([_closing(panda, q, c.qd, blob) for c, q in zip(commands, qs)])
    states = [c.state for c in commands]
    # the arm was closing at its task's pace when the blob appeared: stopped at once, and the
    # braking ramp (each joint within its deceleration limit) closes ever slower, to rest
    assert states[0] == "protective_stop" and closing[0] > 0.02
    ramp = [c.qd for c in commands if c.state == "protective_stop"]
    assert not ramp[-1].any()
    assert np.all(np.diff(closing[:len(ramp)]) <= 1e-9)
    # after it, nothing closes on the blob while below S_p
    assert closing[len(ramp):].max(initial=0.0) <= 1e-6


def test_below_s_p_beyond_the_dampers_a_retreat_goes_on(panda):
    """Moving away, the arm is not stopped; its reference stopped by the speed scale (0 below
    S_p), it slows and settles, and where the settling turns back towards the blob faster than
    ``opening_speed`` it is stopped then."""
    commands, qs, blob, params = _run(panda, side=-1.0)
    closing = np.array([_closing(panda, q, c.qd, blob) for c, q in zip(commands, qs)])
    states = np.array([c.state for c in commands])
    assert closing[0] < -0.1 and states[0] == "return"
    retreating = closing < -params.opening_speed
    assert retreating[:20].all() and not (states[retreating] == "protective_stop").any()
    turned = np.flatnonzero(states == "protective_stop")
    if len(turned):  # stopped only once its settling closes on the blob
        assert closing[turned[0] - 1:turned[0] + 1].max() > 0.0


def test_with_ssm_beyond_dampers_the_closing_rows_act_beyond_d_i(panda):
    """``ssm_beyond_dampers``: the blob beyond d_i but within S_p + the closing band is a damper
    of every step, for the closing rows alone. The approach is braked by the QP within the
    acceleration limits (no protective stop), the closing speed falls at every step, and once
    it has reached 0 the arm closes on the blob no more while below S_p: it recedes at
    ``opening_speed`` (the closing rows' opening row of the nearest damper)."""
    commands, qs, blob, params = _run(panda, side=1.0, beyond=True)
    clearance = np.array([_clearance(panda, q, blob) for q in qs])
    assert clearance.min() > params.influence_distance
    assert all(d < c.protective_separation for c, d in zip(commands, clearance))  # below S_p throughout
    assert all(c.dampers >= 1 for c in commands) and not any(c.state == "protective_stop" for c in commands)
    closing = np.array([_closing(panda, q, c.qd, blob) for c, q in zip(commands, qs)])
    assert closing[0] > 0.2  # it came at the task's pace
    stopped = int(np.argmax(closing <= 1e-6))
    assert stopped > 0 and np.all(np.diff(closing[:stopped + 1]) < 0.0)
    assert closing[stopped:].max() <= 1e-6
    assert closing[-50:].max() <= -0.9 * params.opening_speed  # then opens
