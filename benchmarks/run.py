"""mjca's benchmark suite: one command, one markdown table (``benchmarks/RESULTS.md``).

    make bench                       # = .venv/bin/python benchmarks/run.py
    .venv/bin/python benchmarks/run.py --quick        # fewer repetitions, no 60 s recording

What it measures, all in one run on this machine:

1. **Frames**: a fixed set of Kinect V2 frames rendered with the simulator
   (``mjca.sim.loop.ClosedLoop.render``): the Panda moving, two hands, a room (walls), Kinect
   V2 noise (``benchmarks/scenario.py``). Rendered once and cached in ``benchmarks/.cache/``.
2. **Stages**: each stage of the fast path (``mjca.fastpath``, the default) and of the
   reference path (``backend = "reference"``, Open3D): flying-pixel filter, deprojection, crop,
   voxel grid, outlier removal, self-filter, distance, forces.
3. **The whole frame**: ``Pipeline.process`` (depth image and joint state in, joint forces
   out) with each backend, and the paper-literal baseline (Open3D voxel grid at 2 cm and
   statistical outlier removal on the whole room's cloud, no crop first, then the same crop,
   self-filter, distance and forces), with the ratios, measured in alternating blocks
   so that all three see the same machine load.
4. **One controller step** (``Controller.step`` at 500 Hz, forces held), in task and in avoid,
   with the per-joint limits and, interleaved step by step, with the controller of before
   them (``benchmarks/baseline_control.py``, ``baseline_control_kernels.py``): the ratio of the medians
   (``--controller-only`` runs this part alone).
5. **First calls**: ``import mjca``, building a ``Pipeline`` (numba kernels compiled from an
   empty cache, and loaded from a warm one) and the first frame, in fresh subprocesses.
6. **mjca filter** over a 10 s and a 60 s recording of the same scene at 30 Hz (simulated
   with ``mjca.sim.loop.simulate`` once and cached in ``benchmarks/.cache/``: the 60 s one
   takes several minutes to simulate), all outputs written: frames per second and peak
   resident memory of the ``mjca filter`` process (``getrusage(RUSAGE_CHILDREN)`` in a small
   parent process of its own). Skipped, with a note, where ``mjca filter --help`` does not work.
7. **mjca simulate**: the real-time factor (simulated seconds per wall second) of exp1, exp2
   and fast, per stage (rendering, noise, ground truth, pipeline, control, writing, waiting)
   and in total, with the CPU seconds per simulated second: the fast path (frames made in a
   thread beside the control steps) beside the serial one (``overlap=False``) and the
   reference path (``simulate(reference=True)``, today's plain code) in the same run, their
   recordings compared; and the fast and serial paths on one core (``taskset -c 0``). See
   ``benchmarks/simulation.py``; ``--simulation-only`` runs this section alone and replaces
   it in an existing RESULTS.md; ``--sim-duration S`` simulates the first S seconds only.

Medians, 95th and 99th percentiles of per-call wall times (``time.perf_counter``) after a
warm-up pass. Shared machines are noisy: the load average before and after is reported, and
the ratios come from the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CACHE = HERE / ".cache"
sys.path.insert(0, str(HERE))

import mjca  # noqa: E402
from mjca.cloud import crop_mask  # noqa: E402
from mjca.control import ControlParams, Controller, HoldTask  # noqa: E402
from mjca.sim.loop import ClosedLoop, simulate  # noqa: E402
import image_stage_kernels as K  # noqa: E402
from scenario import benchmark_scenario, frame_configurations  # noqa: E402

FRAME_SET_VERSION = 1
N_FRAMES = 24
RECORDING_VERSION = 1


# --------------------------------------------------------------------------- helpers


def stats(samples) -> dict[str, float]:
    a = np.asarray(samples, dtype=np.float64)
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "min": float(a.min()),
    }


def ms(x: float) -> str:
    return f"{1e3 * x:.3f}"


def us(x: float) -> str:
    return f"{1e6 * x:.1f}"


def machine() -> dict[str, str]:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba
    import open3d
    import pinocchio

    return {
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "usable cores": str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else "?",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "open3d": open3d.__version__,
        "pinocchio": pinocchio.__version__,
        "platform": platform.platform(),
    }


# --------------------------------------------------------------------------- frames


def rendered_frames(loop: ClosedLoop) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth (N, H, W) uint16 mm, q (N, 7), t (N,)), rendered once and cached."""
    path = CACHE / f"frames-v{FRAME_SET_VERSION}-{N_FRAMES}.npz"
    if path.is_file():
        data = np.load(path)
        return data["depth"], data["q"], data["t"]
    times = np.linspace(0.0, 2 * 9.9, N_FRAMES)  # two cycles of the hands
    q = frame_configurations(loop.q0, loop.robot.lower, loop.robot.upper, times)
    depth = np.stack([loop.render(qi, ti) for qi, ti in zip(q, times)])
    CACHE.mkdir(exist_ok=True)
    np.savez_compressed(path, depth=depth, q=q, t=times)
    return depth, q, times


