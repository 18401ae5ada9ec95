"""mjca.io._cdr: the dedicated sensor_msgs/msg/JointState CDR decoder.

Oracles: mcap_ros2's generic, schema-driven decoder (what mjca used before) and rosbags'
deserialiser, an independent implementation. Messages are written by rosbags (little- and
big-endian), mcap_ros2's serialiser (mjca's ``Ros2Encoder``) or by hand.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Schema
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

import mjca.io._cdr as cdr
import mjca.io._source as source
from mjca.io import open_recording
from mjca.io._cdr import JointState, NamesMemo, UnsupportedEncapsulation, decode_joint_state
from mjca.io._decode import ROS_JOINT_STATE, joint_state_msg
from mjca.io._source import BadMessage, Channel
from mjca.io.ros2_write import ROS2_SCHEMAS, Ros2Encoder, stamp_fields
from recording_fixtures import PANDA_JOINTS, TS, ros_scene, write_bag

TYPE = "sensor_msgs/msg/JointState"
_T = TS.types
STANDARD = ROS2_SCHEMAS[TYPE]
ROSBAGS_SCHEMA = TS.generate_msgdef(TYPE, ros_version=2)[0]
_SCHEMA_IDS = iter(range(1, 10**6))


def schema(text: str = STANDARD, name: str = TYPE) -> Schema:
    # mcap_ros2's factory caches decoders by schema id: a fresh id per schema text
    return Schema(id=next(_SCHEMA_IDS), name=name, encoding="ros2msg", data=text.encode())


def generic_decoder(text: str = STANDARD, name: str = TYPE):
    return DecoderFactory().decoder_for("cdr", schema(text, name))


def channel(text: str = STANDARD, name: str = TYPE) -> Channel:
    return Channel("/joint_states", "cdr", schema(text, name), {})


GENERIC = generic_decoder()


def rosbags_bytes(sec=1, nanosec=2, frame_id="", names=(), position=(), velocity=(), effort=(),
                  little_endian=True) -> bytes:
    msg = _T[TYPE](
        header=_T["std_msgs/msg/Header"](stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                         frame_id=frame_id),
        name=list(names), position=np.asarray(position, np.float64), velocity=np.asarray(velocity, np.float64),
        effort=np.asarray(effort, np.float64),
    )
    return bytes(TS.serialize_cdr(msg, TYPE, little_endian=little_endian))


def bits(values) -> np.ndarray:
    """float64 values as their bit patterns: NaN payloads and -0.0 compare exactly."""
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64)).view(np.uint64)


def plain(obj):
    """A generic decoder's object as dicts, lists and values (its classes differ per decoder)."""
    if hasattr(obj, "__slots__") and not isinstance(obj, (str, bytes)):
        return {name: plain(getattr(obj, name)) for name in obj.__slots__}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [plain(v) for v in obj]
    return obj


def assert_matches(ours: JointState, theirs) -> None:
    """ours (mjca's decoder) equals a generic decoder's object field by field, bit for bit."""
    assert type(ours) is JointState
    assert ours.sec == theirs.header.stamp.sec and ours.nanosec == theirs.header.stamp.nanosec
    assert ours.frame_id == theirs.header.frame_id
    assert ours.name == tuple(theirs.name)
    for field in ("position", "velocity", "effort"):
        mine = getattr(ours, field)
        assert isinstance(mine, np.ndarray) and mine.dtype == np.float64 and mine.ndim == 1
        assert mine.flags.writeable and mine.flags.aligned and mine.flags.owndata
        np.testing.assert_array_equal(bits(mine), bits(getattr(theirs, field)))


def assert_decodes_like_oracles(data: bytes) -> JointState:
    ours = decode_joint_state(data)
    assert_matches(ours, GENERIC(data))
    assert_matches(ours, TS.deserialize_cdr(data, TYPE))
    return ours


# ----------------------------------------------------------------------------- against the oracles

