"""Ground truth of a simulation: exact clearances between obstacles and the robot.

- Envelope clearance: the distance between an obstacle's surface and the robot's envelope
  surfaces (the skeleton capsules of radius R_k, and the surfaces of the payloads it carries,
  SPEC 10.3: ``payload_clearance``), the quantity the pipeline estimates.
- Collision: whether an obstacle touches the robot's collision meshes (the envelope links'
  closed collision parts, posed by forward kinematics).

The functions below are the definitions (the reference); ``GroundTruth`` evaluates them at
every control step of a simulation, compiled (``mjca.sim._sim_kernels``) and with what does
not change between steps prepared once, to the reference's numbers within rounding (1e-12 m).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..robot import Robot
from ..selffilter import envelope_parts, signed_distance
from .scenario import ObstacleSpec

__all__ = [
    "segment_segment_distance",
    "point_box_distance",
    "segment_box_distance",
    "envelope_clearance",
    "mesh_clearance",
    "payload_clearance",
    "GroundTruth",
]


def segment_segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Minimum distance between segments p0-p1 and q0-q1 (m), degenerate ones included.

    Ericson, Real-Time Collision Detection, 5.1.9 (ClosestPtSegmentSegment).
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    eps = 1e-15
    if a <= eps and e <= eps:
        return float(np.linalg.norm(r))
    if a <= eps:
        s, t = 0.0, np.clip(f / e, 0.0, 1.0)
    else:
        c = d1 @ r
        if e <= eps:
            s, t = np.clip(-c / a, 0.0, 1.0), 0.0
        else:
            b = d1 @ d2
            denom = a * e - b * b
            s = np.clip((b * f - c * e) / denom, 0.0, 1.0) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = np.clip(-c / a, 0.0, 1.0), 0.0
            elif t > 1.0:
                s, t = np.clip((b - c) / a, 0.0, 1.0), 1.0
    return float(np.linalg.norm((p0 + s * d1) - (q0 + t * d2)))


def point_box_distance(points: np.ndarray, center: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(N,) signed distance from (N, 3) points to an axis-aligned box (negative inside), m."""
    q = np.abs(np.atleast_2d(points) - center) - 0.5 * np.asarray(size)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def segment_box_distance(a: np.ndarray, b: np.ndarray, center: np.ndarray, size: np.ndarray) -> float:
    """Minimum distance from segment a-b to an axis-aligned box (m; negative depth inside).

    The distance to a convex set is convex along the segment: golden-section search.
    """
    lo, hi = 0.0, 1.0
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    f = lambda s: float(point_box_distance(a + s * (b - a), center, size)[0])  # noqa: E731
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(60):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = f(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = f(x2)
    return min(f(0.0), f(1.0), f1, f2)


def envelope_clearance(obstacle: ObstacleSpec, t: float, skeleton: np.ndarray, radii: np.ndarray) -> tuple[float, int]:
    """(clearance m, segment k): the obstacle's surface to the nearest envelope capsule at time t.

    Args:
        obstacle: the obstacle. t: s. skeleton: (n+1, 3) base frame, m. radii: (n,) m.
    """
    best, best_k = np.inf, -1
    for k in range(len(radii)):
        a, b = skeleton[k], skeleton[k + 1]
        if obstacle.shape == "box":
            d = segment_box_distance(a, b, obstacle.center(t), obstacle.size)
        else:
            p0, p1 = obstacle.segment(t)
            d = segment_segment_distance(a, b, p0, p1) - obstacle.radius
        d -= radii[k]
        if d < best:
            best, best_k = d, k
    return float(best), best_k


#: Sides of the polygon circumscribing a cylinder payload's rims against a box obstacle.
_CYLINDER_SIDES = 48


def _primitive_edges(kind: int, dims: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((E, 3) starts, (E, 3) offsets), base frame, m: segments whose union holds every point
    of a primitive's surface that can be nearest a convex body outside it (a box's 12 edges; a
    cylinder's mantle lines and rims, the rims as the polygon of ``_CYLINDER_SIDES`` sides around
    them, so never farther than the cylinder). None for a sphere (its centre serves)."""
    if kind == 0:
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * dims
        pairs = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        starts = corners[[a for a, _ in pairs]]
        ends = corners[[b for _, b in pairs]]
    else:
        angles = np.linspace(0.0, 2.0 * np.pi, _CYLINDER_SIDES, endpoint=False)
        r = dims[0] / np.cos(np.pi / _CYLINDER_SIDES)
        ring = np.column_stack([r * np.cos(angles), r * np.sin(angles), np.zeros_like(angles)])
        nxt = np.roll(ring, -1, axis=0)
        lift = np.array([0.0, 0.0, dims[1]])
        starts = np.vstack([ring - lift, ring - lift, ring + lift])
        ends = np.vstack([ring + lift, nxt - lift, nxt + lift])
    starts = starts @ T[:3, :3].T + T[:3, 3]
    ends = ends @ T[:3, :3].T + T[:3, 3]
    return np.ascontiguousarray(starts), np.ascontiguousarray(ends - starts)


def payload_clearance(obstacle: ObstacleSpec, t: float, payloads) -> float:
    """Clearance (m) between the obstacle's surface and the carried payloads' surfaces at t
    (inf without payloads; <= 0: contact), each payload as the distance stage measures it
    (``mjca.distance.PosedPayloads``: a box, cylinder or sphere; a mesh's oriented bounding box).

    Sphere and capsule obstacles: exact (the payload's signed distance at the centre, or its
    minimum along the axis, minus the radius). A box obstacle: exact against a box or sphere
    payload (the least distance of each body's edges to the other, which two convex polytopes'
    nearest points lie on, or the sphere's centre), against a cylinder within the polygon of
    its rims (never larger than the truth).

    Args:
        obstacle: the obstacle. t: s. payloads: ``Robot.posed_payloads`` at the step's q, or None.
    """
    from ..distance import PosedPayloads, project_payloads

    if payloads is None or len(payloads) == 0:
        return np.inf
    if obstacle.shape != "box":
        p0, p1 = obstacle.segment(t)
        signed = project_payloads(p0[None], (p1 - p0)[None], payloads).envelope_distance
        return float(signed.min()) - obstacle.radius
    half = 0.5 * np.asarray(obstacle.size, dtype=np.float64)
    T_box = np.eye(4)
    T_box[:3, 3] = obstacle.center(t)
    box = PosedPayloads(("obstacle",), ("",), np.zeros(1, dtype=np.int64), half[None], T_box[None],
                        np.zeros(1, dtype=np.int64))
    starts, offsets = _primitive_edges(0, half, T_box)
    best = float(project_payloads(starts, offsets, payloads).envelope_distance.min())
    for p in range(len(payloads)):
        kind, dims, T = int(payloads.kinds[p]), payloads.dims[p], payloads.T_base_shape[p]
        if kind == 2:
            d = float(project_payloads(T[None, :3, 3], None, box).envelope_distance[0, 0]) - dims[0]
        else:
            starts, offsets = _primitive_edges(kind, dims, T)
            d = float(project_payloads(starts, offsets, box).envelope_distance.min())
        best = min(best, d)
    return best


def _box_surface_grid(size: np.ndarray) -> np.ndarray:
    """(P, 3) points on the surface of a box of edges ``size`` centred at 0, a 1 cm grid, m."""
    half = 0.5 * size
    grids = [np.linspace(-h, h, max(2, int(np.ceil(2 * h / 0.01)) + 1)) for h in half]
    faces = []
    for axis in range(3):
        others = [grids[j] for j in range(3) if j != axis]
        u, v = np.meshgrid(*others, indexing="ij")
        for sign in (-1.0, 1.0):
            pts = np.empty((u.size, 3))
            pts[:, axis] = sign * half[axis]
            pts[:, [j for j in range(3) if j != axis]] = np.column_stack([u.ravel(), v.ravel()])
            faces.append(pts)
    return np.vstack(faces)


def _probes(obstacle: ObstacleSpec, t: float, samples: int, box_grid: np.ndarray | None):
    """(P, 3) points of the obstacle probed against the meshes (base frame, m) and the radius
    to take off their signed distances, m (``mesh_clearance``)."""
    if obstacle.shape == "box":
        grid = _box_surface_grid(obstacle.size) if box_grid is None else box_grid
        return grid + obstacle.center(t), 0.0
    if obstacle.shape == "sphere":
        return obstacle.center(t)[None], obstacle.radius
    p0, p1 = obstacle.segment(t)
    return p0 + np.linspace(0.0, 1.0, samples)[:, None] * (p1 - p0), obstacle.radius


def _box_touches_meshes(obstacle: ObstacleSpec, t: float, robot: Robot, poses: dict, q: np.ndarray) -> bool:
    """Whether a vertex of the robot's collision meshes lies in the box at t."""
    if any(link not in poses for link in robot.collision_meshes):
        poses = {**poses, **robot.link_poses(q, [k for k in robot.collision_meshes if k not in poses])}
    for link, meshes in robot.collision_meshes.items():
        T = poses[link]
        for mesh in meshes:
            v = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
            if (point_box_distance(v, obstacle.center(t), obstacle.size) <= 0).any():
                return True
    return False


def mesh_clearance(obstacle: ObstacleSpec, t: float, robot: Robot, q: np.ndarray, samples: int = 41,
                   *, poses: dict | None = None, box_grid: np.ndarray | None = None) -> float:
    """Clearance (m) between the obstacle and the robot's collision meshes at (t, q); <= 0: contact.

    Sphere: exact (the mesh's signed distance at the centre minus the radius). Capsule: the
    axis sampled at ``samples`` points (error below (length / samples)^2 / 8r). Box: the
    box's surface sampled on a 1 cm grid and the meshes' vertices tested inside the box.
    Parts whose bounding sphere is farther than the best clearance so far are not queried.
    ``poses`` (the envelope links' ``robot.link_poses`` at q) and ``box_grid``
    (``_box_surface_grid`` of the box) may be handed in where they are known already.
    """
    parts = envelope_parts(robot)
    if poses is None:
        poses = robot.link_poses(q, sorted({p.link for p in parts}))
    probes, radius = _probes(obstacle, t, samples, box_grid)
    best = np.inf
    for part in parts:
        T = poses[part.link]
        center = T[:3, :3] @ part.center_link + T[:3, 3]
        if np.linalg.norm(probes - center, axis=1).min() - part.radius - radius > best:
            continue
        p_link = (probes - T[:3, 3]) @ T[:3, :3]
        signed = signed_distance(part.scene, p_link)
        best = min(best, float(signed.min()) - radius)
    if obstacle.shape == "box" and best > 0 and _box_touches_meshes(obstacle, t, robot, poses, q):
        return 0.0
    return best


#: Mesh clearance is computed where the capsules are this close (m); farther, no contact.
MESH_CHECK_DISTANCE = 0.25
#: Margin (m) of GroundTruth's plane bounds against the rounding of Open3D's float32 distances.
_BOUND_MARGIN = 1e-6
_NO_BOX = np.full(3, -1.0)
#: GroundTruth's exact (float64) distances to a part's triangles are held within this of
#: Open3D's float32 ones (m): lower and upper bounds of the queries' values.
_EXACT_TOLERANCE = 1e-5


def _bounding_planes(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((M, 3) unit normals, (M,) offsets): planes n.p + o = 0 with every vertex on their inner
    side (n.v + o <= 0: the offsets taken from the vertices themselves, so qhull's rounding
    cannot cut a vertex off), the faces of the vertices' convex hull and of their axis-aligned
    box, coplanar facets once. The max over them of n.p + o is a lower bound of the signed
    distance at p of any closed surface through those vertices (the convex hull's own, inside
    it; the distance to one of its planes, outside), m."""
    from scipy.spatial import ConvexHull

    vertices = np.asarray(vertices, dtype=np.float64)
    normals = [np.vstack([np.eye(3), -np.eye(3)])]
    try:
        normals.append(ConvexHull(vertices).equations[:, :3])
    except Exception:  # noqa: BLE001 -- a flat or degenerate part: its box alone
        pass
    normals = np.vstack(normals)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    _, first = np.unique(np.round(normals, 9), axis=0, return_index=True)
    normals = np.ascontiguousarray(normals[np.sort(first)])
    offsets = -(vertices @ normals.T).max(axis=0)
    return normals, np.ascontiguousarray(offsets)


class GroundTruth:
    """The clearances of one scenario's obstacles at every control step.

    ``clearance(q, t)`` gives what ``mjca.sim.loop.ClosedLoop.clearance`` defines (the
    reference: ``envelope_clearance`` and ``mesh_clearance`` obstacle by obstacle), with the
    robot's skeleton at q beside it: ``(clearance, nearest, mesh clearance or None, static
    clearance, skeleton)``. The obstacles' paths and shapes, the skeleton at q0 and the boxes'
    surface grids are prepared once; the envelope clearances of all obstacles, for the moving
    robot and the robot held at q0, are one compiled call.

    Args:
        robot: the robot. obstacles: the scenario's obstacles. q0: (n_q,) the start, rad.
        mesh_check_distance: envelope clearance (m) under which the meshes are checked.
    """

    def __init__(self, robot: Robot, obstacles, q0: np.ndarray, mesh_check_distance: float = MESH_CHECK_DISTANCE):
        from . import _sim_kernels as K

        self.robot = robot
        self.obstacles = tuple(obstacles)
        self.mesh_check_distance = float(mesh_check_distance)
        self._K = K
        n = len(self.obstacles)
        self._radii = np.ascontiguousarray(robot.radii, dtype=np.float64)
        self._skeleton0 = np.ascontiguousarray(robot.skeleton_points(q0), dtype=np.float64)
        codes = {"sphere": K.SPHERE, "capsule": K.CAPSULE, "box": K.BOX}
        self._shapes = np.array([codes[o.shape] for o in self.obstacles], dtype=np.int64)
        self._halves = np.zeros((n, 3))
        self._radius = np.zeros(n)
        self._box_half = np.zeros((n, 3))
        for i, o in enumerate(self.obstacles):
            self._halves[i] = 0.5 * o.length * o.axis  # ObstacleSpec.segment's
            self._radius[i] = o.radius
            self._box_half[i] = 0.5 * np.asarray(o.size)
        paths = [np.asarray(o.path, dtype=np.float64) for o in self.obstacles]
        self._starts = np.cumsum([0] + [len(p) for p in paths]).astype(np.int64)
        self._times = np.ascontiguousarray(np.concatenate([p[:, 0] for p in paths]) if paths else np.zeros(0))
        self._coords = np.ascontiguousarray(np.concatenate([p[:, 1:] for p in paths]) if paths else np.zeros((0, 3)))
        self._grids = {i: _box_surface_grid(o.size) for i, o in enumerate(self.obstacles) if o.shape == "box"}
        self._parts = envelope_parts(robot)
        self._links = sorted({p.link for p in self._parts})
        # one kinematics pass a step for the skeleton and the parts' links, in data of its own
        # (Robot.skeleton_points' and link_poses' calls: the same numbers)
        import pinocchio as pin

        self._pin = pin
        self._data = robot.model.createData()
        self._skeleton_ids = [robot.model.getFrameId(n) for n in robot.skeleton_frames]
        self._link_ids = [robot.model.getFrameId(n, pin.FrameType.BODY) for n in self._links]
        self._part_link = np.array([self._links.index(p.link) for p in self._parts], dtype=np.intp)
        self._part_centers = np.array([p.center_link for p in self._parts]).reshape(-1, 3)
        self._part_radii = np.array([p.radius for p in self._parts])
        # each part's axis-aligned box in its link frame (envelope_parts' order: the links'
        # collision meshes one after another)
        meshes = [np.asarray(m.vertices, dtype=np.float64) for ms in robot.collision_meshes.values() for m in ms]
        if len(meshes) != len(self._parts):
            raise RuntimeError("the envelope parts are not the robot's collision meshes")
        self._part_vertices = [np.ascontiguousarray(v) for v in meshes]
        faces = [np.asarray(m.faces, dtype=np.int64) for ms in robot.collision_meshes.values() for m in ms]
        self._triangles = np.ascontiguousarray(np.vstack([v[f] for v, f in zip(meshes, faces)]) if faces
                                               else np.zeros((0, 3, 3)))
        self._face_starts = np.cumsum([0] + [len(f) for f in faces]).astype(np.int64)
        planes = [_bounding_planes(v) for v in meshes]
        self._plane_normals = np.ascontiguousarray(np.vstack([n for n, _ in planes]) if planes else np.zeros((0, 3)))
        self._plane_offsets = np.ascontiguousarray(np.concatenate([o for _, o in planes]) if planes else np.zeros(0))
        self._plane_starts = np.cumsum([0] + [len(o) for _, o in planes]).astype(np.int64)
        self._centers = np.zeros((n, 3))
        self._moving = np.zeros(n)
        self._static = np.zeros(n)
        self._ahead = np.zeros(n)
        self._last = None  # (q, t, capsule clearances) of the last clearance call
        self._argmin: dict[int, tuple[int, int]] = {}  # obstacle: its last mesh clearance's (part, probe)
        self._payloads0 = robot.posed_payloads(q0)  # None without payloads

    def envelope(self, skeleton: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """((O,) clearances to the skeleton's capsules, (O,) to the capsules at q0), m, at t."""
        K = self._K
        K.obstacle_centers(float(t), self._times, self._coords, self._starts, self._centers)
        K.envelope_clearances(skeleton, self._radii, self._shapes, self._centers, self._halves, self._radius,
                              self._box_half, self._moving)
        K.envelope_clearances(self._skeleton0, self._radii, self._shapes, self._centers, self._halves, self._radius,
                              self._box_half, self._static)
        return self._moving, self._static

    def _kinematics(self, q: np.ndarray) -> np.ndarray:
        """One Pinocchio pass at q into this object's data (``Robot.skeleton_points``' very
        calls: the same numbers); the (n+1, 3) skeleton, base frame, m."""
        robot, pin, data = self.robot, self._pin, self._data
        qp = np.empty(robot.nq)
        qp[robot.pinocchio_order] = robot.check_q(q)
        pin.forwardKinematics(robot.model, data, qp)
        pin.updateFramePlacements(robot.model, data)
        oMf = data.oMf
        return np.array([oMf[i].translation for i in self._skeleton_ids])

    def closing_speed(self, q: np.ndarray, qd: np.ndarray, t: float, nearest: int, delta: float = 1e-4) -> float:
        """``mjca.sim.loop.ClosedLoop.closing_speed``: -(c(q + qd delta) - c(q)) / delta of the
        capsules' clearance to obstacle ``nearest`` at t, m/s (0 without one). c(q) is the
        last ``clearance`` call's where that was at this very (q, t): one kinematics pass
        and one compiled call (the ahead's) instead of two of each; the same numbers."""
        if nearest < 0:
            return 0.0
        robot, K = self.robot, self._K
        q = np.asarray(q, dtype=np.float64)
        last = self._last
        if last is not None and last[1] == t and np.array_equal(last[0], q):
            now = float(last[2][nearest])
        else:
            now = float(self.envelope(np.ascontiguousarray(self._kinematics(q)), t)[0][nearest])
        ahead = np.clip(q + qd * delta, robot.lower, robot.upper)
        K.obstacle_centers(float(t), self._times, self._coords, self._starts, self._centers)
        K.envelope_clearances(np.ascontiguousarray(self._kinematics(ahead)), self._radii, self._shapes, self._centers,
                              self._halves, self._radius, self._box_half, self._ahead)
        return -(float(self._ahead[nearest]) - now) / delta

    def clearance(self, q: np.ndarray, t: float):
        """(clearance, nearest obstacle, mesh clearance or None, static clearance, (n+1, 3)
        skeleton at q): the reference's figures at (q, t), m."""
        robot, pin = self.robot, self._pin
        skeleton = self._kinematics(q)
        oMf = self._data.oMf
        self._last = None
        if not self.obstacles:
            return np.inf, -1, None, np.inf, skeleton
        moving, static = self.envelope(np.ascontiguousarray(skeleton), t)
        self._last = (np.array(q, dtype=np.float64), t, moving.copy())  # the capsules' alone (closing_speed)
        if self._payloads0 is not None:  # the payloads' surfaces are envelope too (SPEC 10.3)
            payloads = robot.posed_payloads(q, {link: oMf[robot.model.getFrameId(link, pin.FrameType.BODY)].homogeneous
                                                for link in set(self._payloads0.links)})
            for i, obstacle in enumerate(self.obstacles):
                moving[i] = min(moving[i], payload_clearance(obstacle, t, payloads))
                static[i] = min(static[i], payload_clearance(obstacle, t, self._payloads0))
        nearest = int(np.argmin(moving))  # the first of equals, as the reference's strict <
        best = float(moving[nearest])
        if not best < np.inf:
            nearest = -1
        mesh = None
        if nearest >= 0 and best < self.mesh_check_distance:
            poses = np.array([oMf[i].homogeneous for i in self._link_ids])  # (links, 4, 4)
            mesh = min(self._mesh_clearance(i, t, q, poses) for i in range(len(self.obstacles))
                       if moving[i] < self.mesh_check_distance)
        return best, nearest, mesh, float(static.min()), skeleton

    def _mesh_clearance(self, i: int, t: float, q: np.ndarray, poses: np.ndarray) -> float:
        """``mesh_clearance`` of obstacle i: the minimum over the envelope parts and the probes
        of the signed distance minus the radius, as there, with fewer queries. Each (part,
        probe) pair has a lower bound of its signed distance (``_sim_kernels.mesh_candidates``:
        the part's bounding sphere, the planes of its box and convex hull, the exact float64
        distance to its triangles outside the hull; less margins for the float32 queries'
        rounding), and the minimum an upper bound (that exact distance, plus the margin, at the
        last step's pair and at the nearest by bounding sphere): a pair whose bound exceeds
        the upper bound or a value already found cannot be the minimum. The pair of least
        bound is queried first, then, part by part, only the pairs that could still be lower:
        mostly one query. ``poses``: (L, 4, 4) T_base_link of the parts' links (sorted by
        name) at q."""
        K = self._K
        obstacle = self.obstacles[i]
        probes, radius = _probes(obstacle, t, 41, self._grids.get(i))
        probes = np.ascontiguousarray(probes, dtype=np.float64)
        parts = self._parts
        bounds = np.empty((len(parts), probes.shape[0]))
        box_center, box_half = (obstacle.center(t), self._box_half[i]) if obstacle.shape == "box" else (_NO_BOX, _NO_BOX)
        last_k, last_j = self._argmin.get(i, (-1, -1))
        upper, k0, j0 = K.mesh_candidates(probes, poses, self._part_link, self._part_centers, self._part_radii,
                                          self._plane_normals, self._plane_offsets, self._plane_starts, self._triangles,
                                          self._face_starts, float(radius),
                                          box_center, box_half, _BOUND_MARGIN, _EXACT_TOLERANCE, last_k, last_j, bounds)
        self._argmin[i] = (int(k0), int(j0))
        part_poses = poses[self._part_link]

        def query(k: int, rows: np.ndarray) -> float:
            T = part_poses[k]
            p_link = (probes[rows] - T[:3, 3]) @ T[:3, :3]
            return float(signed_distance(parts[k].scene, p_link, nthreads=1).min()) - radius

        best = query(k0, np.array([j0]))
        bounds[k0, j0] = np.inf  # queried
        near = np.flatnonzero((bounds <= best).any(axis=1))
        for k in near[np.argsort(bounds[near].min(axis=1), kind="stable")]:
            rows = np.flatnonzero(bounds[k] <= best)
            if rows.size:
                best = min(best, query(k, rows))
        if obstacle.shape == "box" and best > 0:
            # a vertex inside the box needs its part's bounding sphere to reach the box
            centers = np.einsum("pij,pj->pi", part_poses[:, :3, :3], self._part_centers) + part_poses[:, :3, 3]
            reach = point_box_distance(centers, obstacle.center(t), obstacle.size) - self._part_radii <= 0
            if reach.any() and _box_touches_meshes(obstacle, t, self.robot, dict(zip(self._links, poses)), q):
                return 0.0
        return best
