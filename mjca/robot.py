"""Robot model: URDF + TOML configuration -> kinematics, Jacobians, skeleton, envelopes.

Pinocchio does kinematics and dynamics on a reduced model whose configuration is exactly the
configuration file's arm joints, in its order (the other joints, e.g. fingers, are locked at
the values it gives: Pinocchio ignores URDF ``<mimic>`` tags, so a mimicking joint is set
there too). yourdfpy and trimesh load the collision geometry used as self-filter envelopes.

The configuration format is documented in ``data/robots/README.md``.
"""

from __future__ import annotations

import importlib.metadata
import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["RobotConfig", "Robot", "bundled_robots", "find_package_file", "geometry_meshes", "resolve_package_uri"]

#: Icosphere subdivisions of a URDF ``<sphere>`` (642 vertices: about 0.2 % of the radius flat).
SPHERE_SUBDIVISIONS = 3


def bundled_robots() -> list[str]:
    """Names of the robot configurations shipped in ``data/robots/``."""
    folder = resources.files("mjca.data") / "robots"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def find_package_file(distribution: str, path: str) -> Path:
    """The installed file of Python distribution ``distribution`` whose path ends with ``path``.

    Found through the distribution's RECORD, never a hard-coded site-packages path, so it works
    for any install location (venv, user site, system).
    """
    try:
        dist = importlib.metadata.distribution(distribution)
    except importlib.metadata.PackageNotFoundError:
        raise InputError(f"urdf.package: Python distribution {distribution!r} is not installed") from None
    wanted = path.strip("/").replace("\\", "/")
    matches = [f for f in (dist.files or []) if str(f).replace("\\", "/").endswith(wanted)]
    if not matches:
        raise InputError(f"urdf.path: no file ending in {path!r} in distribution {distribution!r}")
    return Path(dist.locate_file(min(matches, key=lambda f: len(str(f))))).resolve()


def resolve_package_uri(uri: str, urdf_path: Path) -> Path:
    """Resolve a URDF mesh reference (``package://NAME/rest``, ``file://``, or a relative path).

    ``package://NAME/rest``: the folder named NAME nearest above the URDF (the layout of a ROS
    package and of example-robot-data), so no ROS_PACKAGE_PATH is needed.
    """
    if uri.startswith("file://"):
        return Path(uri[len("file://") :])
    if uri.startswith("package://"):
        name, _, rest = uri[len("package://") :].partition("/")
        for folder in urdf_path.parents:
            if folder.name == name:
                return folder / rest
            candidate = folder / name
            if candidate.is_dir():
                return candidate / rest
        raise InputError(f"{urdf_path}: cannot resolve {uri!r}: no folder {name!r} above the URDF")
    path = Path(uri)
    return path if path.is_absolute() else urdf_path.parent / path


def geometry_meshes(geometry, urdf_path: Path) -> list:
    """The ``trimesh.Trimesh`` parts of one URDF ``<geometry>`` in its element's frame (the mesh
    scale applied, the element's origin not): a mesh file's parts (a COLLADA scene keeps its
    parts and their materials), or a box, cylinder or sphere; [] for an empty geometry.

    Raises ``InputError`` for a mesh file that does not exist or holds no triangles.
    """
    import trimesh

    if geometry.mesh is not None:
        filename = resolve_package_uri(geometry.mesh.filename, urdf_path)
        if not filename.is_file():
            raise InputError(f"mesh {str(filename)!r} does not exist")
        loaded = trimesh.load(str(filename))
        if isinstance(loaded, trimesh.Scene):
            dumped = loaded.dump()
            meshes = list(dumped) if isinstance(dumped, (list, tuple)) else [dumped]
        else:
            meshes = [loaded]
        meshes = [m for m in meshes if isinstance(m, trimesh.Trimesh) and len(m.faces)]
        if not meshes:
            raise InputError(f"mesh {str(filename)!r} has no triangles")
        if geometry.mesh.scale is not None:
            for m in meshes:
                m.apply_scale(geometry.mesh.scale)
        return meshes
    if geometry.box is not None:
        return [trimesh.creation.box(extents=geometry.box.size)]
    if geometry.cylinder is not None:
        return [trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length)]
    if geometry.sphere is not None:
        return [trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS, radius=geometry.sphere.radius)]
    return []


