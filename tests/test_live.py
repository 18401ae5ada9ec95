"""--live: a session served to Foxglove as it runs, checked with a client of our own.

The client (``watch``) speaks the Foxglove WebSocket protocol with the ``websockets`` package:
it reads ``serverInfo`` and ``advertise``, sends one ``subscribe``, and decodes the binary
message data (opcode 0x01, subscription id u32 LE, log time u64 LE ns, payload) until the
server closes. What it receives is checked against the output file, read with ``mcap``'s own
reader: the same channels, schemas and encodings, and at each log time the same message.
Every wait is bounded; every process started is ended.

foxglove-sdk 0.30.3 can refuse a subscription sent right after a channel's advertisement
("Unknown channel ID: N" in a status message, about one time in four when 14 channels are
made while a client is connected): the client then subscribes again (at most 50 times).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from mcap.reader import make_reader

import mjca
from mjca.errors import InputError
from mjca.io import SessionWriter
from mjca.io.live import LiveServer, Pacer, parse_address, replay_live
from mjca.io.schemas import TOPICS
from mjca.sim.demo import demo_frame
from mjca_cli.main import main
from test_cli import TINY as CLI_TINY

# foxglove-sdk 0.30 speaks "foxglove.sdk.v1", the protocol first named "foxglove.websocket.v1"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MJCA = str(Path(sys.executable).with_name("mjca"))
WANTED = (TOPICS["obstacles"], TOPICS["distance"])
LOG: list = []  # what the client sent, and the server's other ops (for a failure's message)
TINY = CLI_TINY.replace("duration = 0.3", "duration = 0.2")  # test_cli's scenario, cut to 0.2 s


# ----------------------------------------------------------------------------- the client


async def _watch(url: str, topics, *, wait_s: float, until_s: float, connect_s: float = 0.0):
    """Connect to ``url``, subscribe to ``topics`` once all of them are advertised (None: to
    every channel as it is advertised), and collect until the server closes.

    Returns (serverInfo, {channel id: advertised channel}, [(topic, log time, payload)]).
    """
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    loop = asyncio.get_running_loop()
    channels: dict[int, dict] = {}
    received: list[tuple[str, int, bytes]] = []
    subscribed: dict[int, str] = {}  # subscription id -> topic
    by_id: dict[str, int] = {}  # topic -> channel id
    retries = 50
    info = None
    for attempt in range(int(connect_s / 0.1) + 1):  # a server starting in this process: retry
        try:
            ws = await connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=10)
            break
        except OSError:
            if attempt * 0.1 >= connect_s:
                raise
            await asyncio.sleep(0.1)
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        deadline = loop.time() + wait_s
        try:
            while True:
                timeout = (deadline if not subscribed else loop.time() + until_s) - loop.time()
                message = await asyncio.wait_for(ws.recv(), max(timeout, 0.01))
                if isinstance(message, str):
                    op = json.loads(message)
                    if op["op"] == "serverInfo":
                        info = op
                    elif op["op"] == "advertise":
                        channels.update({c["id"]: c for c in op["channels"]})
                    elif op["op"] == "status":
                        LOG.append(op)
                        refused = re.fullmatch(r"Unknown channel ID: (\d+)", op.get("message", ""))
                        again = [{"id": k, "channelId": by_id[t]} for k, t in subscribed.items()
                                 if refused and by_id.get(t) == int(refused.group(1))]
                        if again and retries > 0:  # see the module's docstring: subscribe again
                            retries -= 1
                            await asyncio.sleep(0.02)
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": again}))
                    by_id = {c["topic"]: c["id"] for c in channels.values()}
                    by_topic = {c["topic"]: c["id"] for c in channels.values()}
                    if topics is None:  # every channel, as it is advertised
                        wanted = [t for t in by_topic if t not in subscribed.values()]
                    else:
                        wanted = [] if subscribed or not all(t in by_topic for t in topics) else list(topics)
                    if wanted:
                        first = 100 + len(subscribed)
                        subs = [{"id": first + k, "channelId": by_topic[t]} for k, t in enumerate(wanted)]
                        subscribed.update({first + k: t for k, t in enumerate(wanted)})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        LOG.append(("subscribe", subs, sorted(by_topic.items())))
                    continue
                assert message[0] == 0x01, f"binary opcode {message[0]}"
                sub_id, log_time = struct.unpack_from("<IQ", message, 1)
                received.append((subscribed[sub_id], log_time, bytes(message[13:])))
        except ConnectionClosed:
            pass
    assert subscribed, f"never saw {topics} advertised: {sorted(c['topic'] for c in channels.values())}"
    return info, channels, received


def watch(url, topics, *, wait_s: float = 60.0, until_s: float = 60.0, connect_s: float = 0.0):
    """``_watch`` on an event loop of its own (bounded: no step waits longer than its limit)."""
    return asyncio.run(_watch(url, topics, wait_s=wait_s, until_s=until_s, connect_s=connect_s))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watcher(threading.Thread):
    """``watch`` in a thread (for a server in this process); ``result()`` joins it."""

    def __init__(self, url, topics, **kwargs):
        super().__init__(daemon=True)
        self._args, self._kwargs, self._out, self._error = (url, topics), kwargs, None, None
        self.start()

    def run(self):
        try:
            self._out = watch(*self._args, **self._kwargs)
        except BaseException as exc:  # noqa: BLE001 -- re-raised in result()
            self._error = exc

    def result(self, timeout: float = 60.0):
        self.join(timeout)
        assert not self.is_alive(), "the client did not finish"
        if self._error is not None:
            raise self._error
        return self._out


@pytest.fixture(scope="module")
def frames(panda):
    frame = demo_frame(panda)
    pipeline = mjca.Pipeline(panda, frame.intrinsics, frame.T_base_camera)
    return frame, [pipeline.process(frame.depth, frame.q, 2.0 + 0.1 * k) for k in range(3)]


def file_messages(path, topics=None):
    """{(topic, log time): (channel, schema, data)} of an MCAP file (every topic for None)."""
    out = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if topics is None or channel.topic in topics:
                key = (channel.topic, message.log_time)
                assert key not in out
                out[key] = (channel, schema, message.data)
    return out


def decode(topic: str, data: bytes):
    """A message of /mjca/obstacles (points, stamp, frame) or a JSON topic, decoded."""
    if topic == TOPICS["obstacles"]:
        cloud = PointCloud.FromString(data)
        assert cloud.point_stride == 12
        points = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 3)
        return points, (cloud.timestamp.seconds, cloud.timestamp.nanos), cloud.frame_id
    return json.loads(data)


def check_same_as_file(received, channels, path, topics):
    """The advertised channels are the file's; each message received is the file's at its log time."""
    in_file = file_messages(path, topics)
    file_channels = {ch.topic: (ch, schema) for ch, schema, _ in in_file.values()}
    advertised = {c["topic"]: c for c in channels.values()}
    for topic, (channel, schema) in file_channels.items():
        c = advertised[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (
            channel.message_encoding, schema.name, schema.encoding)
        binary = schema.encoding in ("protobuf", "flatbuffer")  # sent base64 (the protocol's rule)
        assert (base64.b64decode(c["schema"]) if binary else c["schema"].encode()) == schema.data
    assert received, "nothing received"
    for topic, log_time, payload in received:
        channel, schema, data = in_file[(topic, log_time)]
        assert payload == data
        mine, theirs = decode(topic, payload), decode(topic, data)
        if topic == TOPICS["obstacles"]:
            np.testing.assert_array_equal(mine[0], theirs[0])
            assert mine[1:] == theirs[1:] and mine[1] == divmod(log_time, 1_000_000_000)
        else:
            assert mine == theirs
    return in_file


# ----------------------------------------------------------------------------- the command line


def _stderr_lines(process) -> queue.Queue:
    lines: queue.Queue = queue.Queue()

    def read():
        for line in process.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    return lines


def _port(lines: queue.Queue, seen: list, timeout: float = 90.0) -> int:
    """The port of the ``mjca: live on ws://HOST:PORT`` line (bounded wait)."""
    while True:
        line = lines.get(timeout=timeout)
        assert line is not None, f"mjca ended without a live line: {''.join(seen)}"
        seen.append(line)
        found = re.search(r"^mjca: live on ws://127\.0\.0\.1:(\d+) ", line)
        if found:
            return int(found.group(1))


