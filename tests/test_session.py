"""mjca.session: recordings written by rosbags (and by the simulator) through filter_recording."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

import mjca
from mjca.evaluate import evaluate_file, read_metadata, read_json_topic
from mjca.io import RecordingError
from mjca.io.output import TOPICS, OutputPathError
from mjca.session import (
    FilterSession,
    default_output_path,
    filter_recording,
    load_config,
    session_params,
)
from recording_fixtures import ros_image
from session_fixtures import CAMERA_FRAME, DEPTH_TOPIC, PERIOD_NS, T0_NS, write_demo_bag

SCHEMAS = {
    "/tf": "foxglove.FrameTransforms",
    "/mjca/robot": "foxglove.SceneUpdate",
    "/mjca/obstacles": "foxglove.PointCloud",
    "/mjca/skeleton": "foxglove.SceneUpdate",
    "/mjca/forces": "foxglove.SceneUpdate",
    "/mjca/distance": "mjca.Distance",
    "/mjca/joint_forces": "mjca.JointForces",
    "/mjca/joint_command": "mjca.JointCommand",
}
PROTO = {"foxglove.FrameTransforms": FrameTransforms, "foxglove.PointCloud": PointCloud,
         "foxglove.SceneUpdate": SceneUpdate}


def read_all(path):
    """{topic: [(log_time, schema name, schema encoding, message encoding, schema data, raw, decoded)]}"""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            elif schema.name in PROTO:
                decoded = PROTO[schema.name].FromString(message.data)
            else:
                decoded = None
            out.setdefault(channel.topic, []).append(
                (message.log_time, schema.name, schema.encoding, channel.message_encoding, schema.data,
                 bytes(message.data), decoded)
            )
    return out


@pytest.fixture(scope="module")
def bag(tmp_path_factory, panda):
    return write_demo_bag(tmp_path_factory.mktemp("demo") / "session", panda, 6)


@pytest.fixture(scope="module")
def filtered(tmp_path_factory, bag, panda):
    out = tmp_path_factory.mktemp("out") / "session.mjca.mcap"
    calls = []
    summary = filter_recording(bag.folder, out, robot=panda, progress=lambda done, total: calls.append((done, total)))
    return summary, read_all(out), out, calls


@pytest.fixture(scope="module")
def direct(bag, panda):
    """The oracle: Pipeline.process on the frames as written, at the q written, the render's calibration."""
    pipeline = mjca.Pipeline(panda, bag.intrinsics, bag.T_base_camera, mjca.PipelineParams())
    return [pipeline.process(d, bag.q, s / 1e9) for d, s in zip(bag.depths, bag.stamps)]


def test_results_equal_pipeline_process_on_the_same_frames(filtered, direct, panda):
    summary, topics, _, _ = filtered
    assert summary.frames == 6 and summary.frames_skipped == {} and summary.complete
    distance = [m[6] for m in topics["/mjca/distance"]]
    forces = [m[6] for m in topics["/mjca/joint_forces"]]
    clouds = [m[6] for m in topics["/mjca/obstacles"]]
    assert len(distance) == len(forces) == len(clouds) == len(direct)
    for d, f, cloud, want in zip(distance, forces, clouds, direct):
        assert d["timestamp"]["sec"] * 10**9 + d["timestamp"]["nsec"] == pytest.approx(want.stamp * 1e9, abs=1e3)
        assert d["min_distance_m"] == pytest.approx(want.distance.distance, abs=1e-9)
        np.testing.assert_allclose(d["obstacle_point"], want.distance.obstacle_point, atol=1e-9)
        assert d["segment"] == want.distance.segment and d["obstacle_count"] == len(want.obstacles)
        got = np.array([[v["x"], v["y"], v["z"]] for v in f["forces"]])
        np.testing.assert_allclose(got, want.forces.forces, rtol=0, atol=1e-9)
        assert f["joints"] == list(panda.skeleton_frames)
        points = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 3)
        np.testing.assert_allclose(points, want.obstacles, atol=1e-6)
    # the three renders: 0.12 m, 0.22 m and 0.45 m (beyond rho: no force) from the wrist
    assert [round(m["min_distance_m"], 2) for m in distance[:3]] == [0.12, 0.22, 0.45]
    assert np.abs(got).max() == 0.0
    assert summary.min_distance_m == pytest.approx(min(r.distance.distance for r in direct), abs=1e-12)


