"""The fast frame path: SPEC 1-6 with the reference path's results, in a few milliseconds a frame.

(2.4 ms median for the benchmark's Kinect V2 frames of a bare room on this project's 2-core
machines, 7-10 ms in a furnished room of 7,000 obstacle points: ``benchmarks/RESULTS.md``.)

``Pipeline`` uses it with ``PipelineParams.backend = "fast"`` (the default); ``"reference"``
runs the stage functions of ``mjca.camera``, ``mjca.cloud`` (Open3D), ``mjca.selffilter``,
``mjca.distance`` and ``mjca.forces`` one by one. The fast path keeps their results: the same
counts after every stage, the same obstacle points (the same voxel grid; ``tests/test_fast_path.py``
holds them to 1e-6 m, on rendered frames they agree to about 1e-16 m: deprojecting pixel by
pixel rounds differently than the reference's matrix product), the same distances and forces
(tested to 1e-9). The obstacle points may come in another order (Open3D's voxel order is its
hash map's; here a voxel comes out where its first point does), so an index such as
``JointForces.nearest_index`` names the same point at another position.

Stage by stage (the kernels are in ``mjca._kernels``, one module per stage, compiled by numba and cached
on disk):

- **Image pass**: one pass over the depth image, row by row through a ring of three rows:
  metres and validity, the flying-pixel test of ``mjca.camera.flying_pixel_mask`` (branch-free,
  so the compiler vectorises it), and for the kept pixels whose depth lies in their
  precomputed crop interval (the depths at which the pixel's ray is inside the crop box, a
  pre-test only) deprojection along the undistorted ray (``CameraIntrinsics.ray_axes``
  without distortion, else the ``rays`` table), the base frame and the reference's exact crop
  test. The cropped points are written in row-major pixel order, the reference's order, into
  a chunk of 65536 that the voxel grid takes before the pass goes on: no buffer holds the
  whole cloud (with ``voxel_anchor = "cloud"``, whose grid needs the cloud's bounds first, one
  grown to the largest cloud seen does).
- **Voxel grid**: Open3D's ``voxel_down_sample(_and_trace)`` exactly: voxel index
  floor((p - anchor) / voxel_size), each voxel's points summed in input order and divided by
  their count (bit for bit the same centroids); voxels found through an open-addressing hash
  that grows with the voxels (not the points).
- **Statistical outliers**: exact k nearest neighbours from a uniform grid (cells of three
  voxels across and one along z over the crop box, allocated once; the points counting-sorted
  into it each frame, so that a column of cells is one contiguous run, searched in that order):
  each point gathers the candidates within a radius guessed from its predecessor's k-th
  distance from the columns the ball touches, each cut to the ball's chord through it (grown
  and searched again while fewer than k are inside it, brute force where the search would
  cover more cells than points), then the k smallest, found from the predecessor's k-th
  distance as a first threshold, summed in one form (those below the k-th in order, then the
  k-th's root for the rest) whatever the radius; d_i, mu and sigma as Open3D forms them,
  Open3D's one-sided rule (or the paper's two-sided one).
- **Self-filter**: the capsules first (``self_filter = "capsules"`` only); then each collision part decides its points without
  Open3D where that is certain (outside its bounding sphere or link-frame box grown by the
  padding; a hull plane beyond the padding; a triangle within it; inside a convex part) and
  asks the reference's Open3D ``RaycastingScene`` (single-threaded) about the few it cannot
  decide, so the result is Open3D's (see ``mjca._kernels.selffilter.mesh_parts``).
- **Kinematics**: one Pinocchio forward-kinematics call per frame for the skeleton and every
  envelope link.
- **Distance and forces**: the code of ``mjca.distance`` and ``mjca.forces`` itself (their
  loops are compiled kernels too), point by point (``mjca.distance.project_near``: each
  point's least distance and the pairs nearer than rho, which are all the forces read, with
  no (points, segments) arrays), so the numbers are those of ``skeleton_distance`` and
  ``joint_forces`` on the same obstacle points, the carried payloads' surfaces included
  (segments n + p, ``mjca._kernels.payload.project_payloads``).

Every per-frame buffer is allocated once (the per-voxel ones grow to the largest cloud seen;
what is per pixel is the crop intervals' 8 bytes, the ray table's 16 with distortion, and
with two threads the split pass's mask, 1)
and reused, so a ``FastFrame`` (and a ``Pipeline``) must not process two frames at once from
two threads. The arrays a ``FrameResult`` holds are its own.

**Two threads** (``threads``; by default on the frames that start with a core idle beside
the caller's thread, ``/proc/loadavg``'s running count, since a hand-over to a thread that
must wait for a core costs more than it saves, and where two threads have made the recent
frames faster than one, ``mjca._cores.ThreadChoice``: on a virtual machine whose second core
sleeps between a camera's frames, waking it may cost more than it saves). The image pass is split at a row: above it
the calling thread runs the whole pass, while the other thread tests the pixels of the rows
below (``mjca._kernels.image.keep_rows``, into a mask of one byte a pixel), whose kept pixels
the calling thread then deprojects (``deproject_kept``); the other thread takes every chunk of
points into the voxel grid as it comes (four chunks of 16384 points, in order, so the sums are
the same). The split row follows, frame by frame, the two threads' busy times: near the
image's end where the voxel grid is the larger work (a furnished room, many points in the crop
box), near its middle where the pixels are (a bare room). The other thread then decides the
self-filter for every voxel, and from 2048 voxels on searches the kNN of the sorted points
from some position on, while the calling thread searches those before it (the share balanced
from the last frame's timings; below 2048 the calling thread searches them all).
The results are the one thread's bit for bit: a point's d_i is summed in one form whatever its
search radius or range (``mjca._kernels.knn``), each point's self-filter answer is its own,
and the split pass keeps the pixels and the points' order of the whole pass.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor, wait

import numpy as np
import open3d as o3d

from ._cores import CoreWatch, ThreadChoice, usable_cores
from ._kernels import image as image_kernels
from ._kernels import knn as knn_kernels
from ._kernels import selffilter as selffilter_kernels
from ._kernels import skeleton as skeleton_kernels
from ._kernels.neighbours import capped_neighbour_counts
from .camera import CameraIntrinsics, depth_to_metres
from .distance import DistanceResult, project_near, shadow_offsets
from .fastcloud import (  # noqa: F401 -- the cloud stages' names, here as before
    _KNN_SPLIT_POINTS,
    _KnnGrid,
    _knn_sorted,
    _mean_knn,
    _outlier_keep,
    _Scratch,
    _VoxelGrid,
    _voxelize,
    statistical_outlier_mask_fast,
    voxel_downsample_fast,
)
from .forces import JointForces, _check_parameters, _forces_result
from .params import PipelineParams
from .robot import Robot
from .selffilter import envelope_parts, query_parts, signed_distance

__all__ = ["FastFrame", "voxel_downsample_fast", "statistical_outlier_mask_fast"]

# Link-frame bounding boxes are grown by this much on top of the padding (m): Open3D holds the
# meshes and queries in float32 (about 1e-7 m at a metre).
_BOX_MARGIN = 1e-5
# kNN grid edge, in voxel sizes (measured on furnished-room frames: 3 beats 2 and 4 by 10-20 %).
_KNN_CELL_VOXELS = 3.0
# ... and along z (the columns' axis, contiguous in the sorted order): one voxel, so that a
# column's run is cut to the ball's chord through it.
_KNN_ZCELL_VOXELS = 1.0
# The image pass hands its points to the voxel grid in chunks of at most this many (a fixed
# 1.5 MB buffer instead of 24 bytes a pixel; a few kernel calls a frame); with two threads in
# two chunks of a quarter of that (the grid takes one while the pass fills the other: smaller
# chunks overlap more, for about 50 us a hand-over).
_CHUNK_POINTS = 1 << 16
_CHUNK_POINTS_THREADED = 1 << 14
# ... of which this many (a fixed 1.5 MB): the pass goes on while the voxel grid has not yet
# taken the chunks handed over (it starts on them once the other thread's pixel tests are done)
_CHUNKS_THREADED = 4


def crop_intervals(rays, rotation, translation, lower, upper, block_pixels: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 depths [z_lower, z_upper] between which each pixel's ray lies in the crop box.

    The ray of pixel (u, v) in the base frame is t + z w, w = R (x_ray, y_ray, 1); per axis
    the box bounds z to an interval unless w is (nearly) parallel to the box's faces, where
    the axis is left to the exact test. The intervals are widened by far more than rounding
    (1e-9 of the depth), so they only pre-test: the kernel applies the exact crop test to the
    pixels that pass. Computed a block of whole rows of about ``block_pixels`` pixels at a
    time, so that the temporaries (about 150 bytes a pixel) stay small beside the image.

    Args:
        rays: (H, W, 2) undistorted rays, or ((W,) ray_x, (H,) ray_y) of an image without
            distortion (``CameraIntrinsics.ray_axes``).
    """
    if isinstance(rays, tuple):
        ray_x, ray_y = rays
        h, w = len(ray_y), len(ray_x)

        def block(a, b):
            return np.stack(np.broadcast_arrays(ray_x[None, :], ray_y[a:b, None]), axis=-1)
    else:
        h, w = rays.shape[:2]

        def block(a, b):
            return rays[a:b]
    z_lower = np.empty((h, w), dtype=np.float32)
    z_upper = np.empty((h, w), dtype=np.float32)
    block_rows = max(1, block_pixels // w)
    for a in range(0, h, block_rows):
        b = min(a + block_rows, h)
        z_lower[a:b], z_upper[a:b] = _crop_block(block(a, b), rotation, translation, lower, upper)
    return z_lower, z_upper


def _crop_block(rays, rotation, translation, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """``crop_intervals`` of (h, W, 2) rays."""
    h, w = rays.shape[:2]
    direction = np.concatenate([rays, np.ones((h, w, 1))], axis=2) @ np.asarray(rotation).T
    z_lower = np.zeros((h, w))
    z_upper = np.full((h, w), np.inf)
    for i in range(3):
        wi = direction[..., i]
        usable = np.abs(wi) > 1e-9
        safe = np.where(usable, wi, 1.0)
        a = (lower[i] - translation[i]) / safe
        b = (upper[i] - translation[i]) / safe
        near = np.where(safe > 0, a, b)
        far = np.where(safe > 0, b, a)
        z_lower = np.where(usable, np.maximum(z_lower, near), z_lower)
        z_upper = np.where(usable, np.minimum(z_upper, far), z_upper)
    slack = 1e-9 * (1.0 + np.abs(z_lower))
    z_lower = z_lower - slack
    z_upper = np.where(np.isfinite(z_upper), z_upper + 1e-9 * (1.0 + np.abs(z_upper)), np.inf)
    # float32, rounded outwards (half the memory the pass streams per frame); an empty
    # interval stays empty (z_lower > z_upper): no depth of that ray is in the box
    lower32 = z_lower.astype(np.float32)
    lower32 = np.where(lower32 > z_lower, np.nextafter(lower32, np.float32(-np.inf)), lower32)
    upper32 = z_upper.astype(np.float32)
    upper32 = np.where(upper32 < z_upper, np.nextafter(upper32, np.float32(np.inf)), upper32)
    return lower32, upper32


class _Parts:
    """The self-filter's collision parts, packed for ``mjca._kernels.selffilter.mesh_parts``.

    Per part (the reference's order): its Open3D scene, its link, bounding sphere (centre in
    the link frame, radius + padding), link-frame box grown by the padding, its vertices as
    Open3D holds them (float32) and its convex hull's planes.
    """

    def __init__(self, parts, meshes, links: list[str], padding: float):
        from scipy.spatial import ConvexHull

        self.scenes = [p.scene for p in parts]
        self.link = np.array([links.index(p.link) for p in parts], dtype=np.int64)
        self.centers = np.array([p.center_link for p in parts], dtype=np.float64).reshape(-1, 3)
        self.reaches = np.array([p.radius + padding for p in parts], dtype=np.float64)
        triangles, planes, box_lo, box_hi, convex = [], [], [], [], []
        for mesh in meshes:
            v = np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64)
            tri = v[np.asarray(mesh.faces)]
            area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            triangles.append(tri[np.argsort(-area, kind="stable")])  # most surface points lie on big faces
            hull = ConvexHull(v)
            planes.append(np.unique(np.round(hull.equations, 12), axis=0))
            # convex: the mesh is its own hull (same volume), so inside the hull is inside the mesh
            convex.append(bool(mesh.is_watertight and abs(mesh.volume - hull.volume) <= 1e-6 * hull.volume))
            box_lo.append(v.min(axis=0) - padding - _BOX_MARGIN)
            box_hi.append(v.max(axis=0) + padding + _BOX_MARGIN)
        self.triangle_start = np.cumsum([0] + [len(t) for t in triangles]).astype(np.int64)
        self.plane_start = np.cumsum([0] + [len(f) for f in planes]).astype(np.int64)
        self.triangles = np.ascontiguousarray(np.concatenate(triangles)) if triangles else np.zeros((0, 3, 3))
        # each triangle's bounding sphere (its centroid, its farthest vertex), a pre-test
        self.triangle_centers = np.ascontiguousarray(self.triangles.mean(axis=1))
        self.triangle_radii = np.linalg.norm(self.triangles - self.triangle_centers[:, None, :], axis=2).max(axis=1) \
            if len(self.triangles) else np.zeros(0)
        self.planes = np.ascontiguousarray(np.concatenate(planes)) if planes else np.zeros((0, 4))
        self.convex = np.array(convex, dtype=np.bool_)
        self.box_lo = np.array(box_lo, dtype=np.float64).reshape(-1, 3)
        self.box_hi = np.array(box_hi, dtype=np.float64).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.scenes)


