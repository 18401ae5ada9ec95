"""Scenario files (TOML): the robot, the camera, the task and moving obstacles of a simulation.

The format (SPEC 9 gives the semantics)::

    name = "exp1"
    duration = 6.0              # s
    seed = 0
    [robot]
    config = "panda"            # bundled name or path (relative to the scenario file)
    q0 = [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]
    [camera]
    position = [1.8, 0.0, 0.9]  # base frame, m
    look_at = [0.4, 0.0, 0.4]
    noise = "kinect_v2"         # or "none"
    [task]
    type = "hold"               # or "polygon": center, radius, sides, normal, period
    [[obstacles]]
    shape = "sphere"            # sphere (radius) | capsule (radius, length, axis) | box (size)
    radius = 0.05
    path = [[0.0, 0.45, 0.0, 1.1], [1.5, 0.45, 0.0, 0.62]]   # [t, x, y, z], base frame

Optional keys mjca adds: ``[camera]`` ``latency`` (s, default one camera period), ``rate``
(Hz, 30), ``noise_scale`` (1: the Kinect V2 noise model as measured; 3: three times worse),
``sensor`` (a preset of ``mjca.camera.SENSORS``: "kinect_v2", the default, "realsense_d435",
"realsense_d435_1280x720", "azure_kinect_nfov", "azure_kinect_wfov", ...) and any of the
intrinsics ``width``, ``height``, ``fx``, ``fy``, ``cx``, ``cy``, ``distortion`` (5 plumb_bob
or 8 rational_polynomial coefficients), ``min_depth``, ``max_depth`` over the preset's; ``[scene]`` ``floor`` (true), ``walls`` (false: a room's back and side walls);
``[[robot.payloads]]`` (objects the robot carries, ``mjca.payload``'s tables, mesh paths
relative to the scenario file); ``[sim]`` ``control_rate`` (Hz, 500), ``velocity_lag`` (s, the arm's first-order lag, 0.02);
``[pipeline]`` and ``[control]`` tables with any ``PipelineParams`` / ``ControlParams`` field.
An obstacle's ``name`` is optional. Any other key or table is an ``InputError`` naming the key,
its table and the file; so is every value out of its range.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ..camera import CameraIntrinsics
from ..errors import InputError
from ..params import PipelineParams, check_known_keys, dataclass_from_table, load_toml_table
from ._bundled import bundled_scenarios

__all__ = [
    "ObstacleSpec",
    "CameraSpec",
    "TaskSpec",
    "Scenario",
    "bundled_scenarios",
    "load_scenario",
]

SHAPES = ("sphere", "capsule", "box")
#: ``[camera]`` keys that set the simulated camera's intrinsics over its ``sensor`` preset.
INTRINSICS_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "distortion", "min_depth", "max_depth")
#: The keys of a scenario TOML, and of its tables ([pipeline] and [control] are checked by
#: their parameter classes, [[obstacles]] by ``ObstacleSpec``).
SCENARIO_KEYS = ("name", "duration", "seed", "robot", "camera", "task", "obstacles", "scene", "sim", "pipeline",
                 "control")
SCENARIO_TABLE_KEYS = {
    "robot": ("config", "q0", "payloads"),
    "camera": ("position", "look_at", "noise", "rate", "latency", "noise_scale", "sensor") + INTRINSICS_KEYS,
    "task": ("type", "center", "radius", "sides", "normal", "period"),
    "scene": ("floor", "walls"),
    "sim": ("control_rate", "velocity_lag"),
}


def _vector(value: Any, n: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where} must be {n} numbers, got {value!r}") from None
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise InputError(f"{where} must be {n} finite numbers, got {value!r}")
    return arr


def _number(table: dict, key: str, where: str, default: float | None = None, positive: bool = True) -> float:
    """``table[key]`` as a finite float; ``where`` names the table ("FILE: camera", or "FILE:"
    for the top level) in the errors."""
    name = f"{where} {key}" if where.endswith(":") else f"{where}.{key}"
    if key not in table:
        if default is None:
            raise InputError(f"{where.rstrip(':')}: missing key {key!r}")
        return float(default)
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise InputError(f"{name} must be > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class ObstacleSpec:
    """A rigid obstacle moving along a piecewise-linear path.

    Attributes:
        shape: "sphere", "capsule" or "box".
        radius: m (sphere, capsule). length: capsule segment length, m. axis: (3,) unit
            direction of the capsule's segment. size: (3,) full box edge lengths, m.
        path: (K, 4) rows [t, x, y, z] of the centre, base frame (s, m); linear in between,
            the first row held before it and the last after it.
    """

    shape: str
    path: np.ndarray
    radius: float = 0.0
    length: float = 0.0
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    size: np.ndarray = field(default_factory=lambda: np.zeros(3))
    name: str = ""

    def center(self, t: float) -> np.ndarray:
        """(3,) the centre at time t (s), base frame, m."""
        p = self.path
        return np.array([np.interp(t, p[:, 0], p[:, j]) for j in (1, 2, 3)])

    def velocity(self, t: float, h: float = 1e-4) -> np.ndarray:
        """(3,) the centre's velocity at t, m/s (central difference of the path)."""
        return (self.center(t + h) - self.center(t - h)) / (2 * h)

    def segment(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The capsule's axis end points at t (both the centre for a sphere), base frame."""
        c = self.center(t)
        half = 0.5 * self.length * self.axis
        return c - half, c + half

    def mesh(self, t: float) -> trimesh.Trimesh:
        """The obstacle's surface at time t, base frame, m."""
        return self.surface().apply_translation(self.center(t))

    def surface(self) -> trimesh.Trimesh:
        """The obstacle's surface centred on the base frame's origin (``mesh`` translates it), m."""
        if self.shape == "sphere":
            return trimesh.creation.icosphere(subdivisions=4, radius=self.radius)
        if self.shape == "capsule":
            mesh = trimesh.creation.capsule(height=self.length, radius=self.radius, count=[32, 32])
            z = np.array([0.0, 0.0, 1.0])
            return mesh.apply_transform(trimesh.geometry.align_vectors(z, self.axis))
        return trimesh.creation.box(extents=self.size)

    @classmethod
    def from_table(cls, table: dict, where: str) -> "ObstacleSpec":
        if not isinstance(table, dict):
            raise InputError(f"{where} must be a table, got {table!r}")
        shape = table.get("shape")
        if shape not in SHAPES:
            raise InputError(f"{where}.shape must be one of {SHAPES}, got {shape!r}")
        check_known_keys(table, ("shape", "path", "name", "radius", "length", "axis", "size"), where)
        path = np.asarray(table.get("path", []), dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != 4 or len(path) < 1 or not np.isfinite(path).all():
            raise InputError(f"{where}.path must be rows of [t, x, y, z], got {table.get('path')!r}")
        if (np.diff(path[:, 0]) <= 0).any():
            raise InputError(f"{where}.path times must increase, got {path[:, 0].tolist()}")
        kwargs: dict[str, Any] = dict(shape=shape, path=path, name=str(table.get("name", "")))
        if shape in ("sphere", "capsule"):
            kwargs["radius"] = _number(table, "radius", where)
        if shape == "capsule":
            kwargs["length"] = _number(table, "length", where)
            axis = _vector(table.get("axis", [0.0, 0.0, 1.0]), 3, f"{where}.axis")
            if np.linalg.norm(axis) < 1e-9:
                raise InputError(f"{where}.axis must not be zero")
            kwargs["axis"] = axis / np.linalg.norm(axis)
        if shape == "box":
            size = _vector(table.get("size"), 3, f"{where}.size")
            if (size <= 0).any():
                raise InputError(f"{where}.size must be > 0, got {size.tolist()}")
            kwargs["size"] = size
        return cls(**kwargs)


def _intrinsics(cam: dict, where: str) -> CameraIntrinsics:
    """The ``[camera]`` table's intrinsics: its ``sensor`` preset, the keys it gives over it."""
    sensor = cam.get("sensor", "kinect_v2")
    if not isinstance(sensor, str):
        raise InputError(f"{where}.sensor must be a sensor name, got {sensor!r}")
    try:
        preset = CameraIntrinsics.sensor(sensor)
    except InputError as exc:
        raise InputError(f"{where}.sensor: {exc}") from None
    given = {k: cam[k] for k in INTRINSICS_KEYS if k in cam}
    if not given:
        return preset
    if "distortion" in given:
        if not isinstance(given["distortion"], list):
            raise InputError(f"{where}.distortion must be a list of 5 or 8 numbers, got {given['distortion']!r}")
        given["distortion"] = tuple(given["distortion"])
    if ("width" in given or "height" in given) and not {"cx", "cy"} & set(given):
        # a new size keeps the principal point at the image centre, as the presets have it
        w, h = given.get("width", preset.width), given.get("height", preset.height)
        given.update(cx=(w - 1) / 2, cy=(h - 1) / 2)
    try:
        return dataclasses.replace(preset, **given)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class CameraSpec:
    """The simulated depth camera: pose (SPEC 9: +z_base up), noise, rate, latency and
    intrinsics (default: Kinect V2's)."""

    position: np.ndarray
    look_at: np.ndarray
    noise: str = "kinect_v2"
    rate: float = 30.0
    latency: float | None = None
    noise_scale: float = 1.0
    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics.kinect_v2)

    @property
    def period(self) -> float:
        return 1.0 / self.rate

    @property
    def delay(self) -> float:
        """Seconds from a frame's capture until the controller sees its result."""
        return self.period if self.latency is None else self.latency


@dataclass(frozen=True)
class TaskSpec:
    """The end-effector's task: "hold" (where q0 puts it) or "polygon" (SPEC 9)."""

    type: str = "hold"
    center: np.ndarray | None = None
    radius: float = 0.0
    sides: int = 0
    normal: np.ndarray | None = None
    period: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario file. Paths inside it are relative to ``source``'s folder."""

    name: str
    duration: float
    seed: int
    robot: str
    q0: np.ndarray | None
    camera: CameraSpec
    task: TaskSpec
    obstacles: tuple[ObstacleSpec, ...]
    floor: bool = True
    walls: bool = False
    control_rate: float = 500.0
    velocity_lag: float = 0.02
    pipeline: PipelineParams = field(default_factory=PipelineParams)
    control: dict[str, Any] = field(default_factory=dict)
    source: Path | None = None
    payloads: tuple = ()

    def load_robot(self):
        """The scenario's ``Robot``: its configuration, carrying the scenario's payloads."""
        from ..robot import Robot

        robot = Robot.load(self.robot)
        return robot.with_payloads(self.payloads) if self.payloads else robot

    @classmethod
    def from_toml(cls, path: str | Path) -> "Scenario":
        path = Path(path)
        raw = load_toml_table(path, "scenario")
        return cls.from_dict(raw, path)

    @classmethod
    def from_dict(cls, raw: dict, source: Path | None = None) -> "Scenario":
        where = str(source) if source else "scenario"
        check_known_keys(raw, SCENARIO_KEYS, where)
        for table, keys in SCENARIO_TABLE_KEYS.items():
            if table in raw:
                check_known_keys(raw[table], keys, where, table)
        robot = raw.get("robot", {})
        config = str(robot.get("config", "panda"))
        if source is not None and (config.endswith(".toml") or "/" in config):
            config = str((source.parent / config).resolve())
        q0 = None if "q0" not in robot else np.asarray(robot["q0"], dtype=np.float64)
        from ..payload import parse_payloads

        payloads = (parse_payloads(robot["payloads"], f"{where}: robot", source.parent if source else None)
                    if "payloads" in robot else ())
        cam = raw.get("camera")
        if not isinstance(cam, dict):
            raise InputError(f"{where}: missing table [camera] (position, look_at)")
        noise = cam.get("noise", "kinect_v2")
        if noise not in ("kinect_v2", "none"):
            raise InputError(f"{where}: camera.noise must be 'kinect_v2' or 'none', got {noise!r}")
        camera = CameraSpec(
            position=_vector(cam.get("position"), 3, f"{where}: camera.position"),
            look_at=_vector(cam.get("look_at"), 3, f"{where}: camera.look_at"),
            noise=noise,
            rate=_number(cam, "rate", f"{where}: camera", 30.0),
            latency=None if "latency" not in cam else _number(cam, "latency", f"{where}: camera", positive=False),
            noise_scale=_number(cam, "noise_scale", f"{where}: camera", 1.0),
            intrinsics=_intrinsics(cam, f"{where}: camera"),
        )
        task_raw = raw.get("task", {"type": "hold"})
        kind = task_raw.get("type", "hold")
        if kind == "hold":
            task = TaskSpec("hold")
        elif kind == "polygon":
            tw = f"{where}: task"
            sides = task_raw.get("sides", 6)
            if isinstance(sides, bool) or not isinstance(sides, int) or sides < 3:
                raise InputError(f"{tw}.sides must be an integer >= 3, got {sides!r}")
            task = TaskSpec(
                "polygon",
                center=_vector(task_raw.get("center"), 3, f"{tw}.center"),
                radius=_number(task_raw, "radius", tw),
                sides=sides,
                normal=_vector(task_raw.get("normal", [1.0, 0.0, 0.0]), 3, f"{tw}.normal"),
                period=_number(task_raw, "period", tw),
            )
        else:
            raise InputError(f"{where}: task.type must be 'hold' or 'polygon', got {kind!r}")
        obstacles = tuple(
            ObstacleSpec.from_table(o, f"{where}: obstacles[{i}]") for i, o in enumerate(raw.get("obstacles", []))
        )
        scene = raw.get("scene", {})
        sim = raw.get("sim", {})
        pipeline = dataclass_from_table(PipelineParams, raw.get("pipeline", {}), f"{where}: [pipeline]")
        seed = raw.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise InputError(f"{where}: seed must be an integer, got {seed!r}")
        return cls(
            name=str(raw.get("name", source.stem if source else "scenario")),
            duration=_number(raw, "duration", f"{where}:"),
            seed=seed,
            robot=config,
            q0=q0,
            camera=camera,
            task=task,
            obstacles=obstacles,
            floor=bool(scene.get("floor", True)),
            walls=bool(scene.get("walls", False)),
            control_rate=_number(sim, "control_rate", f"{where}: sim", 500.0),
            velocity_lag=_number(sim, "velocity_lag", f"{where}: sim", 0.02, positive=False),
            pipeline=pipeline,
            control=dict(raw.get("control", {})),
            source=source,
            payloads=payloads,
        )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A bundled scenario by name (see ``bundled_scenarios()``) or a scenario TOML file."""
    text = str(name_or_path)
    if text in bundled_scenarios():
        with resources.as_file(resources.files("mjca.data") / "scenarios" / f"{text}.toml") as p:
            return Scenario.from_toml(p)
    path = Path(text)
    if not path.is_file():
        raise InputError(
            f"scenario {text!r} is neither a bundled one ({', '.join(bundled_scenarios())}) nor an existing file"
        )
    return Scenario.from_toml(path)


def with_parameters(
    scenario: Scenario,
    config: str | Path | None = None,
    pipeline: dict[str, Any] | None = None,
    control: dict[str, Any] | None = None,
) -> Scenario:
    """The scenario with its ``[pipeline]`` and ``[control]`` tables overlaid: first the
    ``config`` file's (as ``mjca filter --config`` reads it), then the overrides (``None``
    values ignored), each winning over the one before (``mjca simulate --config``).

    A ``rho`` override (or the config's ``[pipeline]`` rho, where its ``[control]`` gives
    none) sets the controller's rho too, as for ``mjca filter``. ``ValueError`` naming the
    file and the parameter for an unknown or bad one.
    """
    import dataclasses

    from ..session import load_config

    pipe_table, control_table = load_config(config) if config is not None else ({}, {})
    where = str(config) if config is not None else "parameters"
    pipe_over = {k: v for k, v in (pipeline or {}).items() if v is not None}
    control_over = {k: v for k, v in (control or {}).items() if v is not None}
    if not (pipe_table or control_table or pipe_over or control_over):
        return scenario
    from ..control import ControlParams

    names = {f.name for f in dataclasses.fields(ControlParams)}
    unknown = sorted(set(control_table) - names)
    if unknown:  # named here, not later as the scenario's own [control]
        raise InputError(f"{where}: [control]: unknown parameter(s) {unknown}; known: {sorted(names)}")
    base = {f.name: getattr(scenario.pipeline, f.name) for f in dataclasses.fields(PipelineParams)}
    params = dataclass_from_table(PipelineParams, {**base, **pipe_table, **pipe_over}, where)
    merged = {**scenario.control, **control_table, **control_over}
    if "rho" in pipe_over or ("rho" in pipe_table and "rho" not in control_table):
        merged["rho"] = params.rho
    return dataclasses.replace(scenario, pipeline=params, control=merged)