def test_every_topic_with_its_foxglove_schema(filtered, panda, bag):
    _, topics, out, _ = filtered
    for role, topic in TOPICS.items():
        assert topic in topics, role
        assert {m[1] for m in topics[topic]} == {SCHEMAS[topic]}, topic
    assert len(topics["/mjca/robot"]) == 1
    for topic in ("/tf", "/mjca/obstacles", "/mjca/skeleton", "/mjca/forces"):
        assert all(m[2] == "protobuf" and m[3] == "protobuf" for m in topics[topic])
        assert all(m[6] is not None for m in topics[topic])
    tf = topics["/tf"][0][6]
    camera = [t for t in tf.transforms if t.child_frame_id == CAMERA_FRAME]
    assert len(camera) == 1 and camera[0].parent_frame_id == panda.urdf.base_link
    np.testing.assert_allclose([camera[0].translation.x, camera[0].translation.y, camera[0].translation.z],
                               bag.T_base_camera[:3, 3], atol=1e-9)
    assert topics["/mjca/obstacles"][0][6].frame_id == panda.urdf.base_link
    meta = read_metadata(out)
    assert meta["complete"] == "true" and meta["frames"] == "6"
    assert json.loads(meta["frames_skipped"]) == {} and float(meta["rho"]) == 0.30
    assert meta["robot"] == "panda" and meta["input"] == str(bag.folder)
    assert meta["depth_topic"] == DEPTH_TOPIC and meta["camera_frame"] == CAMERA_FRAME
    assert float(meta["pipeline.voxel_size"]) == 0.02 and float(meta["control.rho"]) == 0.30
    assert int(meta["commands"]) == len(topics["/mjca/joint_command"])


def test_sim_topics_are_copied_through_byte_identical(filtered, bag):
    summary, topics, _, _ = filtered
    with open(bag.path, "rb") as f:
        written = [(m.log_time, m.publish_time, s.name, s.encoding, s.data, c.message_encoding, bytes(m.data))
                   for s, c, m in make_reader(f).iter_messages(topics=["/sim/note"], log_time_order=True)]
    copied = [(m[0], m[1], m[2], m[4], m[3], m[5]) for m in topics["/sim/note"]]
    assert len(written) == 6 and summary.passthrough == 6
    assert copied == [(w[0], w[2], w[3], w[4], w[5], w[6]) for w in written]
    for topic in ("/joint_states", "/tf_static", DEPTH_TOPIC):
        assert topic not in topics  # inputs are not copied


def test_progress_is_reported_per_frame(filtered):
    _, _, _, calls = filtered
    assert [c[0] for c in calls[:6]] == [1, 2, 3, 4, 5, 6]
    assert all(total == 6 for _, total in calls)


def oracle_commands(panda, direct, q, stamps, params: mjca.ControlParams, latency_ns: int = PERIOD_NS):
    """The documented schedule: frame k arrives at its stamp + latency; a grid at the control
    rate from the first arrival; between arrivals, steps with the newest frame's q stamped at or
    before the step; at each arrival, update then a step at it (ns)."""
    controller = mjca.Controller(panda, mjca.HoldTask.from_configuration(panda, q), params)
    dt_ns = round(1e9 / params.control_rate)
    arrivals = [s + latency_ns for s in stamps]

    def q_stamp(t):
        return max(s for s in stamps if s <= t) / 1e9

    out = []
    for k, (result, arrival) in enumerate(zip(direct, arrivals)):
        if k:
            t = arrivals[0]
            while t <= arrivals[k - 1] + dt_ns // 2:
                t += dt_ns
            while t <= arrival - dt_ns // 2:
                out.append((t, controller.step(t / 1e9, q, q_stamp(t))))
                t += dt_ns
        controller.update(result)
        out.append((arrival, controller.step(arrival / 1e9, q, q_stamp(arrival))))
    return out


