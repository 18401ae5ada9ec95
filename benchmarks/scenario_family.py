"""The defaults' worst case over a seeded family of generated scenarios (issue 16, item 4).

    .venv/bin/python benchmarks/scenario_family.py [--count 20] [--seed 0] [--workers 2]
        [--modes defaults,paper] [--out-dir DIR] [--json rows.json]

Each scenario is drawn from the seed: one obstacle (a sphere of radius 4-8 cm, one in four a
20 x 20 x 4 cm box) coming at 0.3-1.6 m/s onto a point of a drawn segment of the skeleton
(upper arm, forearm or hand, at 20-80 % of its length), from a drawn direction (any azimuth,
0-60 degrees above the horizontal), at one of three postures (home and the bundled scenarios'
two others, ``benchmarks/scenario_paths.py``), seen by one of four camera poses; a hold task.
As ``scenario_paths.py`` solves the bundled ones, the obstacle starts 0.70 m from the envelope
of the arm standing still (>= 0.6) and ends 2.5 cm inside it (static clearance <= -0.02),
stays there 0.6 s and leaves in 0.8 s; the run ends 0.4 s into the leaving (the closest
approach is over by then). A draw whose final pose comes within 5 cm (issue 16's target) of
an immovable part of the arm (the Panda's shoulder, on the first two joints' axes) is drawn
again: no escape can clear it (``fixed_clearance``; seed 0's family0_02 was one, 14 mm at
best; seed 1 has none, seed 2 two, indices 11 and 15). The TOMLs are written to the output folder.

``--bystander D``: the obstacle does not leave; it backs off along its approach to D m from the
envelope of the arm standing still and stands there ``BYSTANDER_STAY`` s (a person who stays
beside the arm), so that the way back to the paused point passes beside it (issue 16: the
return's reference at ``return_speed``, slowed only by speed and separation monitoring). The
rows then also give each run's return error (none: not back in its task at the end).

Modes: ``defaults`` (mjca's defaults: the QP escape with approach speeds) and ``paper``
(``data/params/paper.toml``, the paper's forces law), side by side. Each run is a ``mjca
sweep`` task (``mjca.batch``: simulated, filtered and evaluated in a worker of a dask
LocalCluster). Prints one Markdown row per scenario and the worst case of each mode: the
closest true clearance, collisions and avoid entries. A benchmark, not CI.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "data" / "params" / "paper.toml"
sys.path.insert(0, str(Path(__file__).resolve().parent))

CAMERAS = (  # (position, look_at), base frame, m: the bundled scenarios' three and one from above behind
    ((1.8, 0.0, 0.9), (0.4, 0.0, 0.4)),
    ((1.3, -1.3, 1.2), (0.3, 0.0, 0.4)),
    ((1.3, 1.3, 1.1), (0.3, 0.0, 0.45)),
    ((-0.6, 0.3, 1.7), (0.3, 0.0, 0.4)),
)
SEGMENTS = ("upper arm", "forearm", "hand")


#: s: how long a bystander (``--bystander``) stands beside the arm after backing off; the run
#: ends then (pincer's way back, 1 m at 0.5 m/s and 1 m/s^2, takes 2.5 s).
BYSTANDER_STAY = 4.0

#: m: the clearance an escape must be able to keep (issue 16's target): a draw whose final pose
#: comes nearer than this to an immovable part of the arm is drawn again (``fixed_clearance``).
CLEARABLE = 0.05


def fixed_clearance(shape: str, extra: dict, centre: np.ndarray, q) -> float:
    """m: the obstacle's (at ``centre``) clearance to the arm's immovable parts at q: the
    skeleton points no joint moves (their Jacobian zero: the Panda's shoulder, on the first two
    joints' axes), each a sphere of its capsules' larger radius; inf where none is immovable.
    Whatever the escape, the arm keeps no more than this (family0_02's target was the
    shoulder: 14 mm)."""
    import scenario_paths as paths
    from mjca.sim.truth import envelope_clearance

    q = np.asarray(q, dtype=np.float64)
    skeleton = paths.r.skeleton_points(q)
    still = np.abs(paths.r.skeleton_jacobians(q)).reshape(len(skeleton), -1).max(axis=1) < 1e-9
    radii = np.asarray(paths.r.radii, dtype=np.float64)
    cap = np.maximum(np.r_[radii[:1], radii], np.r_[radii, radii[-1:]])  # each point's capsules' radius
    gaps = [envelope_clearance(paths.spec(shape, extra, centre), 0.0, skeleton[[j, j]], cap[j:j + 1])[0]
            for j in np.flatnonzero(still)]
    return float(min(gaps, default=math.inf))


def draw(index: int, seed: int, bystander: float | None = None) -> dict:
    """The index-th scenario of the family: a dict of its draws and its TOML text.

    Drawn from ``np.random.default_rng([seed, index])``; where the obstacle's final pose would
    come within ``CLEARABLE`` of an immovable part of the arm (``fixed_clearance``: no escape
    can clear it), drawn again from ``[seed, index, 1]``, ``[seed, index, 2]``, ... (so the
    other draws of a family stay as they were). ``redrawn`` in the dict: how many were rejected.
    ``bystander``: the obstacle backs off only to that clearance (m) and stays (the module's
    docstring); the draws are the same.
    """
    import scenario_paths as paths  # the bundled scenarios' path solver (its postures, bisection)

    for attempt in range(100):
        rng = np.random.default_rng([seed, index] if attempt == 0 else [seed, index, attempt])
        postures = {"home": paths.HOME, "A": paths.A, "B": paths.B}
        posture = list(postures)[int(rng.integers(len(postures)))]
        q = postures[posture]
        skeleton = paths.r.skeleton_points(np.array(q))
        k = int(rng.integers(len(SEGMENTS)))
        target = skeleton[k] + rng.uniform(0.2, 0.8) * (skeleton[k + 1] - skeleton[k])
        azimuth, elevation = rng.uniform(0.0, 2 * math.pi), math.radians(rng.uniform(0.0, 60.0))
        u = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                      math.sin(elevation)])
        speed = float(rng.uniform(0.3, 1.6))
        if rng.uniform() < 0.25:
            shape, extra = "box", {"size": [0.2, 0.2, 0.04]}
        else:
            shape, extra = "sphere", {"radius": round(float(rng.uniform(0.04, 0.08)), 3)}
        camera = CAMERAS[int(rng.integers(len(CAMERAS)))]
        end = paths.along(shape, extra, target, u, skeleton, -0.025)
        if fixed_clearance(shape, extra, end, q) >= CLEARABLE:
            break
    else:
        raise RuntimeError(f"no clearable draw for index {index}, seed {seed}")
    start = paths.along(shape, extra, target, u, skeleton, 0.70)
    c_start = float(paths.clearance(shape, extra, start, skeleton))
    c_end = float(paths.clearance(shape, extra, end, skeleton))
    t0, hold, leave = 0.5, 0.6, 0.8  # a duration cut (--duration) keeps the approach
    t1 = t0 + float(np.linalg.norm(start - end)) / speed
    rows = [[0.0, *start], [t0, *start], [t1, *end], [t1 + hold, *end], [t1 + hold + leave, *start]]
    duration = t1 + hold + 0.4
    name = f"family{seed}_{index:02d}"
    stand_clearance = None
    if bystander is not None:
        stand = paths.along(shape, extra, target, u, skeleton, bystander)
        stand_clearance = float(paths.clearance(shape, extra, stand, skeleton))
        back = t1 + hold + leave * float(np.linalg.norm(stand - end) / np.linalg.norm(start - end))
        rows = [[0.0, *start], [t0, *start], [t1, *end], [t1 + hold, *end], [back, *stand]]
        duration = back + BYSTANDER_STAY
        name = f"bystander{seed}_{index:02d}"
    fmt = lambda v: "[" + ", ".join(f"{x:.4f}" for x in v) + "]"  # noqa: E731
    shape_line = f"radius = {extra['radius']}" if shape == "sphere" else f"size = {extra['size']}"
    text = f"""# benchmarks/scenario_family.py, seed {seed}, index {index}: a {shape} at {speed:.2f} m/s onto the
# {SEGMENTS[k]} at posture {posture}, {math.degrees(elevation):.0f} deg above the horizontal;
# clearance at the start {c_start:.3f} m, at the end {c_end:.3f} m (the arm standing still){
"" if stand_clearance is None else f"; it then stands at {stand_clearance:.3f} m"}.
name = "{name}"
duration = {duration:.3f}
seed = {index}