names_text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=12)
float_lists = st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=9)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sec=st.integers(-(2**31), 2**31 - 1), nanosec=st.integers(0, 2**32 - 1), frame_id=names_text,
    names=st.lists(names_text, max_size=10), position=float_lists, velocity=float_lists, effort=float_lists,
    little_endian=st.booleans(),
)
def test_random_messages_decode_like_both_oracles(sec, nanosec, frame_id, names, position, velocity, effort,
                                                  little_endian):
    data = rosbags_bytes(sec, nanosec, frame_id, names, position, velocity, effort, little_endian)
    assert data[:2] == (b"\x00\x01" if little_endian else b"\x00\x00")
    assert_decodes_like_oracles(data)


@pytest.mark.parametrize("frame_len", range(8))
@pytest.mark.parametrize("name_lengths", [[], [0], [1], [2], [3], [4], [0, 1, 2, 3], [3, 2, 1, 0, 5, 6, 7]])
@pytest.mark.parametrize("n_position", [0, 1, 2])
@pytest.mark.parametrize("little_endian", [True, False])
def test_every_padding_case(frame_len, name_lengths, n_position, little_endian):
    """Strings of every length mod 4 (3, 2, 1, 0 bytes of padding after each), and frame_id and
    position lengths that put each float64 sequence at both 8-byte alignments."""
    names = ["n" * k for k in name_lengths]
    data = rosbags_bytes(
        7, 8, "f" * frame_len, names, np.arange(n_position) + 0.5, [-1.5, 2.5][: len(names) % 3], [3.25],
        little_endian,
    )
    ours = assert_decodes_like_oracles(data)
    assert ours.name == tuple(names) and ours.frame_id == "f" * frame_len


def test_empty_everything_and_empty_velocity_effort():
    ours = assert_decodes_like_oracles(rosbags_bytes())
    assert ours.name == () and ours.frame_id == "" and ours.position.shape == (0,)
    ours = assert_decodes_like_oracles(rosbags_bytes(names=["a", "b"], position=[1.0, 2.0]))
    assert ours.velocity.shape == (0,) and ours.effort.shape == (0,)
    state = joint_state_msg(ROS_JOINT_STATE, ours)
    assert state.velocity is None and state.names == ("a", "b")


def test_non_ascii_names():
    names = ["gelenk_ä", "関節_2", "sústava-3", "🦾", "ŋ" * 5]
    for little_endian in (True, False):
        ours = assert_decodes_like_oracles(
            rosbags_bytes(names=names, frame_id="база", position=np.arange(5.0), little_endian=little_endian)
        )
        assert ours.name == tuple(names) and ours.frame_id == "база"


def test_mjca_simulator_messages():
    """Ros2Encoder (mcap_ros2's serialiser) is what mjca's simulated recordings hold."""
    rng = np.random.default_rng(3)
    for velocity in (None, rng.uniform(-1, 1, 7)):
        data = Ros2Encoder().joint_state(1_700_000_000.25, PANDA_JOINTS, rng.uniform(-2, 2, 7), velocity)
        ours = assert_decodes_like_oracles(data)
        assert ours.name == PANDA_JOINTS


def test_empty_string_with_length_zero():
    """Some serialisers write the empty string as length 0 (no NUL): both decoders read ""."""
    body = struct.pack("<iII", 5, 6, 0) + struct.pack("<I", 2) + struct.pack("<I", 0) + struct.pack("<I", 2) + b"a\x00"
    body += b"\x00" * (-len(body) & 3) + struct.pack("<I", 2)
    body += b"\x00" * (-len(body) & 7) + struct.pack("<2d", 1.0, 2.0) + struct.pack("<II", 0, 0)
    data = b"\x00\x01\x00\x00" + body
    ours = decode_joint_state(data)
    assert_matches(ours, GENERIC(data))
    assert ours.name == ("", "a") and ours.frame_id == ""


