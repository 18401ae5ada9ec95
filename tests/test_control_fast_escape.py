"""The QP step's compiled escape (``_escape_kernels.control_step``'s first and steered solves,
taken by ``Controller._control`` where ``QPEscape._escape`` would return them, and
``_within_separation``'s sequence on them, ``_separation_kernels.qp_step``) against
``_escape``'s own sequence, solved in Python step by step (``_fast_escape = False``), on the
same inputs: obstacles inside the dampers' stop distance with the arm held, then a pincer
closing on the forearm, closed loop; a pincer below S_p (the cap taken); an obstacle closing
on the side the escape moves to (the closing rows ahead re-solved)."""

from __future__ import annotations

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask

from control_fixtures import HOME, lockstep, scripted_frame


def _spy_module(kernels, spy):
    """``mjca._separation_kernels`` with ``spy`` standing in for the step's one call
    (``qp_step_state``: its arguments are the ``StepState``, then this step's, out the 10th)."""
    return type("Spy", (), {"qp_step_state": staticmethod(spy), "control_step_state": kernels.control_step_state,
                            "make_step_state": kernels.make_step_state})


def _blobs(panda, t):
    """Until 0.25 s, blobs beside the forearm and in front of the hand, inside the dampers' stop
    distance (the arm held: a pincer to steer out of); then two blobs closing on the forearm
    from both sides and one swinging in front of the hand (closed loop)."""
    home = panda.skeleton_points(HOME)
    mid = 0.5 * (home[1] + home[2])
    rng = np.random.default_rng(0)
    if t < 0.25:
        centres = [mid + [0.0, 0.28, 0.0], home[3] + [0.25, 0.0, 0.0]]
    else:
        gap = max(0.30 - 0.6 * (t - 0.25), 0.20)
        centres = [mid + [0.0, gap, 0.0], mid + [0.0, -gap, 0.0], home[3] + [0.22 + 0.1 * np.cos(3 * t), 0.0, 0.0]]
    return np.vstack([c + 0.02 * rng.normal(size=(25, 3)) for c in centres])


@pytest.mark.parametrize("settings", [{}, {"ssm_speed_cap": False, "approach_prediction": False, "qp_jerk": False},
                                      {"ssm_points": "step"}, {"ssm_points": "dampers"}, {"qp_jerk": False}],
                         ids=["defaults", "no-cap-no-prediction", "ssm-step-points", "ssm-held-points", "no-jerk-bound"])
def test_compiled_escape_gives_the_python_sequences_commands(panda, settings):
    """The defaults (SSM on: the closing rows join the dampers; the speed cap and the closing
    rows ahead: the kernel's answers go through ``_within_separation``'s sequence, compiled in
    ``_separation_kernels.qp_step``, or ``_fast_separation`` where it hands over) and without
    those two (the kernel's answers are the commands). (Without the cap and the prediction the
    jerk bound is off: its box follows the last command's acceleration, so one step's route
    through proxsuite in one controller and a certified set in the other, 6e-10 rad/s apart,
    carries on into every later box; this loop, unlike ``lockstep``, keeps each one's own.)"""
    params = ControlParams(avoidance="qp", **settings)
    fast = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow._fast_escape = False
    kernel = fast._separation_kernels.qp_step_state
    seen = {"first": 0, "steered": 0, "separation": 0, "compiled": 0, "changed": 0}
    separation = fast._fast_separation

    def counted(*args):
        seen["separation"] += 1
        return separation(*args)

    fast._fast_separation = counted

    def spy(*args):
        out = kernel(*args)
        seen["first"] += out[6] not in (-1, -3)  # the first solve answered
        seen["steered"] += out[9] == -2 or out[9] >= 0
        if out[12] == 1:  # _within_separation's sequence ran in the kernel
            seen["compiled"] += 1
            answer = fast._qd_first if out[11] == 1 else fast._qd_steered
            seen["changed"] += not np.array_equal(args[9][:len(answer)], answer)  # the rows ahead or the cap
        return out

    fast._separation_kernels = _spy_module(fast._separation_kernels, spy)
    q, t, stamp = HOME.copy(), 0.0, None
    states = set()
    for _ in range(250):
        if stamp is None or t - stamp >= 1.0 / 30.0 - 1e-9:
            stamp = t
            for ctl in (fast, slow):
                ctl.update(scripted_frame(panda, q, _blobs(panda, t), t), t)
        a, b = fast.step(t, q), slow.step(t, q)
        assert a.state == b.state and a.reason == b.reason and a.dampers == b.dampers
        # bit-identical but where proxsuite solves (its answer moves by an ulp with memory layout)
        np.testing.assert_allclose(a.qd, b.qd, rtol=0, atol=1e-12)
        assert abs(a.slack - b.slack) <= 1e-12
        assert np.isfinite(a.qd).all()
        states.add(a.state)
        if t >= 0.25:
            q = q + 0.002 * b.qd
        t += 0.002
    assert seen["first"] > 100 and seen["steered"] > 0  # both compiled answers were taken
    if "ssm_speed_cap" in settings:  # the kernel's answers are the commands
        assert seen["separation"] == 0 and seen["compiled"] == 0
    else:  # they went through _within_separation's sequence, compiled (``qp_step``)
        assert seen["compiled"] > 50
    assert "avoid" in states


