"""The frame pipeline: one depth image and joint state in, obstacles, distance and forces out.

SPEC 1-6 chained in the reference order (the paper's Fig. 2, with mjca's flying-pixel filter
and workspace crop)::

    depth --flying-pixel mask--> valid pixels --eq. (1)--> camera points --T_base_camera-->
    base points --crop--> --voxel--> --statistical outliers--> --self-filter--> S_all
    S_all (+ held points) --SPEC 4, 10.1--> distance result,  --SPEC 5-6--> joint forces

Beyond the paper (``PipelineParams``): the self-filter removes only what lies within the
padding of the robot's collision meshes (SPEC 10.2; ``self_filter = "capsules"`` is the
paper's), each obstacle point stands for its shadow along its viewing ray (SPEC 10.1,
``occlusion = "shadow"``), and an obstacle point that was within rho and has disappeared
inside the self-filter's envelope is held where it was (``hold_vanished``): a ``Pipeline``
keeps that much state from frame to frame, so feed it the frames of one session in order.
``FrameResult.distance_at`` is the one distance function every later stage uses (the
controller's way-back check).

Everything that does not change per frame (the undistorted rays, the transform, the robot's
envelope scenes) is built once in the constructor.

Two implementations of the same stages, chosen by ``PipelineParams.backend`` and run by one
stage loop over a backend object (``mjca.backends``: the same stage names, counts and timing
keys): ``"fast"`` (the default, ``mjca.fastpath``: one compiled pass over the image for the
flying-pixel test, deprojection and crop, then compiled voxel grid, exact kNN outlier removal,
self-filter and isolated-point count; 2-3 ms a bare room's Kinect V2 frame on two cores) and ``"reference"``
(the stage functions of ``mjca.camera``, ``mjca.cloud`` with Open3D and ``mjca.selffilter``,
one after the other). The held points, distance and forces after them are one code for both
(``mjca.distance`` and ``mjca.forces``). The two give the same obstacle points, counts,
distances and forces (``tests/test_fast_path.py``); the fast path may list the obstacle
points in another order. A ``Pipeline`` reuses its buffers from frame to frame: do not call
``process`` of one ``Pipeline`` from two threads at once.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from .backends import TIMED_STAGES, FastStages, FrameState, ReferenceStages
from .camera import CameraIntrinsics
from .distance import DistanceResult, project_near, segment_minima, shadow_offsets
from .forces import JointForces, _check_parameters, _forces_result
from .params import PipelineParams
from .robot import Robot
from .selffilter import SelfFilter
from .transforms import check_transform

__all__ = ["FrameResult", "Pipeline", "STAGES"]

#: The stages of ``FrameResult.counts`` (points left after each) in pipeline order.
STAGES = ("valid", "flying_pixels", "crop", "voxel", "outliers", "self_filter", "isolated")


@dataclass(frozen=True)
class FrameResult:
    """What the pipeline computed for one depth frame.

    Attributes:
        stamp: the frame's time, s.
        q: (n_q,) joint configuration used for the self-filter and skeleton, rad.
        skeleton: (n+1, 3) skeleton points J_0 ... J_n at q, base frame, m.
        obstacles: (M, 3) the obstacle space S_all, base frame, m.
        distance: the ``DistanceResult`` of S_all (SPEC 4).
        forces: the ``JointForces`` at the skeleton joints (SPEC 6).
        counts: points (pixels for the first two) left after each stage of ``STAGES``,
            plus ``robot_removed``, the points the self-filter took out. ``isolated`` is the
            obstacle space after dropping isolated points (``mjca.isolated_point_mask``).
        timings: seconds spent in each stage (keys, in this order for both backends:
            ``flying_pixels``, ``deproject``, ``crop``, ``voxel``, ``outliers``,
            ``self_filter``, ``isolated``, ``total``, ``hold``, ``distance``, ``forces``). The
            fast backend does the flying-pixel test, deprojection, crop and voxel grid in one
            pass over the image: its time is under ``flying_pixels``, and ``deproject``,
            ``crop`` and ``voxel`` are 0.
        held: (G, 3) obstacle points held from earlier frames (``hold_vanished``), base
            frame, m; the distance and forces are those of ``obstacles`` and ``held`` together.
        segments: ((P, 3) starts, (P, 3) offsets), base frame, m: the obstacle segments the
            distance and forces were measured to (each point of ``distance_points`` with its
            shadow, then the reach through the padding of the points near the robot); None
            where the distance was of the points themselves.
        payloads: the carried payloads at q (``mjca.distance.PosedPayloads``; SPEC 10.3),
            whose surfaces the distance and forces count as segments n, n + 1, ...; None
            for a robot without payloads.
    """

    stamp: float
    q: np.ndarray
    skeleton: np.ndarray
    obstacles: np.ndarray
    distance: DistanceResult
    forces: JointForces
    counts: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    held: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    segments: tuple[np.ndarray, np.ndarray] | None = None
    payloads: object | None = None

    @property
    def distance_points(self) -> np.ndarray:
        """(M + G, 3) the points the distance is of: ``obstacles`` then ``held``, base frame, m."""
        if len(self.held) == 0:
            return self.obstacles
        return np.concatenate([self.obstacles, self.held])

    def distance_at(self, skeleton: np.ndarray, radii: np.ndarray, payloads=None) -> DistanceResult:
        """This frame's distance (its points, held points, shadows and reaches: ``segments``)
        to another skeleton: (n+1, 3) joints and (n,) radii, base frame, m, and to the
        payloads posed with it (``Robot.posed_payloads`` at that configuration; None: the
        skeleton alone). The controller's way-back check calls it, so that every stage reads
        the pipeline's own distance."""
        from .distance import skeleton_distance

        if self.segments is None:
            return skeleton_distance(self.distance_points, skeleton, radii, payloads=payloads)
        starts, offsets = self.segments
        return skeleton_distance(starts, skeleton, radii, offsets=offsets, payloads=payloads)

    def segment_minima(self, skeletons: np.ndarray, radii: np.ndarray, reference: np.ndarray | None = None
                       ) -> np.ndarray:
        """(m, n) this frame's distance (``distance_at``'s points and segments) to each segment
        of each of the (m, n+1, 3) skeletons, m: ``distance_at(skeletons[j][k:k + 2],
        radii[k:k + 1]).distance`` at [j, k], in one call (``mjca.distance.segment_minima``;
        ``reference``: an (n+1, 3) skeleton near them all, for its pruning)."""
        if self.segments is None:
            return segment_minima(self.distance_points, skeletons, radii, reference=reference)
        starts, offsets = self.segments
        return segment_minima(starts, skeletons, radii, offsets=offsets, reference=reference)


