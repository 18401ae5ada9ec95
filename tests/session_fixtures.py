"""Recordings of rendered frames for tests/test_session.py and tests/test_cli_recordings.py.

Written by ``rosbags`` (an independent ROS 2 writer) from ``mjca.sim.demo.demo_frame`` renders:
Kinect V2 16UC1 depth in mm, a CameraInfo with the render's intrinsics, ``/tf_static`` base ->
camera with the render's pose (child frame = the images' frame_id), JointState at 100 Hz with
the Panda's names shuffled, and a ``/sim/note`` ground-truth topic (std_msgs/msg/String) to
copy through.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from recording_fixtures import _T, ros_header, ros_image, ros_joint_state, ros_tf, write_bag

T0_NS = 1_700_000_000 * 10**9 + 500_000_000
PERIOD_NS = 33_333_333
STATE_PERIOD_NS = 10_000_000
CAMERA_FRAME = "kinect2_ir_optical_frame"
DEPTH_TOPIC = "/kinect2/sd/image_depth"
INFO_TOPIC = "/kinect2/sd/camera_info"
GAPS = (0.12, 0.22, 0.45)  # sphere clearance of the renders, m (0.45 > rho: no force)


@functools.lru_cache(maxsize=None)
def renders(robot) -> tuple:
    from mjca.sim.demo import demo_frame

    return tuple(demo_frame(robot, gap=g) for g in GAPS)


def camera_info(stamp_ns: int, intrinsics):
    i = intrinsics
    roi = _T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    K = [i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0]
    P = [i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return _T["sensor_msgs/msg/CameraInfo"](
        header=ros_header(stamp_ns, CAMERA_FRAME), height=i.height, width=i.width, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.asarray(K), r=np.eye(3).ravel(), p=np.asarray(P), binning_x=0, binning_y=0, roi=roi,
    )


def sim_note(text: str):
    return _T["std_msgs/msg/String"](data=text)


@dataclass
class DemoBag:
    """What a demo bag holds, for the oracle."""

    path: Path = Path()
    folder: Path = Path()
    messages: list = field(default_factory=list)
    stamps: list = field(default_factory=list)       # image header stamps, ns
    depths: list = field(default_factory=list)
    q: np.ndarray | None = None                      # the (constant) joint state, robot order
    intrinsics: object = None
    T_base_camera: np.ndarray | None = None


def demo_messages(robot, n_frames: int = 6, *, depth_for=None, stamp_for=None, joint_names=None,
                  camera_info_topic: str | None = INFO_TOPIC, sim: bool = True, seed: int = 5) -> DemoBag:
    """Messages of a demo bag: frame i is render i % 3 (or ``depth_for(i, render)``), stamped
    ``stamp_for(i)`` (default T0 + i * 33.3 ms)."""
    frames = renders(robot)
    rng = np.random.default_rng(seed)
    bag = DemoBag(intrinsics=frames[0].intrinsics, T_base_camera=frames[0].T_base_camera, q=frames[0].q.copy())
    names = list(joint_names or robot.joint_names)
    order = rng.permutation(len(names))
    for i in range(n_frames):
        stamp = T0_NS + i * PERIOD_NS if stamp_for is None else stamp_for(i)
        render = frames[i % len(frames)]
        depth = render.depth if depth_for is None else depth_for(i, render)
        bag.stamps.append(stamp)
        bag.depths.append(depth)
        logged = T0_NS + i * PERIOD_NS + 8_000_000  # log time in frame order, whatever the stamp
        bag.messages.append((DEPTH_TOPIC, logged, ros_image(stamp, CAMERA_FRAME, depth)))
        if camera_info_topic:
            bag.messages.append((camera_info_topic, logged, camera_info(stamp, bag.intrinsics)))
        if sim:
            bag.messages.append(("/sim/note", logged + 1_000_000, sim_note(f"frame {i}: gap {GAPS[i % 3]}")))
    first, last = min(bag.stamps), max(bag.stamps)
    n_states = int((last - first + 100_000_000) // STATE_PERIOD_NS) + 1
    for k in range(n_states):
        t = first - 50_000_000 + k * STATE_PERIOD_NS
        msg = ros_joint_state(t, [names[j] for j in order], bag.q[order], np.zeros(len(names)))
        bag.messages.append(("/joint_states", t + 1_000_000, msg))
    T = bag.T_base_camera
    quat = Rotation.from_matrix(T[:3, :3]).as_quat()
    base = robot.urdf.base_link
    bag.messages.append(("/tf_static", first - 200_000_000, ros_tf([(0, base, CAMERA_FRAME, T[:3, 3], quat)])))
    return bag


def write_demo_bag(folder: Path, robot, n_frames: int = 6, **kw) -> DemoBag:
    bag = demo_messages(robot, n_frames, **kw)
    bag.folder = folder
    bag.path = write_bag(folder, bag.messages)
    return bag


__all__ = ["DemoBag", "demo_messages", "write_demo_bag", "renders"]