def _held_blobs(panda, t):
    """The benchmark's ``inside`` case: 40-point blobs 0.28 m from the forearm's middle and
    0.25 m in front of the hand, the arm held: every step's answer solved again capped (and
    the capped answer not taken)."""
    home = panda.skeleton_points(HOME)
    rng = np.random.default_rng(0)
    centres = [0.5 * (home[1] + home[2]) + [0.0, 0.28, 0.0], home[3] + [0.25, 0.0, 0.0]]
    return np.vstack([c + 0.02 * rng.normal(size=(40, 3)) for c in centres])


def _closing_blob(panda, t):
    """A blob 0.27 m beside the forearm and one closing on it from the other side at 0.6 m/s
    (the escape from the first closes on the second: the closing rows ahead bind)."""
    home = panda.skeleton_points(HOME)
    mid = 0.5 * (home[1] + home[2])
    rng = np.random.default_rng(0)
    gap = max(0.45 - 0.6 * t, 0.15)
    centres = [mid + [0.0, 0.27, 0.0], mid + [0.0, -gap, 0.0], home[3] + [0.3, 0.0, 0.0]]
    return np.vstack([c + 0.02 * rng.normal(size=(25, 3)) for c in centres])


def _sphere_and_board(panda, t):
    """A sphere's upper half 0.17 m from the forearm's envelope on one side, a board 0.185 m on
    the other (``test_ssm_escape``'s pincer seen from one side): below S_p with the arm's own
    speed, the escape is speed-capped."""
    skeleton = panda.skeleton_points(HOME)
    mid = 0.5 * (skeleton[1] + skeleton[2])
    axis = (skeleton[2] - skeleton[1]) / np.linalg.norm(skeleton[2] - skeleton[1])
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    grid = np.array([(u, v) for u in np.linspace(-0.15, 0.15, 7) for v in np.linspace(-0.15, 0.15, 7)])
    board = mid - (panda.radii[1] + 0.185) * side + grid[:, :1] * axis + grid[:, 1:] * up
    centre = mid + (panda.radii[1] + 0.21) * side
    u = np.random.default_rng(0).normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.vstack([centre + 0.04 * u[u @ up > 0.0], board])


def _count_proxsuite(monkeypatch):
    """A one-element list counting ``EscapeQP._solve_proxsuite``'s calls from now on."""
    from mjca.control.avoidance import EscapeQP

    calls = [0]
    proxsuite = EscapeQP._solve_proxsuite

    def counted(self, *args):
        calls[0] += 1
        return proxsuite(self, *args)

    monkeypatch.setattr(EscapeQP, "_solve_proxsuite", counted)
    return calls