#: The keys of a robot configuration TOML, and of its tables (``fixed_joints`` takes any joint
#: name; ``limits`` is the controller's per-joint limits table).
ROBOT_KEYS = ("name", "arm_joints", "home", "urdf", "fixed_joints", "skeleton", "envelopes", "limits", "payloads")
ROBOT_TABLE_KEYS = {
    "urdf": ("path", "package"),
    "skeleton": ("frames", "radii"),
    "envelopes": ("padding", "mesh_links"),
    "limits": ("acceleration", "jerk", "velocity"),
}


@dataclass(frozen=True)
class RobotConfig:
    """The parsed contents of a robot configuration TOML (see ``data/robots/README.md``).

    Attributes:
        name: robot name.
        urdf_path: absolute path of the URDF.
        arm_joints: names of the controlled joints, in the order of q.
        fixed_joints: values of the other movable joints (m or rad).
        skeleton_frames: the n+1 URDF frames whose origins are J_0 ... J_n; the last one is
            the end-effector (tool tip).
        radii: (n,) envelope radius of each segment, m.
        padding: self-filter inflation, m.
        mesh_links: links whose collision geometry is a self-filter envelope too.
        home: optional (n_q,) configuration, rad.
        source: the TOML file it came from.
        limits: the ``[limits]`` table's per-joint vectors, in the order of ``arm_joints``:
            "velocity" (rad/s; replaces the URDF's), "acceleration" (rad/s^2), "jerk"
            (rad/s^3); a key left out is absent (``parse_limits``).
        payloads: the carried objects (``mjca.payload.Payload``, the ``[[payloads]]`` tables).
    """

    name: str
    urdf_path: Path
    arm_joints: tuple[str, ...]
    fixed_joints: dict[str, float]
    skeleton_frames: tuple[str, ...]
    radii: tuple[float, ...]
    padding: float
    mesh_links: tuple[str, ...]
    home: tuple[float, ...] | None = None
    source: Path | None = None
    limits: dict[str, tuple[float, ...]] = field(default_factory=dict)
    payloads: tuple = ()

    @classmethod
    def from_toml(cls, path: str | Path) -> "RobotConfig":
        from .params import load_toml_table

        path = Path(path)
        return cls.from_dict(load_toml_table(path, "robot configuration"), path)

    @classmethod
    def from_dict(cls, raw: dict[str, Any], source: Path) -> "RobotConfig":
        where = str(source)

        def need(table: dict, key: str, prefix: str = "") -> Any:
            if key not in table:
                raise InputError(f"{where}: missing key {prefix + key!r}")
            return table[key]

        from .params import check_known_keys

        check_known_keys(raw, ROBOT_KEYS, where)
        for table, keys in ROBOT_TABLE_KEYS.items():
            if table in raw:
                check_known_keys(raw[table], keys, where, table)
        urdf = need(raw, "urdf")
        if not isinstance(urdf, dict):
            raise InputError(f"{where}: 'urdf' must be a table with 'path' (and optional 'package')")
        urdf_rel = str(need(urdf, "path", "urdf."))
        if "package" in urdf:
            urdf_path = find_package_file(str(urdf["package"]), urdf_rel)
        else:
            urdf_path = (source.parent / urdf_rel).resolve()
        if not urdf_path.is_file():
            raise InputError(f"{where}: urdf.path {str(urdf_path)!r} does not exist")
        skeleton = need(raw, "skeleton")
        frames = tuple(str(f) for f in need(skeleton, "frames", "skeleton."))
        radii = tuple(float(r) for r in need(skeleton, "radii", "skeleton."))
        if len(frames) < 2:
            raise InputError(f"{where}: skeleton.frames needs at least 2 frames, got {list(frames)}")
        if len(radii) != len(frames) - 1:
            raise InputError(
                f"{where}: skeleton.radii needs {len(frames) - 1} values (one per segment), got {list(radii)}"
            )
        if any(not math.isfinite(r) or r < 0 for r in radii):
            raise InputError(f"{where}: skeleton.radii must be finite and >= 0, got {list(radii)}")
        envelopes = raw.get("envelopes", {})
        padding = float(envelopes.get("padding", 0.03))
        if not math.isfinite(padding) or padding < 0:
            raise InputError(f"{where}: envelopes.padding must be >= 0 (m), got {padding!r}")
        home = raw.get("home")
        arm_joints = need(raw, "arm_joints")
        limits = parse_limits(raw.get("limits", {}), len(arm_joints), where)
        from .payload import parse_payloads

        payloads = parse_payloads(raw["payloads"], where, source.parent) if "payloads" in raw else ()
        return cls(
            name=str(raw.get("name", source.stem)),
            urdf_path=urdf_path,
            arm_joints=tuple(str(j) for j in arm_joints),
            fixed_joints={str(k): float(v) for k, v in raw.get("fixed_joints", {}).items()},
            skeleton_frames=frames,
            radii=radii,
            padding=padding,
            mesh_links=tuple(str(s) for s in envelopes.get("mesh_links", [])),
            home=None if home is None else tuple(float(v) for v in home),
            source=source,
            limits=limits,
            payloads=payloads,
        )


