"""mjca.evaluate / mjca.plot reading sessions: figures that apply, time in state within the file's
duration, and truncated files (salvaged where something is readable, a clear error where not)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mjca_cli.main import main

from mjca.evaluate import _time_in_state, evaluate_file, iter_frames
from mjca.plot import SessionSeries
from test_cli import TINY  # the short hold scenario (0.3 s, a sphere beside the hand)

T0 = 10_000_000_000  # ns: the hand-built files start at 10 s of log time
MS = 1_000_000


def write_session(path: Path, messages, chunk_size: int = 1024 * 1024) -> Path:
    """An mjca-like MCAP: ``messages`` = [(topic, log time ns, JSON dict)] in write order, then
    the metadata record ``mjca``. ``chunk_size=1`` puts every record in a chunk of its own."""
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start()
        channels: dict[str, int] = {}
        for topic, ns, message in messages:
            if topic not in channels:
                schema = writer.register_schema(topic, "jsonschema", b"{}")
                channels[topic] = writer.register_channel(topic, "json", schema)
            writer.add_message(channels[topic], ns, json.dumps(message).encode(), ns)
        writer.add_metadata("mjca", {"complete": "true", "robot": "panda"})
        writer.finish()
    return path


def frame(ms: int, state: str, d: float):
    return ("/mjca/distance", T0 + ms * MS, {"min_distance_m": d, "state": state, "segment_frames": ["a", "b"]})


def truth(ms: int, state: str, clearance: float, ee_error: float, task: str = "hold"):
    return ("/sim/clearance", T0 + ms * MS, {"clearance_m": clearance, "collision": False,
                                             "static_clearance_m": 0.1, "ee_error_m": ee_error,
                                             "task": task, "state": state})


# A hold task: the obstacle comes (avoid) and goes (return); the file ends at 350 ms, still in
# return. Frames at 0, 100, 200, 300 ms; ground truth also at 350 ms.
NEVER_RETURNED = [
    frame(0, "task", 0.50), truth(0, "task", 0.45, 0.000),
    frame(100, "avoid", 0.25), truth(100, "avoid", 0.22, 0.010),
    frame(200, "avoid", 0.20), truth(200, "avoid", 0.18, 0.030),
    frame(300, "return", 0.28), truth(300, "return", 0.26, 0.020),
    truth(350, "return", 0.30, 0.015),
]


def test_hold_session_that_never_returned_has_no_return_error(tmp_path):
    f = evaluate_file(write_session(tmp_path / "s.mcap", NEVER_RETURNED))
    assert f.return_error_m is None  # it ended in "return": the 15 mm of the last step is no return error
    assert f.max_tracking_error_m is None  # a hold task has no tracking error
    assert f.complete is True and f.robot == "panda" and f.frames == 4
    assert f.avoid_entries == 1
    assert f.min_clearance_m == 0.18 and f.min_clearance_time_s == pytest.approx(0.2, abs=1e-9)
    assert f.min_distance_m == 0.20 and f.min_distance_time_s == pytest.approx(0.2, abs=1e-9)


def test_hold_session_back_in_task_reports_the_last_error(tmp_path):
    back = NEVER_RETURNED + [frame(400, "task", 0.40), truth(400, "task", 0.35, 0.004)]
    f = evaluate_file(write_session(tmp_path / "s.mcap", back))
    assert f.return_error_m == 0.004


def test_tracking_error_counts_only_task_steps(tmp_path):
    steps = [
        frame(0, "task", 0.5), truth(0, "task", 0.45, 0.002, "line"),
        frame(100, "avoid", 0.2), truth(100, "avoid", 0.18, 0.050, "line"),
        frame(200, "return", 0.3), truth(200, "return", 0.25, 0.030, "line"),
        frame(300, "task", 0.5), truth(300, "task", 0.45, 0.001, "line"),
    ]
    f = evaluate_file(write_session(tmp_path / "s.mcap", steps))
    assert f.max_tracking_error_m == 0.002  # the 50 and 30 mm were in avoid and return
    assert f.return_error_m is None
    assert f.resume_error_max_m == 0.001  # the step at 300 ms: back in task after the pause


def test_resume_error_is_the_largest_error_at_a_resume(tmp_path):
    steps = [  # the start (return -> task) is no resume; two pauses resume with 0.7 and 0.9 mm
        truth(0, "return", 0.5, 0.020), truth(10, "task", 0.5, 0.0005), truth(20, "task", 0.5, 0.0001),
        frame(20, "avoid", 0.2), truth(30, "avoid", 0.2, 0.040), truth(40, "return", 0.4, 0.010),
        truth(50, "task", 0.4, 0.0007), truth(60, "task", 0.4, 0.0002), truth(70, "stopped", 0.4, 0.0003),
        truth(80, "return", 0.4, 0.002), truth(90, "task", 0.4, 0.0009), truth(100, "task", 0.4, 0.003),
    ]
    f = evaluate_file(write_session(tmp_path / "s.mcap", steps))
    assert f.resume_error_max_m == 0.0009
    assert f.return_error_m == 0.003  # its meaning kept: the hold task's error at the last step
    f = evaluate_file(write_session(tmp_path / "n.mcap", NEVER_RETURNED))
    assert f.resume_error_max_m is None


def test_time_in_state_adds_up_to_the_duration(tmp_path):
    f = evaluate_file(write_session(tmp_path / "s.mcap", NEVER_RETURNED))
    # first message 0 ms, last 350 ms; the last frame (300 ms, return) lasts until 350 ms
    assert f.duration_s == pytest.approx(0.35, abs=1e-9)
    assert f.time_in_state_s == pytest.approx({"task": 0.1, "avoid": 0.2, "return": 0.05}, abs=1e-9)
    assert sum(f.time_in_state_s.values()) == pytest.approx(f.duration_s, abs=1e-9)
    # ending on a frame: the last frame's state gets no time past the end of the file
    back = NEVER_RETURNED + [frame(400, "task", 0.40), truth(400, "task", 0.35, 0.004)]
    f = evaluate_file(write_session(tmp_path / "b.mcap", back))
    assert f.duration_s == pytest.approx(0.4, abs=1e-9)
    assert f.time_in_state_s == pytest.approx({"task": 0.1, "avoid": 0.2, "return": 0.1}, abs=1e-9)


def test_time_in_state_hand_worked():
    times = [1.0, 1.1, 1.3, 1.6]
    states = ["task", None, "avoid", "task"]
    # task 1.0-1.1 and 1.6-2.0; None 1.1-1.3 is not counted; avoid 1.3-1.6
    assert _time_in_state(times, states, end=2.0) == pytest.approx({"task": 0.5, "avoid": 0.3}, abs=1e-12)
    assert _time_in_state(times, states) == pytest.approx({"task": 0.1, "avoid": 0.3}, abs=1e-12)
    assert _time_in_state([], [], end=2.0) == {}


def cut(path: Path, out: Path, size: int) -> Path:
    out.write_bytes(path.read_bytes()[:size])
    return out


def message_chunk_offset(path: Path, topic_message_ns: int, topic: str) -> int:
    """The file offset of the chunk holding ``topic``'s message at ``topic_message_ns`` (one
    message per chunk: ``write_session(..., chunk_size=1)``)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    channel = next(c.id for c in summary.channels.values() if c.topic == topic)
    hits = [c.chunk_start_offset for c in summary.chunk_indexes
            if channel in c.message_index_offsets and c.message_start_time == topic_message_ns]
    assert len(hits) == 1
    return hits[0]


