"""A frame's time when frames come at a camera's rate, and when they come back to back.

    .venv/bin/python benchmarks/camera_rate.py                 # Kinect V2, bare and furnished, 30 Hz and back to back
    .venv/bin/python benchmarks/camera_rate.py --rates 30,15,0 --sensor realsense_d435

The fast path's second thread pays only where handing work to it costs less than it saves.
Back to back (``mjca filter`` on a recording) both cores stay awake; at a camera's rate the
frame path idles between frames, and on a virtual machine the idle core may be slow to wake.
This times three ``Pipeline``s on the same rendered frames (``benchmarks/sensors.py``'s
scenes): the default (``threads=None``: ``mjca._cores.ThreadChoice`` picks one thread or two
from the recent frames' times), one thread and two threads forced, in alternating blocks of
24 frames, each frame started on the camera's clock (0 Hz: at once). It prints the medians
and 90th percentiles, and the share of the default's frames that ran on two threads.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import mjca  # noqa: E402
from mjca.sim.loop import ClosedLoop  # noqa: E402
from run import machine  # noqa: E402
from scenario import frame_configurations  # noqa: E402
from sensors import scene  # noqa: E402

SETTINGS = (None, 1, 2)


def time_rate(loop: ClosedLoop, frames: list, rate: float, rounds: int) -> dict:
    """Frame times (s) per thread setting, and the default's share of two-thread frames."""
    pipelines = {k: mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, mjca.PipelineParams(), threads=k)
                 for k in SETTINGS}
    for p in pipelines.values():  # warm-up
        for d, q in frames:
            p.process(d, q)
    period = 1.0 / rate if rate > 0 else 0.0
    times = {k: [] for k in SETTINGS}
    two = []
    for r in range(rounds):
        for k in (SETTINGS if r % 2 == 0 else SETTINGS[::-1]):
            due = time.perf_counter()
            for _ in range(3):
                for d, q in frames:
                    t0 = time.perf_counter()
                    pipelines[k].process(d, q)
                    times[k].append(time.perf_counter() - t0)
                    if k is None:
                        two.append(pipelines[k]._fast.pool_now is not None)
                    due += period
                    if period:
                        time.sleep(max(0.0, due - time.perf_counter()))
    return {"times": times, "two": float(np.mean(two))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sensor", default="kinect_v2", help="a sensor preset (mjca.camera.SENSORS)")
    parser.add_argument("--rates", default="30,0", help="comma-separated frame rates, Hz (0: back to back)")
    parser.add_argument("--rounds", type=int, default=8, help="blocks of 24 frames per setting")
    args = parser.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    load0 = os.getloadavg()[0]
    rows = []
    for cluttered in (False, True):
        loop = ClosedLoop(scene(args.sensor, cluttered))
        t = np.linspace(0.0, 19.8, 8)
        qs = frame_configurations(loop.q0, loop.robot.lower, loop.robot.upper, t)
        frames = [(loop.render(q, ti), q) for q, ti in zip(qs, t)]
        for rate in rates:
            rows.append((cluttered, rate, time_rate(loop, frames, rate, args.rounds)))
    info = machine()
    command = "".join(" " + a for a in (sys.argv[1:] if argv is None else argv))
    print(f"`.venv/bin/python benchmarks/camera_rate.py{command}` ({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} "
          f"UTC) on {info.get('cpu', '?')}, {info.get('cores', '?')} cores; load average {load0:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after. {args.sensor}, {args.rounds} blocks of 24 frames per setting, "
          "alternating; medians (90th percentiles), ms.\n")
    print("| scene | rate | default (threads=None) | one thread | two threads | default on two threads |")
    print("|---|---|---|---|---|---|")
    for cluttered, rate, r in rows:
        cells = [f"{1e3 * np.median(r['times'][k]):.2f} ({1e3 * np.percentile(r['times'][k], 90):.2f})"
                 for k in SETTINGS]
        print(f"| {'furnished room' if cluttered else 'room'} | {'back to back' if rate <= 0 else f'{rate:g} Hz'} | "
              + " | ".join(cells) + f" | {100 * r['two']:.0f} % |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
