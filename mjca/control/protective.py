"""The protective stop's command of ``Controller`` (SPEC 10.6): its ramp at the per-joint
deceleration limits, bent by the QP escape's dampers where it must be, and S_p's reaction time.

``ProtectiveStop`` is a part of ``mjca.control.controller.Controller`` (a base class holding
these methods; they read the controller's state): S_p, its terms and the speed scale are
``mjca.control.ssm``'s.
"""

from __future__ import annotations

import numpy as np

from .avoidance import velocity_box
from .command import Command
from .ssm import reaction_time, stop_step

__all__ = ["ProtectiveStop"]


class ProtectiveStop:
    """``Controller``'s speed and separation monitoring steps (see the module docstring)."""

    # -- speed and separation monitoring (SPEC 10.6) ----------------------------------------

    def ssm_reaction_time(self) -> float:
        """T_r of S_p, s: the camera period plus the frame's latency and processing (the
        measured ``reaction_time``: the last frame interval plus the held frame's age at its
        first step; each still unmeasured term counts as ``watchdog_timeout``, the most the
        watchdog lets either be) plus ``command_latency``; ``params.reaction_time`` where
        given, plus ``command_latency``."""
        p = self.params
        if p.reaction_time is not None:
            seen = p.reaction_time
        else:
            interval = p.watchdog_timeout if self._frame_interval is None else self._frame_interval
            age = p.watchdog_timeout if self._frame_age is None else self._frame_age
            seen = max(interval, 0.0) + max(age, 0.0)
        return reaction_time(seen, 0.0, 0.0, p.command_latency)

    def _protective_stop(self, t: float, q: np.ndarray, h: float, skeleton, jacobians,
                         qd_previous: np.ndarray | None = None) -> Command:
        """The protective stop's command: every joint decelerates along its own velocity within
        its own limit (``ssm.stop_step``: all end together), then holds still; the position
        limits' box applies on top (it only slows a joint nearing a limit). With the QP escape
        the ramp is bent, where it must be, so that no damper point is closed on: the command
        nearest the ramp with d_dot >= 0 at every active damper, within the same box (each
        joint still within its deceleration limit; qd = 0 meets the dampers, so the stop ends)."""
        p, robot, lim = self.params, self.robot, self.limits
        # the last command (the kernel of a dropped command has written over self._qd)
        qd_previous = self._qd.copy() if qd_previous is None else qd_previous
        ramp = stop_step(qd_previous, lim.acceleration, h)
        lo, hi = velocity_box(q, qd_previous, robot.lower, robot.upper, lim.velocity, lim.acceleration,
                              p.position_margin, p.watchdog_timeout, h)
        qd = np.clip(ramp, lo, hi)  # the ramp is within the acceleration part of the box
        if self._qp is not None and len(self._damper_segments) and ramp.any():
            a, geometric = self._kernels.damper_rows(
                self._damper_points, self._damper_segments, skeleton, jacobians, self._radii
            )
            active = (geometric < p.influence_distance) & (np.abs(a).sum(axis=1) > 1e-9)
            if active.any() and (a[active] @ qd < 0.0).any():
                bent = self._qp.solve(ramp, a[active], np.zeros(int(active.sum())), lo, hi)
                if bent.ok and np.isfinite(bent.qd).all():
                    qd = bent.qd
        qdd = (qd - qd_previous) / h
        self._qd[:] = qd
        self._qdd[:] = qdd
        self._filter.reset(0.0)  # the smoothing restarts from rest when the stop is left
        nq = robot.nq
        return Command(
            qd=qd.copy(), state="protective_stop", t=t, task_time=self.states.task_time,
            min_distance=self._min_distance(), target=None, end_effector=skeleton[-1].copy(), error=0.0, qdd=qdd,
            f_att=np.zeros(3), tau_att=np.zeros(nq), tau_rep=np.zeros(nq),
            avoid_entries=self.states.avoid_entries, **self._ssm_command_fields(),
        )
