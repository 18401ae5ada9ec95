"""Damaged recordings, impossible inputs and signals, end to end through ``mjca``.

Every recording is written here by ``rosbags`` (``session_fixtures.demo_messages``), then,
where a case needs chunk CRCs and many chunks, rewritten by ``mcap``'s own writer (small
chunks, CRCs on), and damaged byte by byte. Each case checks its exit code, its one line
(naming the file, topic, field or offset) and its output; every output must pass the ``mcap``
library's CRC-checking reader.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.records import Chunk, Message

from mjca.evaluate import read_metadata
from mjca_cli.main import main
from recording_fixtures import write_bag
from session_fixtures import DEPTH_TOPIC, demo_messages

FAST = ["--robot-meshes", "none"]
N_FRAMES = 30


def run(*args):
    result = CliRunner().invoke(main, [str(a) for a in args])
    assert "Traceback" not in result.output, result.output
    return result


def error_line(result, code, *words) -> str:
    assert result.exit_code == code, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1, result.stderr
    for word in words:
        assert word in errors[0], errors[0]
    return errors[0]


def valid_mcap(path: Path) -> int:
    """Messages in ``path``, read by mcap's own reader with every CRC checked."""
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        n = sum(1 for _ in reader.iter_messages())
    with open(path, "rb") as stream:  # the data section's CRC, front to back
        n_stream = sum(1 for r in StreamReader(stream, validate_crcs=True).records if isinstance(r, Message))
    assert n == n_stream
    return n


def frame_stamps(path: Path) -> list[int]:
    """The header stamps (ms: the output's stamps went through float seconds) of the frames in an mjca output, read by mcap and json."""
    with open(path, "rb") as stream:
        texts = [m.data for _, _, m in make_reader(stream).iter_messages(topics=["/mjca/distance"])]
    return [round(((t := json.loads(x)["timestamp"])["sec"] * 10**9 + t["nsec"]) / 1e6) for x in texts]


def rewrite(src: Path, dst: Path, chunk_size: int = 40_000, compression: str = "zstd") -> Path:
    """``src`` rewritten by mcap's writer: small chunks, with CRCs (rosbags writes none)."""
    from mcap.writer import CompressionType, Writer

    kind = {"zstd": CompressionType.ZSTD, "none": CompressionType.NONE}[compression]
    with open(src, "rb") as stream, open(dst, "wb") as out:
        writer = Writer(out, chunk_size=chunk_size, compression=kind)
        writer.start(profile="ros2", library="test")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    return dst


def chunk_indexes(path: Path):
    with open(path, "rb") as stream:
        return sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def chunk_messages(path: Path, index) -> list[tuple[str, int]]:
    """(topic, log_time) of the messages in one intact chunk, by mcap's own code."""
    with open(path, "rb") as stream:
        topics = {i: c.topic for i, c in make_reader(stream).get_summary().channels.items()}
        stream.seek(index.chunk_start_offset)
        records = list(StreamReader(stream, skip_magic=True, emit_chunks=True).records)[:1]
    assert isinstance(records[0], Chunk)
    return [(topics[r.channel_id], r.log_time) for r in breakup_chunk(records[0], validate_crc=True)
            if isinstance(r, Message)]


@pytest.fixture(scope="module")
def demo(tmp_path_factory, panda):
    bag = demo_messages(panda, N_FRAMES, sim=False)
    folder = tmp_path_factory.mktemp("damage")
    path = write_bag(folder / "session", bag.messages)
    crc = rewrite(path, folder / "crc.mcap")
    return bag, path, crc


def expected_frames(bag, lost: list[tuple[str, int]]) -> set[int]:
    """The stamps (ms) of the frames that can be processed when ``lost`` messages are gone: every
    depth frame not lost whose joint states either side (within 50 ms) are not lost either."""
    lost_images = {t - 8_000_000 for topic, t in lost if topic == DEPTH_TOPIC}
    lost_states = {t - 1_000_000 for topic, t in lost if topic == "/joint_states"}
    states = sorted(t - 1_000_000 for topic, t, _ in bag.messages if topic == "/joint_states")
    states = [t for t in states if t not in lost_states]
    out = set()
    for stamp in bag.stamps:
        if stamp in lost_images:
            continue
        before = [t for t in states if t <= stamp]
        after = [t for t in states if t >= stamp]
        if before and after and stamp - before[-1] <= 50_000_000 and after[0] - stamp <= 50_000_000:
            out.add(round(stamp / 1e6))
    return out


