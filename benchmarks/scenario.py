"""The benchmark's scene: the Panda drawing a hexagon in a room, two hands coming and going.

Used by ``benchmarks/run.py`` both for the rendered frame set and for the ``mjca filter``
recordings (``mjca.sim.loop.simulate``). The hands repeat a 10 s cycle so that a recording of
any length keeps moving: one comes down from above towards the end-effector, the other in
from the side towards the elbow; each stays a second and leaves.
"""

from __future__ import annotations

import numpy as np

from mjca.sim.scenario import Scenario

CYCLE = 10.0  # s


def _cycle(duration: float, phase: float, far, near) -> list[list[float]]:
    rows = []
    t0 = -phase
    while t0 < duration + CYCLE:
        for dt, p in ((0.0, far), (2.0, far), (4.0, near), (5.0, near), (7.0, far)):
            t = t0 + dt
            if t >= 0.0 and (not rows or t > rows[-1][0]):
                rows.append([t, *p])
        t0 += CYCLE
    if rows[0][0] > 0.0:
        rows.insert(0, [0.0, *far])
    return rows


def benchmark_scenario(duration: float = 10.0, seed: int = 11) -> Scenario:
    """The scenario, ``duration`` s long (hexagon task, two hands, walls, Kinect V2 noise)."""
    raw = {
        "name": f"bench{duration:g}s",
        "duration": float(duration),
        "seed": seed,
        "robot": {"config": "panda", "q0": [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]},
        "camera": {"position": [1.8, 0.0, 0.9], "look_at": [0.4, 0.0, 0.4], "noise": "kinect_v2"},
        "task": {"type": "polygon", "center": [0.46, 0.0, 0.45], "radius": 0.08, "sides": 6,
                 "normal": [1.0, 0.0, 0.0], "period": 8.0},
        "scene": {"floor": True, "walls": True},
        "obstacles": [
            {"name": "hand_above", "shape": "sphere", "radius": 0.05,
             "path": _cycle(duration, 0.0, (0.45, 0.0, 1.15), (0.45, 0.0, 0.66))},
            {"name": "hand_side", "shape": "sphere", "radius": 0.05,
             "path": _cycle(duration, 3.0, (0.2, 0.95, 0.66), (0.2, 0.22, 0.66))},
        ],
    }
    return Scenario.from_dict(raw)


def frame_configurations(q0: np.ndarray, lower: np.ndarray, upper: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(len(times), 7) arm configurations: q0 plus a smooth motion of every joint (rad)."""
    amplitude = np.array([0.35, 0.25, 0.3, 0.25, 0.4, 0.3, 0.5])
    q = q0[None, :] + amplitude[None, :] * np.sin(0.7 * times[:, None] + np.arange(7)[None, :])
    return np.clip(q, lower, upper)