def test_hand_built_big_endian_message():
    """A big-endian message laid out by hand from the CDR rules (not by any serialiser)."""
    body = struct.pack(">iII", -3, 999_999_999, 4) + b"abc\x00"  # 16 bytes
    body += struct.pack(">I", 2) + struct.pack(">I", 2) + b"j\x00" + b"\x00\x00" + struct.pack(">I", 4) + b"kk2\x00"
    body += struct.pack(">I", 2)  # 40 bytes: the floats need no padding
    body += struct.pack(">2d", 0.5, -0.25)
    body += struct.pack(">I", 0) + struct.pack(">I", 1)  # 64 bytes: 8-aligned again
    body += struct.pack(">d", 9.0)
    assert len(body) == 72
    data = b"\x00\x00\x00\x00" + body
    ours = decode_joint_state(data)
    assert (ours.sec, ours.nanosec, ours.frame_id, ours.name) == (-3, 999_999_999, "abc", ("j", "kk2"))
    np.testing.assert_array_equal(ours.position, [0.5, -0.25])
    assert ours.velocity.shape == (0,)
    np.testing.assert_array_equal(ours.effort, [9.0])
    assert_matches(ours, GENERIC(data))
    assert_matches(ours, TS.deserialize_cdr(data, TYPE))
    assert ours.header.stamp.sec == -3 and ours.header.frame_id == "abc" and ours.stamp_ns == -3 * 10**9 + 999_999_999


def test_trailing_bytes_are_ignored_like_the_generic_decoder():
    data = rosbags_bytes(names=["a"], position=[1.0]) + b"\x00" * 5
    assert_matches(decode_joint_state(data), GENERIC(data))


# ----------------------------------------------------------------------------- the names memo


@settings(max_examples=150, deadline=None)
@given(st.lists(
    st.tuples(st.sampled_from([("a", "b"), ("a", "bb"), ("aa", "b"), ("a",), (), ("é", "b")]),
              st.integers(0, 6), st.booleans(), st.integers(0, 3)),
    min_size=1, max_size=12,
))
def test_memo_gives_what_a_fresh_decode_gives(stream):
    """A stream whose names, frame_id length, array lengths and byte order change from message
    to message: decoding with one memo equals decoding each message alone."""
    memo = NamesMemo()
    for names, frame_len, little_endian, n in stream:
        data = rosbags_bytes(1, 2, "x" * frame_len, names, np.arange(n) * 1.5, [], [2.0] * n, little_endian)
        fresh = decode_joint_state(data)
        remembered = decode_joint_state(data, False, memo)
        assert remembered.name == fresh.name == names
        assert_matches(remembered, GENERIC(data))


def test_memo_does_not_hide_truncation():
    data = rosbags_bytes(names=PANDA_JOINTS, position=np.arange(7.0))
    memo = NamesMemo()
    decode_joint_state(data, False, memo)
    for cut in range(len(data)):
        with pytest.raises((struct.error, ValueError)):
            decode_joint_state(data[:cut], False, memo)


# ----------------------------------------------------------------------------- malformed data


@pytest.mark.parametrize("little_endian", [True, False])
def test_truncated_at_every_cut_raises(little_endian):
    data = rosbags_bytes(12, 34, "base", ["j1", "joint_two", "j3"], [1.0, 2.0, 3.0], [0.5, 0.5, 0.5], [9.0],
                         little_endian)
    for cut in range(len(data)):
        with pytest.raises((struct.error, ValueError)):
            decode_joint_state(data[:cut])
    for empty_effort in (rosbags_bytes(names=["a"], position=[1.0], little_endian=little_endian),
                         rosbags_bytes(little_endian=little_endian)):
        for cut in range(len(empty_effort)):
            with pytest.raises((struct.error, ValueError)):
                decode_joint_state(empty_effort[:cut])


def test_truncated_through_channel_is_a_bad_message():
    data = rosbags_bytes(names=PANDA_JOINTS, position=np.arange(7.0))
    ch = channel()
    assert type(ch.decode(data)) is JointState
    for cut in range(len(data)):
        with pytest.raises(BadMessage):
            ch.decode(data[:cut])


