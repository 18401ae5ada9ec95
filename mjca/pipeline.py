"""The frame pipeline: one depth image and joint state in, obstacles, distance and forces out.

SPEC 1-6 chained in the reference order (the paper's Fig. 2, with mjca's flying-pixel filter
and workspace crop)::

    depth --flying-pixel mask--> valid pixels --eq. (1)--> camera points --T_base_camera-->
    base points --crop--> --voxel--> --statistical outliers--> --self-filter--> S_all
    S_all --SPEC 4--> distance result,  S_all --SPEC 5-6--> joint forces

Everything that does not change per frame (the undistorted rays, the transform, the robot's
envelope scenes) is built once in the constructor.

Two implementations of the same stages, chosen by ``PipelineParams.backend``: ``"fast"``
(the default, ``mjca.fastpath``: one compiled pass over the image for the flying-pixel test,
deprojection and crop, then compiled voxel grid, exact kNN outlier removal, capsule-first
self-filter, distance and forces; about 1.5 ms a frame on two cores) and ``"reference"`` (the
stage functions of ``mjca.camera``, ``mjca.cloud`` with Open3D, ``mjca.selffilter``,
``mjca.distance`` and ``mjca.forces``, one after the other). They give the same obstacle
points, counts, distances and forces (``tests/test_fast_path.py``); the fast path may list
the obstacle points in another order. A ``Pipeline`` reuses its buffers from frame to frame:
do not call ``process`` of one ``Pipeline`` from two threads at once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .camera import CameraIntrinsics, depth_to_metres, depth_to_points, flying_pixel_mask, valid_depth_mask
from .cloud import crop_mask, isolated_point_mask, statistical_outlier_mask, voxel_downsample
from .distance import DistanceResult, skeleton_distance
from .forces import JointForces, joint_forces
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
        timings: seconds spent in each stage (keys: ``flying_pixels``, ``deproject``,
            ``crop``, ``voxel``, ``outliers``, ``self_filter``, ``distance``, ``forces``,
            ``total``). The fast backend does the flying-pixel test, deprojection and crop in
            one pass over the image: its time is under ``flying_pixels``, and ``deproject``
            and ``crop`` are 0.
    """

    stamp: float
    q: np.ndarray
    skeleton: np.ndarray
    obstacles: np.ndarray
    distance: DistanceResult
    forces: JointForces
    counts: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


class Pipeline:
    """Processes depth frames of one camera watching one robot.

    Args:
        robot: the ``Robot`` (its skeleton, radii and envelopes).
        intrinsics: the depth camera's ``CameraIntrinsics``.
        T_base_camera: (4, 4) pose of the camera's optical frame in the robot's base frame.
        params: ``PipelineParams`` (default: the paper's numbers).
    """

    def __init__(
        self,
        robot: Robot,
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        params: PipelineParams | None = None,
    ):
        self.robot = robot
        self.intrinsics = intrinsics
        self.T_base_camera = check_transform(T_base_camera, "T_base_camera")
        self.params = params or PipelineParams()
        self.self_filter = SelfFilter(robot, self.params.padding)
        self._rotation = self.T_base_camera[:3, :3].copy()
        self._translation = self.T_base_camera[:3, 3].copy()
        self._crop_lower = np.array(self.params.crop_lower)
        self._crop_upper = np.array(self.params.crop_upper)
        self._anchor = self._crop_lower if self.params.voxel_anchor == "crop" else None
        intrinsics.rays  # noqa: B018 -- build the per-pixel rays now, not on the first frame
        self._fast = None
        if self.params.backend == "fast":
            from .fastpath import FastFrame  # imports numba: only when it is used

            self._fast = FastFrame(robot, intrinsics, self.T_base_camera, self.params, self.self_filter.padding)
            self._fast.warm_up()

    def _forces(self, obstacles: np.ndarray, skeleton: np.ndarray) -> JointForces:
        p = self.params
        return joint_forces(
            obstacles, skeleton, self.robot.radii, v_max=p.v_max, rho=p.rho, alpha=p.alpha, mode=p.force_mode
        )

    def process(self, depth: np.ndarray, q: np.ndarray, stamp: float = 0.0) -> FrameResult:
        """Run SPEC 1-6 on one frame.

        Args:
            depth: (H, W) ``uint16`` mm or float m depth image.
            q: (n_q,) the arm's joint positions at the image's stamp, rad.
            stamp: the image's time, s.

        Returns:
            A ``FrameResult``.
        """
        p = self.params
        q = self.robot.check_q(q)
        if not np.isfinite(stamp):
            raise ValueError(f"stamp must be finite, got {stamp!r}")
        if self._fast is not None:
            skeleton, obstacles, distance, forces, counts, timings = self._fast.process(depth, q)
            tick = time.perf_counter()
            keep = self._fast.isolated_mask(obstacles, p.isolated_radius, p.isolated_min_neighbors)
            counts["isolated"] = int(keep.sum())
            if not keep.all():  # rare: a stray point; distance and forces without it
                obstacles = obstacles[keep]
                distance = skeleton_distance(obstacles, skeleton, self.robot.radii)
                forces = self._forces(obstacles, skeleton)
            timings["isolated"] = time.perf_counter() - tick
            timings["total"] += timings["isolated"]
            return FrameResult(float(stamp), q, skeleton, obstacles, distance, forces, counts, timings)
        timings: dict[str, float] = {}
        counts: dict[str, int] = {}
        t_start = tick = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal tick
            now = time.perf_counter()
            timings[name] = now - tick
            tick = now

        z = depth_to_metres(depth)
        if z.shape != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(
                f"depth has shape {z.shape}, the intrinsics are for "
                f"({self.intrinsics.height}, {self.intrinsics.width})"
            )
        valid = valid_depth_mask(z, self.intrinsics.min_depth, self.intrinsics.max_depth)
        counts["valid"] = int(valid.sum())
        if p.flying_pixels:
            keep = flying_pixel_mask(
                z,
                self.intrinsics,
                abs_threshold=p.flying_abs_threshold,
                rel_threshold=p.flying_rel_threshold,
                max_fraction=p.flying_max_fraction,
            )
        else:
            keep = valid
        counts["flying_pixels"] = int(keep.sum())
        lap("flying_pixels")

        points = depth_to_points(z, self.intrinsics, keep) @ self._rotation.T + self._translation
        lap("deproject")

        points = points[crop_mask(points, self._crop_lower, self._crop_upper)]
        counts["crop"] = len(points)
        lap("crop")

        points = voxel_downsample(points, p.voxel_size, self._anchor)
        counts["voxel"] = len(points)
        lap("voxel")

        points = points[
            statistical_outlier_mask(points, p.outlier_neighbors, p.outlier_std_ratio, p.outlier_two_sided)
        ]
        counts["outliers"] = len(points)
        lap("outliers")

        obstacles, _ = self.self_filter(points, q)
        counts["self_filter"] = len(obstacles)
        counts["robot_removed"] = counts["outliers"] - counts["self_filter"]
        lap("self_filter")

        obstacles = obstacles[isolated_point_mask(obstacles, p.isolated_radius, p.isolated_min_neighbors)]
        counts["isolated"] = len(obstacles)
        lap("isolated")

        skeleton = self.robot.skeleton_points(q)
        distance = skeleton_distance(obstacles, skeleton, self.robot.radii)
        lap("distance")

        forces = self._forces(obstacles, skeleton)
        lap("forces")
        timings["total"] = time.perf_counter() - t_start
        return FrameResult(float(stamp), q, skeleton, obstacles, distance, forces, counts, timings)
