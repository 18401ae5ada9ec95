"""Recordings for tests/test_recording.py, written by writers independent of mjca's reader.

ROS 2 bags: ``rosbags`` (its own CDR serialiser and rosbag2 MCAP writer, Humble typestore).
Foxglove files: ``mcap``'s writer with ``foxglove_schemas_protobuf`` classes, plus JSON
``mjca.JointState`` messages encoded here with ``json``.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image as PILImage
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

TS = get_typestore(Stores.ROS2_HUMBLE)
_T = TS.types

PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
#: (low, high) inside the Panda URDF's position limits, rad: states mjca filter takes
PANDA_LIMITS = (np.array([-2.8, -1.7, -2.8, -3.0, -2.8, 0.0, -2.8]), np.array([2.8, 1.7, 2.8, -0.1, 2.8, 3.7, 2.8]))
T0_NS = 1_700_000_000 * 10**9 + 123_000_000
IMAGE_PERIOD_NS = 33_333_333
STATE_PERIOD_NS = 10_000_000
W, H = 64, 48


# ----------------------------------------------------------------------------- ROS 2 messages


def ros_time(ns: int):
    return _T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def ros_header(ns: int, frame: str):
    return _T["std_msgs/msg/Header"](stamp=ros_time(ns), frame_id=frame)


def ros_image(stamp_ns: int, frame: str, array: np.ndarray, encoding: str | None = None,
              bigendian: bool = False, pad: int = 0):
    arr = np.asarray(array)
    h, w = arr.shape[:2]
    if encoding is None:
        encoding = "16UC1" if arr.dtype == np.uint16 else "32FC1"
    dt = arr.dtype.newbyteorder(">" if bigendian else "<")
    rows = np.ascontiguousarray(arr.astype(dt)).view(np.uint8).reshape(h, -1)
    if pad:
        rows = np.concatenate([rows, np.full((h, pad), 0xAB, np.uint8)], axis=1)
    return _T["sensor_msgs/msg/Image"](
        header=ros_header(stamp_ns, frame), height=h, width=w, encoding=encoding,
        is_bigendian=int(bigendian), step=rows.shape[1], data=rows.ravel().copy(),
    )


def ros_rgb(stamp_ns: int, frame: str, h: int = H, w: int = W):
    return ros_image(stamp_ns, frame, np.zeros((h, w * 3), np.uint8), encoding="rgb8")


def ros_compressed(stamp_ns: int, frame: str, fmt: str, payload: bytes):
    return _T["sensor_msgs/msg/CompressedImage"](
        header=ros_header(stamp_ns, frame), format=fmt, data=np.frombuffer(payload, np.uint8).copy()
    )


def image_bytes(arr16: np.ndarray, fmt: str = "PNG") -> bytes:
    buf = io.BytesIO()
    PILImage.fromarray(np.asarray(arr16, dtype=np.uint16)).save(buf, format=fmt)
    return buf.getvalue()


def compressed_depth_bytes(arr16: np.ndarray, quant_a: float = 0.0, quant_b: float = 0.0) -> bytes:
    """image_transport's compressedDepth payload: ConfigHeader (int32, 2 float32) + PNG."""
    return struct.pack("<iff", 0, quant_a, quant_b) + image_bytes(arr16, "PNG")


def ros_camera_info(stamp_ns: int, frame: str, K, P, D, model: str = "plumb_bob", w: int = W, h: int = H):
    roi = _T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _T["sensor_msgs/msg/CameraInfo"](
        header=ros_header(stamp_ns, frame), height=h, width=w, distortion_model=model,
        d=np.asarray(D, np.float64), k=np.asarray(K, np.float64), r=np.eye(3).ravel(),
        p=np.asarray(P, np.float64), binning_x=0, binning_y=0, roi=roi,
    )


def ros_joint_state(stamp_ns: int, names, position, velocity=None):
    return _T["sensor_msgs/msg/JointState"](
        header=ros_header(stamp_ns, ""), name=list(names), position=np.asarray(position, np.float64),
        velocity=np.asarray([] if velocity is None else velocity, np.float64), effort=np.zeros(0),
    )


