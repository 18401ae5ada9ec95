"""The simulator's speed: real-time factor per stage and in total, fast path beside the reference.

    .venv/bin/python benchmarks/simulation.py exp1 exp2 fast        # prints a markdown table
    .venv/bin/python benchmarks/simulation.py exp1 --duration 3     # the first 3 s only
    .venv/bin/python benchmarks/simulation.py exp1 --path fast --path serial

Four paths: ``fast`` (the default of a scenario of 2 s or more: each frame made in a process of
its own beside the control steps up to its arrival, ``simulate(..., process=True)``), ``thread``
(the same in a thread of this process: ``process=False``), ``serial`` (the same code, each frame
made at the step it is taken: ``simulate(..., overlap=False)``) and ``reference``
(``simulate(..., reference=True)``: the plain code before issue 12). On the fast path the frames
process times its own stages (``ProcessFrames.stats``: each stage's CPU and wall seconds, its
image encoding counted as writing, the rest of its CPU as threads; its imports and set-up
apart, as ``child_setup_cpu_s`` in ``--json``); the CPU column adds its CPU to this process's.

``mjca.sim.loop.simulate`` runs a scenario with its stages timed from outside: the methods that
make up each stage are wrapped with ``time.perf_counter`` clocks (exclusive time: a stage called
inside another counts for itself only), so the library is timed exactly as it runs:

- rendering: ``ClosedLoop.render`` (posing the meshes, ray casting), the noise excluded;
- noise: ``KinectV2Noise.apply`` and ``to_millimetres`` (the fast path's fused kernel);
- ground truth: ``ClosedLoop.truth`` (the clearances and the end-effector point) and
  ``closing_speed``;
- pipeline: ``Pipeline.process``; control: ``Controller.step`` and ``update``;
- writing: the ``SessionWriter`` and ``Ros2Encoder`` calls, the obstacles' scene and the close;
- waiting: the main thread waiting for a frame made in the frames' thread (fast path);
  on the process path the frames process's own wait for the next submission is printed
  beside it (``ProcessFrames.stats['idle']``, ``child_idle_s`` in ``--json``): which side waits;
- other: the rest of the main thread's loop (the arm's integration, the clearance message's
  dict, Python).

On the fast path rendering, noise and the pipeline run in the frames' thread, beside the main
thread's stages: a stage's seconds are the busy seconds of the thread that runs it, so a row's
shares add up to more than 100 %; ``other`` is the main thread's loop less its timed stages.
The CPU column is the process's CPU seconds (every thread: the frames', the writer's, Open3D's)
per simulated second, set-up excluded: what the loop costs whatever the machine's load.

The real-time factor of a stage is simulated seconds over that stage's wall seconds (the total's
is simulated over the whole loop's); ``setup`` (``ClosedLoop``: robot, pipeline, numba kernels
from their cache; on the fast path also the wait for the frames process's own set-up,
``ProcessFrames.wait_ready``) is reported apart. The two paths run one after the other in this process, each
on the same scenario and seed, and their recordings are compared (depth images and clearances).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

STAGES = ("rendering", "noise", "ground truth", "pipeline", "control", "writing", "waiting", "other")
PATHS = ("fast", "thread", "serial", "reference")


class StageClock:
    """Exclusive wall time per stage and thread: nested timed calls are charged to their own
    stage; ``main`` holds the main thread's share of ``seconds``."""

    def __init__(self):
        import threading

        self.seconds = dict.fromkeys(STAGES, 0.0)
        self.cpu = dict.fromkeys(STAGES, 0.0)  # the calling thread's CPU seconds (time.thread_time)
        self.main = dict.fromkeys(STAGES, 0.0)
        self.main_cpu = dict.fromkeys(STAGES, 0.0)
        self.calls = dict.fromkeys(STAGES, 0)
        self._local = threading.local()
        self._main_thread = threading.main_thread()
        self._lock = threading.Lock()

    def wrap(self, stage: str, func, *, main_only: bool = False):
        import threading

        perf, thread_cpu = time.perf_counter, time.thread_time
        local, seconds, main, calls, lock = self._local, self.seconds, self.main, self.calls, self._lock
        cpu, main_cpu = self.cpu, self.main_cpu
        main_thread = self._main_thread

        def timed(*args, **kwargs):
            on_main = threading.current_thread() is main_thread
            if main_only and not on_main:
                return func(*args, **kwargs)
            stack = local.__dict__.setdefault("stack", [])
            frame = [0.0, 0.0]  # wall and CPU time spent in nested timed calls
            stack.append(frame)
            t0, c0 = perf(), thread_cpu()
            try:
                return func(*args, **kwargs)
            finally:
                elapsed, used = perf() - t0, thread_cpu() - c0
                stack.pop()
                with lock:
                    seconds[stage] += elapsed - frame[0]
                    cpu[stage] += used - frame[1]
                    if on_main:
                        main[stage] += elapsed - frame[0]
                        main_cpu[stage] += used - frame[1]
                    calls[stage] += 1
                if stack:
                    stack[-1][0] += elapsed
                    stack[-1][1] += used

        timed.__wrapped__ = func
        return timed


