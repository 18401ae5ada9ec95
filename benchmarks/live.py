"""What ``--live`` costs ``mjca filter`` when unpaced: without it, with it and no client, with it
and one subscribed client (its messages logged one by one, as before the bursts, and in bursts,
as ``mjca filter --live`` does), in one run.

    .venv/bin/python benchmarks/live.py                    # a 3 s recording, 5 rounds
    .venv/bin/python benchmarks/live.py --duration 6 --rounds 7

The recording is ``benchmark_scenario`` (hexagon task, two hands, Kinect V2 noise) simulated
once into ``benchmarks/.cache/`` (kept for the next run). Each round runs ``FilterSession.run``
(what ``mjca filter`` runs, without the process start-up both share) three ways, one after the
other in this process: the file only; ``--live 127.0.0.1:0`` (``LiveServer``, speed 0) with
no client; and twice with one client (a lean client of its own, ``_client``, in a process of
its own, as a viewer is, subscribed to every channel, reading and dropping the messages; the writer's wait for
its subscriptions is taken out of the time): once with every message logged as it is written
(``LiveServer.log_later`` replaced by ``log``: what ``--live`` did before its bursts), once as
``--live`` does, in bursts (``mjca.io.live``'s "Bursts"). The medians of the rounds and their
ratios to the file-only median are printed as a markdown table (target: < 1.10), with the CPU
time of this process (the session, the file's thread and the server's threads; not the
client's, which is another process) beside the wall time: on a machine with few cores the
client's own work takes cores from the session. Both client runs must receive every message.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

if "--client" not in sys.argv:  # the client's process imports none of mjca (its start-up is lighter)
    from scenario import benchmark_scenario  # noqa: E402

    from mjca.io.live import LiveServer  # noqa: E402
    from mjca.robot import Robot  # noqa: E402
    from mjca.session import FilterSession  # noqa: E402
    from mjca.sim.loop import simulate  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def recording(duration: float) -> Path:
    path = HERE / ".cache" / f"live_bench_{duration:g}s.mcap"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        print(f"simulating {duration:g} s into {path} (once) ...", file=sys.stderr)
        simulate(benchmark_scenario(duration), path)
    return path


def _client(url: str) -> int:
    """A Foxglove WebSocket client subscribed to every channel until the server closes; returns
    the messages it received (and dropped).

    Lean on purpose: a socket, the WebSocket handshake and frames by hand (RFC 6455), so that on
    a machine of 2 cores its own CPU (a viewer's, which the Foxglove app spends elsewhere) takes
    as little as it can from the session measured. (``tests/test_live.py``'s client, written
    with ``websockets``, checks what is received; this one only counts.)
    """
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    sock = socket.create_connection((host, int(port)), timeout=60)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                  f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n").encode())
    buf = bytearray()
    while b"\r\n\r\n" not in buf:
        chunk = sock.recv(65536)
        if not chunk:
            raise ConnectionError(f"{url}: closed during the handshake")
        buf += chunk
    head, _, rest = bytes(buf).partition(b"\r\n\r\n")
    if b" 101 " not in head.split(b"\r\n", 1)[0]:
        raise ConnectionError(f"{url}: handshake refused: {head[:200]!r}")
    buf = bytearray(rest)

    def send(opcode: int, data: bytes) -> None:  # a client's frames are masked (RFC 6455 5.3)
        mask = os.urandom(4)
        n = len(data)
        size = bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        masked = (int.from_bytes(data, "little") ^ int.from_bytes(mask * (n // 4 + 1), "little")).to_bytes(
            n + 4 - n % 4, "little")[:n] if n else b""
        sock.sendall(bytes([0x80 | opcode]) + size + mask + masked)

    def subscribe(ids) -> None:
        send(0x1, json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in ids]}).encode())

    received, subscribed, kind, parts, pos = 0, set(), 0, [], 0
    while True:
        while len(buf) - pos >= 2:  # every whole frame in the buffer
            b0, b1 = buf[pos], buf[pos + 1]
            n, start = b1 & 0x7F, pos + 2
            if n == 126:
                if len(buf) - pos < 4:
                    break
                n, start = struct.unpack_from(">H", buf, pos + 2)[0], pos + 4
            elif n == 127:
                if len(buf) - pos < 10:
                    break
                n, start = struct.unpack_from(">Q", buf, pos + 2)[0], pos + 10
            if len(buf) < start + n:
                break
            opcode, fin, payload = b0 & 0x0F, b0 & 0x80, buf[start:start + n]
            pos = start + n
            if opcode == 0x8:  # the server closes
                sock.close()
                return received
            if opcode == 0x9:
                send(0xA, bytes(payload))
                continue
            if opcode in (0x1, 0x2):
                kind, parts = opcode, [payload]
            elif opcode == 0x0:
                parts.append(payload)
            if not fin:
                continue
            if kind == 0x2:
                received += 1
                continue
            op = json.loads(b"".join(parts))
            if op["op"] == "advertise":
                new = [c["id"] for c in op["channels"] if c["id"] not in subscribed]
                subscribed.update(new)
                subscribe(new)
            elif op["op"] == "status" and op.get("message", "").startswith("Unknown channel ID: "):
                # foxglove-sdk 0.30.3 may refuse a subscription sent right after the
                # advertisement (tests/test_live.py): subscribe again
                time.sleep(0.02)
                subscribe([int(op["message"].rsplit(" ", 1)[1])])
        if pos > 1 << 20:
            del buf[:pos]
            pos = 0
        chunk = sock.recv(1 << 20)
        if not chunk:
            return received
        buf += chunk


def _server_threads_cpu() -> float | None:
    """CPU s so far of this process's threads of the SDK's runtime (``tokio-*``; Linux: None elsewhere)."""
    tick, total = os.sysconf("SC_CLK_TCK"), 0
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return None
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/comm") as f:
                if not f.read().startswith("tokio"):
                    continue
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # a thread that ended
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime
    return total / tick


def run_once(path: Path, robot, mode: str) -> tuple[float, float, float, int]:
    """Wall s, CPU s and the SDK threads' CPU s of one ``FilterSession.run`` (``mode``: file,
    live, one_by_one, client), and the messages the client received."""
    with tempfile.TemporaryDirectory() as folder:
        with_client = mode in ("one_by_one", "client")
        live = None if mode == "file" else LiveServer("127.0.0.1", 0, wait_s=30 if with_client else 0)
        if mode == "one_by_one":  # every message logged as it is written: no bursts
            live.log_later = live.log
        client = None
        try:
            session = FilterSession(path, Path(folder) / "out.mcap", robot=robot, live=live)
            waited = [0.0]
            if with_client:  # a process of its own, as a viewer is
                client = subprocess.Popen([sys.executable, __file__, "--client", live.url], stdout=subprocess.PIPE,
                                          text=True)
                wait = live.wait_for_client

                def timed_wait(timeout=None):  # the wait for the client is not the session's work
                    t = time.perf_counter()
                    try:
                        return wait(timeout)
                    finally:
                        waited[0] += time.perf_counter() - t

                live.wait_for_client = timed_wait
            t0, c0, s0 = time.perf_counter(), time.process_time(), _server_threads_cpu()
            session.run()
            elapsed = time.perf_counter() - t0 - waited[0]
            cpu = time.process_time() - c0  # the wait sleeps: next to no CPU
            s1 = _server_threads_cpu()
            server = 0.0 if s0 is None or s1 is None else s1 - s0
        finally:
            if live is not None:
                live.close()
        received = 0
        if client is not None:
            try:
                received = int(client.communicate(timeout=60)[0] or 0)
            finally:
                if client.poll() is None:
                    client.kill()
                    client.wait()
        return elapsed, cpu, server, received


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0, help="recording length, s")
    parser.add_argument("--rounds", type=int, default=5, help="rounds of the three runs")
    parser.add_argument("--client", metavar="URL", help=argparse.SUPPRESS)  # the client's process
    args = parser.parse_args()
    if args.client:
        print(_client(args.client))
        return
    path = recording(args.duration)
    robot = Robot.load("panda")
    run_once(path, robot, "file")  # warm-up: numba kernels from their cache, the robot models
    times: dict[str, list[float]] = {"file": [], "live": [], "one_by_one": [], "client": []}
    cpus: dict[str, list[float]] = {mode: [] for mode in times}
    servers: dict[str, list[float]] = {mode: [] for mode in times}
    received: dict[str, list[int]] = {"one_by_one": [], "client": []}
    for _ in range(args.rounds):
        for mode in times:
            elapsed, cpu, server, count = run_once(path, robot, mode)
            times[mode].append(elapsed)
            cpus[mode].append(cpu)
            servers[mode].append(server)
            if mode in received:
                received[mode].append(count)
    base, base_cpu = statistics.median(times["file"]), statistics.median(cpus["file"])
    labels = {"file": "file only", "live": "--live, no client",
              "one_by_one": "--live, one client subscribed to all, messages one by one (before)",
              "client": "--live, one client subscribed to all, in bursts (now)"}
    print(f"`mjca filter` (FilterSession.run) of a {args.duration:g} s recording ({path.name}), unpaced, "
          f"median of {args.rounds} rounds, in one run:\n")
    print("| run | wall s | wall ratio | CPU s (this process) | CPU ratio | of it the SDK's threads, s "
          "(share of file only's CPU) |")
    print("|---|---:|---:|---:|---:|---:|")
    for mode, label in labels.items():
        wall, cpu, server = (statistics.median(x[mode]) for x in (times, cpus, servers))
        print(f"| {label} | {wall:.3f} | {wall / base:.3f} | {cpu:.3f} | {cpu / base_cpu:.3f} | "
              f"{server:.3f} ({100 * server / base_cpu:.1f} %) |")
    with tempfile.TemporaryDirectory() as folder:  # what the client must receive: the file's messages
        from mjca.io import McapFile

        FilterSession(path, Path(folder) / "out.mcap", robot=robot).run()
        expected = McapFile(Path(folder) / "out.mcap").message_count
    print(f"\nmessages the client received per run (the file holds {expected}): one by one "
          f"{received['one_by_one']}, in bursts {received['client']}")
    print("(the writer's wait for the client's subscriptions, as it opens, is taken out of the times)")


if __name__ == "__main__":
    main()
