"""Every tunable number of the frame pipeline (SPEC 1-6), one dataclass, TOML in and out.

Defaults are the paper's where it gives one (voxel 2 cm, m = 20, k = 3, V_max = 60 N,
rho = 0.30 m, alpha = 6) and mjca's documented choices elsewhere.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import InputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "BACKENDS",
    "OCCLUSIONS",
    "SELF_FILTERS",
    "PipelineParams",
    "TomlParams",
    "check_known_keys",
    "dataclass_from_table",
    "load_toml_table",
    "to_toml",
]

#: The values of ``PipelineParams.backend``: the fast path, and the reference it is held to.
BACKENDS = ("fast", "reference")
#: The values of ``PipelineParams.occlusion`` (SPEC 10.1): the paper's point distance, or each
#: point's shadow along its viewing ray.
OCCLUSIONS = ("none", "shadow")
#: The values of ``PipelineParams.self_filter`` (SPEC 3, 10.2): the posed collision meshes
#: within the padding only, or the paper's capsules (inflated by the padding) as well.
SELF_FILTERS = ("meshes", "capsules")


def load_toml_table(path: str | Path, what: str = "parameter file") -> dict[str, Any]:
    """Read a TOML file into a dict; ``InputError`` naming the file when it is missing,
    unreadable or not valid TOML (``what`` names the kind of file in the message)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except OSError as exc:
        raise InputError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (TOML expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML: {exc}") from None


def check_known_keys(table: Any, known, where: str, name: str = "") -> dict[str, Any]:
    """``table`` itself when it is a TOML table whose keys are all in ``known``; otherwise an
    ``InputError`` naming ``where`` (the file) and the table ``name`` ("" for the top level)
    and the first unknown keys, with the known ones."""
    place = f" in [{name}]" if name else ""
    if not isinstance(table, dict):
        raise InputError(f"{where}: {name or 'the file'} must be a table, got {table!r}")
    unknown = sorted(set(table) - set(known))
    if unknown:
        keys = ", ".join(repr(k) for k in unknown)
        raise InputError(
            f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {keys}{place} (known: {', '.join(sorted(known))})"
        )
    return table


def dataclass_from_table(cls, table: dict[str, Any], where: str):
    """Build dataclass ``cls`` from a TOML table, rejecting unknown keys by name."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise InputError(f"{where}: unknown parameter(s) {unknown}; known: {sorted(names)}")
    values = {}
    for key, value in table.items():
        default = names[key].default
        if isinstance(value, list):
            value = tuple(value)
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        values[key] = value
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc}") from None


def to_toml(obj) -> str:
    """A flat dataclass of numbers, strings, bools and tuples as TOML text (None is left out)."""
    lines = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if value is None:
            continue
        lines.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def _finite(name: str, value: float, *, positive: bool = False, nonnegative: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise InputError(f"{name} must be > 0, got {value!r}")
    if nonnegative and value < 0:
        raise InputError(f"{name} must be >= 0, got {value!r}")


class TomlParams:
    """TOML in and out for a frozen parameter dataclass: ``from_toml``, ``to_toml``, ``replace``.

    ``TOML_TABLE`` names the table the parameters may sit in (``[pipeline]``, ``[control]``);
    flat ``name = value`` lines work too. Unknown names are an error naming the file.
    """

    TOML_TABLE = ""

    @classmethod
    def from_toml(cls, path: str | Path):
        """Load from a TOML file of ``name = value`` lines or a ``[TOML_TABLE]`` table."""
        table = load_toml_table(path)
        table = table.get(cls.TOML_TABLE, table)
        return dataclass_from_table(cls, table, str(path))

    def to_toml(self) -> str:
        return to_toml(self)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class PipelineParams(TomlParams):
    """Parameters of one depth frame's processing, SPEC 1-6 (SI units: m, s, N).

    Flying pixels (mjca's addition, before deprojection): ``flying_pixels`` on/off and the
    thresholds of ``mjca.flying_pixel_mask``.
    Crop (SPEC 2.0): the workspace box ``crop_lower`` .. ``crop_upper`` in the base frame.
    Voxel grid (SPEC 2.1): ``voxel_size``; ``voxel_anchor`` = "crop" anchors the grid at
    ``crop_lower`` so it stays put in the base frame (static obstacles keep still), "cloud" is
    Open3D's own grid at the cloud's minimum bound.
    Outliers (SPEC 2.2): m = ``outlier_neighbors``, k = ``outlier_std_ratio``;
    ``outlier_two_sided`` selects the paper's two-sided rule (default: Open3D's one-sided).
    Self-filter (SPEC 3, 10.2): ``self_filter`` = "meshes" (the default: a point is the robot's
    only within ``padding`` of a posed collision mesh, so nothing farther than the padding from
    the robot's real surface is ever removed) or "capsules" (the paper's: also every point
    within R_k + padding of a skeleton segment, which hides obstacles beside the thin links);
    ``padding`` (m; None: the robot configuration's, the paper's 0.03 m for the Panda; the
    default 0.05 m leaves no robot point with the camera pose 1 cm and 1 degree off, see
    docs/perception.md); then obstacle points
    with fewer than ``isolated_min_neighbors`` other obstacle points within
    ``isolated_radius`` (m) are dropped (``mjca.isolated_point_mask``; 0 switches it off);
    ``max_state_age``: the largest gap between an image and a joint state used for it.
    Distance (SPEC 4, 10.1): ``occlusion`` = "shadow" (the default: each obstacle point stands
    for the segment behind it along its viewing ray, ``occlusion_depth`` m long, the thickness
    assumed behind a seen surface) or "none" (the paper's point distance).
    ``force_direction``: with shadows or reaches, each force's magnitude is that of the
    segment's distance; its direction points from the seen point ("seen", the default) or from
    the segment's nearest point ("segment") to the skeleton.
    ``fill_margin`` (SPEC 10.2): the self-filter removes what lies within the padding of the
    robot, so an obstacle seen at the padding's edge may go on through it: each obstacle point
    within ``padding + fill_margin`` of a collision mesh also stands for the segment to its
    nearest mesh point (0 switches it off).
    ``hold_vanished`` (SPEC 10.2, issue 13): an obstacle point that was within rho in the
    previous frame and is now inside the self-filter's envelope grown by ``hold_radius`` (the
    way an obstacle moving at up to hold_radius per frame may have gone), with no obstacle point seen
    within ``hold_radius`` (m) of it, is held where it was (``FrameResult.held``) and counts in
    the distance and forces, until the envelope no longer covers it or the camera sees past it
    (its pixel's depth more than ``hold_radius`` beyond it: free space): an obstacle swallowed
    by the self-filter is danger, not clear.
    Forces (SPEC 5-6): ``v_max`` (N), ``rho`` (m), ``alpha``, ``force_mode`` ("all" or
    "nearest").
    Implementation: ``backend`` = "fast" (the default: ``mjca.fastpath``, compiled single-pass
    kernels, 2-3 ms a bare room's Kinect V2 frame on two cores) or "reference" (the stage functions one by one, with
    Open3D's voxel grid and outlier removal). Both give the same obstacle points, counts,
    distances and forces (tested); "reference" is the yardstick.
    """

    TOML_TABLE = "pipeline"

    @classmethod
    def paper(cls, **changes) -> "PipelineParams":
        """The paper's method (SPEC 1-7): ``data/params/paper.toml`` (the capsules in the
        self-filter, no occlusion, no held points), with ``changes`` on top."""
        from importlib.resources import as_file, files

        with as_file(files("mjca.data.params") / "paper.toml") as path:
            params = cls.from_toml(path)
        return dataclasses.replace(params, **changes) if changes else params

    flying_pixels: bool = True
    flying_abs_threshold: float = 0.015
    flying_rel_threshold: float = 0.015
    flying_max_fraction: float = 0.5
    crop_lower: tuple[float, float, float] = (-1.2, -1.2, 0.03)
    crop_upper: tuple[float, float, float] = (1.2, 1.2, 1.6)
    voxel_size: float = 0.02
    voxel_anchor: str = "crop"
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 3.0
    outlier_two_sided: bool = False
    self_filter: str = "meshes"
    padding: float | None = 0.05
    isolated_radius: float = 0.05
    isolated_min_neighbors: int = 2
    max_state_age: float = 0.05
    v_max: float = 60.0
    rho: float = 0.30
    alpha: float = 6.0
    force_mode: str = "all"
    occlusion: str = "shadow"
    occlusion_depth: float = 0.10
    force_direction: str = "seen"
    fill_margin: float = 0.02
    hold_vanished: bool = True
    hold_radius: float = 0.04
    backend: str = "fast"

    def __post_init__(self) -> None:
        for name in ("flying_abs_threshold", "flying_rel_threshold", "outlier_std_ratio", "max_state_age", "v_max"):
            _finite(name, getattr(self, name), nonnegative=True)
        for name in ("voxel_size", "rho", "alpha", "isolated_radius"):
            _finite(name, getattr(self, name), positive=True)
        _finite("flying_max_fraction", self.flying_max_fraction, nonnegative=True)
        if self.flying_max_fraction > 1:
            raise InputError(f"flying_max_fraction must be in [0, 1], got {self.flying_max_fraction!r}")
        if self.padding is not None:
            _finite("padding", self.padding, nonnegative=True)
        if (
            isinstance(self.isolated_min_neighbors, bool)
            or not isinstance(self.isolated_min_neighbors, int)
            or self.isolated_min_neighbors < 0
        ):
            raise InputError(f"isolated_min_neighbors must be an integer >= 0, got {self.isolated_min_neighbors!r}")
        if isinstance(self.outlier_neighbors, bool) or not isinstance(self.outlier_neighbors, int) or self.outlier_neighbors < 1:
            raise InputError(f"outlier_neighbors must be an integer >= 1, got {self.outlier_neighbors!r}")
        for name in ("crop_lower", "crop_upper"):
            value = tuple(getattr(self, name))
            if len(value) != 3:
                raise InputError(f"{name} must have 3 values (x, y, z in m), got {value!r}")
            for v in value:
                _finite(name, v)
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if not all(lo < hi for lo, hi in zip(self.crop_lower, self.crop_upper)):
            raise InputError(f"crop_lower must be below crop_upper, got {self.crop_lower} and {self.crop_upper}")
        if self.voxel_anchor not in ("crop", "cloud"):
            raise InputError(f"voxel_anchor must be 'crop' or 'cloud', got {self.voxel_anchor!r}")
        if self.force_mode not in ("all", "nearest"):
            raise InputError(f"force_mode must be 'all' or 'nearest', got {self.force_mode!r}")
        if self.occlusion not in OCCLUSIONS:
            raise InputError(f"occlusion must be one of {OCCLUSIONS}, got {self.occlusion!r}")
        if self.force_direction not in ("seen", "segment"):
            raise InputError(f"force_direction must be 'seen' or 'segment', got {self.force_direction!r}")
        if self.self_filter not in SELF_FILTERS:
            raise InputError(f"self_filter must be one of {SELF_FILTERS}, got {self.self_filter!r}")
        _finite("occlusion_depth", self.occlusion_depth, nonnegative=True)
        _finite("hold_radius", self.hold_radius, nonnegative=True)
        _finite("fill_margin", self.fill_margin, nonnegative=True)
        if self.backend not in BACKENDS:
            raise InputError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in ("flying_pixels", "outlier_two_sided", "hold_vanished"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be true or false, got {getattr(self, name)!r}")

