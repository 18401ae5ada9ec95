"""A live loop in plain Python: depth frames in, joint velocity commands out.

What a robot integration does, frame by frame: the camera delivers a depth image (30 Hz), the
pipeline turns it and the joint state at its stamp into forces, and the controller turns the
latest forces into a joint velocity command at the control rate (500 Hz). Here the frames are
rendered by mjca itself (a hand-sized sphere sweeping past the Panda's hand) and the "robot"
integrates the commanded velocity; on hardware, replace `render` by the camera driver and
`q += qd * dt` by the robot's velocity interface.

Run: .venv/bin/python examples/live_loop.py [seconds]
"""

import sys

import numpy as np
import trimesh

import mjca
from mjca.sim.render import DepthRenderer, robot_meshes_base

seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 4.0
robot = mjca.Robot.load("panda")
intrinsics = mjca.CameraIntrinsics.kinect_v2()
T_base_camera = mjca.look_at((1.8, 0.0, 0.9), (0.4, 0.0, 0.4))
pipeline = mjca.Pipeline(robot, intrinsics, T_base_camera, mjca.PipelineParams())
q = robot.home.copy()
controller = mjca.Controller(robot, mjca.HoldTask(robot.end_effector(q)), mjca.ControlParams())
renderer = DepthRenderer(intrinsics)
floor = trimesh.creation.box(extents=(4.0, 4.0, 0.02)).apply_translation((0.0, 0.0, -0.01))


def render(q: np.ndarray, t: float) -> np.ndarray:
    """The camera: a 5 cm sphere sweeping in beside the hand and out again, as uint16 mm."""
    y = 0.8 - 0.6 * min(t, 1.5) / 1.5 + 0.6 * max(0.0, t - 2.0)
    hand = trimesh.creation.icosphere(subdivisions=3, radius=0.05).apply_translation((0.46, y, 0.45))
    depth = renderer.render(robot_meshes_base(robot, q) + [hand, floor], T_base_camera)
    return np.round(depth * 1000.0).astype(np.uint16)


dt = 1.0 / controller.params.control_rate
steps_per_frame = int(round(controller.params.control_rate / 30.0))
state = None
t = 1.0  # any clock; ROS stamps are never 0
for frame in range(int(seconds * 30)):
    depth = render(q, t - 1.0)
    result = pipeline.process(depth, q, stamp=t)  # the joint state at the image's stamp
    controller.update(result)
    for _ in range(steps_per_frame):
        command = controller.step(t, q)
        q = q + command.qd * dt  # the robot follows the commanded joint velocities
        t += dt
        if command.state != state:
            state = command.state
            d = result.distance.distance
            print(f"t = {t - 1.0:5.2f} s  state {state:7s}  closest distance "
                  f"{'none' if not np.isfinite(d) else f'{d:.3f} m'}")
error = np.linalg.norm(robot.end_effector(q) - controller.task.desired(controller.task_time))
print(f"end-effector {1000 * error:.2f} mm from its target after {seconds:.1f} s; "
      f"{controller.avoid_entries} avoidance entr{'y' if controller.avoid_entries == 1 else 'ies'}; "
      f"last frame took {1000 * result.timings['total']:.1f} ms")