def ros_tf(items):
    """items: (stamp_ns, parent, child, translation, quaternion_xyzw)."""
    out = []
    for stamp, parent, child, t, q in items:
        tr = _T["geometry_msgs/msg/Transform"](
            translation=_T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
            rotation=_T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        stamped = _T["geometry_msgs/msg/TransformStamped"]
        out.append(stamped(header=ros_header(stamp, parent), child_frame_id=child, transform=tr))
    return _T["tf2_msgs/msg/TFMessage"](transforms=out)


def write_bag(folder: Path, messages) -> Path:
    """A rosbag2 (MCAP) folder from (topic, log_time_ns, message); returns its .mcap file."""
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for topic, t, msg in sorted(messages, key=lambda m: m[1]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=TS)
            writer.write(connections[topic], t, TS.serialize_cdr(msg, msg.__msgtype__))
    return folder / f"{folder.name}.mcap"


# ----------------------------------------------------------------------------- the scene


def T_of(t, q_xyzw) -> np.ndarray:
    """The oracle's transform: scipy's quaternion (x, y, z, w), not mjca's."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q_xyzw).as_matrix()
    T[:3, 3] = t
    return T


def depth_pattern(i: int, h: int = H, w: int = W) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    depth = (700 + 13 * i + 7 * u + 11 * v).astype(np.uint16)
    depth[(u + v + i) % 9 == 0] = 0  # invalid pixels
    return depth


K_TRUE = (365.1, 0.0, 31.7, 0.0, 366.2, 23.9, 0.0, 0.0, 1.0)
P_TRUE = (360.4, 0.0, 30.2, 0.0, 0.0, 361.5, 22.8, 0.0, 0.0, 0.0, 1.0, 0.0)
D_TRUE = (0.09, -0.27, 0.001, -0.002, 0.05)

TF_WORLD_BASE = ((0.1, -0.2, 0.0), Rotation.from_euler("z", 30, degrees=True).as_quat())
TF_WORLD_MOUNT = ((1.5, 0.3, 1.1), Rotation.from_euler("xyz", [5, -20, 170], degrees=True).as_quat())
TF_MOUNT_LINK = ((0.02, 0.0, 0.05), Rotation.from_euler("y", 10, degrees=True).as_quat())
# dynamic kinect2_link -> optical frame samples: (stamp offset from the first image, translation)
TF_DYNAMIC = [(-300_000_000, (0.0, 0.5, 0.0)), (4_000_000, (0.0, 0.052, 0.0)), (400_000_000, (0.0, 0.9, 0.0))]
TF_OPTICAL_Q = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_quat()
CAMERA_FRAME = "kinect2_ir_optical_frame"


def true_camera_pose() -> np.ndarray:
    T_world_base = T_of(*TF_WORLD_BASE)
    T_world_mount = T_of(*TF_WORLD_MOUNT)
    T_mount_link = T_of(*TF_MOUNT_LINK)
    T_link_optical = T_of(TF_DYNAMIC[1][1], TF_OPTICAL_Q)  # the sample nearest the first image
    return np.linalg.inv(T_world_base) @ T_world_mount @ T_mount_link @ T_link_optical


@dataclass
class Scene:
    """What a ROS scene holds, for the oracle."""

    messages: list = field(default_factory=list)
    image_stamps: list = field(default_factory=list)
    depths: list = field(default_factory=list)
    state_stamps: np.ndarray | None = None
    states: np.ndarray | None = None      # (n, 7), robot order
    velocities: np.ndarray | None = None  # (n, 7), robot order
    depth_topic: str = ""
    info_topic: str = ""


def ros_scene(
    *,
    n_images: int = 8,
    depth_topic: str = "/kinect2/sd/image_depth_rect",
    info_topic: str | None = "/kinect2/sd/camera_info",
    encode=None,
    joint_names=PANDA_JOINTS,
    drop_states=None,
    tf: bool = True,
    depth_for=depth_pattern,
    seed: int = 7,
    state_range=(-2.0, 2.0),
) -> Scene:
    """Depth images at 30 Hz, joint states at 100 Hz with shuffled names, CameraInfo, TF.

    encode(stamp, frame, depth) -> message (default: a 16UC1 Image). drop_states(stamp) -> True
    leaves that joint state out. state_range: (low, high) of the random joint states, rad
    (scalars or (7,) each; the default goes beyond the Panda's limits: ``PANDA_LIMITS`` not).
    """
    rng = np.random.default_rng(seed)
    scene = Scene(depth_topic=depth_topic, info_topic=info_topic or "")
    encode = encode or (lambda stamp, frame, depth: ros_image(stamp, frame, depth))
    for i in range(n_images):
        stamp = T0_NS + i * IMAGE_PERIOD_NS
        depth = depth_for(i)
        scene.image_stamps.append(stamp)
        scene.depths.append(depth)
        scene.messages.append((depth_topic, stamp + 8_000_000, encode(stamp, CAMERA_FRAME, depth)))
        if info_topic:
            info = ros_camera_info(stamp, CAMERA_FRAME, K_TRUE, P_TRUE, D_TRUE)
            scene.messages.append((info_topic, stamp + 8_000_000, info))
    n_states = int((n_images * IMAGE_PERIOD_NS + 100_000_000) // STATE_PERIOD_NS)
    stamps = T0_NS - 50_000_000 + STATE_PERIOD_NS * np.arange(n_states, dtype=np.int64)
    states = rng.uniform(*state_range, size=(n_states, 7))
    velocities = rng.uniform(-1.0, 1.0, size=(n_states, 7))
    order = rng.permutation(7)  # the names in the message, shuffled against the robot's
    keep = [k for k, s in enumerate(stamps) if not (drop_states and drop_states(int(s)))]
    for k in keep:
        names = [joint_names[j] for j in order]
        msg = ros_joint_state(int(stamps[k]), names, states[k, order], velocities[k, order])
        scene.messages.append(("/joint_states", int(stamps[k]) + 1_000_000, msg))
    scene.state_stamps = stamps[keep]
    scene.states = states[keep]
    scene.velocities = velocities[keep]
    if tf:
        first = scene.image_stamps[0]
        scene.messages.append(("/tf_static", T0_NS - 400_000_000, ros_tf([
            (0, "world", "panda_link0", *TF_WORLD_BASE),
            (0, "world", "camera_mount", *TF_WORLD_MOUNT),
            (0, "camera_mount", "kinect2_link", *TF_MOUNT_LINK),
        ])))
        for offset, t in TF_DYNAMIC:
            msg = ros_tf([(first + offset, "kinect2_link", CAMERA_FRAME, t, TF_OPTICAL_Q)])
            scene.messages.append(("/tf", first + offset, msg))
    return scene


def interpolate(scene: Scene, t: int, max_age_ns: int = 50_000_000):
    """Hand-computed linear interpolation of the scene's states at stamp t, or None (skip)."""
    s = scene.state_stamps
    after = [k for k in range(len(s)) if s[k] >= t]
    before = [k for k in range(len(s)) if s[k] <= t]
    if not after or not before:
        return None
    k0, k1 = before[-1], after[0]
    if t - s[k0] > max_age_ns or s[k1] - t > max_age_ns:
        return None
    if k0 == k1:
        return scene.states[k0], scene.velocities[k0]
    w = (t - s[k0]) / (s[k1] - s[k0])
    q = (1 - w) * scene.states[k0] + w * scene.states[k1]
    v = (1 - w) * scene.velocities[k0] + w * scene.velocities[k1]
    return q, v


# ----------------------------------------------------------------------------- Foxglove


def write_foxglove(path: Path, messages, chunk_size: int = 1024 * 1024, json_schema: dict | None = None,
                   use_chunking: bool = True) -> Path:
    """An MCAP of (topic, log_time_ns, message): protobuf objects, or dicts (``mjca.JointState``
    JSON with ``json_schema``; any other dict is schemaless JSON when its topic starts with /sim)."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    from mcap_protobuf.schema import register_schema

    with open(path, "wb") as stream:
        writer = McapWriter(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD, use_chunking=use_chunking)
        writer.start(profile="", library="tests")
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for topic, t, msg in messages:
            if topic not in channels:
                if isinstance(msg, dict):
                    if topic.startswith("/sim"):
                        sid = writer.register_schema(name="sim.Obstacle", encoding="jsonschema", data=b"{}")
                    else:
                        if "mjca.JointState" not in schemas:
                            schemas["mjca.JointState"] = writer.register_schema(
                                name="mjca.JointState", encoding="jsonschema", data=json.dumps(json_schema).encode()
                            )
                        sid = schemas["mjca.JointState"]
                    channels[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
                else:
                    name = type(msg).DESCRIPTOR.full_name
                    if name not in schemas:
                        schemas[name] = register_schema(writer, type(msg))
                    channels[topic] = writer.register_channel(
                        topic=topic, message_encoding="protobuf", schema_id=schemas[name]
                    )
            data = json.dumps(msg).encode() if isinstance(msg, dict) else msg.SerializeToString()
            writer.add_message(channels[topic], log_time=t, data=data, publish_time=t)
        writer.finish()
    return path


def fox_time(ns: int):
    from google.protobuf.timestamp_pb2 import Timestamp

    return Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)


def fox_raw_image(stamp_ns: int, frame: str, arr: np.ndarray, pad: int = 0):
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    arr = np.asarray(arr)
    h, w = arr.shape
    encoding = "16UC1" if arr.dtype == np.uint16 else "32FC1"
    rows = np.ascontiguousarray(arr.astype(arr.dtype.newbyteorder("<"))).view(np.uint8).reshape(h, -1)
    if pad:
        rows = np.concatenate([rows, np.full((h, pad), 0xCD, np.uint8)], axis=1)
    return RawImage(timestamp=fox_time(stamp_ns), frame_id=frame, width=w, height=h, encoding=encoding,
                    step=rows.shape[1], data=rows.tobytes())


def fox_calibration(stamp_ns: int, frame: str, K, P, D, model: str = "plumb_bob", w: int = W, h: int = H):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    return CameraCalibration(timestamp=fox_time(stamp_ns), frame_id=frame, width=w, height=h,
                             distortion_model=model, D=list(D), K=list(K), R=list(np.eye(3).ravel()), P=list(P))


def fox_transform(stamp_ns: int, parent: str, child: str, t, q):
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    return FrameTransform(timestamp=fox_time(stamp_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=t[0], y=t[1], z=t[2]),
                          rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def fox_transforms(items):
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    return FrameTransforms(transforms=[fox_transform(*item) for item in items])


def json_joint_state(stamp_ns: int, names, position, velocity=None) -> dict:
    msg = {"timestamp": {"sec": stamp_ns // 10**9, "nsec": stamp_ns % 10**9}, "name": list(names),
           "position": [float(v) for v in position]}
    if velocity is not None:
        msg["velocity"] = [float(v) for v in velocity]
    return msg


def fox_joint_states(stamp_ns: int, names, position, velocity):
    from foxglove_schemas_protobuf.JointState_pb2 import JointState
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

    return JointStates(timestamp=fox_time(stamp_ns), joints=[
        JointState(name=n, position=float(p), velocity=float(v)) for n, p, v in zip(names, position, velocity)
    ])


def foxglove_scene(*, n_images: int = 8, pad: int = 6, float_depth: bool = False, joints: str = "json",
                   seed: int = 3, json_schema: dict | None = None) -> tuple[Scene, list]:
    """The ROS scene's content in Foxglove schemas: (scene for the oracle, messages)."""
    ros = ros_scene(n_images=n_images, seed=seed, tf=False, info_topic=None)
    scene = Scene(image_stamps=ros.image_stamps, state_stamps=ros.state_stamps, states=ros.states,
                  velocities=ros.velocities, depth_topic="/camera/depth", info_topic="/camera/calibration")
    messages = []
    rng = np.random.default_rng(seed)
    order = rng.permutation(7)
    for i, stamp in enumerate(ros.image_stamps):
        depth = depth_pattern(i)
        if float_depth:
            depth = depth.astype(np.float32) * np.float32(1e-3)
            depth[depth == 0] = np.nan
        scene.depths.append(depth)
        messages.append(("/camera/depth", stamp + 8_000_000, fox_raw_image(stamp, CAMERA_FRAME, depth, pad=pad)))
        calibration = fox_calibration(stamp, CAMERA_FRAME, K_TRUE, P_TRUE, D_TRUE)
        messages.append(("/camera/calibration", stamp + 8_000_000, calibration))
        messages.append(("/sim/obstacles", stamp + 9_000_000, {"frame": i, "centre": [0.1 * i, 0.0, 0.5]}))
    for stamp, q, v in zip(ros.state_stamps, ros.states, ros.velocities):
        names = [PANDA_JOINTS[j] for j in order]
        if joints == "json":
            msg = json_joint_state(int(stamp), names, q[order], v[order])
        else:
            msg = fox_joint_states(int(stamp), names, q[order], v[order])
        messages.append(("/joint_states", int(stamp) + 1_000_000, msg))
    first = ros.image_stamps[0]
    messages.append(("/tf_static", T0_NS - 400_000_000, fox_transforms([
        (0, "world", "panda_link0", *TF_WORLD_BASE),
        (0, "world", "camera_mount", *TF_WORLD_MOUNT),
    ])))
    mount = fox_transform(0, "camera_mount", "kinect2_link", *TF_MOUNT_LINK)
    messages.append(("/mount/tf_static", T0_NS - 390_000_000, mount))
    for offset, t in TF_DYNAMIC:
        msg = fox_transforms([(first + offset, "kinect2_link", CAMERA_FRAME, t, TF_OPTICAL_Q)])
        messages.append(("/tf", first + offset, msg))
    messages.sort(key=lambda m: m[1])
    return scene, messages
