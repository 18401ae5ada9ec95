"""The state machine without dynamics (enter, hold, way back clear, return, resume, watchdog),
and the stop reasons of the Controller, one cause at a time and together."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from mjca.control import ControlParams, Controller, HoldTask, StateMachine, watchdog_reason

DT = 0.002
P = ControlParams()  # rho 0.30, hysteresis 0.05, clear_time 0.1


class Judge:
    """The two judgements the state machine asks for, scripted, with the calls counted."""

    def __init__(self, clear=True, arrived=True):
        self.clear, self.arrived = clear, arrived
        self.clear_calls, self.arrived_calls = [], 0

    def pause_clear(self, q_pause):
        self.clear_calls.append(None if q_pause is None else q_pause.copy())
        return self.clear

    def at_target(self):
        self.arrived_calls += 1
        return self.arrived


def run(sm, judge, distances, t0=0.0, q=None):
    """Step once per distance (DT apart); the modes, in order."""
    q = np.zeros(7) if q is None else q
    modes = []
    for k, d in enumerate(distances):
        modes.append(sm.step(t0 + k * DT, DT, d, q, judge.pause_clear, judge.at_target))
    return modes


def test_starts_in_return_and_goes_to_task_once_arrived():
    sm, judge = StateMachine(P), Judge(arrived=False)
    assert sm.mode == "return"
    # the start counts as a step in return: already there, the task starts at the first step
    assert run(sm, judge, [math.inf] * 3) == ["return"] * 3 and judge.arrived_calls == 3
    judge.arrived = True
    assert run(sm, judge, [math.inf]) == ["task"]
    assert sm.task_time == 0.0  # the task's time starts on arrival
    run(sm, judge, [math.inf] * 5)
    assert sm.task_time == pytest.approx(5 * DT)


def test_enter_avoid_below_rho_keeps_the_pause_and_freezes_task_time():
    sm, judge = StateMachine(P), Judge()
    run(sm, judge, [math.inf] * 3)
    assert sm.mode == "task"
    frozen = sm.task_time
    q = np.arange(7.0)
    assert run(sm, judge, [P.rho - 1e-9], q=q) == ["avoid"]
    assert sm.avoid_entries == 1 and sm.task_time == frozen
    np.testing.assert_array_equal(sm.q_pause, q)
    # exactly rho is safe: from task, d = rho does not enter
    sm2, j2 = StateMachine(P), Judge()
    run(sm2, j2, [math.inf] * 3)
    assert run(sm2, j2, [P.rho]) == ["task"] and sm2.avoid_entries == 0


def test_hold_in_avoid_inside_the_hysteresis_band():
    sm, judge = StateMachine(P), Judge()
    run(sm, judge, [math.inf] * 3 + [0.1])
    band = P.rho + 0.5 * P.hysteresis  # safe, but not by the margin
    modes = run(sm, judge, [band] * 200)
    assert set(modes) == {"avoid"} and sm.avoid_entries == 1
    assert judge.clear_calls == []  # the way back is not even judged until d >= rho + hysteresis


def test_way_back_clear_for_clear_time_then_return_then_resume():
    sm, judge = StateMachine(P), Judge(arrived=False)
    judge.arrived = True
    run(sm, judge, [math.inf] * 3)
    q = np.full(7, 0.3)
    run(sm, judge, [0.1], q=q)
    judge.arrived, judge.arrived_calls = False, 0
    far = P.rho + P.hysteresis
    steps_needed = int(round(P.clear_time / DT))  # clear for clear_time without a break
    modes = run(sm, judge, [far] * (steps_needed + 2), t0=1.0)
    assert modes[:steps_needed] == ["avoid"] * steps_needed
    assert modes[steps_needed] == "return"
    # entering return is no arrival: judged from the next step on (steps_needed + 1 of 2)
    assert judge.arrived_calls == 1
    assert len(judge.clear_calls) == 1  # judged once for the frame
    np.testing.assert_array_equal(judge.clear_calls[0], q)  # against the pause configuration
    judge.arrived = True
    assert run(sm, judge, [far], t0=2.0) == ["task"]
    assert sm.avoid_entries == 1


def test_a_break_in_the_clearance_restarts_the_clear_time():
    sm, judge = StateMachine(P), Judge()
    run(sm, judge, [math.inf] * 3 + [0.1])
    far = P.rho + P.hysteresis
    n = int(round(P.clear_time / DT))
    modes = run(sm, judge, [far] * (n - 5) + [P.rho + 0.01] + [far] * (n - 5), t0=1.0)
    assert set(modes) == {"avoid"}


def test_a_blocked_way_back_holds_until_a_new_frame_says_clear():
    sm, judge = StateMachine(P), Judge(clear=False)
    run(sm, judge, [math.inf] * 3 + [0.1])
    far = 1.0
    assert set(run(sm, judge, [far] * 200, t0=1.0)) == {"avoid"}
    assert len(judge.clear_calls) == 1  # cached for the frame
    judge.clear = True
    assert set(run(sm, judge, [far] * 100, t0=2.0)) == {"avoid"}  # still the old frame's judgement
    sm.new_frame()
    modes = run(sm, judge, [far] * 100, t0=3.0)
    assert "return" in modes and len(judge.clear_calls) == 2


def test_return_interrupted_by_a_new_danger_is_a_second_entry():
    sm, judge = StateMachine(P), Judge(arrived=False)
    judge.arrived = True
    run(sm, judge, [math.inf] * 3 + [0.1])
    judge.arrived = False
    run(sm, judge, [1.0] * 60, t0=1.0)
    assert sm.mode == "return"
    assert run(sm, judge, [0.2], t0=2.0) == ["avoid"] and sm.avoid_entries == 2


def test_watchdog_stop_pauses_the_task_and_it_resumes_through_return():
    sm, judge = StateMachine(P), Judge()
    run(sm, judge, [math.inf] * 10)
    frozen = sm.task_time
    sm.stop()
    assert sm.mode == "return" and sm.task_time == frozen
    judge.arrived = False
    assert run(sm, judge, [math.inf] * 3, t0=1.0) == ["return"] * 3
    judge.arrived = True
    assert run(sm, judge, [math.inf], t0=2.0) == ["task"]
    # a stop while avoiding stays in avoid
    run(sm, judge, [0.1], t0=3.0)
    sm.stop()
    assert sm.mode == "avoid"


# --------------------------------------------------------------------------- the watchdog's reasons


CAUSES = ("frame", "joint state", "not stepped")


@pytest.mark.parametrize(
    "kwargs, parts, causes",
    [
        (dict(frame_stamp=None), ["no valid frame yet"], {"frame"}),
        (dict(frame_stamp=None, blind_frames=3), ["no valid frame yet", "3 frame(s) so far had no valid depth"],
         {"frame"}),
        (dict(frame_stamp=0.5), ["frame is 0.500 s old"], {"frame"}),
        (dict(frame_stamp=0.5, blind_frames=2), ["frame is 0.500 s old", "2 frame(s) since had no valid depth"],
         {"frame"}),
        (dict(q_stamp=0.8), ["joint state is 0.200 s old"], {"joint state"}),
        (dict(h=0.3), ["controller not stepped for 0.300 s"], {"not stepped"}),
        (dict(frame_stamp=0.5, q_stamp=0.8), ["frame is 0.500 s old", "joint state is 0.200 s old"],
         {"frame", "joint state"}),
        (dict(frame_stamp=0.5, q_stamp=0.8, h=0.3),
         ["frame is 0.500 s old", "joint state is 0.200 s old", "not stepped for 0.300 s"], set(CAUSES)),
    ],
)
def test_watchdog_reason_names_every_cause(kwargs, parts, causes):
    args = dict(t=1.0, frame_stamp=0.99, q_stamp=1.0, h=DT, timeout=0.1, blind_frames=0)
    args.update(kwargs)
    reason = watchdog_reason(**args)
    for part in parts:
        assert part in reason
    for cause in set(CAUSES) - causes:  # and nothing that does not hold
        assert cause not in reason
    assert watchdog_reason(1.0, 0.95, 0.95, DT, 0.1) == ""  # all within the timeout
    assert watchdog_reason(1.0, 0.9, 0.9, 0.1, 0.1) == ""  # exactly the timeout is still fresh


# --------------------------------------------------------------------------- the controller's stops


def zero_frame(panda, **extra):
    return SimpleNamespace(forces=np.zeros((len(panda.skeleton_frames), 3)), distance=math.inf, obstacles=None,
                           **extra)


@pytest.fixture
def running(panda):
    ctl = Controller(panda, HoldTask.from_configuration(panda, panda.home))
    ctl.update(zero_frame(panda), 0.0)
    assert ctl.step(0.0, panda.home).state == "task"
    return ctl


def test_a_stale_frame_stops_with_its_own_reason(running, panda):
    for k in range(1, 61):  # stepped on time, the joint state fresh: only the frame ages
        cmd = running.step(k * DT, panda.home)
    assert cmd.state == "stopped" and cmd.reason == "frame is 0.120 s old (timeout 0.1 s)"
    assert "joint state" not in cmd.reason and "not stepped" not in cmd.reason


def test_a_stale_frame_and_a_long_gap_are_both_named(running, panda):
    """The defect of the elif chain: the frame's age was overwritten by the step gap."""
    cmd = running.step(0.5, panda.home, q_stamp=0.5)
    assert cmd.state == "stopped"
    assert "frame is 0.500 s old" in cmd.reason and "not stepped for 0.500 s" in cmd.reason