# --------------------------------------------------------------------------- baseline


class PaperLiteral:
    """The paper's order on the whole room: deproject every valid pixel, Open3D voxel grid
    (2 cm, its own grid) and statistical outlier removal (m = 20, k = 3) on all of it, then
    the workspace crop, self-filter, distance and forces of the reference path."""

    def __init__(self, pipeline: mjca.Pipeline):
        self.p = pipeline

    def process(self, depth: np.ndarray, q: np.ndarray):
        import open3d as o3d

        p = self.p
        points = mjca.depth_to_points(depth, p.intrinsics) @ p._rotation.T + p._translation
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud = cloud.voxel_down_sample(p.params.voxel_size)
        cloud, _ = cloud.remove_statistical_outlier(p.params.outlier_neighbors, p.params.outlier_std_ratio)
        points = np.asarray(cloud.points)
        points = points[crop_mask(points, p._crop_lower, p._crop_upper)]
        obstacles, _ = p.self_filter(points, q)
        skeleton = p.robot.skeleton_points(q)
        distance = mjca.skeleton_distance(obstacles, skeleton, p.robot.radii)
        forces = mjca.joint_forces(obstacles, skeleton, p.robot.radii)
        return distance, forces


# --------------------------------------------------------------------------- measurements


def time_frames(loop, depth, qs, reps: int, baseline_every: int) -> dict:
    """Whole-frame and per-stage timings of both backends and the paper-literal baseline.

    Each pass runs one block per pipeline over the frame set (fast, reference, paper-literal on
    every ``baseline_every``-th frame), so that no pipeline runs on caches another has just
    filled with its own data, while all of them see the same drift in machine load. The stage
    times are those ``Pipeline.process`` reports (``FrameResult.timings``); the fast path's
    fused image pass is also split into its three stages, each timed alone in a block of its
    own on inputs prepared beforehand.
    """
    robot, intr, T = loop.robot, loop.intrinsics, loop.T_base_camera
    fast = mjca.Pipeline(robot, intr, T, mjca.PipelineParams(backend="fast"))
    ref = mjca.Pipeline(robot, intr, T, mjca.PipelineParams(backend="reference"))
    paper = PaperLiteral(ref)
    f = fast._fast
    stage_keys = ("flying_pixels", "deproject", "crop", "voxel", "outliers", "self_filter", "distance", "forces")
    out = {"paper": [], "fast_total": [], "ref_total": [], "counts": []}
    frames = list(zip(depth, qs))
    # warm-up: every frame once through everything
    for d, q in frames:
        a, b = fast.process(d, q), ref.process(d, q)
        assert a.counts == b.counts, (a.counts, b.counts)
        out["counts"].append(a.counts)
    paper.process(*frames[0])
    extra = tuple(k for k in out["counts"][0] if k not in ("valid", "robot_removed") and k not in stage_keys
                  and k in fast.process(*frames[0]).timings)  # stages added since (e.g. "isolated")
    stage_keys = stage_keys[:6] + extra + stage_keys[6:]
    fast_samples = {k: [] for k in ("image_pass", "voxel", "outliers", "self_filter", *extra, "distance", "forces")}
    ref_samples = {k: [] for k in stage_keys}
    perf = time.perf_counter
    for rep in range(reps):
        for d, q in frames:
            t0 = perf()
            a = fast.process(d, q)
            out["fast_total"].append(perf() - t0)
            fast_samples["image_pass"].append(a.timings["flying_pixels"])
            for k in fast_samples:
                if k != "image_pass":
                    fast_samples[k].append(a.timings[k])
        for d, q in frames:
            t0 = perf()
            b = ref.process(d, q)
            out["ref_total"].append(perf() - t0)
            for k in stage_keys:
                ref_samples[k].append(b.timings[k])
        for i, (d, q) in enumerate(frames):
            if baseline_every and (rep * len(frames) + i) % baseline_every == 0:
                t0 = perf()
                paper.process(d, q)
                out["paper"].append(perf() - t0)
    # the fused pass's three stages, each alone (the flying-pixel filter with the conversion to
    # metres; deprojection of every kept pixel, as if there were no crop; the crop of those)
    keep = np.zeros((intr.height, intr.width), dtype=np.uint8)
    z_padded = np.zeros((intr.height + 2, intr.width + 2))  # the border stays 0: no neighbour
    cloud_out = np.empty((intr.height * intr.width, 3))  # every kept pixel, no crop
    rays = np.ascontiguousarray(intr.rays)
    no_lower = np.zeros_like(f._z_lower)
    no_upper = np.full_like(f._z_upper, np.inf)
    masks, clouds = [], []
    for d, _ in frames:
        arr, scale = f._depth_scale(d)
        K.fill_depth(arr, scale, intr.min_depth, intr.max_depth, z_padded)
        K.flying_mask(z_padded, 0.015, 0.015, 0.5, no_lower, no_upper, keep, f._column)
        masks.append((z_padded.copy(), keep.copy()))
        n = K.deproject(z_padded, rays, keep, f._rotation, f._translation, cloud_out)
        clouds.append(cloud_out[:n].copy())
    cropped = np.empty_like(cloud_out)
    K.crop(clouds[0], len(clouds[0]), f._lower, f._upper, cropped)  # load it before timing it
    split = {"flying_pixels": [], "deproject": [], "crop": []}
    for rep in range(reps):
        for d, _ in frames:
            arr, scale = f._depth_scale(d)
            t0 = perf()
            K.fill_depth(arr, scale, intr.min_depth, intr.max_depth, z_padded)
            K.flying_mask(z_padded, 0.015, 0.015, 0.5, no_lower, no_upper, keep, f._column)
            split["flying_pixels"].append(perf() - t0)
        for z, mask in masks:
            t0 = perf()
            K.deproject(z, rays, mask, f._rotation, f._translation, cloud_out)
            split["deproject"].append(perf() - t0)
        for cloud in clouds:
            t0 = perf()
            K.crop(cloud, len(cloud), f._lower, f._upper, cropped)
            split["crop"].append(perf() - t0)
    out["fast_stages"] = {k: stats(v) for k, v in {**split, **fast_samples}.items()}
    out["ref_stages"] = {k: stats(v) for k, v in ref_samples.items()}
    out["fast_total"] = stats(out["fast_total"])
    out["ref_total"] = stats(out["ref_total"])
    out["paper"] = stats(out["paper"])
    return out