def _run_live(args, cwd, topics):
    """Start ``mjca ARGS`` (with --live on a free port), watch ``topics``; (client's, rc, stderr)."""
    env = {**os.environ, "MJCA_PROGRESS_INTERVAL": "1000"}
    process = subprocess.Popen([MJCA, *args], cwd=cwd, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    try:
        lines = _stderr_lines(process)
        port = _port(lines, seen)
        watched = watch(f"ws://127.0.0.1:{port}", topics)
        rc = process.wait(timeout=60)
        while (line := lines.get(timeout=10)) is not None:
            seen.append(line)
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=30)
        process.stdout.close()
    return watched, rc, "".join(seen)


def test_simulate_live_serves_the_files_messages_as_they_are_made(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY)
    out = tmp_path / "tiny.mcap"
    # --live-wait: the first message waits for the client's subscription, so it misses none
    (info, channels, received), rc, err = _run_live(
        ["simulate", "tiny.toml", "-o", str(out), "--live", "127.0.0.1:0", "--live-wait", "60"], tmp_path, WANTED)
    assert rc == 0, err
    assert info["name"] == "mjca"
    # the session's channels are advertised before its first frame, the rest as they are made
    topics = {c["topic"] for c in channels.values()}
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {c.topic for c in summary.channels.values()} <= topics
    assert set(TOPICS.values()) <= topics
    in_file = check_same_as_file(received, channels, out, WANTED)
    # every message of both topics, in the file's order: 7 frames (0.2 s at 30 Hz)
    assert [(t, ns) for t, ns, _ in received if t == WANTED[0]] == sorted(k for k in in_file if k[0] == WANTED[0])
    assert sorted((t, ns) for t, ns, _ in received) == sorted(in_file), LOG
    assert len(in_file) == 2 * 7