def test_commands_follow_the_documented_schedule(filtered, direct, panda, bag):
    summary, topics, _, _ = filtered
    want = oracle_commands(panda, direct, bag.q, bag.stamps, mjca.ControlParams())
    got = [m[6] for m in topics["/mjca/joint_command"]]
    assert len(got) == len(want) == summary.commands
    assert 6 + 5 * 15 <= len(got) <= 6 + 5 * 16  # 15-16 steps of 2 ms between frames 33.3 ms apart
    for message, (t, command) in zip(got, want):
        ns = message["timestamp"]["sec"] * 10**9 + message["timestamp"]["nsec"]
        assert abs(ns - t) < 1000
        assert message["name"] == list(panda.joint_names)
        np.testing.assert_allclose(message["velocity"], command.qd, rtol=0, atol=1e-12)
        assert message["state"] == command.state
    times = [m[0] for m in topics["/mjca/joint_command"]]
    assert times == sorted(times) and len(set(times)) == len(times)
    # a frame's state is that of the first step that uses it: the step at its arrival
    frame_states = [m[6]["state"] for m in topics["/mjca/distance"]]
    at_steps = {t: c.state for t, c in want}
    assert frame_states == [at_steps[s + PERIOD_NS] for s in bag.stamps]
    assert "avoid" in frame_states  # 0.12 m < rho
    # the default latency: one camera period, from the frame stamps
    assert summary.latency_s == pytest.approx(PERIOD_NS / 1e9, abs=1e-9)


@pytest.mark.parametrize("latency_ns", [0, 50_000_000])
def test_commands_at_a_given_latency(tmp_path, bag, panda, direct, latency_ns):
    out = tmp_path / "o.mcap"
    summary = filter_recording(bag.folder, out, robot=panda, robot_meshes="none", latency=latency_ns / 1e9)
    assert summary.latency_s == latency_ns / 1e9
    want = oracle_commands(panda, direct, bag.q, bag.stamps, mjca.ControlParams(), latency_ns)
    topics = read_all(out)
    got = [m[6] for m in topics["/mjca/joint_command"]]
    assert len(got) == len(want)
    for message, (t, command) in zip(got, want):
        assert abs(message["timestamp"]["sec"] * 10**9 + message["timestamp"]["nsec"] - t) < 1000
        np.testing.assert_allclose(message["velocity"], command.qd, rtol=0, atol=1e-12)
        assert message["state"] == command.state
    at_steps = {t: c.state for t, c in want}
    assert [m[6]["state"] for m in topics["/mjca/distance"]] == [at_steps[s + latency_ns] for s in bag.stamps]
    assert read_metadata(out)["latency_s"] == repr(latency_ns / 1e9)
    with pytest.raises(ValueError, match="latency"):
        FilterSession(bag.folder, tmp_path / "p.mcap", robot=panda, latency=-0.01)


def test_one_command_per_frame(tmp_path, bag, panda, direct):
    summary = filter_recording(bag.folder, tmp_path / "o.mcap", robot=panda, commands="frame", robot_meshes="none")
    topics = read_all(tmp_path / "o.mcap")
    want = [c for t, c in oracle_commands(panda, direct, bag.q, bag.stamps, mjca.ControlParams())
            if t - PERIOD_NS in bag.stamps]  # one command at each frame's arrival
    assert summary.commands == len(topics["/mjca/joint_command"]) == 6
    for message, command in zip(topics["/mjca/joint_command"], want):
        np.testing.assert_allclose(message[6]["velocity"], command.qd, rtol=0, atol=1e-12)
    assert "/mjca/robot" not in topics