def test_malformed_counts_and_strings_raise():
    good = rosbags_bytes(names=["ab"], position=[1.0])
    name_count_at = 4 + 12 + 1 + 3  # header, stamp + frame_id length, "\0", padding
    huge = good[:name_count_at] + struct.pack("<I", 2**32 - 1) + good[name_count_at + 4 :]
    with pytest.raises(ValueError, match="cannot fit"):
        decode_joint_state(huge)
    long_name = good[: name_count_at + 4] + struct.pack("<I", 1000) + good[name_count_at + 8 :]
    with pytest.raises(ValueError, match="runs past the end"):
        decode_joint_state(long_name)
    long_frame = good[:12] + struct.pack("<I", 1000) + good[16:]
    with pytest.raises(ValueError, match="runs past the end"):
        decode_joint_state(long_frame)
    bad_utf8 = good.replace(b"ab\x00", b"\xff\xfe\x00")
    with pytest.raises(UnicodeDecodeError):
        decode_joint_state(bad_utf8)
    position_count_at = name_count_at + 4 + 4 + 4  # count, length, "ab\0" + 1 padding
    many_floats = good[:position_count_at] + struct.pack("<I", 10**6) + good[position_count_at + 4 :]
    with pytest.raises(ValueError):
        decode_joint_state(many_floats)


@pytest.mark.parametrize("kind", [b"\x00\x02", b"\x00\x03", b"\x00\x06", b"\x00\x07", b"\x01\x01", b"\x00\x11"])
def test_other_encapsulations_are_rejected_and_the_channel_falls_back(kind):
    data = rosbags_bytes(5, 6, "", ["a", "b"], [1.0, 2.0], [3.0, 4.0])
    other = kind + data[2:]
    with pytest.raises(UnsupportedEncapsulation) as caught:
        decode_joint_state(other)
    assert isinstance(caught.value, ValueError)
    # the channel hands such a message to mcap_ros2, as it did every message before: mcap_ros2
    # reads any identifier with its low bit set as little-endian CDR, any other as big-endian
    try:
        expected = GENERIC(other)
    except Exception:
        with pytest.raises(BadMessage):
            channel().decode(other)
        return
    decoded = channel().decode(other)
    assert type(decoded) is not JointState
    assert plain(decoded) == plain(expected)
    if kind[1] & 1:
        state = joint_state_msg(ROS_JOINT_STATE, decoded)
        assert state.names == ("a", "b") and state.stamp_ns == 5 * 10**9 + 6


def test_shorter_than_the_header_raises():
    for data in (b"", b"\x00", b"\x00\x01\x00"):
        with pytest.raises(ValueError):
            decode_joint_state(data)


def test_memoryview_and_bytearray_input():
    data = rosbags_bytes(names=["a", "bc"], position=[1.0, 2.0])
    for view in (memoryview(data), bytearray(data)):
        assert_matches(decode_joint_state(view), GENERIC(data))


# ----------------------------------------------------------------------------- joint_state_msg


@pytest.mark.parametrize("velocity", [[], [0.1, 0.2], [0.1]])
def test_joint_state_msg_is_the_same_for_both_decoders(velocity):
    data = rosbags_bytes(1_700_000_000, 5, "", ["a", "b"], [1.0, 2.0], velocity)
    ours = joint_state_msg(ROS_JOINT_STATE, decode_joint_state(data))
    theirs = joint_state_msg(ROS_JOINT_STATE, GENERIC(data))
    assert ours.stamp_ns == theirs.stamp_ns == 1_700_000_000 * 10**9 + 5
    assert ours.names == theirs.names and type(ours.names) is tuple
    np.testing.assert_array_equal(ours.position, theirs.position)
    if theirs.velocity is None:
        assert ours.velocity is None
    else:
        np.testing.assert_array_equal(ours.velocity, theirs.velocity)


def test_joint_state_msg_rejects_names_without_positions_for_both_decoders():
    data = rosbags_bytes(names=["a", "b"], position=[1.0])
    for decoded in (decode_joint_state(data), GENERIC(data)):
        with pytest.raises(BadMessage):
            joint_state_msg(ROS_JOINT_STATE, decoded)


# ----------------------------------------------------------------------------- the schema check