def test_replay_live_plays_every_message_of_the_file(tmp_path, panda, frames):
    frame, results = frames
    path = tmp_path / "session.mcap"
    with SessionWriter(path, panda, T_base_camera=frame.T_base_camera, robot_meshes="collision") as out:
        for k, result in enumerate(results):
            out.write_frame(result, "task")
            out.write_command(result.stamp, panda.joint_names, np.full(panda.nq, 0.01 * k), "task")
    port = free_port()
    client = Watcher(f"ws://127.0.0.1:{port}", None, connect_s=30)
    run = CliRunner().invoke(main, ["replay", str(path), "--live", f"127.0.0.1:{port}", "--live-wait", "60",
                                    "--speed", "4"])
    assert run.exit_code == 0, run.output
    _, channels, received = client.result()
    assert f"ws://127.0.0.1:{port}" in run.output and "session.mcap: 22 messages played live" in run.output
    in_file = file_messages(path)
    assert sorted((t, ns) for t, ns, _ in received) == sorted(in_file)  # every message, once
    for topic, log_time, payload in received:
        assert payload == in_file[(topic, log_time)][2]
    check_same_as_file([r for r in received if r[0] in WANTED], channels, path, WANTED)


def test_sigterm_while_waiting_for_a_client_ends_it_cleanly(tmp_path, panda, frames):
    frame, results = frames
    path = tmp_path / "w.mcap"
    with SessionWriter(path, panda, T_base_camera=frame.T_base_camera, robot_meshes="none") as out:
        out.write_frame(results[0])
    process = subprocess.Popen([MJCA, "replay", str(path), "--live", "127.0.0.1:0", "--live-wait", "120"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    try:
        lines = _stderr_lines(process)
        port = _port(lines, seen)
        process.send_signal(signal.SIGTERM)  # no client came: it is in the wait
        rc = process.wait(timeout=30)
        while (line := lines.get(timeout=10)) is not None:
            seen.append(line)
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=30)
        process.stdout.close()
    assert rc == 143, "".join(seen)
    assert "terminated (SIGTERM) after 0 messages" in "".join(seen)
    with LiveServer("127.0.0.1", port):  # the port is free again
        pass


# ----------------------------------------------------------------------------- from Python


def test_a_pipeline_loop_publishes_through_its_writer(tmp_path, panda, frames):
    frame, results = frames
    path = tmp_path / "out.mcap"
    with LiveServer("127.0.0.1", 0, wait_s=30) as live:
        client = Watcher(live.url, WANTED)
        with SessionWriter(path, panda, T_base_camera=frame.T_base_camera, robot_meshes="none", live=live) as out:
            assert live.subscribers == 2  # the writer waited for the client's subscription
            for result in results:
                out.write_frame(result, "task")
    _, channels, received = client.result()
    in_file = check_same_as_file(received, channels, path, WANTED)
    assert sorted((t, ns) for t, ns, _ in received) == sorted(in_file) and len(in_file) == 6
    plain = tmp_path / "plain.mcap"
    with SessionWriter(plain, panda, T_base_camera=frame.T_base_camera, robot_meshes="none") as out:
        for result in results:
            out.write_frame(result, "task")
    assert plain.read_bytes() == path.read_bytes()  # the file is as without --live


def test_a_client_connecting_late_still_gets_the_robot(tmp_path, panda, frames):
    frame, results = frames
    path = tmp_path / "late.mcap"
    with LiveServer("127.0.0.1", 0) as live, SessionWriter(
        path, panda, T_base_camera=frame.T_base_camera, robot_meshes="collision", live=live
    ) as out:
        out.write_frame(results[0])  # /mjca/robot goes out with it, to nobody
        client = Watcher(live.url, [TOPICS["robot"], TOPICS["distance"]])
        for _ in range(600):
            if live.subscribers == 2:
                break
            client.join(0.05)
        assert live.subscribers == 2
        for result in results[1:]:
            out.write_frame(result)
    _, _, received = client.result()
    robot = [r for r in received if r[0] == TOPICS["robot"]]
    first = results[0].stamp
    in_file = file_messages(path, {TOPICS["robot"]})
    assert [(t, ns) for t, ns, _ in robot] == [(TOPICS["robot"], round(first * 1e9))] == list(in_file)
    assert robot[0][2] == in_file[robot[0][:2]][2]
    assert sorted(ns for t, ns, _ in received if t == TOPICS["distance"]) == [round(r.stamp * 1e9) for r in results[1:]]


def test_an_unpaced_writer_sends_in_bursts_every_message_as_the_files(tmp_path, panda, frames, monkeypatch):
    """Unpaced, the tee holds messages and logs them in bursts (a frame's at its end, or
    BATCH_MESSAGES at a time): the client still gets every message of the file, once, in order,
    the same bytes."""
    import mjca.io.live as live_module

    monkeypatch.setattr(live_module, "BATCH_S", 1000.0)  # only the frame and the count end a burst here
    monkeypatch.setattr(live_module, "BATCH_MESSAGES", 16)
    frame, results = frames
    path = tmp_path / "bursts.mcap"
    names = panda.joint_names
    with LiveServer("127.0.0.1", 0, wait_s=30) as live:
        client = Watcher(live.url, None)
        with SessionWriter(path, panda, T_base_camera=frame.T_base_camera, robot_meshes="none", live=live) as out:
            out.write_frame(results[0], "task")
            assert live.messages == 6  # the frame's six messages went out as it was written
            for k in range(40):
                out.write_command(results[0].stamp + 0.002 * (k + 1), names, np.full(panda.nq, 0.001 * k), "task")
                # held, but never more than BATCH_MESSAGES
                assert live.messages == 6 + (k + 1) // live_module.BATCH_MESSAGES * live_module.BATCH_MESSAGES
            out.write_frame(results[1], "task")
            assert live.messages == 6 + 40 + 6
            out.write_command(results[1].stamp + 0.002, names, np.zeros(panda.nq), "task")
            assert live.messages == 52  # held: the writer's end sends it
        assert live.messages == 53
    _, channels, received = client.result()
    in_file = file_messages(path)
    assert sorted((t, ns) for t, ns, _ in received) == sorted(in_file) and len(in_file) == 53
    for topic in {t for t, _ in in_file}:
        assert [ns for t, ns, _ in received if t == topic] == sorted(ns for t, ns in in_file if t == topic)
    for topic, log_time, payload in received:
        assert payload == in_file[(topic, log_time)][2]
    check_same_as_file([r for r in received if r[0] in WANTED], channels, path, WANTED)


def test_replay_live_in_python(tmp_path, panda, frames):
    frame, results = frames
    path = tmp_path / "r.mcap"
    with SessionWriter(path, panda, T_base_camera=frame.T_base_camera, robot_meshes="none") as out:
        for result in results:
            out.write_frame(result)
    with LiveServer("127.0.0.1", 0, wait_s=30) as live:
        client = Watcher(live.url, None)
        played = replay_live(path, live)
    _, channels, received = client.result()
    assert played == len(file_messages(path)) == len(received) == 6 * 3
    check_same_as_file([r for r in received if r[0] in WANTED], channels, path, WANTED)


# ----------------------------------------------------------------------------- pacing, addresses, errors


class FakeClock:
    def __init__(self):
        self.now, self.slept = 100.0, []

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.slept.append(seconds)
        self.now += seconds


def test_pacing_holds_messages_to_their_log_time_rate():
    clock = FakeClock()
    pacer = Pacer(2.0, clock, clock.sleep)
    assert pacer.wait(5_000_000_000) == 0.0  # the first message sets the origin
    assert pacer.wait(6_000_000_000) == pytest.approx(0.5)  # 1 s of log time at 2x: 0.5 s
    clock.now += 3.0  # the session fell behind: no wait, and no catching up
    assert pacer.wait(7_000_000_000) == 0.0
    assert clock.now == pytest.approx(103.5)
    assert pacer.wait(13_000_000_000) == pytest.approx(0.5)  # due at the origin + 8 s / 2: 104
    assert clock.now == pytest.approx(104.0) and len(clock.slept) == 2
    unpaced = Pacer(0.0, clock, clock.sleep)
    assert [unpaced.wait(t) for t in (0, 10**12)] == [0.0, 0.0] and len(clock.slept) == 2
    for bad in (-1.0, float("nan"), float("inf"), True):
        with pytest.raises(InputError, match="speed"):
            Pacer(bad)


def test_addresses():
    assert parse_address("127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_address("[::1]:8765") == ("::1", 8765)
    for bad in ("8765", "host", "host:", ":80", "host:99999", "host:8o"):
        with pytest.raises(InputError, match=f"--live: {re.escape(repr(bad))} is not HOST:PORT"):
            parse_address(bad)


def test_live_usage_errors_exit_2(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["replay", str(tmp_path / "x.mcap"), "--speed", "2"])
    assert result.exit_code == 2 and "--speed and --live-wait need --live" in result.output
    result = runner.invoke(main, ["replay", str(tmp_path / "x.mcap"), "--live", "nowhere"])
    assert result.exit_code == 2 and "'nowhere' is not HOST:PORT" in result.output
    result = runner.invoke(main, ["replay", str(tmp_path / "x.mcap"), "--live", "--plot"])
    assert result.exit_code == 2 and "--live and --plot" in result.output
    with LiveServer("127.0.0.1", 0) as taken:
        result = runner.invoke(main, ["replay", str(tmp_path / "x.mcap"), "--live", f"127.0.0.1:{taken.port}"])
    assert result.exit_code == 2 and f"cannot listen on 127.0.0.1:{taken.port}" in result.output