def test_empty_frames_are_skipped_and_counted(tmp_path, panda):
    def depth_for(i, render):
        if i == 1:
            return np.zeros_like(render.depth)
        if i == 3:
            return np.full(render.depth.shape, np.nan, np.float32)
        return render.depth

    bag = write_demo_bag(tmp_path / "empty", panda, 5, depth_for=depth_for)
    summary = filter_recording(bag.folder, tmp_path / "o.mcap", robot=panda, robot_meshes="none")
    assert summary.frames == 3 and summary.frames_skipped == {"empty_depth": 2}
    assert any("2 of 5 frames skipped (empty_depth 2)" in w for w in summary.warnings)
    assert json.loads(read_metadata(tmp_path / "o.mcap")["frames_skipped"]) == {"empty_depth": 2}
    assert evaluate_file(tmp_path / "o.mcap").frames_skipped == {"empty_depth": 2}


def test_stamps_out_of_order_are_put_in_order_within_the_window(tmp_path, panda):
    order = [0, 1, 3, 2, 4, 5]  # frame 3 is stamped before frame 2 but logged after it
    bag = write_demo_bag(tmp_path / "disorder", panda, 6, stamp_for=lambda i: T0_NS + order[i] * PERIOD_NS)
    summary = filter_recording(bag.folder, tmp_path / "in.mcap", robot=panda, robot_meshes="none")
    assert summary.frames == 6 and summary.frames_skipped == {}
    stamps = [m["timestamp"]["sec"] + m["timestamp"]["nsec"] * 1e-9
              for m in read_json_topic(tmp_path / "in.mcap", "/mjca/distance")[1]]
    assert np.allclose(stamps, [(T0_NS + k * PERIOD_NS) / 1e9 for k in range(6)], atol=1e-6)  # in stamp order
    # without the window, the frame that came late is skipped
    summary = filter_recording(bag.folder, tmp_path / "o.mcap", robot=panda, robot_meshes="none", reorder_window=0)
    assert summary.stamps_backwards == {DEPTH_TOPIC: 1}
    assert summary.frames_skipped == {"stamp_out_of_order": 1} and summary.frames == 5
    assert any("backwards" in w and DEPTH_TOPIC in w for w in summary.warnings)
    meta = read_metadata(tmp_path / "o.mcap")
    assert json.loads(meta["stamps_backwards"]) == {DEPTH_TOPIC: 1}


def test_truncated_recording_is_salvaged(tmp_path, bag, panda):
    data = bag.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    summary = filter_recording(cut, robot=panda, robot_meshes="none")
    assert summary.output == str(tmp_path / "cut.mjca.mcap")
    assert summary.truncated and 0 < summary.messages_recovered < len(bag.messages)
    assert 0 < summary.frames < 6 and summary.complete
    assert any("truncated" in w and str(summary.messages_recovered) in w for w in summary.warnings)
    assert read_metadata(summary.output)["truncated_input"] == "true"


@pytest.mark.parametrize("latency, stop_at, kept", [
    (0.0, 3, 3),  # each frame arrives at its own stamp
    (None, 3, 3),  # one camera period: the frames processed still arrive, from the stamps so far
])
def test_interrupt_keeps_a_valid_partial_output(tmp_path, bag, panda, latency, stop_at, kept):
    out = tmp_path / "partial.mcap"
    session = FilterSession(bag.folder, out, robot=panda, robot_meshes="none", latency=latency)

    def progress(done, total):
        if done == stop_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        session.run(progress)
    assert session.summary.complete is False and session.summary.frames == kept
    meta = read_metadata(out)
    assert meta["complete"] == "false" and meta["frames"] == str(kept)
    assert len(read_all(out)["/mjca/distance"]) == kept
    assert [p.name for p in tmp_path.iterdir()] == ["partial.mcap"]  # no temporary file left
    with pytest.raises(RuntimeError, match="once"):
        session.run()