def _patches(clock: StageClock):
    """(owner, attribute, stage) of every timed callable."""
    import mjca.sim.loop as loop_module
    from mjca.control import Controller
    from mjca.io.output import SessionWriter
    from mjca.io.ros2_write import Ros2Encoder
    from mjca.pipeline import Pipeline
    from mjca.sim import noise as noise_module
    from mjca.sim.loop import ClosedLoop

    out = [
        (ClosedLoop, "render", "rendering"),
        (noise_module.KinectV2Noise, "apply", "noise"),
        (loop_module, "to_millimetres", "noise"),
        (ClosedLoop, "truth", "ground truth"),
        (ClosedLoop, "clearance", "ground truth"),
        (ClosedLoop, "closing_speed", "ground truth"),
        (Pipeline, "process", "pipeline"),
        (Controller, "step", "control"),
        (Controller, "update", "control"),
        (loop_module, "_obstacle_scene", "writing"),
    ]
    for name in ("noisy_millimetres",):  # the fast path's fused noise kernel, where it exists
        if hasattr(noise_module.KinectV2Noise, name):
            out.append((noise_module.KinectV2Noise, name, "noise"))
    for name in ("write_frame", "write_command", "write_json", "write_proto", "write_raw", "__exit__"):
        out.append((SessionWriter, name, "writing"))
    for name in ("depth_image", "camera_info", "joint_state", "tf_message"):
        out.append((Ros2Encoder, name, "writing"))
    return out