# ----------------------------------------------------------------------------- 1, 2: damaged chunks


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_damaged_middle_chunk_costs_only_its_own_frames(demo, tmp_path, compression):
    bag, path, _ = demo
    source = rewrite(path, tmp_path / "crc.mcap", compression=compression)
    indexes = chunk_indexes(source)
    assert len(indexes) >= 5
    middle = indexes[len(indexes) // 2]
    lost = chunk_messages(source, middle)
    assert any(topic == DEPTH_TOPIC for topic, _ in lost)
    data = bytearray(source.read_bytes())
    data[middle.chunk_start_offset + middle.chunk_length - 300] ^= 0x01  # one bit of the chunk's data
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    before = hashlib.sha256(data).hexdigest()

    out = tmp_path / "out.mcap"
    result = run("filter", damaged, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    warning = [line for line in result.stderr.splitlines() if "damaged chunk" in line]
    assert len(warning) == 1, result.stderr
    assert str(damaged) in warning[0] and f"offset {middle.chunk_start_offset}" in warning[0]
    assert f"{len(lost)} messages lost" in warning[0]
    if compression == "none":
        assert "CRC" in warning[0]
    assert hashlib.sha256(damaged.read_bytes()).hexdigest() == before  # the input is never modified
    # every frame outside the damaged chunk is processed
    want = expected_frames(bag, lost)
    assert len(want) >= N_FRAMES - sum(t == DEPTH_TOPIC for t, _ in lost) - 1
    assert set(frame_stamps(out)) == want
    valid_mcap(out)
    meta = read_metadata(out)
    assert meta["complete"] == "true" and meta["damaged_chunks"] == "1"

    info = run("info", damaged)
    assert info.exit_code == 0
    assert any(f"damaged chunk at offset {middle.chunk_start_offset}" in line for line in info.stderr.splitlines())
    depth_row = [line for line in info.stdout.splitlines() if line.startswith(DEPTH_TOPIC)]
    assert f" {N_FRAMES - sum(t == DEPTH_TOPIC for t, _ in lost)} " in depth_row[0]


def test_a_damaged_chunk_length_in_an_unindexed_file_is_scanned_past(demo, tmp_path):
    bag, _, source = demo
    indexes = chunk_indexes(source)
    middle, last = indexes[len(indexes) // 2], indexes[-1]
    lost = chunk_messages(source, middle)
    data = bytearray(source.read_bytes())[: last.chunk_start_offset + last.chunk_length + 3]  # no summary
    struct.pack_into("<Q", data, middle.chunk_start_offset + 1, 2**40)  # the chunk's length: garbage
    damaged = tmp_path / "cut.mcap"
    damaged.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    result = run("filter", damaged, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    warning = [line for line in result.stderr.splitlines() if "damaged chunk" in line]
    assert len(warning) == 1 and f"offset {middle.chunk_start_offset}" in warning[0], result.stderr
    assert f"reading went on at offset {indexes[len(indexes) // 2 + 1].chunk_start_offset}" in warning[0]
    assert set(frame_stamps(out)) == expected_frames(bag, lost)
    valid_mcap(out)


def test_an_indexed_file_whose_chunk_index_points_at_garbage(demo, tmp_path):
    bag, _, source = demo
    indexes = chunk_indexes(source)
    target = indexes[-2]
    lost = chunk_messages(source, target)
    data = bytearray(source.read_bytes())
    data[target.chunk_start_offset] = 0x42  # the chunk's opcode
    damaged = tmp_path / "bad-opcode.mcap"
    damaged.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    result = run("filter", damaged, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    warning = [line for line in result.stderr.splitlines() if "damaged chunk" in line]
    assert f"offset {target.chunk_start_offset}" in warning[0] and "opcode 0x42" in warning[0], result.stderr
    assert set(frame_stamps(out)) == expected_frames(bag, lost)
    valid_mcap(out)


# ----------------------------------------------------------------------------- 3, 4, 7: per-frame defects


def with_changes(panda, n=8, *, depth=None, state=None):
    """A demo bag's messages with the depth message of frame i replaced by ``depth(i, msg)``
    (None: left out) and each joint state by ``state(msg)``."""
    from recording_fixtures import ros_image
    from session_fixtures import CAMERA_FRAME

    bag = demo_messages(panda, n, sim=False)
    out, k = [], 0
    for topic, t, msg in bag.messages:
        if topic == DEPTH_TOPIC:
            if depth is not None:
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                msg = depth(k, stamp, msg, lambda arr, **kw: ros_image(stamp, CAMERA_FRAME, arr, **kw))
            k += 1
        elif topic == "/joint_states" and state is not None:
            msg = state(msg)
        if msg is not None:
            out.append((topic, t, msg))
    return bag, out


def test_one_frame_of_another_size_is_skipped_not_the_end(tmp_path, panda):
    def depth(i, stamp, msg, image):
        return image(np.full((424, 500), 900, np.uint16)) if i == 3 else msg

    bag, messages = with_changes(panda, depth=depth)
    path = write_bag(tmp_path / "odd", messages)
    out = tmp_path / "out.mcap"
    result = run("filter", path, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    line = [x for x in result.stdout.splitlines() if x.startswith("wrote")][0]
    assert "7 frames (1 skipped, first size_mismatch at 1700000000.600 s: " in line
    assert "frame 3 is 500x424, the intrinsics (camera info topic /kinect2/sd/camera_info) are for 512x424" in line
    meta = read_metadata(out)
    assert json.loads(meta["frames_skipped"]) == {"size_mismatch": 1}
    first = json.loads(meta["frames_skipped_first"])["size_mismatch"]
    assert first["stamp"] == pytest.approx(bag.stamps[3] / 1e9) and "500x424" in first["detail"]
    assert set(frame_stamps(out)) == {round(s / 1e6) for i, s in enumerate(bag.stamps) if i != 3}
    valid_mcap(out)


def test_a_bad_step_is_skipped_with_its_reason(tmp_path, panda):
    def depth(i, stamp, msg, image):
        if i == 5:
            msg.step = 100  # less than a row of 512 16-bit pixels
        return msg

    bag, messages = with_changes(panda, depth=depth)
    path = write_bag(tmp_path / "step", messages)
    out = tmp_path / "out.mcap"
    result = run("filter", path, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    assert "first bad_image at 1700000000.667 s: frame 5: '16UC1' image (512x424, step 100," in result.stdout
    first = json.loads(read_metadata(out)["frames_skipped_first"])
    assert list(first) == ["bad_image"] and first["bad_image"]["stamp"] == pytest.approx(bag.stamps[5] / 1e9)
    assert len(frame_stamps(out)) == 7
    valid_mcap(out)


def joint4(value, when=lambda stamp: True):
    """A joint-state editor: panda_joint4 set to ``value`` where ``when(stamp)``."""
    def edit(msg):
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if when(stamp):
            msg.position[list(msg.name).index("panda_joint4")] = value
        return msg
    return edit


def test_impossible_joint_states_are_skipped_and_counted(tmp_path, panda):
    from session_fixtures import T0_NS, PERIOD_NS

    # frames 2 and 3 (and only they) see states 1000 rad beyond joint 4's limits
    bad = (T0_NS + 2 * PERIOD_NS - 20_000_000, T0_NS + 3 * PERIOD_NS + 20_000_000)
    bag, messages = with_changes(panda, state=joint4(1000.0, lambda s: bad[0] <= s <= bad[1]))
    path = write_bag(tmp_path / "joints", messages)
    out = tmp_path / "out.mcap"
    result = run("filter", path, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    line = [x for x in result.stdout.splitlines() if x.startswith("wrote")][0]
    assert "6 frames (2 skipped, first joint_limits at 1700000000.567 s: " in line
    assert "joint-state topic '/joint_states': frame 2: panda_joint4 = " in line and "URDF limits [-3.0718, -0.0698]" in line
    assert set(frame_stamps(out)) == {round(s / 1e6) for i, s in enumerate(bag.stamps) if i not in (2, 3)}
    assert json.loads(read_metadata(out)["frames_skipped"]) == {"joint_limits": 2}
    valid_mcap(out)
    # the tolerance is a parameter
    wide = run("filter", path, "-o", tmp_path / "wide.mcap", *FAST, "--joint-limit-tolerance", "2000")
    assert wide.exit_code == 0 and "8 frames (0 skipped)" in wide.stdout, wide.output


def test_every_frame_impossible_is_exit_2_and_no_output(tmp_path, panda):
    bag, messages = with_changes(panda, state=joint4(-1000.0))
    path = write_bag(tmp_path / "all", messages)
    out = tmp_path / "out.mcap"
    result = run("filter", path, "-o", out, *FAST)
    line = error_line(result, 2, str(path), "no frame could be processed of 8 read", "joint_limits 8",
                      "panda_joint4 = -1000", "no output was written")
    assert not out.exists() and not list(tmp_path.glob(".out.mcap.partial-*"))
    # an existing file of the output's name is left as it was
    out.write_bytes(b"earlier")
    result = run("filter", path, "-o", out, *FAST, "--quiet")  # no progress line: only what the error says
    assert "is left as it was" in error_line(result, 2, "joint_limits 8")
    assert out.read_bytes() == b"earlier"
    assert len(result.stderr.strip().splitlines()) <= 2, result.stderr  # the start line and the error


# ----------------------------------------------------------------------------- 5: signals


def _default_signals() -> None:
    """In the child before it runs: SIGINT's default action. A suite run as a background job of
    a shell without job control (``bash -c 'pytest ... &'``, some CI runners) inherits SIGINT
    ignored, and Python then installs no handler: the start-up test's Ctrl-C would be lost."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _mjca(*args, env_extra=None):
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(env_extra or {}))
    exe = Path(sys.executable).with_name("mjca")
    return subprocess.Popen([str(exe), *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, preexec_fn=_default_signals)


def test_sigterm_closes_the_frames_done_and_exits_143(tmp_path, panda):
    from session_fixtures import write_demo_bag

    bag = write_demo_bag(tmp_path / "long", panda, 60, sim=False)
    out = tmp_path / "long.mjca.mcap"
    # 50 kHz control: about 1650 controller steps a frame, so that the run lasts some seconds
    process = _mjca("filter", bag.folder, *FAST, "--control-rate", "50000")
    try:
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".long.mjca.mcap.partial-*")) and process.poll() is None:
            assert time.monotonic() < deadline, "the output was never started"
            time.sleep(0.02)
        time.sleep(0.5)  # some frames done, most to come
        process.send_signal(signal.SIGTERM)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 143, stderr
    assert "Traceback" not in stderr
    ending = [line for line in stderr.splitlines() if line.startswith("terminated (SIGTERM):")]
    assert len(ending) == 1 and "complete = false" in ending[0], stderr
    meta = read_metadata(out)
    kept = int(meta["frames"])
    assert meta["complete"] == "false" and 1 <= kept < 60 and f"keeps the {kept} frames" in ending[0]
    assert len(frame_stamps(out)) == kept
    valid_mcap(out)
    assert not list(tmp_path.glob(".long.mjca.mcap.partial-*"))  # no hidden file left


@pytest.mark.parametrize("sig, code, word", [(signal.SIGINT, 130, "interrupted"),
                                             (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_signal_while_the_libraries_import_is_one_line(tmp_path, sig, code, word):
    """The signal arrives while ``mjca`` imports (held there by a module on PYTHONPATH that
    sleeps when imported, after mjca_cli's own first lines ran)."""
    (tmp_path / "slow_import.py").write_text("import time, sys\nsys.stderr.write('importing\\n')\n"
                                             "sys.stderr.flush()\ntime.sleep(30)\n")
    (tmp_path / "sitecustomize.py").write_text(
        "import builtins\n_real = builtins.__import__\n"
        "def _imp(name, *a, **k):\n"
        "    if name == 'mjca':\n"
        "        builtins.__import__ = _real\n"
        "        import slow_import\n"
        "    return _real(name, *a, **k)\n"
        "builtins.__import__ = _imp\n"
    )
    path = os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])
    process = _mjca("info", tmp_path / "none.mcap", env_extra={"PYTHONPATH": path})
    try:
        line = process.stderr.readline()  # "importing": the libraries are loading
        assert line.strip() == "importing", line
        process.send_signal(sig)
        stdout, stderr = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == code, stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines() == [f"mjca: {word} while starting; nothing was written"]


# ----------------------------------------------------------------------------- 8, 9: paths and order


@pytest.fixture(scope="module")
def small(tmp_path_factory, panda):
    bag = demo_messages(panda, 4, sim=False)
    return bag, write_bag(tmp_path_factory.mktemp("small") / "small", bag.messages)


@pytest.mark.parametrize("where", ["/proc/refused.mcap", "FILE/out.mcap", "MISSING/out.mcap"])
def test_an_output_path_that_cannot_be_written_is_exit_2(small, tmp_path, where):
    _, path = small
    (tmp_path / "FILE").write_text("a file where a folder is expected")
    out = where.replace("FILE", str(tmp_path / "FILE")).replace("MISSING", str(tmp_path / "missing"))
    result = run("filter", path, "-o", out, *FAST)
    error_line(result, 2, repr(out))
    assert not Path(out).exists()


def test_frames_logged_out_of_order_are_taken_in_stamp_order(tmp_path, panda):
    from session_fixtures import PERIOD_NS, T0_NS

    n = 20
    swap = [i + 1 if i % 2 == 0 else i - 1 for i in range(n)]  # logged pairwise swapped: 1, 0, 3, 2, ...
    bag = demo_messages(panda, n, sim=False, stamp_for=lambda i: T0_NS + swap[i] * PERIOD_NS)
    path = write_bag(tmp_path / "order", bag.messages)
    out = tmp_path / "out.mcap"
    result = run("filter", path, "-o", out, *FAST)
    assert result.exit_code == 0, result.output
    assert f"{n} frames (0 skipped)" in result.stdout
    assert frame_stamps(out) == [round((T0_NS + k * PERIOD_NS) / 1e6) for k in range(n)]
    valid_mcap(out)
    narrow = run("filter", path, "-o", tmp_path / "narrow.mcap", *FAST, "--reorder-window", "0")
    assert f"{n // 2} frames ({n // 2} skipped, first stamp_out_of_order" in narrow.stdout, narrow.output


def test_evaluate_a_folder_takes_its_mcap_files(small, tmp_path):
    _, path = small
    folder = tmp_path / "outputs"
    folder.mkdir()
    for name in ("b.mcap", "a.mcap"):
        assert run("filter", path, "-o", folder / name, *FAST).exit_code == 0
    (folder / "notes.txt").write_text("not a recording")
    result = run("evaluate", folder, "--json")
    assert result.exit_code == 0, result.output
    figures = json.loads(result.stdout)
    assert [Path(f["file"]).name for f in figures] == ["a.mcap", "b.mcap"]
    assert all(f["frames"] == 4 for f in figures)
    empty = tmp_path / "empty"
    empty.mkdir()
    error_line(run("evaluate", empty), 2, str(empty), "a folder without .mcap files")
    error_line(run("evaluate", tmp_path / "nothing"), 2, str(tmp_path / "nothing"), "no such file or folder")


def test_evaluate_json_on_a_raw_recording_warns_like_the_table(small):
    _, path = small
    for args in ([], ["--json"]):
        result = run("evaluate", path, *args)
        assert result.exit_code == 0, result.output
        assert f"warning: {path}: no /mjca/distance messages: not a file written by mjca filter or simulate" \
            in result.stderr


# ----------------------------------------------------------------------------- 6: messages that name the fault


def test_nan_in_camera_info_is_named_not_all_zero(tmp_path, panda):
    from session_fixtures import INFO_TOPIC

    bag = demo_messages(panda, 3, sim=False)
    messages = []
    for topic, t, msg in bag.messages:
        if topic == INFO_TOPIC:
            msg.k[0] = float("nan")
            msg.p[0] = float("nan")
        messages.append((topic, t, msg))
    path = write_bag(tmp_path / "nan", messages)
    result = run("filter", path, "-o", tmp_path / "out.mcap", *FAST)
    line = error_line(result, 2, str(path), INFO_TOPIC, "K holds non-finite values (K[0] = nan)")
    assert "all zero" not in line and not (tmp_path / "out.mcap").exists()


@pytest.mark.parametrize("quaternion, why", [((0.0, 0.0, 0.0, 0.0), "its quaternion is zero"),
                                             ((float("nan"), 0.0, 0.0, 1.0), "its quaternion is not finite")])
def test_a_bad_tf_quaternion_is_named_not_frames_none(tmp_path, panda, quaternion, why):
    from recording_fixtures import ros_tf
    from session_fixtures import CAMERA_FRAME

    bag = demo_messages(panda, 3, sim=False)
    base = panda.urdf.base_link
    messages = [(topic, t, ros_tf([(0, base, CAMERA_FRAME, (0.5, 0.0, 1.0), quaternion)]) if topic == "/tf_static"
                 else msg) for topic, t, msg in bag.messages]
    path = write_bag(tmp_path / "tf", messages)
    result = run("filter", path, "-o", tmp_path / "out.mcap", *FAST)
    error_line(result, 2, str(path), "/tf_static", f"1 transform(s) left out: {base} -> {CAMERA_FRAME}: {why}")


def test_a_file_of_only_the_magic_says_so(tmp_path):
    path = tmp_path / "magic.mcap"
    path.write_bytes(b"\x89MCAP0\r\n")
    for command in ("filter", "info"):
        line = error_line(run(command, path), 2, str(path), "only the MCAP magic (8 bytes)")
        assert "depth" not in line