def test_bad_inputs_raise_before_anything_is_written(tmp_path, bag, panda):
    out = tmp_path / "o.mcap"
    wrong = write_demo_bag(tmp_path / "wrong", panda, 2, joint_names=[f"arm_joint{i}" for i in range(1, 8)])
    with pytest.raises(RecordingError, match=r"lacks the robot's joints panda_joint1.*arm_joint"):
        FilterSession(wrong.folder, out, robot=panda)
    no_info = write_demo_bag(tmp_path / "noinfo", panda, 2, camera_info_topic=None)
    with pytest.raises(RecordingError, match=r"no CameraInfo.*--intrinsics"):
        FilterSession(no_info.folder, out, robot=panda)
    with pytest.raises(OutputPathError, match="is the input"):
        FilterSession(bag.path, bag.path, robot=panda)
    with pytest.raises(OutputPathError, match="does not exist"):
        FilterSession(bag.folder, tmp_path / "missing" / "o.mcap", robot=panda)
    with pytest.raises(ValueError, match="commands"):
        FilterSession(bag.folder, out, robot=panda, commands="sometimes")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["noinfo", "wrong"]


def test_intrinsics_and_pose_given_by_file(tmp_path, panda, bag, direct):
    no_info = write_demo_bag(tmp_path / "noinfo", panda, 3, camera_info_topic=None)
    i = bag.intrinsics
    (tmp_path / "k.toml").write_text(
        f"width = {i.width}\nheight = {i.height}\nfx = {i.fx}\nfy = {i.fy}\ncx = {i.cx}\ncy = {i.cy}\n")
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(bag.T_base_camera[:3, :3]).as_quat()
    t = bag.T_base_camera[:3, 3]
    (tmp_path / "pose.toml").write_text(f"translation = {t.tolist()}\nquaternion_xyzw = {q.tolist()}\n")
    summary = filter_recording(no_info.folder, tmp_path / "o.mcap", robot=panda, robot_meshes="none",
                               intrinsics=tmp_path / "k.toml", camera_pose=tmp_path / "pose.toml")
    assert summary.frames == 3 and summary.topics["camera_info"] is None
    distance = [m[6]["min_distance_m"] for m in read_all(tmp_path / "o.mcap")["/mjca/distance"]]
    assert distance == pytest.approx([r.distance.distance for r in direct[:3]], abs=1e-9)
    meta = read_metadata(tmp_path / "o.mcap")
    assert meta["camera_pose_source"] == "given" and meta["intrinsics_source"] == "given"


def test_input_is_not_modified(tmp_path, panda):
    bag = write_demo_bag(tmp_path / "keep", panda, 2)
    before = {p: (hashlib.sha256(p.read_bytes()).hexdigest(), os.stat(p).st_mtime_ns) for p in bag.folder.iterdir()}
    filter_recording(bag.folder, robot=panda, robot_meshes="none")
    after = {p: (hashlib.sha256(p.read_bytes()).hexdigest(), os.stat(p).st_mtime_ns) for p in bag.folder.iterdir()}
    assert after == before
    assert (tmp_path / "keep.mjca.mcap").is_file()


def test_default_output_path(tmp_path):
    assert default_output_path(tmp_path / "session.mcap") == tmp_path / "session.mjca.mcap"
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "metadata.yaml").write_text("x: 1\n")
    assert default_output_path(tmp_path / "bag") == tmp_path / "bag.mjca.mcap"
    assert default_output_path(tmp_path / "bag" / "metadata.yaml") == tmp_path / "bag.mjca.mcap"
    assert default_output_path(tmp_path / "capture.bin") == tmp_path / "capture.mjca.mcap"


def test_session_params_layers(tmp_path):
    params, control = session_params()
    assert params == mjca.PipelineParams() and control == mjca.ControlParams()
    tables = tmp_path / "tables.toml"
    tables.write_text("[pipeline]\nvoxel_size = 0.03\nrho = 0.25\n[control]\ncontrol_rate = 250\n")
    params, control = session_params(tables, {"voxel_size": 0.04, "alpha": None})
    assert params.voxel_size == 0.04 and params.rho == 0.25 and params.alpha == 6.0
    assert control.rho == 0.25 and control.control_rate == 250.0
    params, control = session_params(tables, {"rho": 0.2})
    assert params.rho == control.rho == 0.2
    flat = tmp_path / "flat.toml"
    flat.write_text("voxel_size = 0.05\nrho = 0.35\njoint_damping = 20.0\n")
    assert load_config(flat) == ({"voxel_size": 0.05, "rho": 0.35}, {"rho": 0.35, "joint_damping": 20.0})
    params, control = session_params(flat)
    assert params.voxel_size == 0.05 and control.joint_damping == 20.0 and control.rho == 0.35
    bad = tmp_path / "bad.toml"
    bad.write_text("voxel = 0.05\n")
    with pytest.raises(ValueError, match=r"bad\.toml.*voxel"):
        session_params(bad)
    bad.write_text("[pipeline]\nvoxel_size = 0.05\n[extra]\na = 1\n")
    with pytest.raises(ValueError, match=r"bad\.toml.*extra"):
        session_params(bad)
    with pytest.raises(ValueError, match="voxel_size"):
        session_params(None, {"voxel_size": -1.0})


