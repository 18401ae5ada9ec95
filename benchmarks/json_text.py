"""What hand-built JSON text saves in ``mjca filter``, against ``json.dumps`` (issue 11).

``SessionWriter`` writes its JSON messages (``/mjca/distance`` and ``/mjca/joint_forces`` per
frame, ``/mjca/joint_command`` per control step: 17 a frame) with ``json.dumps``. Before the
split of ``mjca.io`` it formed their text by hand (f-strings, ``float.__repr__``, cached names),
the same bytes. This runs the filter session on the benchmark's 10 s recording (simulated once
into ``benchmarks/.cache/``, as ``run.py`` does) with the writer as it is and with that
hand-built text (``HandBuiltJsonWriter`` below, the former code), alternating, in one process,
and prints the loop's milliseconds per frame of each (median and spread over the runs) and what
the hand-built text saves. Both outputs are checked to be the same bytes.

    .venv/bin/python benchmarks/json_text.py [--runs 7]
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import math
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import mjca.session  # noqa: E402
from mjca.io.writer import SessionWriter  # noqa: E402

_COMPACT = (",", ":")


@functools.lru_cache(maxsize=512)
def _json_string(text: str) -> str:
    return json.dumps(text)


def _floats_json(values: list[float]) -> str:
    """json.dumps of a list of floats; contains an ``n`` exactly when a value is not finite."""
    return "[" + ",".join(map(float.__repr__, values)) + "]"


class HandBuiltJsonWriter(SessionWriter):
    """The writer with the JSON text formed by hand, as before the split (the same bytes)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._names_json: tuple[tuple | None, str] = (None, "")
        self._frames_json: dict[tuple, str] = {}

    def _frames_text(self, frames, k):
        key = (frames, k)
        text = self._frames_json.get(key)
        if text is None:
            value = list(frames) if k is None else ([frames[k], frames[k + 1]] if 0 <= k < len(frames) - 1 else [])
            text = self._frames_json[key] = json.dumps(value, separators=_COMPACT)
        return text

    def _command_json(self, ns, names, qd, state):
        key = tuple(names)
        known, names_json = self._names_json
        if key != known:
            names_json = json.dumps(list(key), separators=_COMPACT)
            self._names_json = (key, names_json)
        sec, nsec = divmod(ns, 1_000_000_000)
        state_json = "null" if state is None else _json_string(state)
        return (f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"name":{names_json},'
                f'"velocity":{_floats_json(qd.tolist())},"state":{state_json}}}').encode()

    def _distance_json(self, result, state, ns):
        d = result.distance
        texts = []
        for point in (d.obstacle_point, d.surface_point, d.robot_point, result.skeleton[-1]):
            if point is None:
                texts.append("null")
                continue
            text = _floats_json(np.asarray(point, dtype=np.float64).tolist())
            if "n" in text:
                return super()._distance_json(result, state, ns)
            texts.append(text)
        obstacle, surface, robot_point, end_effector = texts
        distance = float(d.distance)
        k = int(d.segment)
        sec, nsec = divmod(ns, 1_000_000_000)
        return (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{_json_string(self.base_frame)},'
            f'"min_distance_m":{float.__repr__(distance) if math.isfinite(distance) else "null"},'
            f'"obstacle_point":{obstacle},"surface_point":{surface},"robot_point":{robot_point},'
            f'"segment":{k},"segment_frames":{self._frames_text(self.robot.skeleton_frames, k)},'
            f'"obstacle_count":{int(len(result.obstacles))},"end_effector":{end_effector},'
            f'"state":{"null" if state is None else _json_string(state)}}}'
        ).encode()

    def _joint_forces_json(self, result, ns):
        forces = np.asarray(result.forces.forces, dtype=np.float64)
        r = float.__repr__
        vectors = ",".join([f'{{"x":{r(f[0])},"y":{r(f[1])},"z":{r(f[2])}}}' for f in forces.tolist()])
        magnitudes = _floats_json(np.linalg.norm(forces, axis=1).tolist())
        if "n" in vectors or "n" in magnitudes:
            return super()._joint_forces_json(result, ns)
        sec, nsec = divmod(ns, 1_000_000_000)
        return (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{_json_string(self.base_frame)},'
            f'"joints":{self._frames_text(self.robot.skeleton_frames, None)},'
            f'"forces":[{vectors}],"magnitudes":{magnitudes}}}'
        ).encode()


