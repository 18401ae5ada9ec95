"""The step's compiled call of ``Controller``: its lasting arguments in one object
(``_separation_kernels.StepState``, built again only where a buffer it holds is replaced) and
the warm-up that loads the step's kernels before the first real step.

``StepCall`` is a part of ``mjca.control.controller.Controller`` (a base class holding these
methods; they read the controller's state).
"""

from __future__ import annotations

import numpy as np

from ..distance import segment_minima, skeleton_distance
from .avoidance import point_chains
from .payload_dampers import payload_damper_rows

__all__ = ["StepCall"]


class StepCall:
    """``Controller``'s compiled step call (see the module docstring)."""

    def _warm_up(self) -> None:
        """Load (or, the first time on a machine, compile) the step's kernels now, on scratch
        state, so that the first real step is as fast as the others."""
        robot, kernels, nq = self.robot, self._kernels, self.robot.nq
        q = 0.5 * (robot.lower + robot.upper)
        skeleton, jac_world, mass_upper = robot.pinocchio_pass(q)
        kernels.skeleton_dynamics(jac_world, skeleton, robot.skeleton_support, robot.pinocchio_order, mass_upper)
        skeleton_in, jac_view, mass_view = robot.control_pass(q)
        monitor = self._monitor
        kernels.step_geometry(
            q, jac_view, mass_view, self._no_skeleton if skeleton_in is None else skeleton_in, self._chain,
            self._support, self._perm, self._skeleton, self._jacobians, self._mass, True,
            skeleton[:1].copy(), np.zeros(1, dtype=np.int64), np.zeros(nq), monitor._deceleration, self._radii,
            np.zeros(len(self._radii)), monitor.numbers, monitor.out, monitor.row, (skeleton[:1].copy(), np.ones((1, 3))),
            np.zeros(1, dtype=np.int64), np.empty((1, 3)),
        )
        w = self._filter.window
        kernels.damper_rows(
            skeleton[:1].copy(), np.zeros(1, dtype=np.int64), skeleton, self._jacobians,
            np.ascontiguousarray(robot.radii, dtype=np.float64),
        )
        qp = self._qp is not None
        sk = self._separation_kernels
        # the scratch state: the real one's argument types (so its kernels are the ones loaded)
        separation = self._separation_inputs(0.0)
        segments, a_step, d_step = self._step_monitor_arrays()
        warm = sk.make_step_state(
            self._mass, self._jacobians, self._skeleton, np.zeros(nq), np.zeros(nq), self._qd_previous, q.copy(),
            self._gains, np.zeros((w, nq)), self._bounds, qp, self._unbounded, self._escape_vector, self._radii,
            self._floor_radius, self._acceleration, self._box, self._a_rows, self._b_rows, self._b_still_rows,
            self._active_rows, self._distance_rows, self._closing_vector, monitor.out, *self._qp_arrays()[:9],
            a_step, d_step, np.zeros(6), np.zeros(4), np.zeros((2, nq)), *separation[5:13], *separation[14:],
        )
        step = (q, self._skeleton[-1].copy(), np.zeros(3), True, True, np.zeros(w), 0, self.params.dt,
                np.empty(self._out_size), np.zeros((self._n_joints, 3)), np.empty((0, 3)),
                np.empty(0, dtype=np.int64), *self._no_payload_rows, self._escape_speeds, segments)
        sk.control_step_state(warm, *step)
        self._qd_previous[:] = 0.0
        if qp:
            sk.qp_step_state(warm, *step, separation[3], separation[4], separation[13])
            self._qd_previous[:] = 0.0
            kernels.velocity_box(q, np.zeros(nq), self._bounds[0], self._bounds[1], self._bounds[2], self._bounds[3],
                                 0.1, 0.1, self.params.dt)
            self._qp.solve(np.zeros(nq), np.ones((1, nq)), np.ones(1), -np.ones(nq), np.ones(nq))
            if robot.payloads:
                payload_damper_rows(robot, q, jac_world, skeleton[-1:].copy(), np.zeros(1, dtype=np.int64))
            self.warm_up_ssm()  # the speed cap's and the closing rows ahead's kernels
            # a frame's first steps' kernels: the look-ahead's kinematics and distances, the
            # way back's distance, the monitoring's step points (each 15-55 ms to load at a step)
            point, radii = skeleton[-1:] + 1.0, self._radii
            robot.skeleton_points_many(q[None])
            point_chains(point, 0.05)  # the obstacles' chains (a frame's dampers, their cones)
            for offsets in (None, np.ones((1, 3))):
                skeleton_distance(point, skeleton, radii, offsets=offsets)
                segment_minima(point, skeleton[None], radii, offsets=offsets)
            if self._ssm_step_points:
                one, index = np.zeros((1, 3)), np.zeros(1, dtype=np.int64)
                kernels.monitor_rows_at(one, one, index, one, index, np.zeros((1, nq)), np.zeros(1), self._skeleton,
                                        self._jacobians, radii, np.zeros((1, 3)), np.empty((1, nq)), np.empty(1))

    def _qp_arrays(self) -> tuple:
        """``control_step``'s arguments for the escape's first solve: the QP's numbers, its
        recent active sets (``EscapeQP.codes``, ``filled``: they grow, so read at each step),
        the answer's buffers and the monitoring's step points (``_step_monitor_arrays``)."""
        qp = self._qp
        if qp is None:
            return (self._no_qp_numbers, self._no_codes, self._no_filled, self._qd_first, self._slack_first,
                    self._steer, self._steer_numbers, self._qd_steered, self._qd_nominal, *self._no_step_monitor)
        return (qp.numbers, qp.codes, qp.filled, self._qd_first, self._slack_first, self._steer, self._steer_numbers,
                self._qd_steered, self._qd_nominal, *self._step_monitor_arrays())

    def _step_state_now(self, sg_buffer: np.ndarray):
        """The step's lasting arguments (``_separation_kernels.StepState``): the one built
        before, or a new one where a buffer it holds was replaced since (larger row buffers,
        ``_rows_capacity``; a QP's larger active-set store, ``EscapeQP.reserve``; the closing
        rows ahead's or the speed cap's buffers built). The held frame's arrays are the step
        call's own arguments: a build costs 35-55 us in the benchmark's loop."""
        qp = self._qp
        ahead = getattr(self, "_ahead", None)
        cap = getattr(self, "_speed_cap", None)
        key = self._step_state_key
        state = self._step_state
        if (state is not None and key[0] is ahead and key[1] is cap
                and (qp is None or (key[2] is qp.codes and (ahead is None or key[3] is ahead[5].codes)
                                    and (cap is None or key[4] is self._capped_qp.codes)))):
            return state
        separation = self._separation_inputs(self._t_prev or 0.0)
        _, a_step, d_step = self._step_monitor_arrays()
        state = self._separation_kernels.make_step_state(
            self._mass, self._jacobians, self._skeleton, self._qd, self._qdd, self._qd_previous, self._q_posture,
            self._gains, sg_buffer, self._bounds, qp is not None, self._unbounded, self._escape_vector, self._radii,
            self._floor_radius, self._acceleration, self._box, self._a_rows, self._b_rows, self._b_still_rows,
            self._active_rows, self._distance_rows, self._closing_vector, self._monitor.out, *self._qp_arrays()[:9],
            a_step, d_step, *separation[:3], *separation[5:13], *separation[14:],
        )
        self._step_state = state
        self._step_state_key = (ahead, cap, None if qp is None else qp.codes,
                                None if ahead is None else ahead[5].codes,
                                None if cap is None else self._capped_qp.codes)
        return state