def timed_simulation(scenario, out_path: Path, *, path: str) -> dict:
    """Simulate ``scenario`` into ``out_path`` on ``path`` (one of ``PATHS``) with every stage
    timed; the path's figures."""
    import concurrent.futures

    import mjca.sim.loop as loop_module
    clock = StageClock()
    setup = [0.0, 0.0]  # wall, CPU
    init = loop_module.ClosedLoop.__init__

    def timed_init(self, *args, **kwargs):
        t0, c0 = time.perf_counter(), time.process_time()
        init(self, *args, **kwargs)
        setup[0] += time.perf_counter() - t0
        setup[1] += time.process_time() - c0

    with ExitStack() as stack:
        saved = []
        for owner, name, stage in _patches(clock):
            original = owner.__dict__[name] if name in owner.__dict__ else getattr(owner, name)
            saved.append((owner, name, original))
            setattr(owner, name, clock.wrap(stage, original))
        result = concurrent.futures.Future.result
        saved.append((concurrent.futures.Future, "result", result))
        concurrent.futures.Future.result = clock.wrap("waiting", result, main_only=True)
        saved.append((loop_module.ClosedLoop, "__init__", init))
        loop_module.ClosedLoop.__init__ = timed_init
        try:
            import mjca.sim._frames as frames_module
        except ImportError:  # a baseline before the frames process
            frames_module = None
        if frames_module is not None and hasattr(frames_module.ProcessFrames, "wait_ready"):
            # the wait for the frames process's set-up is set-up (before it, the loop began
            # beside that set-up and waited for it at its first frame)
            ready = frames_module.ProcessFrames.wait_ready
            saved.append((frames_module.ProcessFrames, "wait_ready", ready))

            def timed_ready(self):
                t0, c0 = time.perf_counter(), time.process_time()
                ready(self)
                setup[0] += time.perf_counter() - t0
                setup[1] += time.process_time() - c0

            frames_module.ProcessFrames.wait_ready = timed_ready
        stack.callback(lambda: [setattr(o, n, f) for o, n, f in saved])
        parameters = inspect.signature(loop_module.simulate).parameters
        kwargs = {}
        if path == "reference" and "reference" in parameters:
            kwargs["reference"] = True
        if path == "serial" and "overlap" in parameters:
            kwargs["overlap"] = False
        if "process" in parameters and path in ("fast", "thread"):
            kwargs["process"] = path == "fast"
        child = _child_stats(stack, loop_module)
        t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        summary = loop_module.simulate(scenario, out_path, **kwargs)
        total, cpu, main_cpu = time.perf_counter() - t0, time.process_time() - c0, time.thread_time() - m0
    loop_s = total - setup[0]
    seconds = dict(clock.seconds)
    seconds["other"] = loop_s - sum(v for k, v in clock.main.items() if k != "other")
    stage_cpu = dict(clock.cpu)
    child_cpu = 0.0
    if child:  # the frames process's own clocks (its image encoding is writing)
        child_cpu = child["process"] - child["setup"]
        for kind, out in (("cpu", stage_cpu), ("wall", seconds)):
            for stage, value in child[kind].items():
                out["writing" if stage == "encoding" else stage] += value
        stage_cpu["child threads"] = child_cpu - sum(child["cpu"].values())
    # CPU: "other" is the main thread's outside its timed stages (set-up excluded); "threads" the
    # rest of the process: the frames' thread outside its timed stages, the writer's thread
    # (message records, compression), the noise draws' thread, Open3D's and numpy's workers
    main_loop = main_cpu - setup[1]
    stage_cpu["other"] = main_loop - sum(v for k, v in clock.main_cpu.items() if k != "other")
    stage_cpu["threads"] = (cpu - setup[1]) - main_loop - sum(
        v - clock.main_cpu[k] for k, v in clock.cpu.items() if k != "other")
    if child:  # the child's threads besides its stages: the noise draws', Open3D's
        stage_cpu["threads"] += stage_cpu.pop("child threads")
    return {"total_s": total, "setup_s": setup[0], "loop_s": loop_s, "cpu_s": cpu - setup[1] + child_cpu,
            "parent_cpu_s": cpu - setup[1], "child_cpu_s": child_cpu, "child_setup_cpu_s":
            (child["imports"] + child["setup"]) if child else 0.0, "stages": seconds,
            "stage_cpu": stage_cpu, "child_idle_s": child.get("idle", 0.0) if child else 0.0,
            "calls": clock.calls, "frames": summary.frames, "steps": summary.steps, "duration": scenario.duration,
            "min_clearance_m": summary.min_clearance_m}


def _child_stats(stack: ExitStack, loop_module) -> dict:
    """The frames process's ``stats`` (filled when it closes), through a wrapped ``close``;
    stays empty where the path has none."""
    out: dict = {}
    frames = getattr(loop_module, "ProcessFrames", None)
    if frames is None:
        return out
    close = frames.close

    def closed(self):
        close(self)
        out.update(self.stats)

    frames.close = closed
    stack.callback(setattr, frames, "close", close)
    return out


def compare_recordings(fast: Path, reference: Path) -> dict:
    """Largest depth difference (mm) and clearance difference (m) between two recordings."""
    from mjca.evaluate import read_json_topic

    def depths(path):
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            return [np.frombuffer(bytes(m.data), dtype="<u2").astype(np.int32)
                    for _, _, _, m in reader.iter_decoded_messages(topics=["/kinect2/sd/image_depth"])]

    worst_mm = 0
    a, b = depths(fast), depths(reference)
    if len(a) != len(b):
        return {"depth_mm": float("inf"), "clearance_m": float("inf")}
    for x, y in zip(a, b):
        worst_mm = max(worst_mm, int(np.abs(x - y).max()))
    _, ca = read_json_topic(fast, "/sim/clearance")
    _, cb = read_json_topic(reference, "/sim/clearance")
    worst = 0.0
    for x, y in zip(ca, cb):
        for key in ("clearance_m", "mesh_clearance_m", "static_clearance_m", "ee_error_m"):
            if (x[key] is None) != (y[key] is None):
                worst = float("inf")
            elif x[key] is not None:
                worst = max(worst, abs(x[key] - y[key]))
    return {"depth_mm": worst_mm, "clearance_m": worst if len(ca) == len(cb) else float("inf")}


