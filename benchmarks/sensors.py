"""The frame path at every common depth camera's size, and its memory per pixel (issue 15).

    .venv/bin/python benchmarks/sensors.py            # prints a markdown section
    .venv/bin/python benchmarks/sensors.py --quick    # fewer frames and repetitions

For each sensor preset (``mjca.camera.SENSORS``: Kinect V2 512x424, RealSense D435 848x480
and 1280x720, Azure Kinect NFOV 640x576 and WFOV 1024x1024) it renders frames of the
benchmark scene (``benchmarks/scenario.py``: the Panda moving, two hands, walls, Kinect V2
noise) and of the same scene in a furnished room (a table, a shelf, a cabinet and a chair
beside the arm: ``cluttered``), with that sensor's intrinsics, then times in alternating
blocks, on the same frames: the fast path (``Pipeline.process``, default parameters), and the
paper-literal Open3D pipeline (``run.PaperLiteral``). It prints the medians, the cost per
pixel (ns), each size's cost per pixel relative to Kinect V2's, the ratio to the paper-literal
pipeline, and the fast path's stages.

Memory: for 512x424, 1280x720 and 4096x3392 (synthetic frames: a plane with a box in front,
about 72 % of the pixels in the crop box), in a fresh subprocess each, the peak of
``tracemalloc`` (numpy's allocations included) over building a ``Pipeline`` and processing
three frames, less the same for a 64x48 camera (the fixed base: robot, kernels, the fast
path's fixed buffers); bytes per pixel beyond that base, and the slope of a straight-line fit
over the three sizes. Beside it, what the built ``Pipeline`` holds and the peak while building
it. ``--memory-only`` prints this part alone.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import mjca  # noqa: E402
from mjca.camera import CameraIntrinsics  # noqa: E402
from mjca.sim.loop import ClosedLoop  # noqa: E402
from mjca.sim.scenario import ObstacleSpec, Scenario  # noqa: E402
from run import PaperLiteral, machine, stats  # noqa: E402
from scenario import benchmark_scenario, frame_configurations  # noqa: E402

SIZES = ("kinect_v2", "realsense_d435", "realsense_d435_1280x720", "azure_kinect_nfov", "azure_kinect_wfov")
MEMORY_SIZES = ((64, 48), (512, 424), (1280, 720), (4096, 3392))

#: Furniture of a room beside the arm (static boxes: centre, size, m), the cluttered scene.
FURNITURE = [
    ("table", (0.55, -0.65, 0.37), (0.8, 0.6, 0.74)),
    ("shelf", (-0.3, 0.9, 0.9), (0.9, 0.35, 1.8)),
    ("cabinet", (-0.6, -0.9, 0.45), (0.5, 0.5, 0.9)),
    ("chair", (0.9, 0.7, 0.45), (0.45, 0.45, 0.9)),
]


def scene(sensor: str, cluttered: bool) -> Scenario:
    base = benchmark_scenario(duration=20.0)
    camera = dataclasses.replace(base.camera, intrinsics=CameraIntrinsics.sensor(sensor))
    scenario = dataclasses.replace(base, camera=camera)
    if cluttered:
        furniture = [ObstacleSpec(shape="box", path=np.array([[0.0, *center]]), size=np.asarray(size, float),
                                  name=name) for name, center, size in FURNITURE]
        scenario = dataclasses.replace(scenario, obstacles=tuple(scenario.obstacles) + tuple(furniture))
    return scenario


def time_sensor(sensor: str, cluttered: bool, n_frames: int, reps: int, threads: int | None = None) -> dict:
    loop = ClosedLoop(scene(sensor, cluttered))
    times = np.linspace(0.0, 19.8, n_frames)
    qs = frame_configurations(loop.q0, loop.robot.lower, loop.robot.upper, times)
    frames = [(loop.render(q, t), q) for q, t in zip(qs, times)]
    extra = {} if threads is None else {"threads": threads}  # an older mjca's Pipeline has no threads
    fast = mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, mjca.PipelineParams(), **extra)
    ref = mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, mjca.PipelineParams(backend="reference"))
    paper = PaperLiteral(ref)
    for d, q in frames:  # warm-up
        fast.process(d, q)
    paper.process(*frames[0])
    fast_t, paper_t, stages, obstacles, two = [], [], {}, [], []
    perf = time.perf_counter
    for _ in range(reps):
        for d, q in frames:
            t0 = perf()
            r = fast.process(d, q)
            fast_t.append(perf() - t0)
            obstacles.append(len(r.obstacles))
            two.append(getattr(fast._fast, "pool_now", None) is not None)  # this frame found a core idle
            for k, v in r.timings.items():
                stages.setdefault(k, []).append(v)
        for d, q in frames:
            t0 = perf()
            paper.process(d, q)
            paper_t.append(perf() - t0)
    pixels = loop.intrinsics.width * loop.intrinsics.height
    return {"sensor": sensor, "cluttered": cluttered, "size": f"{loop.intrinsics.width}x{loop.intrinsics.height}",
            "pixels": pixels, "fast": stats(fast_t), "paper": stats(paper_t),
            "stages": {k: float(np.median(v)) for k, v in stages.items()},
            "obstacle_points": float(np.median(obstacles)), "threads": getattr(fast._fast, "threads", 1),
            "two_threads": float(np.mean(two))}


_MEMORY_CHILD = """
import json, sys, tracemalloc
import numpy as np
import mjca
from mjca.camera import CameraIntrinsics
w, h = int(sys.argv[1]), int(sys.argv[2])
robot = mjca.Robot.load("panda")
f = 365.5 * w / 512
intr = CameraIntrinsics(w, h, f, f, (w - 1) / 2, (h - 1) / 2)
T = mjca.look_at((1.8, 0.0, 0.9), (0.4, 0.0, 0.4))
depth = np.full((h, w), 1500, np.uint16)
depth[h // 3: h // 2, w // 3: w // 2] = 900
warm = mjca.Pipeline(robot, CameraIntrinsics(64, 48, 45.7, 45.7, 31.5, 23.5), T, mjca.PipelineParams())
warm.process(np.full((48, 64), 1500, np.uint16), robot.home)  # kernels loaded before measuring
tracemalloc.start()
base = tracemalloc.get_traced_memory()[0]
pipeline = mjca.Pipeline(robot, intr, T, mjca.PipelineParams())
held, build = (x - base for x in tracemalloc.get_traced_memory())
for _ in range(3):
    result = pipeline.process(depth, robot.home)
peak = tracemalloc.get_traced_memory()[1] - base
print(json.dumps({"width": w, "height": h, "peak_bytes": peak, "build_peak_bytes": build, "held_bytes": held,
                  "crop": result.counts["crop"], "voxels": result.counts["voxel"]}))
"""


def memory() -> list[dict]:
    rows = []
    for w, h in MEMORY_SIZES:
        done = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(w), str(h)], capture_output=True,
                              text=True, timeout=900, check=True)
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return rows


def report(rows: list[dict], mem: list[dict], load: tuple, command: str = "") -> str:
    info = machine()
    kinect = {r["cluttered"]: r["fast"]["median"] / r["pixels"] for r in rows if r["sensor"] == "kinect_v2"}
    if not kinect:  # --sensors without Kinect V2: relative to the first size
        kinect = {r["cluttered"]: r["fast"]["median"] / r["pixels"] for r in rows if r["sensor"] == rows[0]["sensor"]}
    lines = [
        "## Every sensor's size (issue 15)",
        "",
        f"`.venv/bin/python benchmarks/sensors.py{command}` ({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC) on "
        f"{info.get('cpu', platform.processor())}, "
        f"{info.get('cores', '?')} cores; load average {load[0]:.1f} before, {load[1]:.1f} after. Fast path "
        f"(default parameters: up to {rows[0].get('threads', 1)} thread(s) a frame, two on the frames that find "
        "a core idle, `2 threads` below) and the paper-literal Open3D "
        "pipeline in alternating blocks on the same rendered frames; medians.",
        "",
        "| sensor | size | scene | obstacle points | fast, ms | ns/pixel | per pixel vs Kinect V2 | paper-literal, ms | ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        per_pixel = r["fast"]["median"] / r["pixels"]
        lines.append(
            f"| {r['sensor']} | {r['size']} | {'furnished room' if r['cluttered'] else 'room'} | "
            f"{r['obstacle_points']:.0f} | {r['fast']['median'] * 1e3:.2f} | {per_pixel * 1e9:.1f} | "
            f"{per_pixel / kinect[r['cluttered']]:.2f} | {r['paper']['median'] * 1e3:.1f} | "
            f"**{r['paper']['median'] / r['fast']['median']:.0f}x** |")
    keys = sorted({k for r in rows for k in r["stages"]}, key=lambda k: list(rows[0]["stages"]).index(k)
                  if k in rows[0]["stages"] else 99)
    lines += ["", "The fast path's stages (medians, ms; `FrameResult.timings`):", "",
              "| sensor | scene | " + " | ".join(keys) + " | 2 threads |", "|---|---|" + "---|" * (len(keys) + 1)]
    for r in rows:
        lines.append(f"| {r['sensor']} | {'furnished' if r['cluttered'] else 'room'} | "
                     + " | ".join(f"{r['stages'].get(k, float('nan')) * 1e3:.2f}" for k in keys)
                     + f" | {100 * r.get('two_threads', float('nan')):.0f} % |")
    lines += [""] + (memory_lines(mem) if mem else [])
    return "\n".join(lines)


def memory_lines(mem: list[dict]) -> list[str]:
    base = mem[0]["peak_bytes"]
    big = mem[1:]
    px = np.array([m["width"] * m["height"] for m in big], float)
    slope = np.polyfit(px, [m["peak_bytes"] for m in big], 1)[0]
    lines = ["Memory: `tracemalloc` peak over building a `Pipeline` and three frames, in a fresh process "
             f"each, less that of a 64x48 camera ({base / 1e6:.1f} MB, the fixed base); the `Pipeline` built "
             "(what it holds) and the peak while building it, less the base's:", "",
             "| size | cropped points | voxels | peak beyond the base, MB | bytes per pixel | held per pixel | "
             "build peak per pixel |", "|---|---|---|---|---|---|---|"]
    b0 = mem[0]
    for m in big:
        n = m["width"] * m["height"]
        held = (m.get("held_bytes", np.nan) - b0.get("held_bytes", np.nan)) / n
        build = (m.get("build_peak_bytes", np.nan) - b0.get("build_peak_bytes", np.nan)) / n
        lines.append(f"| {m['width']}x{m['height']} | {m.get('crop', '?')} | {m.get('voxels', '?')} | "
                     f"{(m['peak_bytes'] - base) / 1e6:.1f} | {(m['peak_bytes'] - base) / n:.1f} | {held:.1f} | "
                     f"{build:.1f} |")
    lines += ["", f"Slope of the straight-line fit over the three sizes: **{slope:.1f} bytes a pixel** "
              "(target: at most 24).", ""]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="4 frames, 2 repetitions")
    parser.add_argument("--no-memory", action="store_true", help="skip the memory part")
    parser.add_argument("--memory-only", action="store_true", help="the memory part alone")
    parser.add_argument("--threads", type=int, default=None,
                        help="the fast path's threads (Pipeline(threads=...)); default: the Pipeline's own")
    parser.add_argument("--sensors", default=",".join(SIZES), help="comma-separated sensor presets to time")
    args = parser.parse_args(argv)
    import os

    if args.memory_only:
        load0 = os.getloadavg()[0]
        mem = memory()
        print(f"`.venv/bin/python benchmarks/sensors.py --memory-only` ({time.strftime('%Y-%m-%d %H:%M', time.gmtime())} "
              f"UTC) on {machine().get('cpu', platform.processor())}; load average {load0:.1f} before, "
              f"{os.getloadavg()[0]:.1f} after.\n")
        print("\n".join(memory_lines(mem)))
        return 0

    load0 = os.getloadavg()[0]
    n_frames, reps = (4, 2) if args.quick else (8, 4)
    rows = []
    for sensor in args.sensors.split(","):
        for cluttered in (False, True):
            rows.append(time_sensor(sensor, cluttered, n_frames, reps, args.threads))
            print(f"{sensor} {'furnished' if cluttered else 'room'}: fast {rows[-1]['fast']['median'] * 1e3:.2f} ms, "
                  f"paper-literal {rows[-1]['paper']['median'] * 1e3:.1f} ms", file=sys.stderr, flush=True)
    mem = [] if args.no_memory else memory()
    command = "".join(" " + a for a in (sys.argv[1:] if argv is None else argv))
    print(report(rows, mem, (load0, os.getloadavg()[0]), command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