[robot]
config = "panda"
q0 = {fmt(q)}

[camera]
position = {fmt(camera[0])}
look_at = {fmt(camera[1])}
noise = "kinect_v2"

[task]
type = "hold"

[[obstacles]]
name = "obstacle"
shape = "{shape}"
{shape_line}
path = [{", ".join(fmt(row) for row in rows)}]
"""
    return {"name": name, "text": text, "speed_mps": speed, "segment": SEGMENTS[k], "posture": posture,
            "elevation_deg": math.degrees(elevation), "azimuth_deg": math.degrees(azimuth), "shape": shape,
            "camera": CAMERAS.index(camera), "start_clearance_m": c_start, "end_clearance_m": c_end,
            "redrawn": attempt, "stand_clearance_m": stand_clearance}


def _mm(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{1000 * v:.0f}"


def main(argv=None) -> int:
    from mjca.batch import run_sweep, sweep_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=20, help="scenarios in the family")
    ap.add_argument("--seed", type=int, default=0, help="the family's seed")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes")
    ap.add_argument("--modes", default="defaults,paper", help="defaults and/or paper (data/params/paper.toml)")
    ap.add_argument("--out-dir", type=Path, default=Path("/tmp/mjca_family"), help="where the TOMLs and runs go")
    ap.add_argument("--duration", type=float, default=None, help="cut each scenario to this many seconds")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument("--bystander", type=float, default=None, metavar="D",
                    help="the obstacle backs off only to D m from the still arm's envelope and stays there "
                         f"{BYSTANDER_STAY:g} s, beside the way back")
    args = ap.parse_args(argv)
    if args.bystander is not None and not 0.0 < args.bystander < 0.6:
        ap.error(f"--bystander must be in (0, 0.6) m, got {args.bystander}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    drawn = [draw(i, args.seed, args.bystander) for i in range(args.count)]
    files = []
    for d in drawn:
        path = args.out_dir / f"{d['name']}.toml"
        text = d["text"]
        if args.duration is not None:
            text = re.sub(r"^duration = .*$", f"duration = {args.duration}", text, count=1, flags=re.M)
        path.write_text(text)
        files.append(str(path))
        assert d["start_clearance_m"] >= 0.6 and d["end_clearance_m"] <= -0.02, d
    modes = args.modes.split(",")
    per_mode = []
    for mode in modes:
        config = PAPER if mode == "paper" else None
        per_mode.append([dataclasses.replace(task, settings={**task.settings, "mode": mode})
                         for task in sweep_tasks(files, config=config, out_dir=args.out_dir / mode)])
    # scenario-major (each scenario's modes side by side), one run number each (dask's key)
    tasks = [dataclasses.replace(task, run=i) for i, task in enumerate(t for group in zip(*per_mode) for t in group)]
    start = time.perf_counter()

    def progress(done: int, total: int, row: dict) -> None:
        print(f"[{time.perf_counter() - start:6.0f} s] {done}/{total} {row.get('scenario')} {row.get('mode')}: "
              f"clearance {_mm(row.get('min_clearance_m'))} mm, collision {row.get('collision')}, "
              f"entries {row.get('avoid_entries')}, error {row.get('error')}", file=sys.stderr, flush=True)

    result = run_sweep(tasks, workers=args.workers, progress=progress)
    rows = {(r["scenario"], r["mode"]): r for r in result.rows}
    print(f"{args.count} scenarios (seed {args.seed}), {len(result.rows)} runs on {result.workers} workers in "
          f"{time.perf_counter() - start:.0f} s\n")
    stays = args.bystander is not None  # each run's return error too
    head = "| scenario | speed m/s | segment | posture | elevation deg | camera | " + " | ".join(
        f"{m} clearance mm | {m} collision | {m} entries" + (f" | {m} return error mm" if stays else "")
        for m in modes) + " |"
    print(head)
    print("|" + "---|" * (6 + (4 if stays else 3) * len(modes)))
    for d in drawn:
        cells = []
        for m in modes:
            r = rows.get((d["name"], m), {})
            if r.get("error"):
                cells += ["error", "-", "-"] + (["-"] if stays else [])
            else:
                cells += [_mm(r.get("min_clearance_m")), "yes" if r.get("collision") else "no", str(r.get("avoid_entries"))]
                if stays:  # (none: not back in its task at the end)
                    error = r.get("return_error_m")
                    cells.append("not back" if error is None else f"{1000 * error:.2f}")
        print(f"| {d['name']} | {d['speed_mps']:.2f} | {d['segment']} | {d['posture']} | {d['elevation_deg']:.0f} | "
              f"{d['camera']} | " + " | ".join(cells) + " |")
    print()
    for m in modes:
        ok = [r for (name, mode), r in rows.items() if mode == m and not r.get("error")]
        errors = [r for (name, mode), r in rows.items() if mode == m and r.get("error")]
        if not ok:
            print(f"{m}: no finished run")
            continue
        worst = min(ok, key=lambda r: r["min_clearance_m"] if r["min_clearance_m"] is not None else math.inf)
        clearances = [r["min_clearance_m"] for r in ok if r["min_clearance_m"] is not None]
        print(f"{m}: worst closest true clearance {_mm(worst['min_clearance_m'])} mm ({worst['scenario']}); "
              f"median {_mm(float(np.median(clearances)))} mm; collisions {sum(bool(r['collision']) for r in ok)} "
              f"of {len(ok)}; below 50 mm {sum(c < 0.05 for c in clearances)}; avoid entries max "
              f"{max(r['avoid_entries'] or 0 for r in ok)}, > 3 in {sum((r['avoid_entries'] or 0) > 3 for r in ok)}; "
              f"stopped (no escape or watchdog) in {sum((r.get('time_in_state_s.stopped') or 0) > 0 for r in ok)}; "
              f"failed runs {len(errors)}"
              + (f"; back in task {sum(r.get('return_error_m') is not None for r in ok)} of {len(ok)}" if stays else ""))
    if args.json:
        args.json.write_text(json.dumps({"drawn": [{k: v for k, v in d.items() if k != 'text'} for d in drawn],
                                         "rows": result.rows}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