def test_truncated_hand_built_file_is_evaluated_on_its_readable_part(tmp_path):
    whole = write_session(tmp_path / "whole.mcap", NEVER_RETURNED, chunk_size=1)
    # cut 5 bytes into the chunk of the frame at 300 ms: frames 0, 100, 200 ms and their truth remain
    offset = message_chunk_offset(whole, T0 + 300 * MS, "/mjca/distance")
    part = cut(whole, tmp_path / "part.mcap", offset + 5)
    f = evaluate_file(part)
    assert f.complete is False and f.robot is None  # the metadata, written last, is lost
    assert f.frames == 3 and f.duration_s == pytest.approx(0.2, abs=1e-9)
    assert f.time_in_state_s == pytest.approx({"task": 0.1, "avoid": 0.1}, abs=1e-9)
    assert f.min_distance_m == 0.20 and f.min_clearance_m == 0.18 and f.avoid_entries == 1
    assert f.return_error_m is None  # it ends in avoid
    assert [r.state for r in iter_frames(part)] == ["task", "avoid", "avoid"]
    series = SessionSeries(part)
    assert series.truncated and list(series.distance) == [0.50, 0.25, 0.20]
    assert not SessionSeries(whole).truncated


def test_truncated_file_without_readable_message_says_so(tmp_path):
    whole = write_session(tmp_path / "whole.mcap", NEVER_RETURNED, chunk_size=1)
    offset = message_chunk_offset(whole, T0, "/mjca/distance")  # the first message's chunk
    part = cut(whole, tmp_path / "part.mcap", offset + 5)
    for read in (evaluate_file, SessionSeries, lambda p: list(iter_frames(p))):
        with pytest.raises(ValueError, match="truncated") as error:
            read(part)
        assert str(part) in str(error.value) and "no readable message" in str(error.value)