def test_frames_of_the_wrong_size_are_skipped_and_none_left_is_bad_input(tmp_path, panda, bag):
    small = write_demo_bag(tmp_path / "small", panda, 2)
    i = bag.intrinsics
    (tmp_path / "k.toml").write_text(f"width = 320\nheight = 240\nfx = {i.fx}\nfy = {i.fy}\ncx = 160\ncy = 120\n")
    session = FilterSession(small.folder, tmp_path / "o.mcap", robot=panda, robot_meshes="none",
                            intrinsics=tmp_path / "k.toml")
    with pytest.raises(RecordingError, match=r"no frame could be processed of 2 read \(skipped: size_mismatch 2; "
                                             r"first size_mismatch at .*frame 0 is 512x424.*320x240"):
        session.run()
    # nothing was written before the error: no output (an empty one would hide an earlier file)
    assert not (tmp_path / "o.mcap").exists() and not list(tmp_path.glob(".o.mcap.partial-*"))
    assert session.summary.complete is False and session.summary.frames == 0


# ----------------------------------------------------------------------------- the simulator's recordings


@pytest.fixture(scope="module")
def simulated(tmp_path_factory, panda):
    from mjca.sim.loop import simulate
    from mjca.sim.scenario import Scenario

    scenario = Scenario.from_dict({
        "name": "tiny", "duration": 0.15, "seed": 1,
        "camera": {"position": [1.8, 0.0, 0.9], "look_at": [0.4, 0.0, 0.4], "noise": "none"},
        "obstacles": [{"shape": "sphere", "radius": 0.05, "path": [[0.0, 0.45, 0.0, 0.9], [0.15, 0.45, 0.0, 0.85]]}],
    })
    folder = tmp_path_factory.mktemp("sim")
    simulate(scenario, folder / "sim.mcap", robot=panda)
    summary = filter_recording(folder / "sim.mcap", robot=panda, robot_meshes="none")
    return folder / "sim.mcap", summary


def test_a_simulator_recording_is_filtered_like_a_capture(simulated):
    recording, summary = simulated
    source, out = read_all(recording), read_all(summary.output)
    assert summary.frames >= 3 and summary.complete
    # the loop's own results, computed on the frames it recorded, are reproduced
    loop = {m[0]: m[6]["min_distance_m"] for m in source["/mjca/distance"]}
    for m in out["/mjca/distance"]:
        assert m[0] in loop
        assert m[6]["min_distance_m"] == pytest.approx(loop[m[0]], abs=1e-9)
    # ground truth copied through unchanged; the recording's own /mjca outputs are not
    for topic in ("/sim/clearance", "/sim/obstacles"):
        assert [(m[0], m[1], m[5]) for m in out[topic]] == [(m[0], m[1], m[5]) for m in source[topic]]
    assert len(out["/mjca/distance"]) == summary.frames
    figures = evaluate_file(summary.output)
    clearance = [m[6]["clearance_m"] for m in out["/sim/clearance"] if m[6]["clearance_m"] is not None]
    assert figures.min_clearance_m == pytest.approx(min(clearance), abs=1e-12)
    assert figures.collision is any(m[6]["collision"] for m in out["/sim/clearance"])
    assert figures.frames == summary.frames