#: The keys of a robot TOML's ``[limits]`` table and their units.
LIMIT_KEYS = {"velocity": "rad/s", "acceleration": "rad/s^2", "jerk": "rad/s^3"}


def parse_limits(table: Any, n_joints: int, where: str) -> dict[str, tuple[float, ...]]:
    """A robot TOML's ``[limits]`` table: per-joint vectors (one value per arm joint, in the
    order of ``arm_joints``, each finite and > 0), key -> tuple. ``InputError`` naming the
    file and the key for anything else."""
    if not isinstance(table, dict):
        raise InputError(f"{where}: 'limits' must be a table ([limits])")
    unknown = sorted(set(table) - set(LIMIT_KEYS))
    if unknown:
        raise InputError(f"{where}: unknown key(s) in [limits]: {', '.join(unknown)} (known: {', '.join(LIMIT_KEYS)})")
    out = {}
    for key, value in table.items():
        unit = LIMIT_KEYS[key]
        ok = isinstance(value, list) and len(value) == n_joints
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        ok = ok and all(math.isfinite(v) and v > 0 for v in value)
        if not ok:
            raise InputError(
                f"{where}: limits.{key} must be {n_joints} finite numbers > 0 ({unit}, one per arm joint), got {value!r}"
            )
        out[key] = tuple(float(v) for v in value)
    return out