def run(names, duration: float | None = None, paths=PATHS) -> list[dict]:
    from mjca.sim.scenario import load_scenario

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            scenario = load_scenario(name)
            if duration is not None:
                scenario = dataclasses.replace(scenario, duration=min(duration, scenario.duration))
            outputs = {}
            for path in paths:
                out = Path(tmp) / f"{name}-{path}.mcap"
                print(f"simulating {name} ({scenario.duration:g} s), {path} path ...", file=sys.stderr, flush=True)
                row = timed_simulation(scenario, out, path=path)
                row.update(scenario=name, path=path)
                print(f"  {row['loop_s']:.1f} s loop, real-time factor {scenario.duration / row['loop_s']:.2f}",
                      file=sys.stderr, flush=True)
                rows.append(row)
                outputs[path] = out
            fast = next((r for r in rows[-len(paths):] if r["path"] == "fast"), None)
            if fast is not None and "reference" in outputs:
                fast["difference"] = compare_recordings(outputs["fast"], outputs["reference"])
            if fast is not None and "serial" in outputs:
                fast["same_bytes_as_serial"] = outputs["fast"].read_bytes() == outputs["serial"].read_bytes()
    return rows


def table(rows: list[dict]) -> list[str]:
    """Markdown: one row per scenario and path, the real-time factor per stage and in total."""
    head = ("| scenario | path | simulated, s | loop wall, s | **real-time factor** | CPU s per simulated s | "
            + " | ".join(STAGES) + " | set-up, s |")
    lines = [head, "| --- | --- | ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in STAGES) + " | ---: |"]
    for r in rows:
        d = r["duration"]
        cells = []
        for stage in STAGES:
            s = r["stages"].get(stage, 0.0)
            shown = s > 1e-3 and (stage != "waiting" or s > 0.005 * r["loop_s"])  # a serial path's instant waits: -
            cells.append(f"{d / s:.3g} ({100 * s / r['loop_s']:.0f} %)" if shown else "-")
        cpu = f"{r['cpu_s'] / d:.2f}" if "cpu_s" in r else "-"
        lines.append(f"| {r['scenario']} | {r['path']} | {d:g} | {r['loop_s']:.1f} | **{d / r['loop_s']:.2f}** | "
                     f"{cpu} | " + " | ".join(cells) + f" | {r['setup_s']:.1f} |")
    return lines


CPU_STAGES = ("rendering", "noise", "ground truth", "pipeline", "control", "writing", "other", "threads")


def cpu_table(rows: list[dict]) -> list[str]:
    """Markdown: CPU seconds per simulated second by stage (each thread's own CPU time in the
    stage's calls, ``time.thread_time``: what the stage costs whatever the machine's load)."""
    head = "| scenario | path | **CPU s per simulated s** | " + " | ".join(CPU_STAGES) + " |"
    lines = [head, "| --- | --- | ---: | " + " | ".join("---:" for _ in CPU_STAGES) + " |"]
    for r in rows:
        d = r["duration"]
        cpu = r.get("stage_cpu")
        cells = [f"{cpu[s] / d:.2f}" if cpu is not None and s in cpu else "-" for s in CPU_STAGES]
        lines.append(f"| {r['scenario']} | {r['path']} | **{r['cpu_s'] / d:.2f}** | " + " | ".join(cells) + " |")
    return lines


def baseline_rows(folder: str, name: str, duration: float | None, *, one_core: bool = False) -> list[dict]:
    """The fast path of an older mjca (a folder holding ``git archive COMMIT | tar -x``: its
    own ``benchmarks/simulation.py`` and ``mjca``) on ``name``, in a child process (under
    ``taskset -c 0`` with ``one_core``); its rows, labelled."""
    import json
    import subprocess

    root = Path(folder).resolve()
    script = root / "benchmarks" / "simulation.py"
    if not script.exists():
        raise SystemExit(f"--baseline {folder}: no benchmarks/simulation.py there")
    cmd = (["taskset", "-c", "0"] if one_core else []) + [sys.executable, str(script), name, "--path", "fast",
                                                          "--json"]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    print(f"simulating {name}, the baseline ({root}) ...", file=sys.stderr, flush=True)
    env = dict(os.environ, PYTHONPATH=str(root))
    run = subprocess.run(cmd, capture_output=True, text=True, cwd=str(root), env=env)
    if run.returncode != 0:
        raise RuntimeError(run.stderr)
    rows = json.loads(run.stdout.strip().splitlines()[-1])
    for row in rows:
        row["path"] = "fast, baseline" + (", one core (`taskset -c 0`)" if one_core else "")
    return rows


def one_core(name: str, duration: float | None = None, paths=("fast", "serial")) -> list[dict]:
    """The fast and serial paths on one core (``taskset -c 0``) in a fresh process; [] without
    taskset."""
    import json
    import shutil
    import subprocess

    if shutil.which("taskset") is None:
        return []
    cmd = ["taskset", "-c", "0", sys.executable, str(Path(__file__).resolve()), name, "--json"]
    for path in paths:
        cmd += ["--path", path]
    if duration is not None:
        cmd += ["--duration", str(duration)]
    run = subprocess.run(cmd, capture_output=True, text=True)
    if run.returncode != 0:
        raise RuntimeError(run.stderr)
    rows = json.loads(run.stdout.strip().splitlines()[-1])
    for row in rows:
        row["path"] = f"{row['path']}, one core (`taskset -c 0`)"
    return rows


def main(argv=None) -> int:
    import json

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="*", default=["exp1", "exp2", "fast"])
    parser.add_argument("--duration", type=float, default=None, help="simulate only the first seconds")
    parser.add_argument("--path", choices=PATHS, action="append", help="a path to run (again: several; "
                        "default all three)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON (one line)")
    parser.add_argument("--baseline", metavar="DIR", default=None,
                        help="also run an older mjca's fast path (DIR: `git archive COMMIT | tar -x -C DIR`) before "
                             "each scenario's paths, one process at a time")
    parser.add_argument("--one-core", action="store_true",
                        help="also the first scenario's fast path on one core (`taskset -c 0`; the baseline's too)")
    args = parser.parse_args(argv)
    paths = tuple(args.path) if args.path else PATHS
    load = os.getloadavg()
    rows = []
    for name in args.scenarios:
        if args.baseline:
            rows += baseline_rows(args.baseline, name, args.duration)
        rows += run([name], args.duration, paths)
    if args.one_core and args.scenarios:
        if args.baseline:
            rows += baseline_rows(args.baseline, args.scenarios[0], args.duration, one_core=True)
        rows += one_core(args.scenarios[0], args.duration, paths=("fast",))
    if args.json:
        print(json.dumps(rows))
        return 0
    print("\n".join(table(rows)))
    print()
    print("\n".join(cpu_table(rows)))
    for r in rows:
        if r.get("child_idle_s"):
            print(f"{r['scenario']} ({r['path']}): the parent waited {r['stages']['waiting']:.2f} s for frames, the frames "
                  f"process {r['child_idle_s']:.2f} s for submissions, of a {r['loop_s']:.1f} s loop")
    for r in rows:
        if "difference" in r:
            print(f"{r['scenario']}: fast vs reference: depth {r['difference']['depth_mm']} mm, "
                  f"clearances {r['difference']['clearance_m']:.3g} m")
        if "same_bytes_as_serial" in r:
            print(f"{r['scenario']}: fast and serial recordings byte for byte the same: {r['same_bytes_as_serial']}")
    for r in rows:
        if r["path"].startswith("fast, baseline"):
            mine = next((x for x in rows if x["scenario"] == r["scenario"]
                         and x["path"] == r["path"].replace("fast, baseline", "fast")), None)
            if mine is not None:
                print(f"{r['scenario']} ({r['path'].replace('fast, baseline', 'fast')}): CPU per simulated s "
                      f"{r['cpu_s'] / r['duration']:.2f} (baseline) -> {mine['cpu_s'] / mine['duration']:.2f}, "
                      f"{r['cpu_s'] / mine['cpu_s']:.2f}x less; real-time factor {r['duration'] / r['loop_s']:.2f} -> "
                      f"{mine['duration'] / mine['loop_s']:.2f}")
    print(f"load average before {load[0]:.2f}, after {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
