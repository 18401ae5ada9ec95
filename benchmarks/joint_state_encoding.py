"""What the dedicated JointState encoder saves in ``mjca simulate`` (issue 12).

The simulator writes one ``sensor_msgs/msg/JointState`` per 500 Hz control step. This times
``Ros2Encoder.joint_state`` (``mjca.io._cdr.JointStateEncoder``, the part after the stamp formed
once per set of names) against mcap_ros2's generic, schema-driven serialiser on the Panda's
seven joints, alternating, in one process; checks that both give the same bytes; and prints the
median microseconds per message of each, their ratio, and what the difference is per simulated
second at 500 Hz.

    .venv/bin/python benchmarks/joint_state_encoding.py [--repeat 15]
"""

from __future__ import annotations

import argparse
import os
import statistics
import timeit

import numpy as np

from mjca.io.ros2_write import Ros2Encoder, stamp_fields

TYPE = "sensor_msgs/msg/JointState"
NAMES = [f"panda_joint{i}" for i in range(1, 8)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=15, help="timed rounds of each (alternating)")
    parser.add_argument("--number", type=int, default=2000, help="messages per round")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    q, qd = rng.uniform(-2, 2, 7), rng.uniform(-1, 1, 7)
    encoder = Ros2Encoder()
    stamp = 1_700_000_000.002

    def generic() -> bytes:
        return encoder.encode(TYPE, {
            "header": {"stamp": stamp_fields(stamp), "frame_id": ""}, "name": list(NAMES),
            "position": [float(v) for v in q], "velocity": [float(v) for v in qd], "effort": [],
        })

    def dedicated() -> bytes:
        return encoder.joint_state(stamp, NAMES, q, qd)

    if generic() != dedicated():
        raise SystemExit("the two encoders differ: fix that before timing them")
    times = {"generic (mcap_ros2)": [], "dedicated (mjca.io._cdr)": []}
    for _ in range(args.repeat):
        for name, fn in zip(times, (generic, dedicated)):
            times[name].append(timeit.timeit(fn, number=args.number) / args.number * 1e6)
    medians = {name: statistics.median(v) for name, v in times.items()}
    print(f"JointState encoding, 7 joints, median of {args.repeat} rounds of {args.number}; "
          f"load average {os.getloadavg()[0]:.2f}")
    for name, us in medians.items():
        print(f"  {name:26s} {us:7.1f} us a message")
    slow, fast = medians.values()
    print(f"  ratio {slow / fast:.1f}x; at 500 Hz: {(slow - fast) * 500 / 1000:.0f} ms saved a simulated second")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
