"""The two implementations of the frame's stages up to the isolated-point filter, behind one
interface that ``Pipeline.process`` runs in one loop (``PipelineParams.backend``).

A backend has one method per stage of ``TIMED_STAGES``, each taking the frame's
``FrameState`` (its points so far, replaced by the stage) and returning the counts it
settles (``FrameResult.counts``: points, or pixels for ``valid`` and ``flying_pixels``, left
after it). ``fused`` names the stages an earlier one already did (the fast path's image pass
deprojects, crops and voxelises): the loop does not call them and times them 0. The same stage names,
count keys and timing keys for both; after them the ``Pipeline`` measures held points,
distance and forces with one code for both.

- ``ReferenceStages``: the stage functions of ``mjca.camera``, ``mjca.cloud`` (Open3D) and
  ``mjca.selffilter``, one after the other.
- ``FastStages``: ``mjca.fastpath.FastFrame``'s compiled stages.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import depth_to_metres, depth_to_points, flying_pixel_mask, valid_depth_mask
from .cloud import crop_mask, isolated_point_mask, statistical_outlier_mask, voxel_downsample

__all__ = ["TIMED_STAGES", "FrameState", "ReferenceStages", "FastStages"]

#: The stages ``FrameResult.timings`` times (s), in pipeline order (then ``total``, ``hold``,
#: ``distance`` and ``forces``).
TIMED_STAGES = ("flying_pixels", "deproject", "crop", "voxel", "outliers", "self_filter", "isolated")


@dataclass
class FrameState:
    """One frame on its way through the stages.

    Attributes:
        depth: the (H, W) image as given (``uint16`` mm or float m). q: (n_q,) rad, validated.
        points: (N, 3) the points left after the last stage, base frame, m (None before the
            image is deprojected).
        skeleton: (n+1, 3) the skeleton at q, base frame, m (set by ``self_filter``).
        scratch: a backend's own per-frame values between its stages.
    """

    depth: np.ndarray
    q: np.ndarray
    points: np.ndarray | None = None
    skeleton: np.ndarray | None = None
    scratch: dict = field(default_factory=dict)


def _check_shape(shape: tuple, intrinsics) -> None:
    if shape != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth has shape {shape}, the intrinsics are for ({intrinsics.height}, {intrinsics.width})")


class ReferenceStages:
    """The reference path's stages (``backend = "reference"``).

    Args:
        robot, intrinsics, params: the ``Pipeline``'s. self_filter: its ``SelfFilter``.
        rotation, translation: T_base_camera's (3, 3) and (3,).
    """

    fused: tuple[str, ...] = ()

    def __init__(self, robot, intrinsics, params, self_filter, rotation, translation):
        self.robot, self.intrinsics, self.params, self._self_filter = robot, intrinsics, params, self_filter
        self._rotation, self._translation = rotation, translation
        self._lower = np.array(params.crop_lower)
        self._upper = np.array(params.crop_upper)
        self._anchor = self._lower if params.voxel_anchor == "crop" else None

    def flying_pixels(self, frame: FrameState) -> dict[str, int]:
        p, intr = self.params, self.intrinsics
        z = depth_to_metres(frame.depth)
        _check_shape(z.shape, intr)
        valid = valid_depth_mask(z, intr.min_depth, intr.max_depth)
        keep = valid
        if p.flying_pixels:
            keep = flying_pixel_mask(z, intr, abs_threshold=p.flying_abs_threshold,
                                     rel_threshold=p.flying_rel_threshold, max_fraction=p.flying_max_fraction)
        frame.scratch["z"], frame.scratch["keep"] = z, keep
        return {"valid": int(valid.sum()), "flying_pixels": int(keep.sum())}

    def deproject(self, frame: FrameState) -> dict[str, int]:
        z, keep = frame.scratch.pop("z"), frame.scratch.pop("keep")
        frame.points = depth_to_points(z, self.intrinsics, keep) @ self._rotation.T + self._translation
        return {}

    def crop(self, frame: FrameState) -> dict[str, int]:
        frame.points = frame.points[crop_mask(frame.points, self._lower, self._upper)]
        return {"crop": len(frame.points)}

    def voxel(self, frame: FrameState) -> dict[str, int]:
        frame.points = voxel_downsample(frame.points, self.params.voxel_size, self._anchor)
        return {"voxel": len(frame.points)}

    def outliers(self, frame: FrameState) -> dict[str, int]:
        p = self.params
        frame.points = frame.points[
            statistical_outlier_mask(frame.points, p.outlier_neighbors, p.outlier_std_ratio, p.outlier_two_sided)
        ]
        return {"outliers": len(frame.points)}

    def self_filter(self, frame: FrameState) -> dict[str, int]:
        frame.points, _ = self._self_filter(frame.points, frame.q)
        frame.skeleton = self.robot.skeleton_points(frame.q)
        return {"self_filter": len(frame.points)}

    def isolated(self, frame: FrameState) -> dict[str, int]:
        p = self.params
        frame.points = frame.points[isolated_point_mask(frame.points, p.isolated_radius, p.isolated_min_neighbors)]
        return {"isolated": len(frame.points)}


class FastStages:
    """The fast path's stages (``backend = "fast"``, ``mjca.fastpath``): one compiled pass over
    the image for the flying-pixel test, deprojection, crop and voxel grid (timed as
    ``flying_pixels``), then the compiled outlier removal, self-filter and isolated-point count.
    With two threads (``FastFrame.pool_now``) the self-filter decides every voxel beside the
    outlier removal (timed under ``outliers``) and its stage keeps the survivors' answers.

    Args:
        fast: the ``mjca.fastpath.FastFrame`` (its buffers: one frame at a time).
    """

    fused = ("deproject", "crop", "voxel")

    def __init__(self, fast):
        self.fast = fast
        self.params = fast.params

    def flying_pixels(self, frame: FrameState) -> dict[str, int]:
        valid, kept, cropped, frame.points = self.fast.image_to_voxels(frame.depth)
        return {"valid": valid, "flying_pixels": kept, "crop": cropped, "voxel": len(frame.points)}

    def outliers(self, frame: FrameState) -> dict[str, int]:
        if self.fast.pool_now is not None:  # the self-filter's answers too, in the other thread
            keep, robot, frame.skeleton, _ = self.fast.outlier_and_robot_masks(frame.points, frame.q)
            frame.scratch["robot"] = robot[keep]
        else:
            keep = self.fast.outlier_mask(frame.points)
        frame.points = frame.points[keep]
        return {"outliers": len(frame.points)}

    def self_filter(self, frame: FrameState) -> dict[str, int]:
        robot = frame.scratch.pop("robot", None)
        if robot is None:
            frame.skeleton, poses = self.fast.kinematics(frame.q)
            robot = self.fast.robot_mask(frame.points, frame.skeleton, poses)
        frame.points = frame.points[~robot]
        return {"self_filter": len(frame.points)}

    def isolated(self, frame: FrameState) -> dict[str, int]:
        p = self.params
        frame.points = frame.points[self.fast.isolated_mask(frame.points, p.isolated_radius, p.isolated_min_neighbors)]
        self.fast.end_frame()  # the stages that may use two threads are done
        return {"isolated": len(frame.points)}
