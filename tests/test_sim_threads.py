"""The simulator's threads: the frames made beside the control steps, the MCAP writer's chunks
compressed in a thread of its own. Held to: the serial loop's recording byte for byte, the
plain mcap writer's bytes, a valid file (complete = false) after an interrupt or an error, and
no thread left running."""

from __future__ import annotations

import dataclasses
import io
import math
import multiprocessing
import sys
import threading

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import mjca.sim.loop as loop_module
from mjca.io._writer_thread import BackgroundWriter
from mjca.sim.loop import simulate
from mjca.sim.noise import KinectV2Noise, NoiseTerms
from mjca.sim.scenario import Scenario

# the equivalence test's busy scene, shorter
from test_sim_speed_equivalence import BUSY

SHORT = {**BUSY, "duration": 0.2}


def _threads() -> set[str]:
    return {t.name for t in threading.enumerate() if t.name.startswith(("mjca-frames", "mjca-mcap-writer"))}


def _children() -> set[str]:
    return {p.name for p in multiprocessing.active_children()}


def _messages(writer, rng, deferred_none: bool):
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = [writer.register_channel(f"/t{k}", "json", schema) for k in range(3)]
    for i in range(400):  # chunks of 1 MB fill several times: compression and indexes on the way
        size = int(rng.integers(1, 40_000))
        data = rng.integers(0, 255, size, dtype=np.uint8).tobytes()
        channel = channels[i % 3]
        if i % 7 == 0:
            yield channel, i, (lambda d=data: d)  # deferred: made later
        elif i % 11 == 0 and deferred_none:
            yield channel, i, (lambda: None)  # deferred and then left out
        else:
            yield channel, i, data


def _write(background: bool, deferred_none: bool) -> bytes:
    out = io.BytesIO()
    writer = Writer(out, compression=CompressionType.ZSTD)
    if background:
        writer = BackgroundWriter(writer, batch_bytes=50_000, max_batches=3)
    writer.start(profile="", library="test")
    for channel, i, data in _messages(writer, np.random.default_rng(1), deferred_none):
        if not background:
            if callable(data):
                data = data()
            if data is None:
                continue
        writer.add_message(channel, 1000 + i, data, 1000 + i)
    writer.add_metadata("m", {"k": "v"})
    writer.finish()
    if background:
        writer.stop()
    return out.getvalue()


def test_background_writer_writes_the_plain_writers_bytes():
    before = _threads()
    assert _write(True, False) == _write(False, False)
    with_gaps = _write(True, True)
    assert with_gaps == _write(False, True)
    # the messages whose deferred data was None are not in the file
    reader = make_reader(io.BytesIO(with_gaps))
    kept = sum(1 for _ in reader.iter_messages())
    expected = sum(1 for i in range(400) if not (i % 7 != 0 and i % 11 == 0))
    assert kept == expected < 400
    assert _threads() == before


def test_background_writer_raises_the_threads_error_and_stops():
    writer = BackgroundWriter(Writer(io.BytesIO()))
    writer.start()
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channel = writer.register_channel("/t", "json", schema)

    def broken():
        raise OSError("disk gone")

    writer.add_message(channel, 1, broken, 1)
    with pytest.raises(RuntimeError, match="disk gone"):
        writer.drain()
    with pytest.raises(RuntimeError, match="disk gone"):  # every later call says so too
        writer.finish()
    writer.stop()
    writer.stop()  # twice: nothing
    assert not writer._thread.is_alive()


def test_noise_terms_of_a_frame_are_those_of_the_whole_image():
    rng = np.random.default_rng(4)
    noise = KinectV2Noise.heavy(2.0)
    shape = (40, 50)
    depth0 = rng.uniform(0.5, 4.0, shape).astype(np.float32)
    cos0 = rng.random(shape).astype(np.float32)
    depth0[0, :5] = 0.0  # misses
    terms = NoiseTerms(noise, depth0, cos0)
    for _ in range(3):
        changed = np.sort(rng.choice(depth0.size, int(rng.integers(0, 900)), replace=False))
        depth, cos = depth0.copy(), cos0.copy()
        depth.reshape(-1)[changed] = rng.uniform(0.3, 2.0, changed.size)
        cos.reshape(-1)[changed] = rng.random(changed.size)
        theta, z15 = terms.of(depth, cos, changed)
        whole_theta, whole_z15 = noise.transcendentals(depth, cos)
        np.testing.assert_array_equal(theta, whole_theta)
        np.testing.assert_array_equal(z15, whole_z15)


def test_overlapped_simulation_records_the_serial_loops_bytes(tmp_path, panda):
    scenario = Scenario.from_dict(SHORT)
    before, interval = _threads(), sys.getswitchinterval()
    a, b = tmp_path / "overlap.mcap", tmp_path / "serial.mcap"
    sa = simulate(scenario, a, robot=panda, process=False)
    sb = simulate(scenario, b, robot=panda, overlap=False)
    assert (sa.frames, sa.steps) == (sb.frames, sb.steps) == (7, 101)
    assert a.read_bytes() == b.read_bytes()
    assert _threads() == before
    assert sys.getswitchinterval() == interval  # restored


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        counts: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        f.seek(0)
        metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return counts, metadata["mjca"]