ROS2_HUMBLE_TEXT = """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).

std_msgs/Header header

string[] name
float64[] position
float64[] velocity   # trailing comment
float64[]   effort

================================================================================
MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id

================================================================================
MSG: builtin_interfaces/Time
# The time in seconds.
int32 sec

# The nanoseconds component, valid in the range [0, 10e9).
uint32 nanosec
"""

_HEADER_DEPS = (
    "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
)


@pytest.mark.parametrize("text, name", [
    (STANDARD, TYPE),
    (ROSBAGS_SCHEMA, TYPE),
    (ROS2_HUMBLE_TEXT, TYPE),
    (ROS2_HUMBLE_TEXT.replace("\n", "\r\n"), TYPE),
    (STANDARD, "sensor_msgs/JointState"),
    (STANDARD.replace("MSG: std_msgs/Header", "MSG: std_msgs/msg/Header"), TYPE),
])
def test_standard_schemas_use_the_dedicated_decoder(text, name):
    assert cdr.is_standard_joint_state(name, text)
    data = rosbags_bytes(9, 10, "f", ["a", "é"], [1.0, 2.0], [3.0, 4.0], [5.0, 6.0])
    decoded = channel(text, name).decode(data)
    assert type(decoded) is JointState
    assert_matches(decoded, generic_decoder(text, name)(data))


NON_STANDARD = {
    "extra field": STANDARD.replace("float64[] effort\n", "float64[] effort\nstring extra\n"),
    "float32 position": STANDARD.replace("float64[] position", "float32[] position"),
    "renamed field": STANDARD.replace("float64[] velocity", "float64[] speed"),
    "reordered": STANDARD.replace("float64[] position\nfloat64[] velocity", "float64[] velocity\nfloat64[] position"),
    "fixed-size array": STANDARD.replace("float64[] effort", "float64[3] effort"),
    "bounded array": STANDARD.replace("float64[] effort", "float64[<=8] effort"),
    "header with seq": STANDARD.replace("string frame_id\n", "uint32 seq\nstring frame_id\n"),
    "int64 sec": STANDARD.replace("int32 sec", "int64 sec"),
}


@pytest.mark.parametrize("what", sorted(NON_STANDARD))
def test_non_standard_schemas_fall_back_to_the_generic_decoder(what):
    text = NON_STANDARD[what]
    assert not cdr.is_standard_joint_state(TYPE, text)
    message = {
        "header": {"stamp": {"sec": 3, "nanosec": 4}, "frame_id": "", "seq": 1}, "name": ["a", "b", "c"],
        "position": [1.0, 2.0, 3.0], "velocity": [0.1, 0.2, 0.3], "speed": [0.1, 0.2, 0.3],
        "effort": [0.0, 0.0, 0.0], "extra": "x",
    }
    data = serialize_dynamic(TYPE, text)[TYPE](message)
    decoded = channel(text).decode(data)
    assert type(decoded) is not JointState
    assert plain(decoded) == plain(generic_decoder(text)(data))
    assert list(decoded.name) == ["a", "b", "c"]


def test_other_message_types_are_not_taken():
    assert not cdr.is_standard_joint_state("my_msgs/msg/JointState", STANDARD)
    ch = channel(STANDARD, "my_msgs/msg/JointState")
    assert type(ch.decode(rosbags_bytes(names=["a"], position=[1.0]))) is not JointState


def test_a_schema_without_time_reads_sec_unsigned_like_mcap_ros2():
    """mcap_ros2's own builtin_interfaces/Time (used where a schema leaves it out) has uint32 sec."""
    without_time = STANDARD.split("=" * 80 + "\nMSG: builtin_interfaces/Time")[0]
    assert cdr.joint_state_sec_unsigned(TYPE, without_time) is True
    assert cdr.joint_state_sec_unsigned(TYPE, STANDARD) is False
    data = rosbags_bytes(-5, 6, "", ["a"], [1.0])
    for text, sec in ((without_time, 2**32 - 5), (STANDARD, -5)):
        decoded = channel(text).decode(data)
        assert type(decoded) is JointState and decoded.sec == sec
        assert_matches(decoded, generic_decoder(text)(data))