def baseline_controller(robot, task, params: ControlParams):
    """The controller of before the per-joint limits, whole: ``benchmarks/baseline_control.py``
    (the original commit's ``mjca/control.py``) running ``benchmarks/baseline_control_kernels.py``
    (its compiled step: the limits scale the whole joint vector), loaded inside the ``mjca``
    package so that its relative imports resolve; the old code path, timed in the same process
    as the new one. Its own ``ControlParams`` (the old defaults, 7.5 rad/s^2 for every joint)."""
    import importlib.util

    def load(name: str, path: Path, replace: tuple[str, str] | None = None):
        full = f"mjca.{name}"
        if full in sys.modules:
            return sys.modules[full]
        source = path.read_text()
        if replace:
            source = source.replace(*replace)
        spec = importlib.util.spec_from_loader(full, loader=None, origin=str(path))
        module = importlib.util.module_from_spec(spec)
        module.__file__ = str(path)
        sys.modules[full] = module
        exec(compile(source, str(path), "exec"), module.__dict__)
        return module

    # compiled afresh (no on-disk cache for a module loaded from source this way)
    load("_baseline_control_kernels", HERE / "baseline_control_kernels.py", ("cache=True", "cache=False"))
    old = load("_baseline_control", HERE / "baseline_control.py",
               ("from . import _control_kernels", "from . import _baseline_control_kernels as _control_kernels"))
    return old.Controller(robot, task, old.ControlParams(rho=params.rho))


def time_controller(loop, depth, qs, steps: int) -> dict:
    """Controller.step in task (no obstacle in reach) and avoid (a hand near the wrist), with
    the per-joint limits and, interleaved step by step, with the controller of before them."""
    robot = loop.robot
    pipe = mjca.Pipeline(robot, loop.intrinsics, loop.T_base_camera)
    results = [pipe.process(d, q) for d, q in zip(depth, qs)]
    near = min(results, key=lambda r: r.distance.distance)
    far = max(results, key=lambda r: r.distance.distance if np.isfinite(r.distance.distance) else 1e9)
    out = {}
    for name, result in (("task", far), ("avoid", near)):
        q = result.q
        task = HoldTask.from_configuration(robot, q)
        controllers = {"new": Controller(robot, task, ControlParams()),
                       "old": baseline_controller(robot, task, ControlParams())}
        dt = controllers["new"].params.dt
        samples = {k: [] for k in controllers}
        states = {k: set() for k in controllers}
        for i in range(steps):
            t = (i + 1) * dt
            for key in (("new", "old") if i % 2 else ("old", "new")):  # alternate who goes first
                controller = controllers[key]
                if i % 17 == 0:  # a frame every 34 ms, as from a 30 Hz camera
                    controller.update(dataclasses.replace(result, stamp=t), t)
                t0 = time.perf_counter()
                command = controller.step(t, q, t)
                samples[key].append(time.perf_counter() - t0)
                states[key].add(command.state)
        out[name] = stats(samples["new"][200:])
        out[name]["states"] = sorted(states["new"])
        out[name]["distance"] = float(result.distance.distance)
        out[name]["baseline"] = stats(samples["old"][200:])
        out[name]["baseline"]["states"] = sorted(states["old"])
        out[name]["ratio"] = out[name]["median"] / out[name]["baseline"]["median"]
    return out


