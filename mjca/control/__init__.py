"""Motion control, SPEC section 7 (the paper's Fig. 7): forces in, joint velocity commands out.

The rooms, each with one job:

- ``params``: ``ControlParams``, every tunable number (why each default: ``docs/control.md``);
- ``filters``: the causal Savitzky-Golay filter over qdd and the joint limits;
- ``tasks``: ``HoldTask``, ``PolygonTask``, ``TrajectoryTask`` (SPEC 9);
- ``states``: the task / avoid / return / protective_stop state machine and the watchdog,
  without dynamics;
- ``ssm``: speed and separation monitoring (SPEC 10.6): S_p from its terms, the task's speed
  scale, the protective stop's ramp and ``SeparationMonitor``, a controller's S_p at each step;
- ``controller``: ``Controller`` (the step: dynamics, forces, the compiled kernel of
  ``mjca._control_kernels``); ``command``: its ``Command`` and ``repulsive_torque``;
- ``approach``, ``avoidance``, ``escape``, ``payload_dampers``, ``qp_escape``: the approach
  speeds (SPEC 10.4) and the QP escape (SPEC 10.5: its QP, damper points, look-ahead, the
  payloads' dampers and the controller's escape step); ``protective``: the controller's
  protective stop (SPEC 10.6).

Everything public is importable from here (``from mjca.control import Controller``) and from
``mjca``.
"""

from .controller import Command, Controller, repulsive_torque
from .filters import SavitzkyGolay, limit_joint_velocity, savgol_coefficients
from .params import ControlParams
from .states import STATES, StateMachine, watchdog_reason
from .tasks import HoldTask, PolygonTask, Task, TrajectoryTask

__all__ = [
    "STATES",
    "ControlParams",
    "savgol_coefficients",
    "SavitzkyGolay",
    "Task",
    "HoldTask",
    "PolygonTask",
    "TrajectoryTask",
    "Command",
    "Controller",
    "StateMachine",
    "watchdog_reason",
    "repulsive_torque",
    "limit_joint_velocity",
]