# (the capped scenes without the QP's jerk bound, ``qp_jerk``: laid out for the compiled sequence
# to answer without it; with it, every first solve there needs proxsuite or slack, measured, so
# the step goes to Python and the compiled sequence never runs)
@pytest.mark.parametrize("scene, steps, closed, settings", [
    (_held_blobs, 120, False, {}),
    # the seen points' dampers (``damper_distance = "seen"``)
    (_sphere_and_board, 250, True, {"human_speed": 4.0, "damper_distance": "seen", "qp_jerk": False}),
    # the defaults' dampers (the pipeline's distance)
    (_sphere_and_board, 250, True, {"human_speed": 4.0, "qp_jerk": False}),
    # the monitoring at each damper's point re-found at the step (``ssm_points``), and at the held ones
    (_sphere_and_board, 250, True, {"human_speed": 4.0, "ssm_points": "step", "qp_jerk": False}),
    (_sphere_and_board, 250, True, {"human_speed": 4.0, "ssm_points": "dampers", "qp_jerk": False})],
    ids=["held", "capped-seen", "capped", "capped-step-points", "capped-held-points"])
def test_compiled_separation_is_the_python_sequence_bit_for_bit(panda, monkeypatch, scene, steps, closed, settings):
    """``_separation_kernels.qp_step`` runs ``_within_separation``'s sequence (the rows ahead's
    re-solve, the speed cap's capped solve) on the kernel's answer: its commands are the Python
    sequence's (``_fast_escape = False``) bit for bit at every step where no proxsuite solve ran
    (in either controller), and to 1e-12 at the others; its own answers change the kernel's
    first answer (the rows ahead, the cap) at some steps."""
    calls = _count_proxsuite(monkeypatch)
    params = ControlParams(avoidance="qp", **settings)
    fast = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow = Controller(panda, HoldTask(panda.end_effector(HOME)), params)
    slow._fast_escape = False
    kernel = fast._separation_kernels.qp_step_state
    seen = {"compiled": 0, "changed": 0, "python": 0, "exact": 0}

    def spy(*args):
        out = kernel(*args)
        seen["compiled"] += out[12] == 1
        seen["python"] += out[12] == -1
        if out[12] == 1:  # did the rows ahead or the cap change the kernel's answer?
            answer = fast._qd_first if out[11] == 1 else fast._qd_steered
            seen["changed"] += not np.array_equal(args[9][:len(answer)], answer)
        return out

    fast._separation_kernels = _spy_module(fast._separation_kernels, spy)
    seen["exact"] = lockstep(panda, fast, slow, scene, steps, calls, closed)
    if scene is _held_blobs:  # every step capped, the capped answer refused (more slack)
        assert seen["compiled"] > steps // 2 and seen["exact"] > steps // 2
    else:  # the capped answer taken by the compiled sequence (no hand-over to Python in this scene since the cones are compiled)
        # (with ``ssm_axis_tie``, the default, its rows bind at most steps here and fewer active
        # sets certify: more steps go to proxsuite, compared to 1e-12)
        assert seen["changed"] >= 3 and seen["exact"] > steps // 3


def test_numpy_sum_is_numpys_order_of_additions():
    """``numpy_sum`` against numpy's own sum, bit for bit, on lengths about its unrolled blocks."""
    from mjca._separation_kernels import PAIRWISE_BLOCK, numpy_sum

    rng = np.random.default_rng(3)
    for n in [*range(0, 40), 63, 64, 65, 127, PAIRWISE_BLOCK]:
        x = rng.exponential(size=n + 3) * 10.0 ** rng.integers(-12, 3, size=n + 3)
        assert numpy_sum(x, n) == float(x[:n].sum())
    assert np.isnan(numpy_sum(np.ones(PAIRWISE_BLOCK + 1), PAIRWISE_BLOCK + 1))


