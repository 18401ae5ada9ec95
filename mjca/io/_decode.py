"""Decoded ROS 2 / Foxglove / mjca messages -> plain numbers and numpy arrays.

Image decoding is vectorised (``np.frombuffer`` views, one copy); ``step`` (row padding) and
``is_bigendian`` are honoured.
"""

from __future__ import annotations

import io
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._cdr import JointState as CdrJointState
from ._source import BadMessage

# Schema names, normalised ("pkg/Type" -> "pkg/msg/Type").
ROS_IMAGE = "sensor_msgs/msg/Image"
ROS_COMPRESSED = "sensor_msgs/msg/CompressedImage"
ROS_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ROS_JOINT_STATE = "sensor_msgs/msg/JointState"
ROS_TF = "tf2_msgs/msg/TFMessage"
FOX_RAW_IMAGE = "foxglove.RawImage"
FOX_CALIBRATION = "foxglove.CameraCalibration"
FOX_TRANSFORM = "foxglove.FrameTransform"
FOX_TRANSFORMS = "foxglove.FrameTransforms"
FOX_JOINT_STATES = "foxglove.JointStates"
MJCA_JOINT_STATE = "mjca.JointState"

IMAGE_TYPES = frozenset({ROS_IMAGE, ROS_COMPRESSED, FOX_RAW_IMAGE})
CAMERA_INFO_TYPES = frozenset({ROS_CAMERA_INFO, FOX_CALIBRATION})
JOINT_TYPES = frozenset({ROS_JOINT_STATE, MJCA_JOINT_STATE, FOX_JOINT_STATES})
TF_TYPES = frozenset({ROS_TF, FOX_TRANSFORM, FOX_TRANSFORMS})

RAW_DEPTH_ENCODINGS = {"16UC1": np.dtype(np.uint16), "32FC1": np.dtype(np.float32)}
SUPPORTED_DEPTH = (
    "Image/RawImage 16UC1 (mm) or 32FC1 (m); CompressedImage '16UC1; png compressed', "
    "'16UC1; tiff compressed' or compressedDepth png (16UC1, 32FC1)"
)
# compressed_depth_image_transport's ConfigHeader: int32 format, float32 depthQuantA, depthQuantB.
_DEPTH_HEADER = struct.Struct("<iff")
# A float depth image whose median valid value exceeds this is in millimetres (raw libfreenect2).
FLOAT_MM_THRESHOLD = 20.0