def test_a_schema_without_header_falls_back():
    text = STANDARD.split("=" * 80)[0]
    assert not cdr.is_standard_joint_state(TYPE, text)


# ----------------------------------------------------------------------------- a whole recording


def test_recording_frames_are_the_same_with_the_generic_decoder(tmp_path, monkeypatch):
    scene = ros_scene(n_images=6)
    path = write_bag(tmp_path / "bag", scene.messages)
    calls = []
    dedicated = cdr.decode_joint_state

    def counting(*args):
        calls.append(1)
        return dedicated(*args)

    with monkeypatch.context() as patch:
        patch.setattr(cdr, "decode_joint_state", counting)
        fast_rec = open_recording(path)
        fast = list(fast_rec.frames(PANDA_JOINTS))
    assert calls, "the dedicated decoder was not used"
    with monkeypatch.context() as patch:
        patch.setattr(source, "_dedicated_cdr_decoder", lambda channel: None)
        slow_rec = open_recording(path)
        slow = list(slow_rec.frames(PANDA_JOINTS))
    assert len(fast) == len(slow) == 6
    for a, b in zip(fast, slow):
        assert a.index == b.index and a.stamp_ns == b.stamp_ns
        np.testing.assert_array_equal(a.q, b.q)
        np.testing.assert_array_equal(a.qd, b.qd)
    assert fast_rec.stats.joint_states_ignored == slow_rec.stats.joint_states_ignored


# -- the encoder ------------------------------------------------------------------------------

_GENERIC_JOINT_STATE = serialize_dynamic(TYPE, ROS2_SCHEMAS[TYPE])[TYPE]


def _generic_bytes(sec, nanosec, frame_id, names, position, velocity, effort) -> bytes:
    """mcap_ros2's schema-driven serialiser: the oracle."""
    return _GENERIC_JOINT_STATE({
        "header": {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id},
        "name": list(names),
        "position": [float(v) for v in position],
        "velocity": [float(v) for v in velocity],
        "effort": [float(v) for v in effort],
    })


_floats = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=150, deadline=None)
@given(
    sec=st.integers(-(2**31), 2**31 - 1),
    nanosec=st.integers(0, 999_999_999),
    frame_id=st.text(max_size=7),
    names=st.lists(st.text(max_size=13), max_size=9),
    data=st.data(),
)
def test_the_encoder_writes_what_the_generic_serialiser_writes(sec, nanosec, frame_id, names, data):
    # every length of name, frame id and sequence walks the paddings through each alignment
    position = data.draw(st.lists(_floats, max_size=9))
    velocity = data.draw(st.lists(_floats, max_size=9))
    effort = data.draw(st.lists(_floats, max_size=3))
    ours = cdr.JointStateEncoder(names, frame_id).encode(sec, nanosec, position, velocity, effort)
    assert ours == _generic_bytes(sec, nanosec, frame_id, names, position, velocity, effort)


def test_the_simulators_joint_states_decode_to_what_was_given():
    rng = np.random.default_rng(3)
    q, qd = rng.uniform(-2, 2, 7), rng.uniform(-1, 1, 7)
    encoder = Ros2Encoder()
    stamp = 1_700_000_000.123456789
    data = encoder.joint_state(stamp, PANDA_JOINTS, q, qd)
    time = stamp_fields(stamp)  # the stamp as every other message of the simulator has it
    assert data == _generic_bytes(time["sec"], time["nanosec"], "", PANDA_JOINTS, q, qd, [])
    decoded = decode_joint_state(data)
    assert decoded.name == tuple(PANDA_JOINTS)
    np.testing.assert_array_equal(decoded.position, q)
    np.testing.assert_array_equal(decoded.velocity, qd)
    assert len(decoded.effort) == 0
    # no velocity given: an empty sequence, as before
    assert len(decode_joint_state(encoder.joint_state(1.5, PANDA_JOINTS, q)).velocity) == 0
