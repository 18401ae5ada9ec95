"""The closed loop: a short scenario in CI, replay equality, and the paper's experiments."""

import json

import numpy as np
import pytest

from mjca.evaluate import evaluate_file, read_json_topic, read_metadata
from mjca.session import filter_recording
from mjca.sim.loop import SIM_TOPICS, simulate
from mjca.sim.scenario import Scenario, bundled_scenarios, load_scenario

SHORT = {
    "name": "short",
    "duration": 1.2,
    "seed": 7,
    "robot": {"config": "panda", "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]},
    "camera": {"position": [1.8, 0.0, 0.9], "look_at": [0.4, 0.0, 0.4], "noise": "kinect_v2"},
    "task": {"type": "hold"},
    "obstacles": [
        {"shape": "sphere", "radius": 0.05, "path": [[0.0, 0.46, 0.6, 0.45], [0.8, 0.46, 0.2, 0.45]]},
    ],
}


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "short.mcap"
    summary = simulate(Scenario.from_dict(SHORT), out)
    return out, summary


def test_short_scenario_records_inputs_outputs_and_truth(short_run):
    out, summary = short_run
    assert summary.frames == 37 and summary.steps == 601  # 30 Hz frames on 500 Hz ticks, 1.2 s
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        summary_record = make_reader(f).get_summary()
    topics = {c.topic: summary_record.schemas[c.schema_id].name for c in summary_record.channels.values()}
    assert topics[SIM_TOPICS["depth"]] == "sensor_msgs/msg/Image"
    assert topics[SIM_TOPICS["camera_info"]] == "sensor_msgs/msg/CameraInfo"
    assert topics[SIM_TOPICS["joints"]] == "sensor_msgs/msg/JointState"
    assert topics[SIM_TOPICS["tf_static"]] == "tf2_msgs/msg/TFMessage"
    assert topics[SIM_TOPICS["obstacles"]] == "foxglove.SceneUpdate"
    assert topics["/mjca/obstacles"] == "foxglove.PointCloud"
    _, truth = read_json_topic(out, SIM_TOPICS["clearance"])
    assert len(truth) == summary.steps
    # the sphere comes within rho of the hand once: one approach costs one entry into
    # avoidance (SPEC 7: no chatter of returns and pushes)
    figures = evaluate_file(out)
    states = [m["state"] for m in truth]
    assert "avoid" in states and figures.collision is False
    assert figures.avoid_entries == 1 == sum(a != "avoid" and b == "avoid" for a, b in zip(states, states[1:]))
    assert figures.min_clearance_m == pytest.approx(summary.min_clearance_m)
    assert read_metadata(out)["complete"] == "true"


def test_filter_on_the_recording_reproduces_the_loops_forces(short_run, tmp_path):
    """At the loop's own latency (its camera delay on the 500 Hz grid) mjca filter gives each
    frame to the controller at the step the loop did, on the loop's grid of steps."""
    out, summary = short_run
    filtered = tmp_path / "short.mjca.mcap"
    scenario = Scenario.from_dict(SHORT)
    latency = round(scenario.camera.delay / 0.002) * 0.002  # the loop's delay, in whole ticks
    result = filter_recording(out, filtered, robot_meshes="none", latency=latency)
    assert result.frames == summary.frames
    t_loop_cmd, _ = read_json_topic(out, "/mjca/joint_command")
    t_filt_cmd, _ = read_json_topic(filtered, "/mjca/joint_command")
    assert len(t_filt_cmd) > summary.frames
    during = t_filt_cmd[t_filt_cmd <= t_loop_cmd[-1] + 1e-9]  # the filter also gives the last frames their step
    assert len(t_filt_cmd) - len(during) <= 2 * 17
    assert set(np.round(during * 1e9).astype(np.int64)) <= set(np.round(t_loop_cmd * 1e9).astype(np.int64))
    t_loop, loop = read_json_topic(out, "/mjca/joint_forces")
    t_filt, filt = read_json_topic(filtered, "/mjca/joint_forces")
    np.testing.assert_array_equal(t_loop, t_filt)
    forces = lambda msgs: np.array([[[f["x"], f["y"], f["z"]] for f in m["forces"]] for m in msgs])  # noqa: E731
    assert np.abs(forces(loop)).max() > 1.0  # something to compare
    np.testing.assert_allclose(forces(filt), forces(loop), rtol=0, atol=1e-9)
    # the ground truth is copied through unchanged
    _, truth_in = read_json_topic(out, SIM_TOPICS["clearance"])
    _, truth_out = read_json_topic(filtered, SIM_TOPICS["clearance"])
    assert truth_in == truth_out
    # the simulation's chunks are LZ4 (less CPU in the loop), the filter's output zstd; both read
    from mcap.reader import make_reader

    def compressions(path):
        with open(path, "rb") as f:
            return {c.compression for c in make_reader(f).get_summary().chunk_indexes}

    assert compressions(out) == {"lz4"} and compressions(filtered) == {"zstd"}


def test_bundled_scenarios_parse():
    names = bundled_scenarios()
    assert {"exp1", "exp2", "squeeze", "elbow", "fast", "noisy"} <= set(names)
    for name in names:
        scenario = load_scenario(name)
        assert scenario.duration > 0 and scenario.obstacles


@pytest.mark.parametrize(
    "table, match",
    [
        ({"obstacles": [{"shape": "cone", "path": [[0, 0, 0, 0]]}]}, "shape"),
        ({"obstacles": [{"shape": "sphere", "path": [[0, 0, 0, 0]]}]}, "radius"),
        ({"obstacles": [{"shape": "sphere", "radius": 0.1, "path": [[1, 0, 0, 0], [0, 0, 0, 0]]}]}, "increase"),
        ({"task": {"type": "circle"}}, "task.type"),
        ({"camera": {"position": [1, 0], "look_at": [0, 0, 0]}}, "camera.position"),
        ({"duration": -1.0}, "duration"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_scenarios(table, match):
    raw = json.loads(json.dumps(SHORT))
    raw.update(table)
    with pytest.raises(ValueError, match=match):
        Scenario.from_dict(raw)


def _simulate_and_evaluate(name: str, settings: str, out: str):
    """One paper experiment in closed loop, then evaluated (run in a worker process)."""
    from importlib.resources import as_file, files

    from mjca.sim.scenario import with_parameters

    scenario = load_scenario(name)
    if settings == "paper":
        with as_file(files("mjca.data.params") / "paper.toml") as config:
            scenario = with_parameters(scenario, config)
        assert scenario.pipeline.occlusion == "none" and scenario.pipeline.self_filter == "capsules"
    simulate(scenario, out)
    return evaluate_file(out)


EXPERIMENTS = [(name, settings) for name in ("exp1", "exp2") for settings in ("defaults", "paper")]


@pytest.fixture(scope="module")
def experiments(tmp_path_factory):
    """The four closed-loop runs started at once on a process pool (one worker a core, at most
    four): each is single-threaded for the most part, and together they were a third of the
    suite's time run one after another. Each test waits for its own."""
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    folder = tmp_path_factory.mktemp("experiments")
    workers = max(1, min(len(EXPERIMENTS), os.cpu_count() or 1))
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    futures = {(name, settings): pool.submit(_simulate_and_evaluate, name, settings, str(folder / f"{name}-{settings}.mcap"))
               for name, settings in EXPERIMENTS}
    yield futures
    pool.shutdown(cancel_futures=True)


@pytest.mark.slow
@pytest.mark.parametrize("name, settings", EXPERIMENTS, ids=[f"{n}-{s}" for n, s in EXPERIMENTS])
def test_paper_experiments_meet_their_goals(name, settings, experiments):
    """SPEC 8: both hard (a still robot would be hit); clearance >= 0.15 m, no collision;
    exp1 return error <= 1.6 mm, exp2 tracking error <= 2.6 mm, one entry per approach. With
    mjca's defaults and with data/params/paper.toml (the paper's method, SPEC 1-7)."""
    f = experiments[name, settings].result()
    assert f.static_clearance_m <= 0
    assert f.collision is False
    assert f.min_clearance_m >= 0.15
    if name == "exp1":
        assert f.return_error_m <= 0.0016
        assert f.avoid_entries == 2  # two hands, one entry each
    else:
        assert f.max_tracking_error_m <= 0.0026
        assert f.avoid_entries == 1


def test_a_frames_state_is_that_of_the_first_step_that_uses_it(short_run):
    """/mjca/distance.state in the loop: the step at the frame's arrival (one camera delay on),
    not the step before the frame was taken; a frame that never arrived has none."""
    out, _ = short_run
    t_frames, frames = read_json_topic(out, "/mjca/distance")
    t_cmd, commands = read_json_topic(out, "/mjca/joint_command")
    state_at = {int(round(t * 1e9)): c["state"] for t, c in zip(t_cmd, commands)}
    delay_ns = round(Scenario.from_dict(SHORT).camera.delay / 0.002) * 2_000_000
    arrived = [int(round(t * 1e9)) + delay_ns in state_at for t in t_frames]
    assert sum(arrived) >= len(frames) - 1 and not all(arrived[-1:])  # the last one came too late
    want = [state_at.get(int(round(t * 1e9)) + delay_ns) for t in t_frames]
    assert [f["state"] for f in frames] == want
    # the state changes at the arrival: the frame that sent the arm into avoid says so itself
    first_avoid = want.index("avoid")
    # (below rho as seen, or as predicted over the reaction time: approach_prediction)
    seen = min(frames[first_avoid]["min_distance_m"], frames[first_avoid]["predicted_distance_m"])
    assert want[first_avoid - 1] != "avoid" and seen < 0.30