class Pipeline:
    """Processes depth frames of one camera watching one robot.

    Args:
        robot: the ``Robot`` (its skeleton, radii and envelopes).
        intrinsics: the depth camera's ``CameraIntrinsics``.
        T_base_camera: (4, 4) pose of the camera's optical frame in the robot's base frame.
        params: ``PipelineParams`` (default: the paper's numbers).
        threads: threads the fast path's frame may use, 1 or 2 (``mjca.fastpath.FastFrame``;
            default: two on the frames that find a second core idle, where two have made
            the recent frames faster than one, ``mjca._cores.ThreadChoice``); the results do
            not depend on it.
    """

    def __init__(
        self,
        robot: Robot,
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        params: PipelineParams | None = None,
        *,
        threads: int | None = None,
    ):
        self.robot = robot
        self.intrinsics = intrinsics
        self.T_base_camera = check_transform(T_base_camera, "T_base_camera")
        self.params = params or PipelineParams()
        capsules = self.params.self_filter == "capsules"
        self.self_filter = SelfFilter(robot, self.params.padding, capsules=capsules)
        self._viewpoint = self.T_base_camera[:3, 3].copy()
        self._occlusion_depth = float(self.params.occlusion_depth) if self.params.occlusion == "shadow" else 0.0
        # hold_vanished: the previous frame's points within rho (and held ones), base frame, m
        self._hold_candidates = np.empty((0, 3))
        self._poses: dict[str, np.ndarray] | None = None
        self._rotation = self.T_base_camera[:3, :3].copy()
        self._translation = self.T_base_camera[:3, 3].copy()
        self._crop_lower = np.array(self.params.crop_lower)
        self._crop_upper = np.array(self.params.crop_upper)
        self._anchor = self._crop_lower if self.params.voxel_anchor == "crop" else None
        self._fast = None
        if self.params.backend == "fast":
            from .fastpath import FastFrame  # imports numba: only when it is used

            self._fast = FastFrame(robot, intrinsics, self.T_base_camera, self.params, self.self_filter.padding,
                                   threads=threads)
            self._fast.warm_up()
            self._backend = FastStages(self._fast)
        else:
            intrinsics.rays  # noqa: B018 -- build the per-pixel rays now, not on the first frame
            self._backend = ReferenceStages(robot, intrinsics, self.params, self.self_filter, self._rotation,
                                            self._translation)

    def reset(self) -> None:
        """Forget the points held from earlier frames (a new session)."""
        self._hold_candidates = np.empty((0, 3))

    def _segments(self, points: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The obstacle segments of (N, 3) points: (starts (P, 3), offsets (P, 3), owner (P,)
        index of the point each stands for), or None for the points themselves. Each point
        with its shadow (``occlusion``); then each point within ``padding + fill_margin`` of a
        collision mesh once more, reaching to its nearest mesh point: the self-filter removed
        what lies within the padding, so an obstacle seen at its edge may go on through it to
        the robot's surface (SPEC 10.2)."""
        p = self.params
        n = len(points)
        owner = np.arange(n)
        if self._occlusion_depth > 0:
            offsets = shadow_offsets(points, self._viewpoint, self._occlusion_depth)
        else:
            offsets = np.zeros((n, 3))
        starts = points
        if p.fill_margin > 0 and n:
            gap, nearest = self.self_filter.nearest_surface(points, q, self.self_filter.padding + p.fill_margin,
                                                            self._link_poses(q))
            near = np.flatnonzero(np.isfinite(gap))
            if near.size:
                starts = np.concatenate([points, points[near]])
                offsets = np.concatenate([offsets, nearest[near] - points[near]])
                owner = np.concatenate([owner, near])
        if starts is points and self._occlusion_depth == 0:
            return None
        return np.ascontiguousarray(starts), np.ascontiguousarray(offsets), owner

    def _distance_forces(self, points: np.ndarray, skeleton: np.ndarray, q: np.ndarray):
        """(DistanceResult, JointForces, segments) of (N, 3) points: SPEC 4 (10.1-10.2) and
        5-6 on one shared projection, the code of ``skeleton_distance`` and ``joint_forces``,
        measured to the points' segments (``_segments``). ``distances`` is per point (the
        nearest of its segments), ``nearest_index`` names the point. The payloads (posed from
        this frame's link poses) are segments n, n + 1, ... (SPEC 10.3)."""
        p = self.params
        payloads = self._payloads(q)
        radii = np.ascontiguousarray(self.robot.radii, dtype=np.float64)
        v_max, rho, alpha = _check_parameters(p.v_max, p.rho, p.alpha)
        points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0:
            distance = DistanceResult(np.inf, None, None, None, -1, np.empty(0))
            return distance, _forces_result(points, None, len(radii), v_max, rho, alpha, p.force_mode,
                                            payloads), None
        segments = self._segments(points, q)
        if segments is None:
            distance, pairs = project_near(points, skeleton, radii, rho, payloads=payloads)
            return distance, _forces_result(points, pairs, len(radii), v_max, rho, alpha, p.force_mode, payloads), None
        starts, offsets, owner = segments
        # the pairs nearer than rho only, point by point (no (points, segments) arrays). The
        # forces' magnitudes are the segments' (d_e, S_k, O_min, sigma), their directions from
        # the seen point O to P (``force_direction = "seen"``, the default), not from the
        # segment's nearest point: on the bundled elbow scenario, directions from the shadow's
        # nearest point, which may lie beside the link, pushed the elbow sideways under a hand
        # coming down on it (closest true clearance 0.000 m, against 0.023 m seen)
        full, pairs = project_near(starts, skeleton, radii, rho, offsets=offsets, payloads=payloads,
                                   seen=p.force_direction == "seen")
        per_point = full.distances[: len(points)].copy()
        np.minimum.at(per_point, owner[len(points):], full.distances[len(points):])
        distance = DistanceResult(full.distance, full.obstacle_point, full.robot_point, full.surface_point,
                                  full.segment, per_point)
        forces = _forces_result(starts, pairs, len(radii), v_max, rho, alpha, p.force_mode, payloads)
        if len(starts) > len(points):  # name the point a reach stands for
            index = np.where(forces.nearest_index >= 0, owner[np.maximum(forces.nearest_index, 0)], -1)
            index.setflags(write=False)
            forces = dataclasses.replace(forces, nearest_index=index)
        return distance, forces, (starts, offsets)

    def _payloads(self, q: np.ndarray):
        """The payloads posed at q from this frame's link poses (None without payloads)."""
        if not self.robot.payloads:
            return None
        return self.robot.posed_payloads(q, self._link_poses(q))

    def _envelope_mask(self, points: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N,) True for points within ``padding + hold_radius`` of the collision meshes: where a
        vanished point may be hidden, with the way it may travel in a frame."""
        return self.self_filter.within(points, q, self.self_filter.padding + self.params.hold_radius,
                                       self._link_poses(q))

    def _link_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """The envelope links' poses of this frame (the fast path's own forward kinematics,
        else one ``Robot.link_poses`` call), computed once per frame."""
        if self._poses is None:
            if self._fast is not None:
                _, poses = self._fast.kinematics(q)
                self._poses = {link: poses[k].copy() for k, link in enumerate(self.self_filter._links)}
            else:
                self._poses = self.self_filter.link_poses(q)
        return self._poses

    def _seen_through(self, points: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(N,) True for the points the camera sees past: their pixel's measured depth lies more
        than ``hold_radius`` beyond them (free space there; the self-filter removes points in
        3D, the image still holds what it removed). Points off the image, behind the camera or
        at an invalid pixel are not seen past (unknown)."""
        out = np.zeros(len(points), dtype=bool)
        p_cam = (points - self._translation) @ self._rotation
        ahead = np.flatnonzero(p_cam[:, 2] > 1e-6)
        if ahead.size == 0:
            return out
        uv = np.round(self.intrinsics.project(p_cam[ahead])).astype(np.int64)
        h, w = self.intrinsics.height, self.intrinsics.width
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        rows = ahead[inside]
        z = np.asarray(depth)[uv[inside, 1], uv[inside, 0]].astype(np.float64)
        if np.asarray(depth).dtype == np.uint16:
            z = z * 1e-3
        valid = np.isfinite(z) & (z >= self.intrinsics.min_depth) & (z <= self.intrinsics.max_depth)
        out[rows] = valid & (z > p_cam[rows, 2] + self.params.hold_radius)
        return out

    def _held(self, obstacles: np.ndarray, q: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(G, 3) the points held this frame: the previous frame's points within rho (held ones
        included) that lie within padding + hold_radius of the collision meshes at q, that the
        camera does not see past (``_seen_through``), with no obstacle point seen within
        ``hold_radius`` of them (``hold_vanished``)."""
        candidates = self._hold_candidates
        if not self.params.hold_vanished or len(candidates) == 0 or depth is None:
            return np.empty((0, 3))
        keep = self._envelope_mask(candidates, q)
        if keep.any():  # the camera sees past it: nothing there
            keep[np.flatnonzero(keep)[self._seen_through(candidates[keep], depth)]] = False
        if keep.any() and len(obstacles):
            from scipy.spatial import cKDTree

            gap, _ = cKDTree(obstacles).query(candidates[keep], k=1, distance_upper_bound=self.params.hold_radius)
            keep[np.flatnonzero(keep)[np.isfinite(gap)]] = False  # seen again: its points speak for it
        return candidates[keep]

    def _finish(self, skeleton, q, obstacles, depth, stamp, counts, timings) -> FrameResult:
        """Held points, the distance and forces (the one place both backends measure them),
        the next frame's hold candidates."""
        p = self.params
        tick = time.perf_counter()
        self._poses = None  # this frame's, on first use
        held = self._held(obstacles, q, depth)
        counts["held"] = len(held)
        points = obstacles if not len(held) else np.concatenate([obstacles, held])
        now = time.perf_counter()
        timings["hold"], tick = now - tick, now
        distance, forces, segments = self._distance_forces(points, skeleton, q)
        if p.hold_vanished:
            self._hold_candidates = points[distance.distances < p.rho].copy() if len(points) else np.empty((0, 3))
        timings["distance"] = time.perf_counter() - tick
        timings["forces"] = 0.0  # on the distance's projection: its time is under "distance"
        timings["total"] += timings["hold"] + timings["distance"]
        return FrameResult(float(stamp), q, skeleton, obstacles, distance, forces, counts, timings, held, segments,
                           self._payloads(q))

    def process_points(self, obstacles: np.ndarray, q: np.ndarray, stamp: float = 0.0) -> FrameResult:
        """SPEC 4-6 on an obstacle space given directly (no image, no filtering, no
        self-filter): the simulator's oracle (``mjca.sim.oracle``), whose points are the
        obstacles' true surfaces. The distance and forces are this pipeline's own (its
        ``occlusion`` and ``fill_margin`` apply); no point is held (nothing is hidden).

        Args:
            obstacles: (M, 3) obstacle points, base frame, m. q: (n_q,) rad. stamp: s.
        """
        q = self.robot.check_q(q)
        if not np.isfinite(stamp):
            raise ValueError(f"stamp must be finite, got {stamp!r}")
        obstacles = np.ascontiguousarray(obstacles, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(obstacles).all():
            raise ValueError("obstacles must be finite")
        counts = {stage: len(obstacles) for stage in STAGES}
        # every pixel "valid": an empty obstacle space given is "nothing there", not a blind camera
        counts["valid"] = counts["flying_pixels"] = self.intrinsics.width * self.intrinsics.height
        counts["robot_removed"] = 0
        timings = dict.fromkeys((*TIMED_STAGES, "total"), 0.0)
        return self._finish(self.robot.skeleton_points(q), q, obstacles, None, stamp, counts, timings)

    def process(self, depth: np.ndarray, q: np.ndarray, stamp: float = 0.0) -> FrameResult:
        """Run SPEC 1-6 on one frame: the backend's stages (``mjca.backends``) in one loop, then
        the held points, distance and forces.

        Args:
            depth: (H, W) ``uint16`` mm or float m depth image.
            q: (n_q,) the arm's joint positions at the image's stamp, rad.
            stamp: the image's time, s.

        Returns:
            A ``FrameResult``.
        """
        q = self.robot.check_q(q)
        if not np.isfinite(stamp):
            raise ValueError(f"stamp must be finite, got {stamp!r}")
        backend = self._backend
        frame = FrameState(depth, q)
        counts: dict[str, int] = {}
        timings: dict[str, float] = {}
        t_start = tick = time.perf_counter()
        for name in TIMED_STAGES:
            if name in backend.fused:  # done by an earlier stage, whose time it is under
                timings[name] = 0.0
                continue
            counts.update(getattr(backend, name)(frame))
            if name == "self_filter":
                counts["robot_removed"] = counts["outliers"] - counts["self_filter"]
            now = time.perf_counter()
            timings[name], tick = now - tick, now
        timings["total"] = tick - t_start
        return self._finish(frame.skeleton, q, frame.points, depth, stamp, counts, timings)