def test_raw_input_frames_written_by_hand_still_decode(tmp_path, panda, bag):
    """A 32FC1 (m) depth topic gives the same distances as the 16UC1 (mm) one."""
    from session_fixtures import demo_messages
    from recording_fixtures import write_bag

    messages = demo_messages(panda, 3).messages
    converted = []
    for topic, t, msg in messages:
        if topic == DEPTH_TOPIC:
            depth = np.frombuffer(bytes(msg.data), "<u2").reshape(msg.height, msg.width).astype(np.float32) / 1000
            depth[depth == 0] = np.nan
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            msg = ros_image(stamp, CAMERA_FRAME, depth)
        converted.append((topic, t, msg))
    path = write_bag(tmp_path / "float", converted)
    summary = filter_recording(path, tmp_path / "o.mcap", robot=panda, robot_meshes="none")
    ref = filter_recording(bag.path, tmp_path / "ref.mcap", robot=panda, robot_meshes="none")
    got = [m[6]["min_distance_m"] for m in read_all(tmp_path / "o.mcap")["/mjca/distance"]]
    want = [m[6]["min_distance_m"] for m in read_all(tmp_path / "ref.mcap")["/mjca/distance"]][:3]
    assert summary.frames == 3 and ref.frames == 6
    assert got == pytest.approx(want, abs=2e-3)


def test_a_foxglove_recording_is_filtered_too(tmp_path, panda):
    from mjca.io import JOINT_STATE_SCHEMA
    from recording_fixtures import foxglove_scene, interpolate, write_foxglove

    scene, messages = foxglove_scene(json_schema=JOINT_STATE_SCHEMA)
    path = write_foxglove(tmp_path / "fox.mcap", messages)
    summary = filter_recording(path, robot=panda, robot_meshes="none")
    assert summary.output == str(tmp_path / "fox.mjca.mcap")
    images = [t for t in scene.image_stamps if t is not None]
    assert len(images) == 8 and summary.topics["depth"] == "/camera/depth"
    # the scene's random states go beyond the Panda's limits: a frame whose state (the scene's,
    # interpolated by hand) is more than 0.1 rad out is skipped
    lo, hi = panda.lower - 0.1, panda.upper + 0.1
    kept = [t for t in images if ((q := interpolate(scene, t)[0]) >= lo).all() and (q <= hi).all()]
    assert 0 < len(kept) < 8
    assert summary.frames == len(kept) and summary.frames_skipped == {"joint_limits": 8 - len(kept)}
    out = read_all(summary.output)
    written = [m for m in messages if m[0] == "/sim/obstacles"]
    assert [(m[0], m[1], json.loads(m[5])) for m in out["/sim/obstacles"]] == [
        (t, "sim.Obstacle", msg) for _, t, msg in written
    ]


def test_copied_messages_held_back_are_bounded(tmp_path, panda, bag, monkeypatch):
    """Where frames do not come (here all but the last are empty), copied messages do not pile
    up in memory: beyond PASSTHROUGH_WAITING the oldest are written at once, and all arrive."""
    import mjca.session as session_module

    monkeypatch.setattr(session_module, "PASSTHROUGH_WAITING", 2)
    empty = write_demo_bag(tmp_path / "empty", panda, 6,
                           depth_for=lambda i, render: np.zeros_like(render.depth) if i < 5 else render.depth)
    session = FilterSession(empty.folder, tmp_path / "o.mcap", robot=panda, robot_meshes="none")
    held = []
    hold = session._hold_passthrough

    def watch(message):
        hold(message)
        held.append(len(session._passthrough))

    session._frames = session.recording.frames(
        panda.joint_names, session.params.max_state_age, passthrough=session.passthrough_topics, on_passthrough=watch
    )
    summary = session.run()
    assert summary.frames == 1 and summary.passthrough == 6
    assert max(held) == 2
    with open(empty.path, "rb") as f:
        written = sorted(bytes(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/sim/note"]))
    copied = sorted(m[5] for m in read_all(tmp_path / "o.mcap")["/sim/note"])
    assert copied == written and len(written) == 6