def test_truncated_file_without_frames_says_so(tmp_path):
    whole = write_session(tmp_path / "whole.mcap", [truth(0, "task", 0.4, 0.0)] + NEVER_RETURNED, chunk_size=1)
    offset = message_chunk_offset(whole, T0, "/mjca/distance")  # only the first truth is before it
    part = cut(whole, tmp_path / "part.mcap", offset + 5)
    for read in (evaluate_file, SessionSeries, lambda p: list(iter_frames(p))):
        with pytest.raises(ValueError, match="truncated") as error:
            read(part)
        message = str(error.value)
        assert str(part) in message and "(1 message," in message and "/mjca/distance" in message
        assert f"mjca info {part}" in message


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from mjca.sim.loop import simulate
    from mjca.sim.scenario import load_scenario

    folder = tmp_path_factory.mktemp("tiny")
    (folder / "tiny.toml").write_text(TINY)
    out = folder / "tiny.mcap"
    simulate(load_scenario(folder / "tiny.toml"), out)
    return out


def one_line_error(result, *words):
    assert result.exit_code == 2, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1, result.stderr
    for word in words:
        assert word in errors[0], errors[0]


def test_simulated_hold_that_ends_in_avoid_has_no_return_error(tiny_run):
    with open(tiny_run, "rb") as f:
        last = list(make_reader(f).iter_messages(topics=["/sim/clearance"]))[-1][2]
    assert json.loads(last.data)["state"] == "avoid"  # the sphere stays beside the hand
    f = evaluate_file(tiny_run)
    assert f.return_error_m is None and f.avoid_entries == 1
    assert sum(f.time_in_state_s.values()) <= f.duration_s + 1e-9


def test_mjca_output_cut_in_half(tiny_run, tmp_path):
    # mjca's output is zstd-chunked and its first chunk (the depth images) is more than half of
    # this file: cut in half, nothing is readable
    half = cut(tiny_run, tmp_path / "half.mcap", tiny_run.stat().st_size // 2)
    with pytest.raises(ValueError, match="truncated") as error:
        evaluate_file(half)
    assert str(half) in str(error.value) and "no readable message" in str(error.value)
    for command in ("evaluate", "replay"):
        result = CliRunner().invoke(main, [command, str(half)])
        one_line_error(result, str(half), "truncated", "no readable message")


def test_mjca_output_cut_after_three_chunks(tiny_run, tmp_path):
    with open(tiny_run, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4
    part = cut(tiny_run, tmp_path / "part.mcap", chunks[3].chunk_start_offset + 100)
    whole = evaluate_file(tiny_run)
    f = evaluate_file(part)
    assert f.complete is False and f.robot is None
    # the readable messages are those of chunks 0-2: their time range is in the chunk index
    assert f.duration_s == pytest.approx((chunks[2].message_end_time - chunks[0].message_start_time) * 1e-9, abs=1e-9)
    with open(tiny_run, "rb") as fh:
        stamps = [m.log_time for _s, _c, m in make_reader(fh).iter_messages(topics=["/mjca/distance"])]
    assert sum(t < chunks[3].message_start_time for t in stamps) <= f.frames
    assert f.frames <= sum(t <= chunks[2].message_end_time for t in stamps) < whole.frames
    assert sum(f.time_in_state_s.values()) <= f.duration_s + 1e-9
    assert len(list(iter_frames(part))) == f.frames == len(SessionSeries(part).t)
    assert f.truncated and not whole.truncated
    result = CliRunner().invoke(main, ["evaluate", str(part), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["frames"] == f.frames and json.loads(result.stdout)["truncated"] is True
    result = CliRunner().invoke(main, ["evaluate", str(part)])
    assert result.exit_code == 0 and "truncated or damaged: the figures are from its readable part" in result.stderr
    result = CliRunner().invoke(main, ["replay", str(part)])
    assert result.exit_code == 0 and len(result.stdout.splitlines()) == 1 + f.frames  # a header, then the frames
    assert f"warning: {part}: truncated or damaged: these are the frames of its readable part" in result.stderr
    result = CliRunner().invoke(main, ["replay", str(part), "--plot", "-o", str(tmp_path / "figs")])
    assert result.exit_code == 0 and (tmp_path / "figs" / "distance.png").is_file(), result.output
    assert f"warning: {part}: truncated or damaged: the figures are of its readable part" in result.stderr
    whole_replay = CliRunner().invoke(main, ["replay", str(tiny_run)])
    assert whole_replay.exit_code == 0 and "warning" not in whole_replay.stderr


def test_metadata_rho_falls_back_in_order():
    from mjca.evaluate import metadata_rho

    assert metadata_rho({"rho": "0.25", "pipeline.rho": "0.4"}) == 0.25
    assert metadata_rho({"pipeline.rho": "0.4"}) == 0.4
    assert metadata_rho({"rho": "nan", "pipeline.rho": "0.4"}) == 0.4  # not a usable distance
    assert metadata_rho({"rho": "-1"}) == 0.30 and metadata_rho({}) == 0.30
    assert metadata_rho({"rho": "abc"}, default=0.5) == 0.5