def controller_lines(ctl: dict) -> list[str]:
    """The controller's section of RESULTS.md."""
    lines = [
        "## One controller step",
        "",
        "`Controller.step` (500 Hz, the frame's forces held, a new frame every 17 steps), microseconds per call, "
        "with the per-joint limits and, interleaved step by step in the same run, with the controller of before them "
        "(`benchmarks/baseline_control.py` and `baseline_control_kernels.py`, the original commit's code: one module, "
        "the limits scaling the whole vector):",
        "",
        "| state | median | p95 | p99 | min | before: median | ratio of medians |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name in ("task", "avoid"):
        c = ctl[name]
        lines.append(f"| {name} (held distance {c['distance']:.3f} m; states seen: {', '.join(c['states'])}) | "
                     f"{us(c['median'])} | {us(c['p95'])} | {us(c['p99'])} | {us(c['min'])} | "
                     f"{us(c['baseline']['median'])} | {c['ratio']:.3f} |")
    worst = max(ctl[n]["median"] for n in ("task", "avoid"))
    ratio = max(ctl[n]["ratio"] for n in ("task", "avoid"))
    lines += [
        "",
        f"Target: median <= 50 microseconds ({'met' if worst <= 50e-6 else 'NOT met'}: {us(worst)}); "
        f"per-joint limits within 10 % of the step before them ({'met' if ratio <= 1.10 else 'NOT met'}: "
        f"ratio {ratio:.3f}).",
    ]
    return lines


FIRST_CALL = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import mjca
t1 = time.perf_counter()
robot = mjca.Robot.load("panda")
intr = mjca.CameraIntrinsics.kinect_v2()
T = mjca.look_at((1.8, 0.0, 0.9), (0.4, 0.0, 0.4))
ref = mjca.Pipeline(robot, intr, T, mjca.PipelineParams(backend="reference"))
data = np.load(sys.argv[1])
d, q = data["depth"][0], data["q"][0]
t2 = time.perf_counter()
fast = mjca.Pipeline(robot, intr, T)
t3 = time.perf_counter()
fast.process(d, q)
t4 = time.perf_counter()
samples = []
for i in range(20):
    a = time.perf_counter(); fast.process(d, q); samples.append(time.perf_counter() - a)
result = fast.process(d, q, 0.002)
t5 = time.perf_counter()
controller = mjca.Controller(robot, mjca.HoldTask.from_configuration(robot, q))
t6 = time.perf_counter()
controller.update(result, 0.002)
steps = []
for i in range(21):
    t = 0.002 * (i + 1)
    a = time.perf_counter(); controller.step(t, q, t); steps.append(time.perf_counter() - a)
print(json.dumps({"import": t1 - t0, "robot_and_reference_pipeline": t2 - t1, "fast_pipeline": t3 - t2,
                  "first_frame": t4 - t3, "steady_frame": float(np.median(samples)),
                  "controller": t6 - t5, "first_step": steps[0], "steady_step": float(np.median(steps[1:]))}))
"""


def first_calls(frames_path: Path) -> dict:
    """Fresh interpreters: with an empty numba cache (compile) and then with it warm (load)."""
    out = {}
    with tempfile.TemporaryDirectory() as cache_dir:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
        for name in ("cold cache (compile)", "warm cache (load)"):
            run = subprocess.run([sys.executable, "-c", FIRST_CALL, str(frames_path)], env=env, capture_output=True,
                                 text=True, cwd=str(ROOT))
            if run.returncode != 0:
                raise RuntimeError(run.stderr)
            out[name] = json.loads(run.stdout.strip().splitlines()[-1])
    return out


def recording(seconds: int) -> Path:
    path = CACHE / f"bench{seconds}s-v{RECORDING_VERSION}.mcap"
    if not path.is_file():
        CACHE.mkdir(exist_ok=True)
        print(f"simulating the {seconds} s recording for mjca filter (once; cached in {path}) ...", flush=True)
        t0 = time.perf_counter()
        simulate(benchmark_scenario(float(seconds)), path)
        print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)
    return path


# Runs a command and prints its peak resident memory (KB) as the last line. A small process of
# its own, so that the peak is the command's: a child forked straight from this (large)
# interpreter would count this interpreter's memory too until it execs (vfork).
_PEAK_RSS = (
    "import resource, subprocess, sys; code = subprocess.call(sys.argv[1:]); "
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, flush=True); sys.exit(code)"
)


def run_filter(path: Path, models_cache: Path, backend: str = "fast") -> dict:
    """``mjca filter`` in a subprocess: wall time, its own frames/s line, peak resident memory.
    ``models_cache``: its ``MJCA_CACHE_DIR`` (the encoded robot meshes: empty, the first run
    encodes them; then read)."""
    mjca_cmd = Path(sys.executable).parent / "mjca"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.mcap"
        cmd = [str(mjca_cmd), "filter", str(path), "-o", str(out), "--backend", backend]
        cold = not any(models_cache.glob("robot-models-*.bin"))
        env = dict(os.environ, MJCA_CACHE_DIR=str(models_cache))
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-c", _PEAK_RSS, *cmd], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, cwd=str(ROOT), env=env)
        wall = time.perf_counter() - t0
        if run.returncode != 0:
            raise RuntimeError(f"{shlex.join(cmd)} failed:\n{run.stdout}")
        size = out.stat().st_size
    lines = run.stdout.strip().splitlines()
    peak_kb = int(lines[-1])
    line = [s for s in lines if s.startswith("wrote ")][-1]
    frames = int(line.split(": ", 1)[1].split(" frames")[0])
    tail = line.rsplit("; ", 1)[1]  # "2.8 s, 108.4 frames/s"
    loop_s = float(tail.split(" s,")[0])
    return {
        "frames": frames,
        "wall_s": wall,
        "loop_s": loop_s,
        "fps_loop": float(tail.split(", ")[1].split(" frames/s")[0]),
        "fps_wall": frames / wall,
        "peak_rss_mb": peak_kb / 1024.0,
        "output_mb": size / 2**20,
        "line": line,
        "models": "encoded (cold cache)" if cold else "read (warm cache)",
    }


def filter_available() -> bool:
    mjca_cmd = Path(sys.executable).parent / "mjca"
    try:
        run = subprocess.run([str(mjca_cmd), "filter", "--help"], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return run.returncode == 0


# --------------------------------------------------------------------------- report


def report(args, info, load, frames, stage, ctl, first, filt, started) -> str:
    fs, rs = stage["fast_stages"], stage["ref_stages"]
    ft, rt, pt = stage["fast_total"], stage["ref_total"], stage["paper"]
    counts = stage["counts"]
    lines = [
        "# mjca benchmarks",
        "",
        f"Made by `{args.command}` on {started:%Y-%m-%d %H:%M} UTC "
        f"({'quick' if args.quick else 'full'} run, {time.perf_counter() - args.t0:.0f} s).",
        "",
        "## Machine",
        "",
        f"- CPU: {info['cpu']}, {info['cores']} cores ({info['usable cores']} usable)",
        f"- Python {info['python']}, numpy {info['numpy']}, numba {info['numba']}, Open3D {info['open3d']}, "
        f"Pinocchio {info['pinocchio']}; {info['platform']}",
        f"- load average (1, 5, 15 min) before: {load[0][0]:.2f}, {load[0][1]:.2f}, {load[0][2]:.2f}; "
        f"after: {load[1][0]:.2f}, {load[1][1]:.2f}, {load[1][2]:.2f}"
        + (" -- a shared machine: other jobs ran beside this one, so absolute times are inflated and spread; "
           "the ratios below come from one run, the pipelines alternating" if max(load[0][0], load[1][0]) > 1.0 else ""),
        "",
        "## Frames",
        "",
        f"{frames['n']} Kinect V2 frames (512 x 424, uint16 mm, Kinect V2 noise) rendered by the simulator: the Panda "
        "moving (every joint on its own sine), two 5 cm hands (one from above towards the end-effector, one from the "
        "side towards the elbow), a room (floor, back and side walls); `benchmarks/scenario.py`. Points per stage "
        "(median over the frames): "
        + ", ".join(f"{k} {int(np.median([c[k] for c in counts]))}" for k in counts[0]) + ".",
        "",
        "Every frame gave the same counts after every stage on both backends (checked in this run; "
        "`tests/test_fast_path.py` checks points, distances and forces).",
        "",
        "## The whole frame (depth image and joint state in, joint forces out)",
        "",
        f"Wall time per frame, ms ({ft['n']} frames: {args.reps} passes over the frame set after a warm-up pass; "
        f"the baseline on {pt['n']} of them; each pipeline in its own block per pass, the blocks alternating):",
        "",
        "| pipeline | median | p95 | p99 | min | median vs fast |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
        f"| fast path (default, `backend = \"fast\"`) | {ms(ft['median'])} | {ms(ft['p95'])} | {ms(ft['p99'])} | {ms(ft['min'])} | 1 |",
        f"| reference path (`backend = \"reference\"`, Open3D, crop first) | {ms(rt['median'])} | {ms(rt['p95'])} | {ms(rt['p99'])} | {ms(rt['min'])} | {rt['median'] / ft['median']:.1f}x |",
        f"| paper-literal baseline (Open3D voxel 2 cm + outlier removal on the whole room, no crop first) | {ms(pt['median'])} | {ms(pt['p95'])} | {ms(pt['p99'])} | {ms(pt['min'])} | **{pt['median'] / ft['median']:.0f}x** |",
        "",
        f"Targets: median <= 2 ms ({'met' if ft['median'] <= 2e-3 else 'NOT met'}: {ms(ft['median'])} ms), "
        f"p99 <= 5 ms ({'met' if ft['p99'] <= 5e-3 else 'NOT met'}: {ms(ft['p99'])} ms), "
        f">= 40x faster than the paper-literal baseline ({'met' if pt['median'] / ft['median'] >= 40 else 'NOT met'}: "
        f"{pt['median'] / ft['median']:.0f}x).",
        "",
        "## Stages",
        "",
        "Wall time per stage, ms, as `Pipeline.process` reports it (`FrameResult.timings`) in the runs above. The fast "
        "path does the first four stages in one pass over the image (`image pass`, the voxel grid fed in chunks: its own "
        "row reads 0); for comparison each of the first three is "
        "also timed alone, in a block of its own (the flying-pixel filter with the conversion to metres, over the whole "
        "image; the deprojection of every kept pixel, as if there were no crop; the crop of those points).",
        "",
        "| stage | fast median | fast p95 | fast p99 | reference median | reference p95 | reference p99 | ratio (median) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    names = {"flying_pixels": "flying-pixel filter", "deproject": "deprojection (to the base frame)", "crop": "crop",
             "image_pass": "image pass (flying pixels + deprojection + crop + voxel grid, fused)", "voxel": "voxel grid (2 cm)",
             "outliers": "statistical outlier removal (m = 20, k = 3)",
             "self_filter": "self-filter (kinematics, capsules, meshes)", "isolated": "isolated obstacle points",
             "distance": "distance (SPEC 4)",
             "forces": "forces (SPEC 5-6)"}
    for k in fs:
        names.setdefault(k, k.replace("_", " "))

    def ratio(slow: float, fast: float) -> str:
        # a stage timed as 0 (forces: measured on the distance's projection, under "distance")
        return f"{slow / fast:.1f}x" if fast > 0 else "-"
    for k, label in ((k, names[k]) for k in fs):
        a = fs[k]
        if k in rs:
            b = rs[k]
            lines.append(f"| {label} | {ms(a['median'])} | {ms(a['p95'])} | {ms(a['p99'])} | {ms(b['median'])} | "
                         f"{ms(b['p95'])} | {ms(b['p99'])} | {ratio(b['median'], a['median'])} |")
        else:
            ref_sum = sum(rs[s]["median"] for s in ("flying_pixels", "deproject", "crop", "voxel"))
            lines.append(f"| {label} | {ms(a['median'])} | {ms(a['p95'])} | {ms(a['p99'])} | ({ms(ref_sum)}, the sum) | | | "
                         f"{ref_sum / a['median']:.1f}x |")
    lines += [
        "",
        *controller_lines(ctl),
        "",
        "## First calls",
        "",
        "Fresh interpreters, seconds: `import mjca`; loading the robot and building a reference `Pipeline`; building the "
        "fast `Pipeline` (numba kernels: compiled into an empty cache, or loaded from it, plus a warm-up on a synthetic "
        "frame); its first frame; a steady frame (median of 20); building a `Controller` (its numba kernels, compiled "
        "or loaded, run once on scratch state); its first step; a steady step (median of 20).",
        "",
        "| numba cache | import mjca | robot + reference pipeline | fast pipeline | first frame | steady frame "
        "| controller | first step | steady step |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, c in first.items():
        lines.append(f"| {name} | {c['import']:.2f} | {c['robot_and_reference_pipeline']:.2f} | {c['fast_pipeline']:.2f} | "
                     f"{c['first_frame'] * 1e3:.1f} ms | {c['steady_frame'] * 1e3:.2f} ms | {c['controller']:.2f} | "
                     f"{us(c['first_step'])} us | {us(c['steady_step'])} us |")
    lines += [
        "",
        "The kernels are cached by numba (`cache=True`) beside their modules, `mjca/_kernels/` (one module a "
        "stage) and `mjca/_control_kernels.py` (`mjca/_kernels/__pycache__`, `mjca/__pycache__`), or in numba's user-wide cache where that is not writable; `NUMBA_CACHE_DIR` moves it.",
        "",
        "## mjca filter",
        "",
    ]
    if filt is None:
        lines.append("Skipped: `mjca filter --help` did not work here.")
    else:
        lines += [
            "Recordings of the same scene (hexagon task, two hands, room, noise; 30 Hz depth, 500 Hz joint states, "
            "with the simulator's ground truth), simulated once and cached in `benchmarks/.cache/`. `mjca filter REC -o "
            "OUT` in a subprocess, all outputs written (Foxglove scene, JSON channels, a command per 500 Hz control "
            "step, /sim passthrough). Frames per second: frames over the processing loop's time (the line `mjca filter` "
            "prints) and over the whole process (start-up included). Peak resident memory of the `mjca filter` process "
            "(`getrusage(RUSAGE_CHILDREN)` in a small parent of its own). The robot's meshes: the first run encodes "
            "them into an empty models cache (`MJCA_CACHE_DIR`), the later runs read them from it.",
            "",
            "| recording | backend | robot meshes | frames | frames/s (loop) | frames/s (whole process) | wall, s "
            "| peak RSS, MB | output, MB |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for name, r in filt.items():
            lines.append(f"| {name} | {r['backend']} | {r['models']} | {r['frames']} | {r['fps_loop']:.0f} | "
                         f"{r['fps_wall']:.0f} | {r['wall_s']:.1f} | {r['peak_rss_mb']:.0f} | {r['output_mb']:.1f} |")
        fast_runs = {k: v for k, v in filt.items() if v["backend"] == "fast"}
        if "10 s" in fast_runs and "60 s" in fast_runs:
            a, b = fast_runs["10 s"], fast_runs["60 s"]
            growth = b["peak_rss_mb"] / a["peak_rss_mb"] - 1
            first_run = fast_runs.get("10 s, first run")
            also = "" if first_run is None else f"; {first_run['fps_loop']:.0f} on the first run, encoding the meshes"
            fps_met = "met" if min(a["fps_loop"], b["fps_loop"]) >= 150 else "NOT met"
            rss_met = "met" if max(a["peak_rss_mb"], b["peak_rss_mb"]) <= 600 else "NOT met"
            lines += [
                "",
                f"Targets: >= 150 frames/s ({fps_met}: {a['fps_loop']:.0f} and {b['fps_loop']:.0f} in the loop{also}), "
                f"peak memory <= 600 MB ({rss_met}), the 60 s peak within 10 % of the 10 s one "
                f"({'met' if abs(growth) <= 0.10 else 'NOT met'}: {100 * growth:+.1f} %).",
            ]
    lines.append("")
    return "\n".join(lines)


SIM_SCENARIOS = ("exp1", "exp2", "fast")
SIM_HEADING = "## mjca simulate"


def simulation_benchmark(quick: bool, duration: float | None = None) -> dict:
    """Section 7's measurements: the three scenarios on the three paths, then one core."""
    import simulation

    duration = 3.0 if quick else duration
    load = os.getloadavg()
    rows = simulation.run(SIM_SCENARIOS, duration)
    print("  one core (taskset -c 0) ...", flush=True)
    single = simulation.one_core(SIM_SCENARIOS[0], duration)
    return {"rows": rows, "one_core": single, "load": (load, os.getloadavg()), "duration": duration}


def simulation_report(sim: dict) -> list[str]:
    import simulation

    rows = list(sim["rows"]) + list(sim["one_core"] or [])
    (l0, l1) = sim["load"]
    lines = [
        SIM_HEADING,
        "",
        "The closed loop of `mjca simulate` (`mjca.sim.loop.simulate`: 500 Hz control, ground truth at every "
        "control step, 30 Hz Kinect V2 frames rendered with noise, the pipeline, the recording written) on bundled "
        "scenarios" + (f" (their first {sim['duration']:g} s)" if sim["duration"] else "")
        + ", three paths one after the other in this process: fast (the default: each frame's rendering, noise and "
        "pipeline in a thread beside the control steps up to its arrival, the writer's compression in another), "
        "serial (the same code, each frame made at the step it is taken: `simulate(..., overlap=False)`) and "
        "reference (`simulate(..., reference=True)`: every mesh into a new Open3D scene and every ray cast per frame, "
        "the noise model in numpy, the clearances obstacle by obstacle in Python: today's path, the code before "
        "issue 12). Real-time factor: simulated seconds over wall seconds of the loop (above 1: faster than real "
        "time); CPU: the process's CPU seconds (all threads) per simulated second, set-up excluded; per stage, "
        "simulated seconds over the stage's own seconds, with its share of the loop in brackets "
        "(`benchmarks/simulation.py` times each stage's calls with `perf_counter`, in the thread that runs them: on "
        "the fast path rendering, noise and pipeline run beside the rest, so a row's shares add up to more than "
        "100 %; writing is `SessionWriter` and the ROS 2 encoding, waiting is the main thread waiting for a frame, "
        "other is the main thread's own Python). Set-up: `ClosedLoop` (robot, pipeline, kernels from their cache, "
        "the static hits). "
        f"Load average (1 min) {l0[0]:.2f} before, {l1[0]:.2f} after"
        + (" -- a shared machine: other jobs ran beside this one, so the absolute figures are low; the ratios "
           "between the paths come from the same run" if max(l0[0], l1[0]) > 1.0 else "") + ".",
        "",
        *simulation.table(rows),
        "",
    ]
    for r in sim["rows"]:
        if "same_bytes_as_serial" in r:
            serial = next(x for x in sim["rows"] if x["scenario"] == r["scenario"] and x["path"] == "serial")
            lines.append(f"- {r['scenario']}: the fast path {serial['loop_s'] / r['loop_s']:.2f}x the serial one's "
                         f"speed; their recordings byte for byte the same: "
                         f"{'yes' if r['same_bytes_as_serial'] else 'NO'}.")
        if "difference" in r:
            ref = next(x for x in sim["rows"] if x["scenario"] == r["scenario"] and x["path"] == "reference")
            lines.append(f"- {r['scenario']}: the fast path {ref['loop_s'] / r['loop_s']:.1f}x the reference's speed; "
                         f"recordings compared: depth images differ by at most {r['difference']['depth_mm']} mm, "
                         f"clearances by at most {r['difference']['clearance_m']:.2g} m "
                         f"(`tests/test_sim_speed_equivalence.py` holds them equal).")
    lines.append("")
    return lines


def _splice(path: Path, section: list[str]) -> str:
    """RESULTS.md with its simulation section replaced (or appended)."""
    text = path.read_text() if path.is_file() else "# mjca benchmarks\n"
    head, found, rest = text.partition(SIM_HEADING)
    tail = ""
    if found:
        after = rest.split("\n## ", 1)
        tail = "\n## " + after[1] if len(after) == 2 else ""
    return head.rstrip("\n") + "\n\n" + "\n".join(section).rstrip("\n") + "\n" + tail


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions; no 60 s recording")
    parser.add_argument("--reps", type=int, default=None, help="passes over the frame set (default 10, quick 2)")
    parser.add_argument("--out", type=Path, default=HERE / "RESULTS.md", help="the markdown file to write")
    parser.add_argument("--no-filter", action="store_true", help="skip the mjca filter benchmark")
    parser.add_argument("--no-simulation", action="store_true", help="skip the mjca simulate benchmark")
    parser.add_argument("--sim-duration", type=float, default=None,
                        help="simulate only the scenarios' first seconds (default: whole)")
    parser.add_argument("--simulation-only", action="store_true",
                        help="only the mjca simulate benchmark, replacing its section in --out")
    parser.add_argument("--controller-only", action="store_true",
                        help="time the controller step only (beside the step of before the per-joint limits) "
                             "and print its table; RESULTS.md is left as it is")
    args = parser.parse_args(argv)
    args.t0 = time.perf_counter()
    args.reps = args.reps or (2 if args.quick else 10)
    args.command = "make bench" if os.environ.get("MJCA_BENCH_VIA_MAKE") else "python benchmarks/run.py " + " ".join(
        argv if argv is not None else sys.argv[1:])
    args.command = args.command.strip()
    started = datetime.datetime.now(datetime.timezone.utc)
    load_before = os.getloadavg()
    info = machine()
    print(f"mjca benchmarks on {info['cpu']} ({info['cores']} cores), load {load_before[0]:.2f}", flush=True)
    if args.simulation_only:
        print("mjca simulate: fast, serial and reference paths ...", flush=True)
        args.out.write_text(_splice(args.out, simulation_report(simulation_benchmark(args.quick, args.sim_duration))))
        print(f"wrote {args.out} (its {SIM_HEADING!r} section)")
        return 0

    loop = ClosedLoop(benchmark_scenario(10.0))
    depth, qs, _ = rendered_frames(loop)
    if args.controller_only:
        ctl = time_controller(loop, depth, qs, 2000 if args.quick else 6000)
        print("\n".join(controller_lines(ctl)))
        return 0
    frames_path = CACHE / f"frames-v{FRAME_SET_VERSION}-{N_FRAMES}.npz"
    print(f"{len(depth)} frames; timing the frame path ({args.reps} passes) ...", flush=True)
    stage = time_frames(loop, depth, qs, args.reps, baseline_every=4 if args.quick else 2)
    print(f"  fast median {ms(stage['fast_total']['median'])} ms, reference {ms(stage['ref_total']['median'])} ms, "
          f"paper-literal {ms(stage['paper']['median'])} ms", flush=True)
    print("timing the controller ...", flush=True)
    ctl = time_controller(loop, depth, qs, 2000 if args.quick else 6000)
    print("first calls (fresh interpreters) ...", flush=True)
    first = first_calls(frames_path)
    filt = None
    if args.no_filter:
        print("mjca filter: skipped (--no-filter)")
    elif not filter_available():
        print("mjca filter: skipped, `mjca filter --help` does not work here", flush=True)
    else:
        filt = {}
        with tempfile.TemporaryDirectory() as models_cache:
            runs = [("10 s, first run", 10), ("10 s", 10)] + ([] if args.quick else [("60 s", 60)])
            for name, seconds in runs:
                path = recording(seconds)
                print(f"mjca filter on the {seconds} s recording ...", flush=True)
                filt[name] = dict(run_filter(path, Path(models_cache)), backend="fast")
                print(f"  {filt[name]['line']}; peak RSS {filt[name]['peak_rss_mb']:.0f} MB", flush=True)
            path = recording(10)
            filt["10 s (reference)"] = dict(run_filter(path, Path(models_cache), "reference"), backend="reference")
    sim = None
    if not args.no_simulation:
        print("mjca simulate: fast, serial and reference paths ...", flush=True)
        sim = simulation_benchmark(args.quick, args.sim_duration)
    text = report(args, info, (load_before, os.getloadavg()), {"n": len(depth)}, stage, ctl, first, filt, started)
    if sim is not None:
        text = text.rstrip("\n") + "\n\n" + "\n".join(simulation_report(sim))
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