@pytest.mark.parametrize("process", [False, True], ids=["thread", "process"])
def test_an_interrupt_closes_the_steps_done_into_a_valid_file(tmp_path, panda, process):
    scenario = Scenario.from_dict(SHORT)
    before, children = _threads(), _children()
    out = tmp_path / "cut.mcap"

    def progress(fraction):
        if fraction >= 0.5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(scenario, out, robot=panda, progress=progress, process=process)
    assert _children() == children  # the frames process ended
    counts, metadata = _read(out)
    assert metadata["complete"] == "false"
    # every frame taken is in the file: its image, its camera info, its pipeline output
    assert 2 <= counts["/kinect2/sd/image_depth"] == counts["/kinect2/sd/camera_info"] == counts["/mjca/distance"] < 7
    assert counts["/joint_states"] == counts["/sim/clearance"] == int(metadata["commands"]) < 101
    assert _threads() == before


def test_an_error_in_the_frames_thread_reaches_the_caller(tmp_path, panda, monkeypatch):
    scenario = Scenario.from_dict(SHORT)
    before = _threads()
    render = loop_module.ClosedLoop.render
    calls = []

    def failing(self, q, t):
        calls.append(threading.current_thread().name)
        if len(calls) == 3:
            raise ValueError("renderer broke")
        return render(self, q, t)

    monkeypatch.setattr(loop_module.ClosedLoop, "render", failing)
    out = tmp_path / "broken.mcap"
    with pytest.raises(ValueError, match="renderer broke"):
        simulate(scenario, out, robot=panda, process=False)
    assert calls[0].startswith("mjca-frames")  # made in the frames' thread
    counts, metadata = _read(out)
    assert metadata["complete"] == "false"
    # the error surfaces at the broken frame's arrival, after the next frame was taken: the
    # three frames made are in the file (the last with no state), the broken one's image not
    assert counts["/kinect2/sd/camera_info"] == 4
    assert counts["/kinect2/sd/image_depth"] == counts["/mjca/distance"] == 3
    assert _threads() == before


def test_an_error_in_the_frames_process_reaches_the_caller():
    from mjca.sim._frames import ProcessFrames

    children = _children()
    broken = dataclasses.replace(Scenario.from_dict(SHORT), robot="no_such_robot")
    with ProcessFrames(broken) as frames:
        first, second = frames.submit(np.zeros(7), 0.0, 1.0), frames.submit(np.zeros(7), 0.1, 1.1)
        for future in (first, second):  # the child's own error, for each frame
            with pytest.raises(Exception, match="no_such_robot"):
                future.result(timeout=120)
    assert _children() == children
    with pytest.raises(RuntimeError, match="closed"):
        frames.submit(np.zeros(7), 0.2, 1.2)


def test_the_frames_process_answers_in_order_with_a_frame_failing_between(panda):
    """After ``wait_ready`` (the child's set-up done), a frame that fails (q of the wrong
    length) is answered with its error, in its turn, and the frames around it are the thread
    path's own (the child's pipeline on one thread, the thread path's on its default)."""
    from mjca.sim._frames import ProcessFrames, ThreadFrames
    from mjca.sim.loop import ClosedLoop

    scenario = Scenario.from_dict(SHORT)
    q = panda.home
    with ProcessFrames(scenario) as frames:
        frames.wait_ready()
        futures = [frames.submit(q, 0.0, 1.0), frames.submit(np.zeros(3), 0.1, 1.1), frames.submit(q, 0.2, 1.2)]
        with pytest.raises(ValueError):
            futures[1].result(timeout=120)
        answers = [futures[0].result(timeout=120), futures[2].result(timeout=120)]
    loop = ClosedLoop(scenario)
    with ThreadFrames(loop, overlap=False) as here:
        expected = [here.submit(q, 0.0, 1.0).result(), here.submit(q, 0.2, 1.2).result()]
    for (image, result), (image_here, result_here) in zip(answers, expected):
        assert image == image_here
        assert np.array_equal(result.obstacles, result_here.obstacles)
        assert result.distance.distance == result_here.distance.distance or (
            math.isinf(result.distance.distance) and math.isinf(result_here.distance.distance))


def test_frames_process_is_started_where_simulate_would_start_one():
    from mjca.sim._frames import PROCESS_MIN_DURATION_S, frames_process

    scenario = Scenario.from_dict({**BUSY, "duration": PROCESS_MIN_DURATION_S})
    short = Scenario.from_dict({**BUSY, "duration": 0.5 * PROCESS_MIN_DURATION_S})
    assert frames_process(short) is None  # shorter than the child's start is worth
    assert frames_process(scenario, process=False) is None
    assert frames_process(scenario, process=True, oracle=True) is None
    assert frames_process(scenario, process=True, reference=True) is None
    assert frames_process(scenario, process=True, overlap=False) is None
    children = _children()
    child = frames_process(scenario, process=True)
    try:
        assert child is not None and child.scenario is scenario
        assert _children() - children  # a new child process runs
    finally:
        child.close()
    assert _children() == children


def test_simulate_takes_a_frames_process_started_before_and_refuses_another_scenarios(tmp_path, panda):
    from mjca.sim._frames import frames_process
    from mjca.sim.loop import simulate

    scenario = Scenario.from_dict(SHORT)
    children = _children()
    early = simulate(scenario, tmp_path / "early.mcap", robot=panda, frames=frames_process(scenario, process=True))
    assert _children() == children  # closed by simulate
    here = simulate(scenario, tmp_path / "here.mcap", robot=panda, process=False)
    assert (early.frames, early.steps) == (here.frames, here.steps)
    assert early.min_clearance_m == here.min_clearance_m
    other = Scenario.from_dict(SHORT)  # equal, yet another object: its child may not be this one's
    child = frames_process(other, process=True)
    with pytest.raises(ValueError, match="frames"):
        simulate(scenario, tmp_path / "other.mcap", robot=panda, frames=child)
    assert _children() == children  # closed all the same
    assert not (tmp_path / "other.mcap").exists()