def test_a_stale_frame_and_a_stale_joint_state_are_both_named(running, panda):
    running.step(0.05, panda.home)
    cmd = running.step(0.15, panda.home, q_stamp=0.0)
    assert "frame is 0.150 s old" in cmd.reason and "joint state is 0.150 s old" in cmd.reason


def test_a_stale_joint_state_alone(running, panda):
    running.update(zero_frame(panda), 0.002)
    cmd = running.step(0.002, panda.home, q_stamp=-0.2)
    assert cmd.state == "stopped" and cmd.reason == "joint state is 0.202 s old (timeout 0.1 s)"


def test_a_long_gap_alone(running, panda):
    running.update(zero_frame(panda), 0.5)
    cmd = running.step(0.5, panda.home)
    assert cmd.reason == "controller not stepped for 0.500 s (timeout 0.1 s)"


def test_a_blind_camera_is_named(running, panda):
    for k in range(1, 60):
        running.update(zero_frame(panda, counts={"valid": 0}), k * DT)
        cmd = running.step(k * DT, panda.home)
    assert cmd.state == "stopped"
    assert "frame is 0.118 s old" in cmd.reason and "59 frame(s) since had no valid depth pixel" in cmd.reason


def test_no_frame_yet(panda):
    cmd = Controller(panda, HoldTask.from_configuration(panda, panda.home)).step(0.0, panda.home)
    assert cmd.reason == "no valid frame yet"