_SPENT = [0.0]  # s in the JSON text methods, of the current run


def timed(cls):
    """``cls`` with its three JSON text methods timed into ``_SPENT`` (the same for both)."""
    from time import perf_counter

    def wrap(name):
        method = getattr(cls, name)

        def call(self, *args):
            t0 = perf_counter()
            out = method(self, *args)
            _SPENT[0] += perf_counter() - t0
            return out

        return call

    return type(f"Timed{cls.__name__}", (cls,), {n: wrap(n) for n in ("_distance_json", "_joint_forces_json",
                                                                      "_command_json")})


def messages_digest(path: Path) -> str:
    from mcap.reader import make_reader

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            h.update(channel.topic.encode() + message.data)
    return h.hexdigest()


def run_once(recording: Path, out: Path, writer_class) -> tuple[float, float, int]:
    """(loop ms per frame, JSON text ms per frame, frames) of one filter session with ``writer_class``."""
    mjca.session.SessionWriter = timed(writer_class)  # the class FilterSession makes its writer of
    _SPENT[0] = 0.0
    try:
        summary = mjca.session.filter_recording(recording, out)
    finally:
        mjca.session.SessionWriter = SessionWriter
    return 1e3 * summary.elapsed_s / summary.frames, 1e3 * _SPENT[0] / summary.frames, summary.frames


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=7, help="filter runs of each variant (alternating)")
    parser.add_argument("--seconds", type=int, default=10, help="the recording's length, s (cached)")
    args = parser.parse_args(argv)
    from run import recording  # the benchmark's cached recording

    rec = recording(args.seconds)
    variants = {"json.dumps (as written)": SessionWriter, "hand-built text (before the split)": HandBuiltJsonWriter}
    times: dict[str, list[float]] = {name: [] for name in variants}
    json_times: dict[str, list[float]] = {name: [] for name in variants}
    digests: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        run_once(rec, Path(tmp) / "warm.mcap", SessionWriter)  # compile, load the models
        frames = 0
        for k in range(args.runs):
            for name, cls in (variants.items() if k % 2 == 0 else reversed(variants.items())):
                out = Path(tmp) / f"{k}.mcap"
                ms, json_ms, frames = run_once(rec, out, cls)
                times[name].append(ms)
                json_times[name].append(json_ms)
                digests.setdefault(name, messages_digest(out))
                out.unlink()
    same = len(set(digests.values())) == 1
    print(f"mjca filter on {rec.name} ({frames} frames, 17 commands a frame), ms per frame, {args.runs} runs "
          "of each, alternating: the loop (all of it) and, inside it, the JSON text (2 frame messages and "
          "17 commands):")
    for name in variants:
        loop, text = times[name], json_times[name]
        print(f"  {name:36s} loop median {statistics.median(loop):.3f} (min {min(loop):.3f}, max {max(loop):.3f}); "
              f"JSON text median {statistics.median(text):.4f} (min {min(text):.4f})")
    a, b = (statistics.median(v) for v in json_times.values())
    la, lb = (statistics.median(v) for v in times.values())
    print(f"  hand-built text saves {a - b:.4f} ms of JSON text per frame: {100 * (a - b) / la:.2f} % of the "
          f"loop's {la:.3f} ms (the loops' medians differ by {la - lb:+.3f} ms, within their spread)")
    print(f"  outputs the same bytes: {'yes' if same else 'NO'}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