def test_compiled_separation_against_each_python_call(panda, monkeypatch):
    """``_separation_kernels._separation`` on the inputs of every ``_within_separation`` call of
    the Python sequence (its own steps too: the still-world and pincer steps that stay in
    Python), on copies of the recent active sets: the same command bit for bit where that call
    ran no proxsuite solve, within 1e-12 where it did (its active set then certified), or a
    hand-over to Python (none here: the Python call found the frame's damper speeds and cones).
    The closing rows ahead are built and re-solved, and the cap caps."""
    from mjca import _separation_kernels as kernels
    calls = _count_proxsuite(monkeypatch)
    ctl = Controller(panda, HoldTask(panda.end_effector(HOME)), ControlParams(avoidance="qp", human_speed=4.0))
    ctl._fast_escape = False
    python = ctl._within_separation
    ahead_calls = ctl._predicted_rows
    seen = {"done": 0, "python": 0, "ahead": 0, "changed": 0, "exact": 0}
    t_now = [0.0]

    def predicted(solution, *args):
        out = ahead_calls(solution, *args)
        seen["ahead"] += out[0] is not solution  # the rows ahead's re-solve took over
        return out

    def compare(solution, objective, a, b, lo, hi, m, a_dampers, skeleton, jacobians, c):
        before = calls[0]
        qd, dampers, slack = python(solution, objective, a, b, lo, hi, m, a_dampers, skeleton, jacobians, c)
        numbers = ctl._separation_inputs(t_now[0])
        flags, damper_speeds, theta = numbers[0].copy(), numbers[3], numbers[13]
        flags[0] = 1.0
        ahead, cap = ctl._ahead, ctl._speed_cap
        copies = [x.copy() for x in (ahead[5].codes, ahead[5].filled, ctl._capped_qp.codes, ctl._capped_qp.filled)]
        nq = len(qd)
        qd_out = np.zeros(nq)
        status, total = kernels._separation(
            1, m, c, len(b) - m, 0.0, np.array(objective), np.array(solution.qd), np.array(solution.slack),
            np.zeros(nq), 0.0, np.zeros(nq), np.zeros(7), np.array(a), np.array(b), ctl._distance_rows,
            ctl._active_rows, np.array([lo, hi]), flags, ctl._arm, ctl._arm_q, damper_speeds, ctl._payload_segments,
            ctl._escape_speeds, ctl._monitor.out, ctl._closing_vector, ctl._a_grown, ctl._b_grown, ahead[0].copy(),
            ahead[1].copy(), ahead[2].copy(), ahead[3].copy(), copies[0], copies[1], ctl._qp.numbers,
            ctl._damper_points, ctl._damper_segments, skeleton, jacobians, ctl._acceleration, theta,
            ctl._monitor.numbers, cap[1].copy(), np.zeros((2, nq)), copies[2], copies[3],
            *ctl._step_monitor_arrays(), qd_out)
        if status == kernels.DONE:
            seen["done"] += 1
            seen["changed"] += not np.array_equal(qd, solution.qd)
            if calls[0] == before:
                assert np.array_equal(qd_out, qd) and total == slack
                seen["exact"] += 1
            else:
                np.testing.assert_allclose(qd_out, qd, rtol=0, atol=1e-12)
        else:
            assert status == kernels.PYTHON
            seen["python"] += 1
        return qd, dampers, slack

    ctl._within_separation, ctl._predicted_rows = compare, predicted
    q, t, stamp = HOME.copy(), 0.0, None
    for i in range(250):
        scene = _closing_blob if i < 150 else _sphere_and_board
        if stamp is None or t - stamp >= 1.0 / 30.0 - 1e-9 or i == 150:
            stamp = t
            ctl.update(scripted_frame(panda, q, scene(panda, t), t), t)
        t_now[0] = t
        q = q + 0.002 * ctl.step(t, q).qd
        t += 0.002
    assert seen["done"] > 200 and seen["exact"] > 100  # (after the Python call: the frame's speeds and cones found)
    assert seen["ahead"] > 10 and seen["changed"] > 10
