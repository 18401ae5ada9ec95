"""Figures of a processed session in the style of the paper's Fig. 9 and Fig. 10 (matplotlib).

Headless by default: standalone matplotlib figures written as PNG, without pyplot, so the
caller's matplotlib backend and pyplot state are left alone; ``show=True`` makes them pyplot
figures and opens their windows too where a display is available.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np

from .evaluate import _Source, metadata_rho, read_metadata

__all__ = ["SessionSeries", "read_series", "plot_session", "default_plot_dir", "LIMIT_M"]

#: The paper's safety limit drawn on Fig. 9, m.
LIMIT_M = 0.150


class SessionSeries:
    """The time series of one mjca MCAP, times in s from the first frame.

    Attributes:
        t: (K,) frame times. distance: (K,) perceived minimum distance, m (inf: none).
        states: K controller states (or None). end_effector: (K, 3) or None, base frame, m.
        force_t, forces: (F,) times and (F, n+1, 3) joint forces, N; joints: their names.
        command_t, commands: (C,) times and (C, n_q) joint velocity commands, rad/s; names.
        truth_t, clearance: (G,) times and true clearance, m, where the file has ground truth.
        truncated: the file is truncated or damaged: the series are those of its readable part.

    ``ValueError`` naming the file where it is not an MCAP or holds no (readable) frame.
    """

    def __init__(self, path: str | Path):
        path = Path(path)
        source = _Source(path)
        times, distance = source.json_topic("/mjca/distance")
        if not distance:
            if source.truncated:
                raise ValueError(source.missing("/mjca/distance"))
            raise ValueError(f"{path}: no /mjca/distance messages: not a file written by mjca filter or simulate")
        t0 = times[0]
        self.t = times - t0
        self.distance = np.array([np.inf if m.get("min_distance_m") is None else m["min_distance_m"] for m in distance])
        self.states = [m.get("state") for m in distance]
        ee = [m.get("end_effector") for m in distance]
        self.end_effector = np.array(ee, dtype=float) if all(e is not None for e in ee) else None
        ft, forces = source.json_topic("/mjca/joint_forces")
        self.force_t = ft - t0
        self.forces = (
            np.array([[[f["x"], f["y"], f["z"]] for f in m["forces"]] for m in forces], dtype=float)
            if forces
            else np.zeros((0, 0, 3))
        )
        self.joints = forces[0]["joints"] if forces else []
        ct, commands = source.json_topic("/mjca/joint_command")
        self.command_t = ct - t0
        self.commands = np.array([m["velocity"] for m in commands], dtype=float) if commands else np.zeros((0, 0))
        self.names = commands[0]["name"] if commands else []
        gt, truth = source.json_topic("/sim/clearance")
        self.truth_t = gt - t0
        self.clearance = np.array([np.inf if m.get("clearance_m") is None else m["clearance_m"] for m in truth])
        self.truncated = source.truncated


def read_series(path: str | Path) -> SessionSeries:
    return SessionSeries(path)


def default_plot_dir(path: str | Path) -> Path:
    """``<stem>-plots/`` beside the file: ``session.mjca.mcap`` -> ``session.mjca-plots/``."""
    path = Path(path)
    stem = path.name[: -len(".mcap")] if path.name.endswith(".mcap") else path.stem
    return path.with_name(f"{stem}-plots")


def plot_session(
    path: str | Path,
    out_dir: str | Path | None = None,
    *,
    rho: float | None = None,
    show: bool = False,
    on_truncated: Callable[[str], None] | None = None,
) -> list[Path]:
    """Write the session's figures as PNGs into ``out_dir`` (created; default
    ``default_plot_dir(path)``); returns their paths. ``rho``: the safe distance drawn, m
    (default: the file's metadata ``rho``, else 0.30). A truncated file is drawn from its
    readable part, and ``on_truncated(message)`` (one line naming the file) is called.

    distance.png: closest distance over time with rho and the 150 mm limit (red dashed), the
    true clearance too where the file has it (Fig. 9). trajectory.png: the end-effector's path
    in 3D coloured by time (Fig. 10). forces.png: |F| at each skeleton joint.
    commands.png: the joint velocity commands.
    """
    if show:  # pyplot's figures, for its windows
        import matplotlib.pyplot as plt

        def new_figure(size: tuple[float, float]):
            return plt.figure(figsize=size)
    else:  # standalone figures: no pyplot state, and matplotlib's backend is left as it is
        from matplotlib.figure import Figure

        def new_figure(size: tuple[float, float]):
            return Figure(figsize=size)

    series = SessionSeries(path)
    if series.truncated and on_truncated is not None:
        on_truncated(f"{path}: truncated or damaged: the figures are of its readable part")
    if rho is None:
        rho = metadata_rho(read_metadata(path))
    out = default_plot_dir(path) if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        target = out / name
        tmp = out / f".{name}.partial.png"
        fig.savefig(tmp, dpi=120, bbox_inches="tight")
        os.replace(tmp, target)
        written.append(target)

    fig = new_figure((8, 4))
    ax = fig.subplots()
    finite = np.where(np.isfinite(series.distance), series.distance, np.nan)
    ax.plot(series.t, finite, label="perceived closest distance", color="tab:blue")
    if len(series.truth_t):
        ax.plot(series.truth_t, np.where(np.isfinite(series.clearance), series.clearance, np.nan),
                label="true clearance", color="tab:green", alpha=0.7)
    ax.axhline(LIMIT_M, color="red", linestyle="--", label="150 mm limit")
    ax.axhline(rho, color="gray", linestyle=":", label=f"rho = {rho:.2f} m")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_title("Closest robot-obstacle distance")
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    save(fig, "distance.png")

    if series.end_effector is not None and len(series.end_effector):
        fig = new_figure((6, 5))
        ax3 = fig.add_subplot(projection="3d")
        p = series.end_effector
        sc = ax3.scatter(p[:, 0], p[:, 1], p[:, 2], c=series.t, cmap="viridis", s=6)
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], color="gray", linewidth=0.5)
        ax3.set_xlabel("x (m)")
        ax3.set_ylabel("y (m)")
        ax3.set_zlabel("z (m)")
        ax3.set_title("End-effector trajectory")
        fig.colorbar(sc, ax=ax3, label="time (s)", shrink=0.7)
        save(fig, "trajectory.png")

    if series.forces.size:
        fig = new_figure((8, 4))
        ax = fig.subplots()
        magnitudes = np.linalg.norm(series.forces, axis=2)
        for j, name in enumerate(series.joints):
            ax.plot(series.force_t, magnitudes[:, j], label=name)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("|F| (N)")
        ax.set_title("Repulsive force at each skeleton joint")
        ax.legend(loc="best")
        ax.grid(True, alpha=0.3)
        save(fig, "forces.png")

    if series.commands.size:
        fig = new_figure((8, 4))
        ax = fig.subplots()
        for j, name in enumerate(series.names):
            ax.plot(series.command_t, series.commands[:, j], label=name, linewidth=0.8)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("joint velocity command (rad/s)")
        ax.set_title("Joint velocity commands")
        ax.legend(loc="best", fontsize="small", ncol=2)
        ax.grid(True, alpha=0.3)
        save(fig, "commands.png")

    if show:
        plt.show()
    return written