class Robot:
    """A robot arm for collision avoidance: Pinocchio kinematics plus envelopes.

    Build it with ``Robot.load("panda")`` (a bundled configuration) or
    ``Robot.load("path/to/robot.toml")``. q is always the (n_q,) vector of
    ``joint_names``, in rad (m for prismatic joints). All poses and points are in the base
    frame (the URDF root).

    Attributes:
        config: the ``RobotConfig``.
        model: the reduced Pinocchio model (nq = n_q).
        joint_names: the arm joints, in the order of q.
        radii: (n,) envelope radii of the skeleton segments, m.
        padding: self-filter padding, m.
        lower, upper: (n_q,) position limits from the URDF.
        velocity_limits: (n_q,) velocity limits, rad/s: the configuration's
            ``limits.velocity``, else the URDF's.
        acceleration_limits, jerk_limits: (n_q,) the configuration's ``limits.acceleration``
            (rad/s^2) and ``limits.jerk`` (rad/s^3); None where it gives none.
        cache: a dict where later stages keep heavy objects derived from this robot
            (e.g. the self-filter's ray-casting scenes) so they are built once.
    """

    def __init__(self, config: RobotConfig):
        import pinocchio as pin

        self._pin = pin
        self.config = config
        full = pin.buildModelFromUrdf(str(config.urdf_path))
        where = str(config.source or config.urdf_path)
        movable = [full.names[i] for i in range(1, full.njoints)]
        for name in config.arm_joints:
            if not full.existJointName(name):
                raise InputError(f"{where}: arm joint {name!r} is not in the URDF (joints: {movable})")
            joint = full.joints[full.getJointId(name)]
            if joint.nq != 1:
                raise InputError(f"{where}: arm joint {name!r} must be revolute or prismatic (nq = 1)")
        if len(set(config.arm_joints)) != len(config.arm_joints):
            raise InputError(f"{where}: arm_joints lists a joint twice: {list(config.arm_joints)}")
        for name in config.fixed_joints:
            if not full.existJointName(name):
                raise InputError(f"{where}: fixed joint {name!r} is not in the URDF (joints: {movable})")
        q_ref = pin.neutral(full)
        lock = []
        for jid in range(1, full.njoints):
            name = full.names[jid]
            if name in config.arm_joints:
                continue
            joint = full.joints[jid]
            if joint.nq == 1:
                q_ref[joint.idx_q] = config.fixed_joints.get(name, 0.0)
            lock.append(jid)
        model = pin.buildReducedModel(full, lock, q_ref) if lock else full
        reduced_order = [model.names[i] for i in range(1, model.njoints)]
        # Pinocchio orders joints by the tree; q follows the configuration's order.
        self._perm = np.array([reduced_order.index(n) for n in config.arm_joints])
        self._identity_order = bool((self._perm == np.arange(len(self._perm))).all())
        self._lower_triangle = np.tril_indices(len(self._perm), -1)
        self.model = model
        self._data = model.createData()
        self.joint_names: tuple[str, ...] = config.arm_joints
        frames = {f.name for f in model.frames}
        for name in config.skeleton_frames:
            if name not in frames:
                raise InputError(f"{where}: skeleton frame {name!r} is not a URDF link or joint")
        self._skeleton_ids = [model.getFrameId(n) for n in config.skeleton_frames]
        # support[f, v]: Pinocchio velocity column v moves skeleton point f.
        self.skeleton_support = np.zeros((len(self._skeleton_ids), model.nv), dtype=np.bool_)
        for k, fid in enumerate(self._skeleton_ids):
            for jid in model.supports[model.frames[fid].parentJoint]:
                if jid > 0:
                    joint = model.joints[jid]
                    self.skeleton_support[k, joint.idx_v : joint.idx_v + joint.nv] = True
        self.skeleton_support.setflags(write=False)
        self.pinocchio_order = self._perm.astype(np.int64)
        self.pinocchio_order.setflags(write=False)
        self.radii = np.array(config.radii, dtype=np.float64)
        self.padding = float(config.padding)
        self.lower = np.asarray(model.lowerPositionLimit)[self._perm].copy()
        self.upper = np.asarray(model.upperPositionLimit)[self._perm].copy()
        self.velocity_limits = np.asarray(model.velocityLimit)[self._perm].copy()
        if "velocity" in config.limits:
            self.velocity_limits = np.array(config.limits["velocity"])
        accel, jerk = config.limits.get("acceleration"), config.limits.get("jerk")
        self.acceleration_limits = None if accel is None else np.array(accel)
        self.jerk_limits = None if jerk is None else np.array(jerk)
        self.cache: dict[str, Any] = {}
        self._link_names = {f.name for f in model.frames if f.type == pin.FrameType.BODY}
        for link in config.mesh_links:
            if link not in self._link_names:
                raise InputError(f"{where}: envelopes.mesh_links names {link!r}, not a URDF link")
        names = [p.name for p in config.payloads]
        for payload in config.payloads:
            if payload.link not in self._link_names:  # named where it was declared, if known
                raise InputError(f"{payload.source or where}: payload {payload.name!r} is carried by {payload.link!r}, "
                                 f"not a link of the URDF (links: {', '.join(sorted(self._link_names))})")
            if names.count(payload.name) > 1:
                raise InputError(f"{where}: two payloads are named {payload.name!r}")

    def with_payloads(self, payloads) -> "Robot":
        """A new ``Robot``: this one carrying ``payloads`` (``Payload`` s, or a TOML path of
        ``[[payloads]]`` tables) besides its own. Raises ``InputError`` for a payload whose link
        is not the URDF's, or whose name is taken."""
        from .payload import Payload, load_payload_file

        if isinstance(payloads, (str, Path)):
            payloads = load_payload_file(payloads)
        payloads = tuple(payloads)
        for payload in payloads:
            if not isinstance(payload, Payload):
                raise TypeError(f"payloads must be mjca.payload.Payload objects, got {type(payload).__name__}")
        return Robot(dataclasses.replace(self.config, payloads=tuple(self.config.payloads) + payloads))

    @property
    def payloads(self) -> tuple:
        """The carried objects (``mjca.payload.Payload``), in declaration order."""
        return tuple(self.config.payloads)

    @property
    def mesh_links(self) -> tuple[str, ...]:
        """The links whose collision geometry is an envelope: ``envelopes.mesh_links``, then
        any other link that carries a payload."""
        extra = [p.link for p in self.config.payloads if p.link not in self.config.mesh_links]
        return tuple(self.config.mesh_links) + tuple(dict.fromkeys(extra))

    def payload_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """T_base_payload (4, 4) of each payload at configuration q (its link's pose times its
        ``T_link_payload``)."""
        if not self.config.payloads:
            return {}
        links = self.link_poses(q, list(dict.fromkeys(p.link for p in self.config.payloads)))
        return {p.name: links[p.link] @ p.T_link_payload for p in self.config.payloads}

    @cached_property
    def payload_support(self) -> np.ndarray:
        """(P, nv) bool: Pinocchio velocity column v moves payload p (its link), as
        ``skeleton_support`` for the skeleton points."""
        pin, model = self._pin, self.model
        out = np.zeros((len(self.config.payloads), model.nv), dtype=np.bool_)
        for p, payload in enumerate(self.config.payloads):
            link = model.frames[model.getFrameId(payload.link, pin.FrameType.BODY)]
            for jid in model.supports[link.parentJoint]:
                if jid > 0:
                    joint = model.joints[jid]
                    out[p, joint.idx_v: joint.idx_v + joint.nv] = True
        out.setflags(write=False)
        return out

    @cached_property
    def payload_joints(self) -> np.ndarray:
        """(P,) for each payload, the skeleton joint its force acts at (``mjca.forces``): among
        the skeleton points moved by no joint that does not move its link, the one moved by
        the most joints (the last of those: on the Panda's hand, ``panda_hand_tcp``).
        Raises ``InputError`` where no skeleton point qualifies (a payload on the base's side
        of every skeleton point)."""
        out = []
        for payload, moves in zip(self.config.payloads, self.payload_support):
            best, best_count = -1, -1
            for k, support in enumerate(self.skeleton_support):
                if not (support & ~moves).any() and int(support.sum()) >= best_count:
                    best, best_count = k, int(support.sum())
            if best < 0:
                raise InputError(f"payload {payload.name!r} on {payload.link!r}: no skeleton point moves with it")
            out.append(best)
        arr = np.array(out, dtype=np.int64)
        arr.setflags(write=False)
        return arr

    @cached_property
    def _payload_primitives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        from .distance import PAYLOAD_KINDS

        kinds, dims, shapes = [], [], []
        for payload in self.config.payloads:
            kind, d, T_payload_shape = payload.primitive()
            kinds.append(PAYLOAD_KINDS.index(kind))
            dims.append(d)
            shapes.append(payload.T_link_payload @ T_payload_shape)
        return (np.array(kinds, dtype=np.int64), np.array(dims, dtype=np.float64).reshape(-1, 3),
                np.array(shapes, dtype=np.float64).reshape(-1, 4, 4))

    def posed_payloads(self, q: np.ndarray | None = None, link_poses: dict[str, np.ndarray] | None = None):
        """The payloads as the distance stage measures them (``mjca.distance.PosedPayloads``) at
        configuration q, or from the carrying links' poses where known (``link_poses``,
        T_base_link by link name). None for a robot without payloads."""
        from .distance import PosedPayloads

        if not self.config.payloads:
            return None
        links = [p.link for p in self.config.payloads]
        if link_poses is None or any(link not in link_poses for link in links):
            link_poses = self.link_poses(q, list(dict.fromkeys(links)))
        kinds, dims, T_link_shape = self._payload_primitives
        T_base_shape = np.stack([link_poses[link] for link in links]) @ T_link_shape
        return PosedPayloads(tuple(p.name for p in self.config.payloads), tuple(links), kinds, dims,
                             T_base_shape, self.payload_joints)

    @classmethod
    def load(cls, name_or_path: str | Path = "panda") -> "Robot":
        """Load a bundled configuration by name (see ``bundled_robots()``) or a TOML path."""
        text = str(name_or_path)
        if text in bundled_robots():
            with resources.as_file(resources.files("mjca.data") / "robots" / f"{text}.toml") as p:
                return cls(RobotConfig.from_toml(p))
        path = Path(text)
        if not path.is_file():
            raise InputError(
                f"robot {text!r} is neither a bundled configuration ({', '.join(bundled_robots())}) "
                "nor an existing TOML file"
            )
        return cls(RobotConfig.from_toml(path))

    # -- configuration ---------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self.config.name

    @property
    def nq(self) -> int:
        return len(self.joint_names)

    @property
    def skeleton_frames(self) -> tuple[str, ...]:
        return self.config.skeleton_frames

    @property
    def home(self) -> np.ndarray:
        """(n_q,) the configuration's home position, or the middle of the limits, rad."""
        if self.config.home is not None:
            return self.check_q(self.config.home, "home")
        return 0.5 * (self.lower + self.upper)

    def check_q(self, q: np.ndarray, name: str = "q") -> np.ndarray:
        """Validate a configuration: (n_q,) finite values. Returns float64."""
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (self.nq,):
            raise ValueError(
                f"{name} must have {self.nq} values ({', '.join(self.joint_names)}), got shape {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} must be finite, got {arr.tolist()}")
        return arr

    def pinocchio_q(self, q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(n_q,) the configuration q (this robot's joint order, rad) in Pinocchio's order:
        out[pinocchio_order] = q, into ``out`` where given. The one joint permutation every
        kinematics call uses (this class's and the fast path's). q is not validated."""
        if out is None:
            out = np.empty(self.nq)
        out[self._perm] = q
        return out

    def _pin_q(self, q: np.ndarray) -> np.ndarray:
        return self.pinocchio_q(q)

    def _pin_cols(self, matrix: np.ndarray) -> np.ndarray:
        """Reorder Pinocchio's velocity columns into the configuration's joint order."""
        return matrix[..., self._perm]

    def _forward(self, q: np.ndarray) -> None:
        pin = self._pin
        pin.forwardKinematics(self.model, self._data, self._pin_q(self.check_q(q)))
        pin.updateFramePlacements(self.model, self._data)

    def full_configuration(self, q: np.ndarray) -> dict[str, float]:
        """Every movable URDF joint's value for arm configuration q (arm joints plus fixed ones)."""
        q = self.check_q(q)
        values = dict(self.config.fixed_joints)
        values.update(zip(self.joint_names, q.tolist()))
        return values

    # -- kinematics ------------------------------------------------------------------------

    def skeleton_points(self, q: np.ndarray) -> np.ndarray:
        """(n+1, 3) skeleton points J_0 ... J_n (frame origins), base frame, m."""
        self._forward(q)
        return np.array([self._data.oMf[i].translation for i in self._skeleton_ids])

    def skeleton_points_many(self, qs: np.ndarray) -> np.ndarray:
        """(m, n+1, 3) ``skeleton_points`` of each of the (m, n_q) configurations, base frame, m:
        compiled in one call where ``kinematic_chain`` has the tables (the same bits), else
        Pinocchio's, one configuration at a time."""
        qs = np.asarray(qs, dtype=np.float64)
        if qs.ndim != 2 or qs.shape[1] != self.nq:
            raise ValueError(f"qs must have shape (m, {self.nq}), got {qs.shape}")
        if not np.isfinite(qs).all():
            raise ValueError("qs must be finite")
        chain = self.kinematic_chain
        if chain is None:
            return np.array([self.skeleton_points(q) for q in qs]).reshape(len(qs), -1, 3)
        from ._control_kernels import chain_points_many

        out = np.empty((len(qs), len(self._skeleton_ids), 3))
        chain_points_many(np.ascontiguousarray(qs), *chain, out)
        return out

    def end_effector(self, q: np.ndarray) -> np.ndarray:
        """(3,) the end-effector point (the last skeleton point), base frame, m."""
        return self.skeleton_points(q)[-1]

    def frame_pose(self, q: np.ndarray, frame: str) -> np.ndarray:
        """(4, 4) T_base_frame of a URDF link or joint frame at configuration q."""
        if not self.model.existFrame(frame):
            raise ValueError(f"frame {frame!r} is not in robot {self.name!r}")
        self._forward(q)
        return self._data.oMf[self.model.getFrameId(frame)].homogeneous.copy()

    def link_poses(self, q: np.ndarray, links: list[str] | None = None) -> dict[str, np.ndarray]:
        """T_base_link (4, 4) of each named link (default: every link) at configuration q."""
        names = sorted(self._link_names) if links is None else list(links)
        for name in names:
            if name not in self._link_names:
                raise ValueError(f"link {name!r} is not in robot {self.name!r}")
        self._forward(q)
        model, data = self.model, self._data
        return {n: data.oMf[model.getFrameId(n, self._pin.FrameType.BODY)].homogeneous.copy() for n in names}

    def skeleton_jacobians(self, q: np.ndarray) -> np.ndarray:
        """(n+1, 3, n_q) position Jacobians of the skeleton points (LOCAL_WORLD_ALIGNED), m/rad.

        Column j is d J_i / d q_j in the base frame, q in the configuration's joint order.
        """
        pin = self._pin
        qp = self._pin_q(self.check_q(q))
        pin.computeJointJacobians(self.model, self._data, qp)
        pin.updateFramePlacements(self.model, self._data)
        out = np.empty((len(self._skeleton_ids), 3, self.nq))
        for k, fid in enumerate(self._skeleton_ids):
            jac = pin.getFrameJacobian(self.model, self._data, fid, pin.LOCAL_WORLD_ALIGNED)
            out[k] = self._pin_cols(jac[:3])
        return out

    def dynamics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What a control step needs, in one Pinocchio pass over the tree.

        Returns:
            skeleton: (n+1, 3) skeleton points, base frame, m.
            jacobians: (n+1, 3, n_q) their position Jacobians (LOCAL_WORLD_ALIGNED), m/rad.
            mass: (n_q, n_q) joint-space inertia M(q) (CRBA), symmetric.
        """
        pin = self._pin
        model, data = self.model, self._data
        skeleton, _, mass = self.pinocchio_pass(q)
        ids = self._skeleton_ids
        jacobians = np.empty((len(ids), 3, self.nq))
        for k, fid in enumerate(ids):  # Pinocchio's own frame Jacobians, from the pass's data
            jacobians[k] = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
        mass[self._lower_triangle] = mass.T[self._lower_triangle]  # CRBA fills the upper triangle
        if not self._identity_order:
            jacobians = self._pin_cols(jacobians)
            mass = mass[np.ix_(self._perm, self._perm)]
        return skeleton, jacobians, mass

    def pinocchio_pass(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The raw material of ``dynamics``, for a caller that assembles it compiled
        (``mjca._control_kernels.skeleton_dynamics``, held to ``dynamics`` by the tests).

        Returns:
            skeleton: (n+1, 3) skeleton points, base frame, m.
            jac_world: (6, nv) every joint's twist at the base origin (Pinocchio's WORLD
                Jacobian, linear part first), in Pinocchio's column order
                (``pinocchio_order[i]`` is joint i's column; ``skeleton_support`` says which
                columns move which point).
            mass_upper: (nv, nv) M(q) from CRBA, valid in the upper triangle, Pinocchio's order.
        """
        pin = self._pin
        model, data = self.model, self._data
        qp = self._pin_q(self.check_q(q))
        pin.computeJointJacobians(model, data, qp)
        pin.updateFramePlacements(model, data)
        oMf = data.oMf
        skeleton = np.array([oMf[i].translation for i in self._skeleton_ids])
        jac_world = data.J.copy()
        mass_upper = pin.crba(model, data, qp).copy()
        return skeleton, jac_world, mass_upper

    @cached_property
    def kinematic_chain(self) -> tuple[np.ndarray, ...] | None:
        """The tables of ``mjca._control_kernels.chain_points`` (the skeleton points by
        Pinocchio's forward kinematics, compiled, to the bit), or None where a joint is not a
        revolute joint about its z axis (``JointModelRZ``, every bundled robot's): then the
        points are Pinocchio's (``control_pass`` says which).

        Returns (joint_q (nj,) int64: the index in q of Pinocchio joint j's coordinate (-1 for
        the universe), parents (nj,) int64, placements (nj, 3, 4) each joint's fixed placement
        in its parent [R | p], frame_parents (n+1,) int64 the skeleton frames' joints,
        frame_points (n+1, 3) their origins in those joints' frames, m)."""
        model = self.model
        nj = model.njoints
        if any(model.joints[j].shortname() != "JointModelRZ" for j in range(1, nj)):
            return None
        position = {int(p): i for i, p in enumerate(self._perm)}  # Pinocchio's q index -> q's
        joint_q = np.array([-1] + [position[model.joints[j].idx_q] for j in range(1, nj)], dtype=np.int64)
        parents = np.array([model.parents[j] for j in range(nj)], dtype=np.int64)
        placements = np.zeros((nj, 3, 4))
        for j in range(nj):
            placements[j, :, :3] = model.jointPlacements[j].rotation
            placements[j, :, 3] = model.jointPlacements[j].translation
        frames = [model.frames[i] for i in self._skeleton_ids]
        frame_parents = np.array([f.parentJoint for f in frames], dtype=np.int64)
        frame_points = np.array([f.placement.translation for f in frames], dtype=np.float64).reshape(-1, 3)
        tables = (joint_q, parents, placements, frame_parents, frame_points)
        for table in tables:
            table.setflags(write=False)
        return tables

    def control_pass(self, q: np.ndarray) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """``pinocchio_pass`` for the control step, without its copies: (skeleton (n+1, 3) m, or
        None where ``kinematic_chain`` computes it compiled; jac_world (6, nv), a view of
        Pinocchio's data, valid until the next kinematics call on this robot; mass_upper
        (nv, nv)). q: (n_q,) float64, already validated."""
        pin = self._pin
        model, data = self.model, self._data
        qp = q if self._identity_order else self.pinocchio_q(q)
        pin.computeJointJacobians(model, data, qp)
        skeleton = None
        if self.kinematic_chain is None:
            pin.updateFramePlacements(model, data)
            oMf = data.oMf
            skeleton = np.array([oMf[i].translation for i in self._skeleton_ids])
        mass_upper = pin.crba(model, data, qp)  # a new array; data.J is not touched by CRBA
        return skeleton, data.J, mass_upper

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """(n_q, n_q) joint-space inertia M(q) (Pinocchio's CRBA), symmetric, in q's order."""
        pin = self._pin
        m = pin.crba(self.model, self._data, self._pin_q(self.check_q(q)))
        m = np.triu(m) + np.triu(m, 1).T
        return m[np.ix_(self._perm, self._perm)]

    # -- geometry --------------------------------------------------------------------------

    @cached_property
    def urdf(self):
        """The yourdfpy URDF (collision meshes loaded lazily by ``collision_meshes``)."""
        import yourdfpy

        path = self.config.urdf_path
        return yourdfpy.URDF.load(
            str(path),
            build_scene_graph=True,
            load_meshes=False,
            load_collision_meshes=False,
            filename_handler=lambda uri: str(resolve_package_uri(uri, path)),
        )

    @cached_property
    def collision_meshes(self) -> dict[str, list]:
        """Each envelope link's collision geometry, in the link's frame, m (``mesh_links``).

        A list of ``trimesh.Trimesh`` per link, one per URDF ``<collision>`` element, then one
        per payload the link carries: the parts stay apart because each is closed on its own,
        while their union need not be (inside tests by ray parity would fail where two parts
        overlap). A payload is thus removed by the self-filter, rendered by the simulator and
        part of its collision test as the link's own geometry is.
        """
        out = {}
        for link in self.mesh_links:
            parts = self._link_collision_mesh(link) if link in self.config.mesh_links else []
            out[link] = parts + [p.link_mesh() for p in self.config.payloads if p.link == link]
        return out

    def _link_collision_mesh(self, link_name: str):
        import trimesh

        link = self.urdf.link_map[link_name]
        parts = []
        for collision in link.collisions:
            try:
                meshes = geometry_meshes(collision.geometry, self.config.urdf_path)
            except InputError as exc:
                raise InputError(f"{self.config.urdf_path}: link {link_name!r}: collision {exc}") from None
            if not meshes:
                continue
            # one closed part per <collision> element (a file of several parts as one mesh)
            mesh = meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
            if collision.origin is not None:
                mesh.apply_transform(collision.origin)
            parts.append(mesh)
        if not parts:
            raise InputError(f"{self.config.urdf_path}: link {link_name!r} has no collision geometry")
        return parts

    def __repr__(self) -> str:
        return (
            f"Robot({self.name!r}, {self.nq} arm joints, skeleton {list(self.skeleton_frames)}, "
            f"radii {self.radii.tolist()})"
        )