def normalise_type(name: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (ROS 2 spelling); other names unchanged."""
    parts = name.split("/")
    if len(parts) == 2 and parts[0] and parts[1]:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def ros_stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def proto_stamp_ns(stamp: Any) -> int:
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def json_stamp_ns(value: Any) -> int:
    if not isinstance(value, dict):
        raise BadMessage("timestamp must be an object {sec, nsec}")
    sec, nsec = value.get("sec"), value.get("nsec")
    if not isinstance(sec, int) or not isinstance(nsec, int) or isinstance(sec, bool) or isinstance(nsec, bool):
        raise BadMessage("timestamp needs integer sec and nsec")
    if sec < 0 or not 0 <= nsec < 1_000_000_000:
        raise BadMessage(f"timestamp out of range: sec={sec}, nsec={nsec}")
    return sec * 1_000_000_000 + nsec


def strip_frame(frame: str) -> str:
    """TF frame ids without ROS 1's leading slash."""
    return frame.lstrip("/")


# ----------------------------------------------------------------------------- images


@dataclass
class ImageMsg:
    """The fields of an image message that matter here.

    kind is "raw" (encoding, height, width, step, bigendian) or "compressed" (``encoding`` holds
    the CompressedImage ``format``).
    """

    kind: str
    encoding: str
    height: int
    width: int
    step: int
    bigendian: bool
    data: bytes
    stamp_ns: int
    frame_id: str


def image_msg(schema_name: str, msg: Any) -> ImageMsg:
    try:
        if schema_name == ROS_IMAGE:
            return ImageMsg(
                "raw", str(msg.encoding), int(msg.height), int(msg.width), int(msg.step),
                bool(msg.is_bigendian), bytes(msg.data), ros_stamp_ns(msg.header.stamp), str(msg.header.frame_id),
            )
        if schema_name == ROS_COMPRESSED:
            return ImageMsg(
                "compressed", str(msg.format), 0, 0, 0, False, bytes(msg.data),
                ros_stamp_ns(msg.header.stamp), str(msg.header.frame_id),
            )
        if schema_name == FOX_RAW_IMAGE:
            return ImageMsg(
                "raw", str(msg.encoding), int(msg.height), int(msg.width), int(msg.step), False,
                bytes(msg.data), proto_stamp_ns(msg.timestamp), str(msg.frame_id),
            )
    except (AttributeError, TypeError, ValueError) as exc:
        raise BadMessage(f"malformed {schema_name}: {exc}") from None
    raise BadMessage(f"not an image schema: {schema_name}")


def depth_codec(img: ImageMsg) -> str | None:
    """How to decode this image as depth: "16UC1", "32FC1", "png16" (a 16UC1 png/tiff
    CompressedImage), "cdepth16"/"cdepth32" (compressedDepth png), "rvl" (compressedDepth RVL,
    recognised but unsupported), or None when it is not a depth image."""
    if img.kind == "raw":
        encoding = img.encoding.strip().upper()
        return encoding if encoding in RAW_DEPTH_ENCODINGS else None
    fmt = img.encoding.strip().lower()
    original = fmt.split(";", 1)[0].strip().upper()
    if "compresseddepth" in fmt:
        if "rvl" in fmt:
            return "rvl"
        if original == "16UC1":
            return "cdepth16"
        if original == "32FC1":
            return "cdepth32"
        return None
    if original == "16UC1" and ("png" in fmt or "tiff" in fmt):
        return "png16"
    return None


def decode_depth(img: ImageMsg, codec: str) -> tuple[np.ndarray | None, bool]:
    """(depth, converted_from_mm): (H, W) ``uint16`` mm or ``float32`` m, or (None, False)
    for a malformed image. A 32FC1 image whose median valid value is above 20 is taken to be in
    mm (a raw libfreenect2 float image) and converted to m."""
    if codec in RAW_DEPTH_ENCODINGS:
        depth = _decode_raw(img, RAW_DEPTH_ENCODINGS[codec])
        if depth is None or codec == "16UC1":
            return depth, False
        return _float_to_metres(depth)
    if codec == "png16":
        return _decode_png16(img.data), False
    if codec in ("cdepth16", "cdepth32"):
        if len(img.data) <= _DEPTH_HEADER.size:
            return None, False
        _fmt, quant_a, quant_b = _DEPTH_HEADER.unpack_from(img.data)
        values = _decode_png16(img.data[_DEPTH_HEADER.size :])
        if values is None or codec == "cdepth16":
            return values, False
        # inverse-depth quantisation: depth = depthQuantA / (value - depthQuantB), 0 invalid
        v = values.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(quant_a) / (v - np.float32(quant_b))
        depth[values == 0] = np.nan
        return depth.astype(np.float32, copy=False), False
    raise ValueError(f"unknown depth codec {codec!r}")


def _decode_raw(img: ImageMsg, dtype: np.dtype) -> np.ndarray | None:
    h, w = img.height, img.width
    bpp = dtype.itemsize
    row = w * bpp
    step = img.step or row
    if h <= 0 or w <= 0 or step < row or len(img.data) < step * h:
        return None
    source = dtype.newbyteorder(">" if img.bigendian else "<")
    if step == row:
        arr = np.frombuffer(img.data, dtype=source, count=h * w).reshape(h, w)
    else:
        rows = np.frombuffer(img.data, dtype=np.uint8, count=step * h).reshape(h, step)[:, :row]
        arr = np.ascontiguousarray(rows).view(source).reshape(h, w)
    return arr.astype(dtype.newbyteorder("="), copy=True)


def _float_to_metres(depth: np.ndarray) -> tuple[np.ndarray, bool]:
    with np.errstate(invalid="ignore"):
        valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size and float(np.median(valid)) > FLOAT_MM_THRESHOLD:
        return depth * np.float32(1e-3), True
    return depth, False


def _decode_png16(data: bytes) -> np.ndarray | None:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as image:
            image.load()
            mode = image.mode
            arr = np.asarray(image)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return None
    if arr.ndim != 2:
        return None
    if mode.startswith("I;16"):
        return arr.astype(np.uint16, copy=True)
    if mode == "I" and arr.size and arr.min() >= 0 and arr.max() <= 65535:
        return arr.astype(np.uint16)
    return None


def has_valid_depth(depth: np.ndarray) -> bool:
    """False for an all-zero or all-NaN (all-invalid) frame."""
    if depth.dtype == np.uint16:
        return bool(depth.any())
    with np.errstate(invalid="ignore"):
        return bool(np.any(np.isfinite(depth) & (depth > 0)))


# ----------------------------------------------------------------------------- calibration


@dataclass
class CameraInfoMsg:
    width: int
    height: int
    distortion_model: str
    D: tuple[float, ...]
    K: tuple[float, ...]
    P: tuple[float, ...]
    frame_id: str


def camera_info_msg(schema_name: str, msg: Any) -> CameraInfoMsg:
    try:
        if schema_name == ROS_CAMERA_INFO:
            return CameraInfoMsg(
                int(msg.width), int(msg.height), str(msg.distortion_model),
                tuple(float(v) for v in msg.d), tuple(float(v) for v in msg.k), tuple(float(v) for v in msg.p),
                str(msg.header.frame_id),
            )
        if schema_name == FOX_CALIBRATION:
            return CameraInfoMsg(
                int(msg.width), int(msg.height), str(msg.distortion_model),
                tuple(float(v) for v in msg.D), tuple(float(v) for v in msg.K), tuple(float(v) for v in msg.P),
                str(msg.frame_id),
            )
    except (AttributeError, TypeError, ValueError) as exc:
        raise BadMessage(f"malformed {schema_name}: {exc}") from None
    raise BadMessage(f"not a camera info schema: {schema_name}")


# ----------------------------------------------------------------------------- joint states


@dataclass
class JointStateMsg:
    stamp_ns: int
    names: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray | None


def joint_state_msg(schema_name: str, msg: Any) -> JointStateMsg:
    try:
        if type(msg) is CdrJointState:
            # from mjca.io._cdr (a standard JointState schema): already ints, strings, float64 arrays
            stamp = msg.sec * 1_000_000_000 + msg.nanosec
            names = msg.name
            position = msg.position
            velocity = msg.velocity if len(msg.velocity) else None
        elif schema_name == ROS_JOINT_STATE:
            stamp = ros_stamp_ns(msg.header.stamp)
            names = tuple(str(n) for n in msg.name)
            position = np.asarray(msg.position, dtype=np.float64)
            velocity = np.asarray(msg.velocity, dtype=np.float64) if len(msg.velocity) else None
        elif schema_name == MJCA_JOINT_STATE:
            if not isinstance(msg, dict):
                raise BadMessage("mjca.JointState must be a JSON object")
            stamp = json_stamp_ns(msg.get("timestamp"))
            raw_names, raw_pos, raw_vel = msg.get("name"), msg.get("position"), msg.get("velocity")
            if not isinstance(raw_names, list) or not all(isinstance(n, str) for n in raw_names):
                raise BadMessage("name must be a list of strings")
            if not isinstance(raw_pos, list):
                raise BadMessage("position must be a list of numbers")
            names = tuple(raw_names)
            position = _json_floats(raw_pos, "position")
            velocity = None if raw_vel is None or raw_vel == [] else _json_floats(raw_vel, "velocity")
        elif schema_name == FOX_JOINT_STATES:
            stamp = proto_stamp_ns(msg.timestamp)
            names = tuple(str(j.name) for j in msg.joints)
            position = np.array([j.position if j.HasField("position") else math.nan for j in msg.joints])
            has_vel = all(j.HasField("velocity") for j in msg.joints)
            velocity = np.array([j.velocity for j in msg.joints]) if has_vel and len(msg.joints) else None
        else:
            raise BadMessage(f"not a joint-state schema: {schema_name}")
    except (AttributeError, TypeError, ValueError) as exc:
        raise BadMessage(f"malformed {schema_name}: {exc}") from None
    if position.shape != (len(names),):
        raise BadMessage(f"{len(names)} names but {position.size} positions")
    if velocity is not None and velocity.shape != (len(names),):
        velocity = None
    return JointStateMsg(stamp, names, position, velocity)


def _json_floats(values: list, name: str) -> np.ndarray:
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        raise BadMessage(f"{name} must be a list of numbers")
    return np.asarray(values, dtype=np.float64)


# ----------------------------------------------------------------------------- transforms


@dataclass
class TransformMsg:
    parent: str
    child: str
    stamp_ns: int
    translation: tuple[float, float, float]
    rotation_xyzw: tuple[float, float, float, float]


def transform_msgs(schema_name: str, msg: Any) -> list[TransformMsg]:
    try:
        if schema_name == ROS_TF:
            return [
                TransformMsg(
                    strip_frame(str(t.header.frame_id)), strip_frame(str(t.child_frame_id)),
                    ros_stamp_ns(t.header.stamp),
                    _xyz(t.transform.translation),
                    (*_xyz(t.transform.rotation), float(t.transform.rotation.w)),
                )
                for t in msg.transforms
            ]
        if schema_name == FOX_TRANSFORM:
            return [_fox_transform(msg)]
        if schema_name == FOX_TRANSFORMS:
            return [_fox_transform(t) for t in msg.transforms]
    except (AttributeError, TypeError, ValueError) as exc:
        raise BadMessage(f"malformed {schema_name}: {exc}") from None
    raise BadMessage(f"not a transform schema: {schema_name}")


def _xyz(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _fox_transform(t: Any) -> TransformMsg:
    rotation = (float(t.rotation.x), float(t.rotation.y), float(t.rotation.z), float(t.rotation.w))
    if rotation == (0.0, 0.0, 0.0, 0.0):
        # protobuf cannot default w to 1: an unset Foxglove rotation is the identity
        rotation = (0.0, 0.0, 0.0, 1.0)
    return TransformMsg(
        strip_frame(str(t.parent_frame_id)), strip_frame(str(t.child_frame_id)), proto_stamp_ns(t.timestamp),
        (float(t.translation.x), float(t.translation.y), float(t.translation.z)),
        rotation,
    )
