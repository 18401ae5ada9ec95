"""The controller's state machine (SPEC 7) and its watchdog, without the dynamics.

States (``Command.state``):

- ``task``: the target is ``task.desired(task_time)``; task time runs.
- ``avoid``: entered from ``task`` or ``return`` as soon as the held minimum distance
  d < ``rho``. Only the repulsive forces act (zero once d >= rho), so the arm is pushed clear
  and then holds still (damping only); the task time is frozen. It is left for ``return`` only
  once the way back is clear: d >= rho + ``hysteresis`` for ``clear_time`` without a break
  and the obstacle points are also at least rho + hysteresis from the skeleton at the
  configuration where the task paused (the caller's ``pause_clear`` judges that, once per
  frame). Returning into an obstacle that is still there would cost a second entry; holding
  still instead costs none.
- ``return``: the target is the task's desired point at the frozen task time (the controller
  tracks a reference on its way there, ``mjca.control.return_path``). The task resumes once the
  end-effector is there (the caller's ``at_target``: within ``return_tolerance`` and slower than
  ``return_speed_tolerance``; the controller's also waits for its reference to arrive and the
  hand to stay there ``clear_time``), after at least one step in return. The controller
  also starts in ``return``: where the task's first point is not where the end-effector is, it
  goes there first and task time starts when it arrives.
- ``protective_stop`` (SPEC 10.6, ISO/TS 15066's speed and separation monitoring): entered
  from any of the three when the controller judges the separation below the protective
  separation distance S_p and avoidance not opening it (the caller's ``protect``). The arm
  stops within its deceleration limits and holds still; the task time is frozen. It is left
  for ``avoid`` once the separation is >= S_p + ``hysteresis`` for ``clear_time`` without a
  break (the caller's ``separation_clear``); that is no new avoid entry (``avoid_entries``
  counts entries from task and return only), and avoid then judges the way back as ever.
- ``stopped`` (watchdog, ``watchdog_reason``): reported in ``Command.state`` only. It freezes
  the task time; afterwards the controller goes on in ``avoid`` if it was avoiding, else in
  ``return`` (the arm may have moved while it braked).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .params import ControlParams

__all__ = ["STATES", "StateMachine", "watchdog_reason"]

STATES = ("task", "avoid", "return", "protective_stop", "stopped")
"""The values of ``Command.state``."""


def watchdog_reason(
    t: float,
    frame_stamp: float | None,
    q_stamp: float,
    h: float,
    timeout: float,
    blind_frames: int = 0,
) -> str:
    """Why a step at time t must stop ("" when it may go on), SPEC 7's watchdog.

    Args:
        t: the step's time, s. frame_stamp: the held frame's stamp, s (None: none yet).
        q_stamp: the joint state's time, s. h: the time since the last step, s.
        timeout: ``watchdog_timeout``, s. blind_frames: frames without a valid depth pixel
            received since the held one (named in the reason of a frame-age stop).

    Every cause that holds is named, joined by "; ": a stale frame and a stale joint state
    both say so.
    """
    reasons = []
    if frame_stamp is None:
        frame = "no valid frame yet"
    elif abs(t - frame_stamp) > timeout:
        frame = f"frame is {t - frame_stamp:.3f} s old (timeout {timeout} s)"
    else:
        frame = ""
    if frame:
        if blind_frames:
            since = "since" if frame_stamp is not None else "so far"
            frame += f"; {blind_frames} frame(s) {since} had no valid depth pixel (camera blind?)"
        reasons.append(frame)
    if abs(t - q_stamp) > timeout:
        reasons.append(f"joint state is {t - q_stamp:.3f} s old (timeout {timeout} s)")
    if h > timeout:
        reasons.append(f"controller not stepped for {h:.3f} s (timeout {timeout} s)")
    return "; ".join(reasons)


class StateMachine:
    """The task / avoid / return states of SPEC 7 over the held distance, with the task's time.

    It knows no dynamics: the controller passes the held minimum distance and two judgements,
    ``pause_clear(q_pause)`` (are the frame's obstacle points clear of the skeleton at the pause
    configuration?) and ``at_target()`` (has the end-effector arrived where the task paused?).

    Args:
        params: the thresholds ``rho``, ``hysteresis``, ``clear_time``.
    """

    def __init__(self, params: ControlParams):
        self.params = params
        self.mode = "return"
        self.task_time = 0.0
        self.avoid_entries = 0
        self.q_pause: np.ndarray | None = None
        self._clear_since: float | None = None
        self._pause_clear: bool | None = None  # judged once per frame

    def new_frame(self) -> None:
        """A new frame is held: the way back is judged afresh against its obstacle points."""
        self._pause_clear = None

    def stop(self) -> None:
        """The watchdog stopped the arm: the task pauses (it resumes through ``return``)."""
        self._clear_since = None
        if self.mode == "task":
            self.mode = "return"  # the arm may move while it brakes: go back before resuming

    def step(
        self,
        t: float,
        h: float,
        distance: float,
        q: np.ndarray,
        pause_clear: Callable[[np.ndarray | None], bool],
        at_target: Callable[[], bool],
        rate: float = 1.0,
        separation_clear: bool = True,
    ) -> str:
        """Advance by one control step at time t (h s after the last one); returns the mode.

        Args:
            t: now, s. h: the step, s (task time grows by it in ``task``).
            distance: the held minimum distance d, m (inf without obstacles).
            q: (n_q,) the configuration, rad (kept as the pause configuration on entering
                avoid from task).
            pause_clear: called with the pause configuration (None if the task never ran)
                at most once per frame, while d >= rho + hysteresis in avoid.
            at_target: called in return after at least one step there.
            rate: the task's time rate in [0, 1] (task time grows by rate h in ``task``:
                ``mjca.control.ssm.speed_scale``).
            separation_clear: the separation is >= S_p + hysteresis (``protective_stop`` is
                left after ``clear_time`` of it; ``protective_stop()`` enters it).
        """
        p = self.params
        previous = self.mode
        if self.mode == "protective_stop":
            if not separation_clear:
                self._clear_since = None
            else:
                if self._clear_since is None:
                    self._clear_since = t
                if t - self._clear_since >= p.clear_time:
                    self.mode = "avoid"  # not a new entry: avoid judges the way back from here
                    self._clear_since = None
                    self._pause_clear = None
            return self.mode
        if self.mode in ("task", "return") and distance < p.rho:
            if self.mode == "task":
                self.q_pause = q.copy()
            self.mode = "avoid"
            self.avoid_entries += 1
            self._clear_since = None
            self._pause_clear = None  # judged afresh against this pause
        elif self.mode == "avoid" and self._way_back_clear(t, distance, pause_clear):
            self.mode = "return"
        if self.mode == "task" and previous == "task":
            self.task_time += rate * h
        if self.mode == "return" and previous == "return" and at_target():
            self.mode = "task"
        return self.mode

    def protective_stop(self, q: np.ndarray) -> None:
        """Enter ``protective_stop`` (the controller found the separation below S_p and the
        avoidance's command not opening it): the task pauses at q if it was running."""
        if self.mode == "protective_stop":
            return
        if self.mode == "task":
            self.q_pause = q.copy()
            self._pause_clear = None
        self.mode = "protective_stop"
        self._clear_since = None

    def _way_back_clear(self, t: float, distance: float, pause_clear: Callable[[np.ndarray | None], bool]) -> bool:
        p = self.params
        if distance < p.rho + p.hysteresis:
            self._clear_since = None
            return False
        if self._pause_clear is None:
            self._pause_clear = bool(pause_clear(self.q_pause))
        if not self._pause_clear:
            self._clear_since = None
            return False
        if self._clear_since is None:
            self._clear_since = t
        return t - self._clear_since >= p.clear_time