class FastFrame:
    """Per-camera, per-robot state of the fast path: precomputed data and reusable buffers.

    Args:
        robot, intrinsics, T_base_camera, params: as for ``Pipeline``.
        padding: the self-filter's padding, m (``SelfFilter.padding``).
        threads: threads a frame may use, 1 or 2 (None, the default: 2 where this process may
            run on two cores, on the frames that find one of them idle when they start and
            where two threads have made the recent frames faster than one
            (``mjca._cores.ThreadChoice``), else 1); the results do not depend on it.
    """

    def __init__(
        self,
        robot: Robot,
        intrinsics: CameraIntrinsics,
        T_base_camera: np.ndarray,
        params: PipelineParams,
        padding: float,
        threads: int | None = None,
    ):
        import pinocchio as pin

        self.robot = robot
        self.intrinsics = intrinsics
        self.params = params
        self.padding = float(padding)
        self.capsules = params.self_filter == "capsules"
        self._viewpoint = np.ascontiguousarray(T_base_camera[:3, 3], dtype=np.float64)
        self._occlusion_depth = float(params.occlusion_depth) if params.occlusion == "shadow" else 0.0
        h, w = intrinsics.height, intrinsics.width
        self._rotation = np.ascontiguousarray(T_base_camera[:3, :3], dtype=np.float64)
        self._translation = np.ascontiguousarray(T_base_camera[:3, 3], dtype=np.float64)
        self._lower = np.array(params.crop_lower, dtype=np.float64)
        self._upper = np.array(params.crop_upper, dtype=np.float64)
        self._anchor = self._lower.copy() if params.voxel_anchor == "crop" else None
        # the rays: two vectors without distortion (no per-pixel table), else the table
        self._separable = not intrinsics.has_distortion
        self._ray_x, self._ray_y = intrinsics.ray_axes
        self._rays = np.zeros((1, 1, 2)) if self._separable else np.ascontiguousarray(intrinsics.rays)
        self._ring = np.zeros((3, w + 2))
        self._keep_row = np.zeros(8 * ((w + 7) // 8), dtype=np.uint8)
        self._column = np.zeros(w + 2, dtype=np.int64)
        self._z_lower, self._z_upper = crop_intervals(
            (self._ray_x, self._ray_y) if self._separable else self._rays, self._rotation, self._translation,
            self._lower, self._upper,
        )
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads!r}")
        #: None: two threads on the frames that find a core idle when they start (``mjca._cores.CoreWatch``)
        #: where two have made the recent frames faster than one (``mjca._cores.ThreadChoice``)
        self._adaptive = threads is None
        self._cores_watch = CoreWatch() if self._adaptive else None
        self.threads = min(usable_cores(), 2) if threads is None else min(int(threads), 2)
        # a second thread for the stages that split their work (their kernels release the GIL)
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mjca-fastpath") if self.threads > 1 else None
        self.thread_choice = ThreadChoice() if self._adaptive and self._pool is not None else None
        self._frame_start: float | None = None
        self._knn_split_from = _KNN_SPLIT_POINTS  # the kNN search in two threads from this many points
        #: the other thread's executor for this frame (None: this frame runs in one thread)
        self.pool_now = self._pool
        self._knn_share = 0.5  # the kNN's share this thread searches beside the self-filter
        # the image pass's output, a chunk of rows at a time, voxelised before the next one, or
        # with two threads by the other thread while the pass fills the next chunks
        chunk = _CHUNK_POINTS if self.threads == 1 else _CHUNK_POINTS_THREADED
        self._chunks = [np.empty((max(chunk, w), 3)) for _ in range(1 if self.threads == 1 else _CHUNKS_THREADED)]
        self._cloud = self._chunks[0]  # image_to_cloud's whole cloud, grown to the largest seen
        if self.threads > 1:
            # with two threads the pass is split at a row: the other thread tests the pixels of
            # the rows below it into this mask (1 byte a pixel), whose kept ones this thread
            # deprojects after its own rows, in order
            self._keep = np.zeros((h, 8 * ((w + 7) // 8)), dtype=np.uint8)
            self._ring_other = np.zeros((3, w + 2))
            self._column_other = np.zeros(w + 2, dtype=np.int64)
            self._split_row = h // 2  # the first row the other thread tests (balanced frame by frame)
            self._row_cost = 0.0  # s a row's pixel tests, the last measured
        self._grid = _VoxelGrid(params.voxel_size, 16384)
        self._scratch = _Scratch(16384)
        self._knn = _KnnGrid(self._lower, self._upper, _KNN_CELL_VOXELS * params.voxel_size,
                             _KNN_ZCELL_VOXELS * params.voxel_size)
        _check_parameters(params.v_max, params.rho, params.alpha)
        # kinematics: one Pinocchio call per frame for the skeleton and the envelope links
        self._pin = pin
        self._model = robot.model
        self._data = robot.model.createData()
        self._qp = np.empty(robot.nq)
        self._skeleton_ids = [robot.model.getFrameId(f) for f in robot.skeleton_frames]
        self._radii = np.ascontiguousarray(robot.radii, dtype=np.float64)
        # the self-filter's collision parts, in the order of mjca.selffilter
        parts = envelope_parts(robot)
        meshes = [m for link in robot.collision_meshes for m in robot.collision_meshes[link]]
        links = sorted({p.link for p in parts})
        self._link_ids = [robot.model.getFrameId(n, pin.FrameType.BODY) for n in links]
        self._parts = _Parts(parts, meshes, links, self.padding)
        self._poses = np.empty((len(links), 4, 4))
        #: points sent to Open3D by the self-filter so far (the rest were decided without it)
        self.ambiguous_queries = 0

    # -- stages ----------------------------------------------------------------------------

    def _depth_scale(self, depth: np.ndarray) -> tuple[np.ndarray, float]:
        arr = np.asarray(depth)
        if arr.ndim != 2:
            raise ValueError(f"depth must be a 2-D (H, W) image, got shape {arr.shape}")
        if arr.dtype == np.uint16:
            scale = 1e-3
        elif arr.dtype in (np.float64, np.float32):
            scale = 1.0
        elif np.issubdtype(arr.dtype, np.floating):
            arr, scale = depth_to_metres(arr), 1.0
        else:
            raise ValueError(f"depth must be uint16 millimetres or float metres, got dtype {arr.dtype}")
        if arr.shape != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(
                f"depth has shape {arr.shape}, the intrinsics are for "
                f"({self.intrinsics.height}, {self.intrinsics.width})"
            )
        return arr, scale

    def image_to_cloud(self, depth: np.ndarray) -> tuple[int, int, np.ndarray]:
        """(valid, kept, cropped points view): the flying-pixel test, deprojection and crop in one
        pass, every cropped point kept (a buffer grown to the largest cloud seen)."""
        arr, scale = self._depth_scale(depth)
        valid = kept = n = v = 0
        h = self.intrinsics.height
        while v < h:
            if len(self._cloud) - n < self.intrinsics.width:
                grown = np.empty((2 * len(self._cloud), 3))
                grown[:n] = self._cloud[:n]
                self._cloud = grown
            dv, dk, dn, v = self._image_pass(arr, scale, self._cloud[n:], v)
            valid, kept, n = valid + dv, kept + dk, n + dn
        return valid, kept, self._cloud[:n]

    def image_to_voxels(self, depth: np.ndarray) -> tuple[int, int, int, np.ndarray]:
        """(valid, kept, cropped, voxel centroids view): the image pass and the voxel grid, the
        pass's points handed to the grid a chunk at a time (in their order, so the sums are
        the same), so that no buffer holds the whole cloud. With ``voxel_anchor = "cloud"`` (the
        grid needs the whole cloud's bounds first) or a voxel index out of range: the pass,
        then the grid."""
        self.begin_frame()
        if self._anchor is None:
            valid, kept, cloud = self.image_to_cloud(depth)
            return valid, kept, len(cloud), self.voxelize(cloud)
        arr, scale = self._depth_scale(depth)
        if self.pool_now is not None:
            return self._image_to_voxels_two(arr, scale, depth)
        grid = self._grid
        grid.begin(self._anchor)
        valid = kept = n = v = 0
        ok = True
        h = self.intrinsics.height
        while v < h:
            dv, dk, dn, v = self._image_pass(arr, scale, self._chunks[0], v)
            valid, kept, n = valid + dv, kept + dk, n + dn
            ok = ok and grid.add(self._chunks[0], dn)
        if not ok:
            valid, kept, cloud = self.image_to_cloud(depth)
            return valid, kept, len(cloud), self.voxelize(cloud)
        return valid, kept, n, grid.finish()

    def begin_frame(self) -> None:
        """A new frame (``image_to_voxels`` starts one): with ``threads=None``, its thread count
        (``thread_choice``), timed until ``end_frame``."""
        if self.thread_choice is None:
            return
        two = self.thread_choice.pick(self._cores_watch.idle()) == 2
        self.pool_now = self._pool if two else None
        self._frame_start = time.perf_counter()

    def end_frame(self) -> None:
        """The frame's stages that may use two threads are done (``mjca.backends.FastStages``
        calls it after the isolated points): its time goes to ``thread_choice``."""
        if self.thread_choice is None or self._frame_start is None:
            return
        self.thread_choice.record(1 if self.pool_now is None else 2, time.perf_counter() - self._frame_start)
        self._frame_start = None

    def _image_to_voxels_two(self, arr, scale, depth) -> tuple[int, int, int, np.ndarray]:
        """``image_to_voxels`` in two threads. This one runs the whole pass on the rows above
        ``_split_row`` while the other tests the pixels of the rows from there on
        (``keep_rows``), then deprojects the pixels that one kept (``deproject_kept``); the
        other thread takes every chunk of points into the voxel grid, in order, as they come
        (so the sums are the one thread's). ``_split_row`` moves, frame by frame, to where
        both threads are busy alike: towards the image's end where the voxel grid is the
        larger work (a furnished room), towards its middle where the pixels are (a bare room)."""
        grid, pool = self._grid, self.pool_now
        grid.begin(self._anchor)
        h = self.intrinsics.height
        split = int(np.clip(self._split_row, 0, h))
        perf = time.perf_counter
        other = {"ok": True, "busy": 0.0, "mask": 0.0}

        def mask():
            tick = perf()
            counts = self._keep_rows(arr, scale, split, h)
            other["mask"] = perf() - tick
            other["busy"] += other["mask"]
            return counts

        def add(chunk, dn):
            if not other["ok"]:  # an index out of range: the grid is done with
                return False
            tick = perf()
            other["ok"] = grid.add(chunk, dn)
            other["busy"] += perf() - tick
            return other["ok"]

        start = perf()
        masked = pool.submit(mask) if split < h else None
        pending: list = []  # (future, chunk) of the grid's adds, in order
        free = list(self._chunks)
        waited = 0.0
        valid = kept = n = v = 0

        def take():
            nonlocal waited
            if not free:  # the oldest chunk handed over is free once the grid has it
                tick = perf()
                future, chunk = pending.pop(0)
                future.result()
                waited += perf() - tick
                free.append(chunk)
            return free.pop()

        try:
            while v < split:
                chunk = take()
                dv, dk, dn, v = self._image_pass(arr, scale, chunk, v, v_end=split)
                valid, kept, n = valid + dv, kept + dk, n + dn
                pending.append((pool.submit(add, chunk, dn), chunk))
            if masked is not None:
                tick = perf()
                dv, dk = masked.result()
                waited += perf() - tick
                valid, kept = valid + dv, kept + dk
                while v < h:
                    chunk = take()
                    dn, v = self._deproject_kept(arr, scale, chunk, v)
                    n += dn
                    pending.append((pool.submit(add, chunk, dn), chunk))
        finally:
            tick = perf()
            futures = [f for f, _ in pending] + ([masked] if masked is not None else [])
            wait(futures)  # nothing of this frame's is left running, whatever happened
            waited += perf() - tick
        ok = all(f.result() for f, _ in pending)
        total = perf() - start
        self._balance_split(split, total - waited, other["busy"], other["mask"])
        if not ok:
            valid, kept, cloud = self.image_to_cloud(depth)
            return valid, kept, len(cloud), self.voxelize(cloud)
        return valid, kept, n, grid.finish()

    def _balance_split(self, split: int, mine: float, others: float, mask: float) -> None:
        """The next frame's ``_split_row``: moved by half the rows that would even the two
        threads' busy times (this thread's ``mine``, the other's ``others``, s), at the cost of
        a row's pixel tests (from the other thread's ``mask`` of rows split..H, else this
        thread's whole pass as an upper bound). The results do not depend on it."""
        h = self.intrinsics.height
        if split < h and mask > 0.0:
            self._row_cost = mask / (h - split)
        elif split > 0:
            self._row_cost = min(self._row_cost, mine / split) if self._row_cost > 0.0 else mine / split
        if self._row_cost <= 0.0:
            return
        shift = 0.5 * (others - mine) / self._row_cost
        self._split_row = int(np.clip(round(split + shift), 0, h))

    def _keep_rows(self, arr, scale, v_begin: int, v_end: int) -> tuple[int, int]:
        """(valid, kept) of rows v_begin..v_end: their pixel tests into ``self._keep``
        (``keep_rows``, with ring and column buffers of the other thread's own)."""
        p, intr = self.params, self.intrinsics
        return image_kernels.keep_rows(
            arr, scale, intr.min_depth, intr.max_depth, self._z_lower, self._z_upper, p.flying_pixels,
            p.flying_abs_threshold, p.flying_rel_threshold, p.flying_max_fraction, self._ring_other,
            self._column_other, self._keep, v_begin, v_end,
        )

    def _deproject_kept(self, arr, scale, out, v_start: int) -> tuple[int, int]:
        """(cropped, next row): the points of the pixels ``_keep_rows`` kept, from row
        ``v_start`` on, as far as ``out`` holds (``deproject_kept``)."""
        return image_kernels.deproject_kept(
            arr, scale, self._keep, self._ray_x, self._ray_y, self._rays, self._separable, self._rotation,
            self._translation, self._lower, self._upper, out, v_start,
        )

    def _split_pass_corner(self, depth, scale, out) -> None:
        """The split pass's kernels on the image's top-left corner the size of ``depth``, with
        buffers of their own (``warm_up``)."""
        p, intr = self.params, self.intrinsics
        h, w = depth.shape
        ray_x, ray_y = self._ray_x[:w].copy(), self._ray_y[:h].copy()
        rays = self._rays if self._separable else np.ascontiguousarray(self._rays[:h, :w])
        keep = np.zeros((h, 8 * ((w + 7) // 8)), dtype=np.uint8)
        image_kernels.keep_rows(
            depth, scale, intr.min_depth, intr.max_depth, self._z_lower[:h, :w].copy(), self._z_upper[:h, :w].copy(),
            p.flying_pixels, p.flying_abs_threshold, p.flying_rel_threshold, p.flying_max_fraction,
            np.zeros((3, w + 2)), np.zeros(w + 2, dtype=np.int64), keep, 0, h,
        )
        image_kernels.deproject_kept(depth, scale, keep, ray_x, ray_y, rays, self._separable, self._rotation,
                                     self._translation, self._lower, self._upper, out, 0)

    def _image_pass(self, arr, scale, out, v_start: int = 0, rows: int | None = None, cols: int | None = None,
                    v_end: int | None = None):
        """The compiled pass into ``out`` from row ``v_start`` to ``v_end`` (None: the last; the
        kernel's (valid, kept, cropped, next row)); ``rows``, ``cols``: on the image's top-left
        corner only, with buffers of its own (``warm_up``: the same compiled code, a small image)."""
        p, intr = self.params, self.intrinsics
        ray_x, ray_y, rays = self._ray_x, self._ray_y, self._rays
        z_lower, z_upper, ring, keep_row, column = self._z_lower, self._z_upper, self._ring, self._keep_row, self._column
        if rows is not None:
            ray_x, ray_y = ray_x[:cols].copy(), ray_y[:rows].copy()
            if not self._separable:
                rays = np.ascontiguousarray(rays[:rows, :cols])
            z_lower, z_upper = z_lower[:rows, :cols].copy(), z_upper[:rows, :cols].copy()
            ring, column = np.zeros((3, cols + 2)), np.zeros(cols + 2, dtype=np.int64)
            keep_row = np.zeros(8 * ((cols + 7) // 8), dtype=np.uint8)
        return image_kernels.image_to_cloud(
            arr, scale, intr.min_depth, intr.max_depth, ray_x, ray_y, rays, self._separable, self._rotation,
            self._translation, self._lower, self._upper, z_lower, z_upper,
            p.flying_pixels, p.flying_abs_threshold, p.flying_rel_threshold, p.flying_max_fraction,
            ring, keep_row, column, out, v_start, z_lower.shape[0] if v_end is None else v_end,
        )

    def voxelize(self, cloud: np.ndarray) -> np.ndarray:
        """Voxel centroids of a cloud (a view into a reused buffer)."""
        pts = np.ascontiguousarray(cloud, dtype=np.float64)
        return _voxelize(pts, len(pts), self._anchor, self._grid)

    def outlier_mask(self, points: np.ndarray) -> np.ndarray:
        """(N,) True for the points statistical outlier removal keeps (Open3D's result)."""
        p = self.params
        n = points.shape[0]
        if n < 2:
            return np.zeros(n, dtype=bool)
        self._scratch.ensure(n)
        d = _mean_knn(np.ascontiguousarray(points), p.outlier_neighbors, self._knn, self._scratch, self.pool_now,
                      self._knn_split_from)
        return _outlier_keep(d, p.outlier_std_ratio, p.outlier_two_sided)

    def outlier_and_robot_masks(self, points: np.ndarray, q: np.ndarray):
        """(keep, robot, skeleton, poses): ``outlier_mask(points)``, ``robot_mask(points, ...)``
        (a copy) and ``kinematics(q)`` at once, with two threads: the other thread decides the
        self-filter for every voxel (each point's answer is its own, so those of the outliers'
        survivors are what the self-filter after the outliers gives) and then searches the
        kNN of the sorted points from position x on while this thread searches those before x.
        x balances the two from the last frame's timings (the results do not depend on it)."""
        p = self.params
        n = points.shape[0]
        skeleton, poses = self.kinematics(q)
        pts = np.ascontiguousarray(points)
        if self.pool_now is None or n < 2:
            keep = self.outlier_mask(pts)
            return keep, self.robot_mask(pts, skeleton, poses).copy(), skeleton, poses
        if n < self._knn_split_from:  # a search too small to split: the self-filter beside it
            self._scratch.ensure(n)  # both use it: grown here, before either runs
            later = self.pool_now.submit(lambda: self.robot_mask(pts, skeleton, poses).copy())
            try:
                keep = self.outlier_mask(pts)
            finally:
                robot = later.result()
            return keep, robot, skeleton, poses
        sc = self._scratch
        sc.ensure(n)
        out = sc.d[:n]
        args = _knn_sorted(pts, p.outlier_neighbors, self._knn, sc)
        work = max(args[1], 16)
        x = int(np.clip(round(n * self._knn_share), n // 2, n - 1))

        def other() -> tuple[np.ndarray, float]:
            tick = time.perf_counter()
            robot = self.robot_mask(pts, skeleton, poses).copy()
            robot_s = time.perf_counter() - tick
            knn_kernels.knn_search(*args, x, n, sc.near1, np.empty(work), out)
            return robot, robot_s

        later = self.pool_now.submit(other)
        try:
            tick = time.perf_counter()
            knn_kernels.knn_search(*args, 0, x, sc.near, np.empty(work), out)
            per_point = (time.perf_counter() - tick) / x
        finally:
            robot, robot_s = later.result()
        # next frame: this thread's x points as long as the self-filter and the n - x others
        self._knn_share = float(np.clip(0.5 + 0.5 * robot_s / max(per_point * n, 1e-9), 0.5, 0.9))
        keep = _outlier_keep(out, p.outlier_std_ratio, p.outlier_two_sided)
        return keep, robot, skeleton, poses

    def isolated_mask(self, points: np.ndarray, radius: float, min_neighbors: int) -> np.ndarray:
        """``mjca.isolated_point_mask``'s result: True for the points with at least
        ``min_neighbors`` others within ``radius``, counted on a grid and only up to
        ``min_neighbors`` (``mjca._kernels.neighbours``): a furnished room's thousands of
        obstacle points cost what a bare cell's few dozen do, per point."""
        n = points.shape[0]
        if min_neighbors == 0 or n == 0:
            return np.ones(n, dtype=bool)
        counts = np.empty(n, dtype=np.int64)
        capped_neighbour_counts(np.ascontiguousarray(points), float(radius), int(min_neighbors), counts)
        return counts >= min_neighbors

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(skeleton (n+1, 3), T_base_link (L, 4, 4) of the envelope links) at q, one FK call.

        Pinocchio as ``Robot.skeleton_points`` and ``Robot.link_poses`` use it (the same
        numbers); the poses are a reused buffer.
        """
        self.robot.pinocchio_q(q, self._qp)
        self._pin.framesForwardKinematics(self._model, self._data, self._qp)
        oMf = self._data.oMf
        skeleton = np.array([oMf[i].translation for i in self._skeleton_ids])
        poses = self._poses
        for k, i in enumerate(self._link_ids):
            poses[k] = oMf[i].homogeneous
        return skeleton, poses

    def robot_mask(self, points: np.ndarray, skeleton: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(N,) True for the robot's own points (``SelfFilter.robot_mask``'s result).

        Capsules first (with ``self_filter = "capsules"`` only); then the collision parts, decided without Open3D where a vertex is
        within the padding or a hull plane beyond it, and by the reference's Open3D query
        (single-threaded: a handful of points do not pay for a thread pool) where neither is.
        The result is a view into a reused buffer.
        """
        n = points.shape[0]
        self._scratch.ensure(n)
        inside = self._scratch.inside[:n]
        if n == 0:
            return inside
        points = np.ascontiguousarray(points)
        if self.capsules:
            skeleton_kernels.capsule_mask(points, skeleton, self._radii, self.padding, inside)
        else:
            inside[:] = False
        parts = self._parts
        if not len(parts):
            return inside
        sc = self._scratch
        na = selffilter_kernels.mesh_parts(
            points, inside, poses, parts.link, parts.centers, parts.reaches, parts.box_lo, parts.box_hi,
            parts.triangles, parts.triangle_start, parts.triangle_centers, parts.triangle_radii, parts.planes,
            parts.plane_start, parts.convex, self.padding,
            _BOX_MARGIN,
            sc.amb_part, sc.amb_index, sc.amb_link,
        )
        if na < 0:  # more ambiguous points than the buffer holds: the reference's way
            self.ambiguous_queries += n
            query_parts(points, inside, parts.scenes, poses[parts.link], parts.centers, parts.reaches, self.padding,
                        nthreads=1)
            return inside
        if na:
            self.ambiguous_queries += na
            amb_part = sc.amb_part[:na]
            bounds = np.flatnonzero(np.diff(amb_part)) + 1
            for a, b in zip(np.concatenate(([0], bounds)), np.concatenate((bounds, [na]))):
                index = sc.amb_index[a:b]
                todo = ~inside[index]  # an earlier part may have claimed it meanwhile
                if not todo.any():
                    continue
                query = np.ascontiguousarray(sc.amb_link[a:b][todo])
                signed = signed_distance(parts.scenes[int(amb_part[a])], query, nthreads=1,
                                         recheck_below=max(self.padding, 0.0))
                inside[index[todo][signed <= self.padding]] = True
        return inside

    def distance(self, obstacles: np.ndarray, skeleton: np.ndarray, payloads=None):
        """SPEC 4 (10.1 with ``occlusion = "shadow"``): ``skeleton_distance``'s result (its own
        code, point by point: ``mjca.distance.project_near``), and the projection's pairs
        nearer than rho for ``forces``. ``payloads``: the carried payloads at the skeleton's
        configuration (``Robot.posed_payloads``), SPEC 10.3."""
        if obstacles.shape[0] == 0:
            return DistanceResult(np.inf, None, None, None, -1, np.empty(0)), None
        obstacles = np.ascontiguousarray(obstacles, dtype=np.float64)
        offsets = None
        if self._occlusion_depth > 0.0:
            offsets = shadow_offsets(obstacles, self._viewpoint, self._occlusion_depth)
        return project_near(obstacles, skeleton, self._radii, float(self.params.rho), offsets, payloads)

    def forces(self, obstacles: np.ndarray, projection, payloads=None) -> JointForces:
        """SPEC 5-6: ``joint_forces``'s result (its own code) from ``distance``'s pairs (with the
        same ``payloads``)."""
        p = self.params
        return _forces_result(
            obstacles, projection, self._radii.shape[0], float(p.v_max), float(p.rho), float(p.alpha), p.force_mode,
            payloads,
        )

    def warm_up(self) -> None:
        """Load every kernel the frame path uses (compile it, in a fresh cache) and Open3D's
        ray-casting on a synthetic frame, so that the first real frame costs about what every
        frame costs. Leaves no state behind."""
        h, w = min(self.intrinsics.height, 32), min(self.intrinsics.width, 32)
        rng = np.random.default_rng(0)
        # a tilted plane in front of the camera, 1-2 m away, with a few specks, on the image's
        # corner (the compiled code does not depend on the size; no image-sized temporaries)
        z = 1.0 + np.linspace(0.0, 1.0, w)[None, :] + np.zeros((h, 1))
        z[rng.random((h, w)) < 0.01] = 0.0
        out = np.empty((h * w, 3))
        for depth in (z, z.astype(np.float32), np.round(z * 1000).astype(np.uint16)):
            scale = 1e-3 if depth.dtype == np.uint16 else 1.0
            self._image_pass(depth, scale, out, 0, h, w)
            if self.threads > 1:  # the pass split in two (``_keep_rows``, ``_deproject_kept``)
                self._split_pass_corner(depth, scale, out)
        # the other kernels on points of their own (the plane may lie outside the crop box)
        pts = self._lower + rng.random((200, 3)) * (self._upper - self._lower)
        self.voxelize(pts)
        _voxelize(pts, len(pts), None, _VoxelGrid(self.params.voxel_size, 2))  # min_bound, a growing table
        self.outlier_mask(pts)
        skeleton, poses = self.kinematics(self.robot.home)
        near = skeleton[-1] + rng.normal(0.0, 0.1, (50, 3))
        self.robot_mask(near, skeleton, poses)
        if len(self._parts):
            self._parts.scenes[0].compute_signed_distance(o3d.core.Tensor(np.zeros((1, 3), np.float32)), nthreads=1)
        self.isolated_mask(near, 0.05, 2)
        payloads = self.robot.posed_payloads(self.robot.home)
        distance, projection = self.distance(near, skeleton, payloads)
        self.forces(near, projection, payloads)
