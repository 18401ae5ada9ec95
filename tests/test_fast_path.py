"""The fast frame path (``PipelineParams.backend = "fast"``) against the reference (Open3D).

On rendered Kinect V2 frames of the Panda moving in a room with two hands, with sensor noise
(and on frames of the same room at every common depth camera's size, ``SIZES``), the two paths
must give the same counts after every stage, the same obstacle points (the same
voxel grid: equal to 1e-6 m as sets), and the same distances and forces to 1e-9. Each fast
stage is also checked on its own against the reference function, on clouds made to hit the
edge cases (voxel boundaries, duplicates, tiny clouds, points at the self-filter's padding).
"""

import dataclasses

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

import mjca
from mjca import fastpath
from mjca.cloud import statistical_outlier_mask, voxel_downsample
from mjca.pipeline import STAGES

# (t, joint offset phase): hands far, hand above near the wrist, both hands away, hand below
# near the elbow, hand below withdrawing; the arm is at a different pose in each.
FRAMES = ((0.3, 0.0), (1.5, 1.0), (3.2, 2.0), (5.2, 3.0), (6.2, 4.0))


@pytest.fixture(scope="module")
def loop(panda):
    from mjca.sim.loop import ClosedLoop
    from mjca.sim.scenario import load_scenario

    scenario = dataclasses.replace(load_scenario("exp1"), walls=True)
    return ClosedLoop(scenario, panda)


@pytest.fixture(scope="module")
def frames(loop):
    out = []
    for t, phase in FRAMES:
        q = np.clip(loop.q0 + 0.25 * np.sin(np.arange(7) + phase), loop.robot.lower, loop.robot.upper)
        out.append((loop.render(q, t), q, t))
    return out


def pipelines(loop, **changes):
    params = mjca.PipelineParams(**changes)
    ref = mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, params.replace(backend="reference"))
    fast = mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, params.replace(backend="fast"))
    return ref, fast


def matching(a: np.ndarray, b: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The permutation p with b[p] == a to ``tol`` (a bijection); fails otherwise."""
    assert a.shape == b.shape
    if len(a) == 0:
        return np.zeros(0, dtype=int)
    dist, index = cKDTree(b).query(a)
    assert dist.max() <= tol
    assert len(np.unique(index)) == len(index)
    return index


def assert_same_result(ref: mjca.FrameResult, fast: mjca.FrameResult) -> None:
    assert fast.counts == ref.counts and list(fast.counts) == list(ref.counts)
    assert list(fast.timings) == list(ref.timings)  # one stage loop: the same keys, the same order
    np.testing.assert_array_equal(fast.skeleton, ref.skeleton)
    perm = matching(ref.obstacles, fast.obstacles)  # fast.obstacles[perm] == ref.obstacles
    d, e = ref.distance, fast.distance
    assert e.segment == d.segment
    if np.isfinite(d.distance):
        assert e.distance == pytest.approx(d.distance, abs=1e-9)
        for name in ("obstacle_point", "robot_point", "surface_point"):
            np.testing.assert_allclose(getattr(e, name), getattr(d, name), atol=1e-9, rtol=0)
    else:
        assert e.distance == np.inf and e.obstacle_point is None
    assert len(fast.held) == len(ref.held)  # points held from the frame before (hold_vanished)
    held = matching(ref.held, fast.held) if len(ref.held) else np.zeros(0, dtype=np.int64)
    perm_all = np.concatenate([perm, len(fast.obstacles) + held]).astype(np.int64)
    np.testing.assert_allclose(e.distances[perm_all], d.distances, atol=1e-9, rtol=0)
    f, g = ref.forces, fast.forces
    np.testing.assert_allclose(g.forces, f.forces, atol=1e-9, rtol=0)
    np.testing.assert_allclose(g.segment_forces, f.segment_forces, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(g.dangerous_counts, f.dangerous_counts)
    np.testing.assert_array_equal(g.squeezed, f.squeezed)
    np.testing.assert_allclose(g.nearest_distance, f.nearest_distance, atol=1e-9, rtol=0)
    np.testing.assert_allclose(g.nearest_sigma, f.nearest_sigma, atol=1e-9, rtol=0)
    assert g.mode == f.mode
    for k in range(len(f.nearest_index)):
        if f.nearest_index[k] < 0:
            assert g.nearest_index[k] == -1
        elif fast.segments is None:  # the same point, at its own place in each path's list
            np.testing.assert_allclose(fast.distance_points[g.nearest_index[k]],
                                       ref.distance_points[f.nearest_index[k]], atol=1e-6)
        else:  # segments (shadows along one ray overlap): a point as near, ties in list order
            for result, forces in ((ref, f), (fast, g)):
                assert result.distance.distances[forces.nearest_index[k]] <= forces.nearest_distance[k] + 1e-9


def test_rendered_frames_give_the_reference_result(loop, frames):
    ref, fast = pipelines(loop)
    assert fast.params.backend == "fast" and mjca.PipelineParams().backend == "fast"
    seen_forces = 0
    for depth, q, t in frames:
        a, b = ref.process(depth, q, t), fast.process(depth, q, t)
        assert_same_result(a, b)
        assert b.counts["crop"] > 1000 and b.counts["robot_removed"] > 100
        seen_forces += bool(np.abs(a.forces.forces).sum() > 0)
        assert b.timings["deproject"] == 0.0 and b.timings["total"] > 0
    assert seen_forces >= 2  # the hands come within rho of the arm in some frames


def test_one_thread_and_two_give_the_same_result(loop, frames):
    """The fast path on one thread and on two (the voxel grid beside the image pass, the kNN
    search split): the same numbers bit for bit, and the same as the reference's."""
    ref, fast = pipelines(loop)
    p = fast.params
    frame = {th: fastpath.FastFrame(loop.robot, loop.intrinsics, loop.T_base_camera, p, fast._fast.padding, threads=th)
             for th in (1, 2)}
    assert frame[1]._pool is None and frame[2]._pool is not None
    frame[2]._knn_split_from = 2  # the bare room's few hundred voxels split too
    with pytest.raises(ValueError, match="threads"):
        fastpath.FastFrame(loop.robot, loop.intrinsics, loop.T_base_camera, p, fast._fast.padding, threads=0)
    for depth, q, t in frames[:3]:
        one, two = (frame[th].image_to_voxels(depth) for th in (1, 2))
        assert one[:3] == two[:3]
        voxels = one[3].copy()
        np.testing.assert_array_equal(two[3], voxels)
        keep, d = {}, {}
        for th in (1, 2):
            keep[th] = frame[th].outlier_mask(voxels)
            d[th] = frame[th]._scratch.d[: len(voxels)].copy()
        np.testing.assert_array_equal(d[2], d[1])
        np.testing.assert_array_equal(keep[2], keep[1])
        np.testing.assert_array_equal(keep[1], statistical_outlier_mask(voxels, p.outlier_neighbors,
                                                                         p.outlier_std_ratio))
    # the whole frame: the self-filter beside the outliers (every voxel's answer, the survivors'
    # kept); by default (None) two threads on the frames that find a core idle, else one
    one, two, auto = (mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, p, threads=th)
                      for th in (1, 2, None))
    two._fast._knn_split_from = 2
    assert isinstance(auto._fast._cores_watch.idle(), bool) and two._fast._cores_watch is None
    for depth, q, t in frames:
        a, b, c = one.process(depth, q, t), two.process(depth, q, t), auto.process(depth, q, t)
        for other in (b, c):
            assert a.counts == other.counts
            np.testing.assert_array_equal(other.obstacles, a.obstacles)
            np.testing.assert_array_equal(other.distance.distances, a.distance.distances)
            np.testing.assert_array_equal(other.forces.forces, a.forces.forces)
        assert_same_result(ref.process(depth, q, t), b)


def test_stage_by_stage(loop, frames):
    """Every stage's output, fed the reference's input, against the reference function."""
    ref, fast = pipelines(loop)
    f = fast._fast
    p = ref.params
    for depth, q, _ in frames[:3]:
        keep = mjca.flying_pixel_mask(depth, loop.intrinsics)
        pts = mjca.depth_to_points(depth, loop.intrinsics, keep) @ ref._rotation.T + ref._translation
        pts = pts[mjca.crop_mask(pts, ref._crop_lower, ref._crop_upper)]
        valid, kept, cloud = f.image_to_cloud(depth)
        assert kept == keep.sum() and valid == mjca.camera.valid_depth_mask(depth * 1e-3, 0.5, 4.5).sum()
        np.testing.assert_allclose(cloud, pts, atol=1e-12, rtol=0)  # same points, same order
        voxels = voxel_downsample(pts, p.voxel_size, ref._anchor)
        got = f.voxelize(pts).copy()
        matching(voxels, got, 1e-12)
        keep_ref = statistical_outlier_mask(voxels, p.outlier_neighbors, p.outlier_std_ratio)
        perm = matching(voxels, got, 1e-12)
        np.testing.assert_array_equal(f.outlier_mask(got)[perm], keep_ref)
        points = voxels[keep_ref]
        skeleton, poses = f.kinematics(q)
        np.testing.assert_array_equal(skeleton, loop.robot.skeleton_points(q))
        np.testing.assert_array_equal(f.robot_mask(points, skeleton, poses), ref.self_filter.robot_mask(points, q))


@pytest.mark.parametrize("threads", [1, 2])
def test_image_pass_in_chunks_and_a_growing_voxel_grid(loop, frames, threads):
    """The image pass handing its points to the voxel grid a few rows at a time (with two
    threads: the grid taking each chunk in the other thread while the pass fills the next),
    into a table that must grow many times: Open3D's voxel grid of the reference's cloud, bit
    for bit the same as in one piece."""
    ref, fast = pipelines(loop)
    f = fast._fast
    small = fastpath.FastFrame(loop.robot, loop.intrinsics, loop.T_base_camera, fast.params, f.padding,
                               threads=threads)
    assert small.threads == threads and len(small._chunks) == (1 if threads == 1 else fastpath._CHUNKS_THREADED)
    small._chunks = [np.empty((loop.intrinsics.width + 7, 3)) for _ in small._chunks]  # one row a call
    small._grid = fastpath._VoxelGrid(fast.params.voxel_size, 2)
    for depth, _, _ in frames[:2]:
        keep = mjca.flying_pixel_mask(depth, loop.intrinsics)
        pts = mjca.depth_to_points(depth, loop.intrinsics, keep) @ ref._rotation.T + ref._translation
        pts = pts[mjca.crop_mask(pts, ref._crop_lower, ref._crop_upper)]
        valid, kept, cropped, voxels = small.image_to_voxels(depth)
        assert (kept, cropped) == (keep.sum(), len(pts))
        matching(voxel_downsample(pts, ref.params.voxel_size, ref._anchor), voxels, 1e-12)
        whole = f.image_to_voxels(depth)
        assert whole[:3] == (valid, kept, cropped)
        np.testing.assert_array_equal(whole[3], voxels)
    assert len(small._grid.table_keys) >= 2 * len(voxels) > 4  # grown from 4 entries


@pytest.mark.parametrize("where", ["first", "second", "third", "last-but-one", "after-last"])
def test_image_pass_split_between_two_threads_at_any_row(loop, frames, where):
    """With two threads the rows above the split run the whole pass in the calling thread,
    those from it on have their pixels tested in the other (``keep_rows``) and are then
    deprojected (``deproject_kept``): wherever the split lies (the image's first row, a third
    of the way, its last row, past it), and with the chunks handed to the voxel grid a row at
    a time, the counts and the voxels are the one-thread pass's bit for bit, which the
    reference's Open3D grid checks; float depth too."""
    ref, fast = pipelines(loop)
    one = fastpath.FastFrame(loop.robot, loop.intrinsics, loop.T_base_camera, fast.params, fast._fast.padding,
                             threads=1)
    two = fastpath.FastFrame(loop.robot, loop.intrinsics, loop.T_base_camera, fast.params, fast._fast.padding,
                             threads=2)
    two._chunks = [np.empty((loop.intrinsics.width + 7, 3)) for _ in two._chunks]  # one row a call
    h = loop.intrinsics.height
    split = {"first": 0, "second": 1, "third": h // 3, "last-but-one": h - 1, "after-last": h}[where]
    for depth, _, _ in frames[:2]:
        for image in (depth.astype(np.float32) * np.float32(1e-3), depth):  # the uint16 one checked below
            two._split_row = split
            expected = one.image_to_voxels(image)
            valid, kept, cropped, voxels = two.image_to_voxels(image)
            assert (valid, kept, cropped) == expected[:3]
            np.testing.assert_array_equal(voxels, expected[3])
        keep = mjca.flying_pixel_mask(depth, loop.intrinsics)
        pts = mjca.depth_to_points(depth, loop.intrinsics, keep) @ ref._rotation.T + ref._translation
        pts = pts[mjca.crop_mask(pts, ref._crop_lower, ref._crop_upper)]
        matching(voxel_downsample(pts, ref.params.voxel_size, ref._anchor), voxels, 1e-12)
    assert 0 <= two._split_row <= h  # balanced for the next frame, within the image


@pytest.mark.parametrize(
    "changes",
    [
        dict(flying_pixels=False),
        dict(voxel_anchor="cloud"),
        dict(outlier_two_sided=True, outlier_std_ratio=1.0),
        dict(force_mode="nearest", rho=0.5, v_max=20.0, alpha=4.0),
        dict(voxel_size=0.03, crop_lower=(-0.8, -1.0, 0.0), crop_upper=(1.0, 1.0, 1.2), padding=0.05),
        dict(flying_abs_threshold=0.03, flying_rel_threshold=0.0, flying_max_fraction=0.25, outlier_neighbors=8),
        dict(crop_lower=(-1.7, -2.5, -0.5), crop_upper=(2.5, 2.5, 3.0)),  # the camera and the room inside
        dict(self_filter="capsules", occlusion="none", hold_vanished=False),  # the paper's (paper.toml)
        dict(occlusion_depth=0.3, hold_radius=0.0, padding=0.05),
    ],
    ids=["no-flying", "cloud-anchor", "two-sided", "nearest", "voxel-crop-padding", "thresholds", "camera-in-crop",
         "paper", "deep-shadow"],
)
def test_parameter_variants(loop, frames, changes):
    ref, fast = pipelines(loop, **changes)
    for depth, q, t in (frames[1], frames[3]):
        assert_same_result(ref.process(depth, q, t), fast.process(depth, q, t))


#: The common depth cameras' sizes (issue 15), each rendered with its preset's intrinsics.
SIZES = ("kinect_v2", "realsense_d435", "realsense_d435_1280x720", "azure_kinect_nfov", "azure_kinect_wfov")


@pytest.mark.parametrize("sensor", SIZES)
def test_every_sensor_size_gives_the_reference_result(panda, sensor):
    """At every common camera's size (issue 15), on frames of the room and its two hands
    rendered with that sensor's intrinsics, and with Azure Kinect's rational_polynomial
    distortion on its NFOV frame (the rays a table, not two vectors): the fast path on one
    thread and on two (the split pass at the middle row and at a third) gives the reference's
    counts, points, distances and forces, and the two the same bits."""
    from mjca.camera import CameraIntrinsics
    from mjca.sim.loop import ClosedLoop
    from mjca.sim.scenario import load_scenario

    intrinsics = CameraIntrinsics.sensor(sensor)
    if sensor == "azure_kinect_nfov":
        intrinsics = dataclasses.replace(intrinsics, distortion=(0.51, -2.66, 5e-4, -2e-4, 1.55, 0.39, -2.49, 1.48))
        assert intrinsics.has_distortion
    scenario = dataclasses.replace(load_scenario("exp1"), walls=True)
    scenario = dataclasses.replace(scenario, camera=dataclasses.replace(scenario.camera, intrinsics=intrinsics))
    loop = ClosedLoop(scenario, panda)
    ref, fast = pipelines(loop)
    one = mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, fast.params, threads=1)
    two = mjca.Pipeline(loop.robot, loop.intrinsics, loop.T_base_camera, fast.params, threads=2)
    for (t, phase), split in zip(FRAMES[1:4:2], (2, 3)):
        q = np.clip(loop.q0 + 0.25 * np.sin(np.arange(7) + phase), loop.robot.lower, loop.robot.upper)
        depth = loop.render(q, t)
        assert depth.shape == (intrinsics.height, intrinsics.width)
        two._fast._split_row = intrinsics.height // split
        expected = ref.process(depth, q, t)
        a, b = one.process(depth, q, t), two.process(depth, q, t)
        assert_same_result(expected, a)
        assert a.counts == b.counts and a.counts["crop"] > 1000
        np.testing.assert_array_equal(b.obstacles, a.obstacles)
        np.testing.assert_array_equal(b.distance.distances, a.distance.distances)
        np.testing.assert_array_equal(b.forces.forces, a.forces.forces)


def test_float_depth_and_distortion(loop, frames):
    depth, q, t = frames[3]
    ref, fast = pipelines(loop)
    metres = depth.astype(np.float64) * 1e-3
    metres[5, 7] = np.nan
    metres[9, 9] = np.inf
    for image in (metres, metres.astype(np.float32)):
        assert_same_result(ref.process(image, q, t), fast.process(image, q, t))
    k = loop.intrinsics
    # min_depth below the flying-pixel threshold: the kernel's general neighbour count
    distorted = mjca.CameraIntrinsics(k.width, k.height, k.fx, k.fy, k.cx, k.cy, distortion=(0.09, -0.27, 0.001, -0.002, 0.09),
                                      min_depth=0.0)
    a = mjca.Pipeline(loop.robot, distorted, loop.T_base_camera, mjca.PipelineParams(backend="reference"))
    b = mjca.Pipeline(loop.robot, distorted, loop.T_base_camera)
    assert_same_result(a.process(depth, q, t), b.process(depth, q, t))
    with pytest.raises(ValueError, match="shape"):
        b.process(depth[:-1], q)
    with pytest.raises(ValueError, match="dtype"):
        b.process(depth.astype(np.int32), q)
    with pytest.raises(ValueError, match="q must have"):
        b.process(depth, q[:-1])


def test_empty_and_blank_frames(loop):
    ref, fast = pipelines(loop)
    q = loop.q0
    for depth in (np.zeros((424, 512), np.uint16), np.full((424, 512), 9000, np.uint16)):
        a, b = ref.process(depth, q), fast.process(depth, q)
        assert_same_result(a, b)
        assert b.counts["valid"] == 0 and b.distance.distance == np.inf and not b.forces.forces.any()


def test_voxel_grid_is_open3d(rng):
    for trial in range(4):
        pts = rng.uniform(-0.5, 0.5, (4000, 3))
        pts[:500] = np.round(pts[:500] / 0.02) * 0.02  # on the voxel boundaries of the grid at 0
        for anchor in (np.zeros(3) - 0.6, None, np.array([-0.6, -0.61, -0.59])):
            expected = voxel_downsample(pts, 0.02, anchor)
            got = fastpath.voxel_downsample_fast(pts, 0.02, anchor)
            matching(expected, got, 0.0)  # the same sums in the same order: bit for bit
    assert fastpath.voxel_downsample_fast(np.empty((0, 3)), 0.02).shape == (0, 3)
    far = np.array([[1e5, 0.0, 0.0], [1e5 + 0.001, 0.0, 0.0], [0.0, 0.0, 0.0]])  # beyond the hash's 2^20 voxels
    matching(voxel_downsample(far, 0.02, np.zeros(3)), fastpath.voxel_downsample_fast(far, 0.02, np.zeros(3)), 1e-9)
    with pytest.raises(ValueError, match="voxel_size"):
        fastpath.voxel_downsample_fast(pts, 0.0)


def test_voxel_grid_runs_are_open3d(rng):
    """Points in runs of one voxel, voxels revisited after others (a row of pixels crossing
    voxels, the next row coming back to them), fed in chunks that cut runs, into a table that
    grows mid-run: Open3D's centroids bit for bit (a voxel's running sum held across its run is
    the same sum in the same order); and a voxel index out of range after a run."""
    centres = rng.uniform(-0.4, 0.4, (60, 3))
    visits = rng.integers(0, 60, 400)
    runs = [centres[v] + rng.uniform(-0.009, 0.009, (int(rng.integers(1, 12)), 3)) for v in visits]
    pts = np.concatenate(runs)
    anchor = np.full(3, -0.6)
    expected = voxel_downsample(pts, 0.02, anchor)
    matching(expected, fastpath.voxel_downsample_fast(pts, 0.02, anchor), 0.0)
    grid = fastpath._VoxelGrid(0.02, 2)
    grid.begin(anchor)
    for a in range(0, len(pts), 37):
        chunk = np.ascontiguousarray(pts[a:a + 37])
        assert grid.add(chunk, len(chunk))
    matching(expected, grid.finish().copy(), 0.0)
    far = np.concatenate([pts[:50], [[1e5, 0.0, 0.0]], pts[50:80]])
    matching(voxel_downsample(far, 0.02, anchor), fastpath.voxel_downsample_fast(far, 0.02, anchor), 1e-12)
    # more points than a block of keys (``KEY_BLOCK``), the table growing within a block, in one add
    from mjca._kernels.voxel import KEY_BLOCK

    big = np.concatenate([pts] * (2 * KEY_BLOCK // len(pts) + 2))
    assert len(big) > 2 * KEY_BLOCK
    grid = fastpath._VoxelGrid(0.02, 2)
    grid.begin(anchor)
    assert grid.add(big, len(big))
    matching(voxel_downsample(big, 0.02, anchor), grid.finish().copy(), 0.0)
    far = np.concatenate([big[: KEY_BLOCK + 10], [[1e5, 0.0, 0.0]], pts[:30]])  # out of range in the second block
    matching(voxel_downsample(far, 0.02, anchor), fastpath.voxel_downsample_fast(far, 0.02, anchor), 1e-12)


@pytest.mark.parametrize("n", [2, 3, 19, 20, 21, 300, 3000])
def test_outlier_removal_is_open3d(rng, n):
    clusters = rng.normal(size=(4, 3))
    pts = clusters[rng.integers(0, 4, n)] + 0.05 * rng.normal(size=(n, 3))
    pts[: max(1, n // 50)] += rng.uniform(-2, 2, (max(1, n // 50), 3))  # outliers
    if n > 10:
        pts[5] = pts[6]  # a duplicate
    for neighbors, ratio in ((20, 3.0), (5, 1.0), (1, 2.0), (50, 0.5)):
        for two_sided in (False, True):
            expected = statistical_outlier_mask(pts, neighbors, ratio, two_sided)
            np.testing.assert_array_equal(
                fastpath.statistical_outlier_mask_fast(pts, neighbors, ratio, two_sided), expected
            )
            # the grid's cell changes the speed only
            np.testing.assert_array_equal(
                fastpath.statistical_outlier_mask_fast(pts, neighbors, ratio, two_sided, cell=0.01), expected
            )
    d = fastpath._mean_knn(pts, 20, fastpath._KnnGrid(pts.min(0), pts.max(0), 0.1), fastpath._Scratch(n))
    np.testing.assert_allclose(d, mjca.mean_neighbor_distances(pts, 20), atol=1e-15, rtol=1e-13)
    # flat cells along z, and the search split over two threads: on one grid the same d_i bit
    # for bit (a point's sum depends neither on its search radius nor on its range)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:
        grid = fastpath._KnnGrid(pts.min(0), pts.max(0), 0.1, 0.02)
        one = fastpath._mean_knn(pts, 20, grid, fastpath._Scratch(n)).copy()
        np.testing.assert_allclose(one, d, atol=1e-15, rtol=1e-13)
        two = fastpath._mean_knn(pts, 20, grid, fastpath._Scratch(n), pool, split_from=2)
        np.testing.assert_array_equal(two, one)
        two = fastpath._mean_knn(pts, 20, fastpath._KnnGrid(pts.min(0), pts.max(0), 0.1), fastpath._Scratch(n),
                                 pool, split_from=2)
        np.testing.assert_array_equal(two, d)
    assert not fastpath.statistical_outlier_mask_fast(pts[:1]).any()


def test_self_filter_at_the_padding(panda, rng):
    """Points sampled around every collision part, many within 1 mm of the padding's shell, so
    that the certain tests, the ambiguous Open3D queries and the capsules all take part."""
    f = fastpath.FastFrame(panda, mjca.CameraIntrinsics.kinect_v2(), np.eye(4), mjca.PipelineParams(), panda.padding)
    reference = mjca.SelfFilter(panda)
    for trial in range(3):
        q = panda.lower + rng.random(panda.nq) * (panda.upper - panda.lower)
        poses = panda.link_poses(q)
        samples = []
        for link, meshes in panda.collision_meshes.items():
            T = poses[link]
            for mesh in meshes:
                surface, face = mesh.sample(150, return_index=True)
                normal = mesh.face_normals[face]
                offset = np.concatenate([
                    panda.padding + rng.uniform(-1e-3, 1e-3, 100),  # at the padding's shell
                    rng.uniform(-0.02, 0.08, 50),  # inside, near, beyond
                ])
                p_link = surface + offset[:, None] * normal
                samples.append(p_link @ T[:3, :3].T + T[:3, 3])
        points = np.concatenate(samples)
        skeleton, link_poses = f.kinematics(q)
        np.testing.assert_array_equal(f.robot_mask(points, skeleton, link_poses), reference.robot_mask(points, q))
    assert f.ambiguous_queries > 0
    # more ambiguous points than the buffer holds: the reference's own way, same answer
    small = fastpath.FastFrame(panda, mjca.CameraIntrinsics(8, 6, 5.0, 5.0, 3.5, 2.5), np.eye(4), mjca.PipelineParams(), panda.padding)
    small._scratch.amb_part = small._scratch.amb_part[:3]
    skeleton, link_poses = small.kinematics(q)
    np.testing.assert_array_equal(small.robot_mask(points, skeleton, link_poses), reference.robot_mask(points, q))


def test_distance_and_forces_edge_cases(panda, rng):
    f = fastpath.FastFrame(panda, mjca.CameraIntrinsics.kinect_v2(), np.eye(4), mjca.PipelineParams(occlusion="none"),
                           panda.padding)
    q = panda.home
    skeleton = panda.skeleton_points(q)
    middle = 0.5 * (skeleton[1] + skeleton[2])
    cases = [
        np.empty((0, 3)),
        skeleton[-1] + rng.normal(0, 0.2, (300, 3)),
        np.vstack([middle, middle + [0.0, 0.3, 0.0]]),  # a point on the axis
        np.vstack([skeleton[2] + [0.0, 0.15, 0.0], skeleton[2] - [0.0, 0.15, 0.0]]),  # around a shared joint
        np.array([[5.0, 5.0, 5.0]]),  # far: no force
    ]
    for points in cases:
        for mode in ("all", "nearest"):
            f.params = mjca.PipelineParams(force_mode=mode)
            d, projection = f.distance(points, skeleton)
            g = f.forces(points, projection)
            e = mjca.skeleton_distance(points, skeleton, panda.radii)
            h = mjca.joint_forces(points, skeleton, panda.radii, mode=mode)
            assert d.segment == e.segment and d.distance == pytest.approx(e.distance, abs=1e-12)
            np.testing.assert_allclose(d.distances, e.distances, atol=1e-12, rtol=0)
            for name in ("forces", "segment_forces", "nearest_distance", "nearest_sigma"):
                np.testing.assert_allclose(getattr(g, name), getattr(h, name), atol=1e-12, rtol=0)
            for name in ("squeezed", "dangerous_counts", "nearest_index"):
                np.testing.assert_array_equal(getattr(g, name), getattr(h, name))
            assert not g.forces.flags.writeable


def test_isolated_points_are_the_reference(panda, rng):
    f = fastpath.FastFrame(panda, mjca.CameraIntrinsics.kinect_v2(), np.eye(4), mjca.PipelineParams(), panda.padding)
    for n in (0, 1, 2, 40, 300, 700):
        points = rng.uniform(-0.3, 0.3, (n, 3))
        points[: n // 3] = np.round(points[: n // 3] / 0.05) * 0.05  # neighbours exactly 5 cm apart
        for radius, m in ((0.05, 2), (0.1, 5), (0.02, 0), (0.05, 1)):
            np.testing.assert_array_equal(f.isolated_mask(points, radius, m), mjca.isolated_point_mask(points, radius, m))


def test_backend_parameter(tmp_path):
    with pytest.raises(ValueError, match="backend"):
        mjca.PipelineParams(backend="gpu")
    params = mjca.PipelineParams(backend="reference")
    path = tmp_path / "p.toml"
    path.write_text(params.to_toml())
    assert mjca.PipelineParams.from_toml(path) == params
    assert tuple(STAGES) == ("valid", "flying_pixels", "crop", "voxel", "outliers", "self_filter", "isolated")


def test_open3d_single_thread_query_is_the_same(panda, rng):
    """The fast path queries Open3D with nthreads=1; the reference with its default."""
    part = fastpath.envelope_parts(panda)[0]
    points = rng.uniform(-0.2, 0.2, (500, 3)).astype(np.float32)
    a = part.scene.compute_signed_distance(o3d.core.Tensor(points)).numpy()
    b = part.scene.compute_signed_distance(o3d.core.Tensor(points), nthreads=1).numpy()
    np.testing.assert_array_equal(a, b)


def test_project_near_is_the_dense_projection(panda, rng):
    """The distance stage point by point (no (N, n) arrays): the dense projection's per-point
    distances, nearest point and its pairs below the bound, bit for bit; the per-point
    distances also against a numpy statement of SPEC 4 (a point's least |O - P| - R_k)."""
    from mjca.distance import NearPairs, distance_result, project_near, project_onto_segments, shadow_offsets

    skeleton = panda.skeleton_points(panda.home)
    radii = np.asarray(panda.radii, dtype=np.float64)
    points = skeleton[rng.integers(0, len(skeleton), 400)] + rng.normal(0.0, 0.25, (400, 3))
    a, b = skeleton[:-1], skeleton[1:]
    ab = b - a
    sigma = np.clip(((points[:, None] - a) * ab).sum(axis=2) / (ab * ab).sum(axis=1), 0.0, 1.0)
    oracle = (np.linalg.norm(points[:, None] - (a + sigma[..., None] * ab), axis=2) - radii).min(axis=1)
    T_box, T_ball = np.eye(4), np.eye(4)
    T_box[:3, 3], T_ball[:3, 3] = skeleton[-1] + [0.0, 0.0, -0.1], skeleton[3]
    payloads = mjca.distance.PosedPayloads(("box", "ball"), ("panda_hand", "panda_link4"), np.array([0, 2]),
                                           np.array([[0.05, 0.04, 0.08], [0.07, 0.0, 0.0]]), np.stack([T_box, T_ball]),
                                           np.array([7, 3]))
    offsets = shadow_offsets(points, np.array([1.8, 0.0, 0.9]), 0.1)
    for off, pay, seen in ((None, None, False), (offsets, None, True), (offsets, None, False), (None, payloads, False),
                           (offsets, payloads, True)):
        dense = project_onto_segments(points, skeleton, radii, offsets=off, payloads=pay)
        want = distance_result(points, radii, dense)
        got, pairs = project_near(points, skeleton, radii, 0.3, offsets=off, payloads=pay, seen=seen)
        np.testing.assert_array_equal(got.distances, want.distances)
        assert got.segment == want.segment and got.distance == want.distance
        for name in ("obstacle_point", "robot_point", "surface_point"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        near = NearPairs.from_projection(dense, 0.3)
        assert 0 < len(pairs.point) < dense.sigma.size
        # the same pairs, each column's in point order (the payloads' are listed after the segments')
        mine, theirs = np.lexsort((pairs.point, pairs.column)), np.lexsort((near.point, near.column))
        pairs = NearPairs(*(getattr(pairs, f)[mine] for f in NearPairs.__dataclass_fields__))
        near = NearPairs(*(getattr(near, f)[theirs] for f in NearPairs.__dataclass_fields__))
        for name in ("point", "column", "sigma", "closest", "envelope_distance"):
            np.testing.assert_array_equal(getattr(pairs, name), getattr(near, name))
        if seen:  # the seen direction: from the point itself
            np.testing.assert_array_equal(pairs.obstacle, points[pairs.point])
            np.testing.assert_allclose(pairs.axis_distance, np.linalg.norm(pairs.closest - points[pairs.point], axis=1),
                                       rtol=0, atol=1e-15)
        else:
            np.testing.assert_array_equal(pairs.obstacle, near.obstacle)
            np.testing.assert_array_equal(pairs.axis_distance, near.axis_distance)
        if off is None and pay is None:
            np.testing.assert_allclose(got.distances, oracle, rtol=0, atol=1e-12)
    # a payload's surface the nearest: P on it, P_e = P (R = 0)
    T_far = np.eye(4)
    T_far[:3, 3] = [1.0, 1.0, 0.5]
    far = mjca.distance.PosedPayloads(("box",), ("panda_hand",), np.array([0]), np.array([[0.05, 0.04, 0.08]]),
                                      T_far[None], np.array([7]))
    two = np.array([[0.0, 0.0, 1.5], [1.07, 1.0, 0.5]])
    got, _ = project_near(two, skeleton, radii, 0.3, payloads=far)
    want = distance_result(two, radii, project_onto_segments(two, skeleton, radii, payloads=far))
    assert got.segment == want.segment == len(radii) and got.distance == want.distance == pytest.approx(0.02)
    np.testing.assert_array_equal(got.surface_point, [1.05, 1.0, 0.5])
    np.testing.assert_array_equal(got.obstacle_point, want.obstacle_point)
    # a buffer too small for the pairs grows: every point within the bound of every segment
    got, pairs = project_near(points[:3], skeleton, radii, 100.0)
    assert len(pairs.point) == 3 * len(radii)
    np.testing.assert_array_equal(pairs.column, np.tile(np.arange(len(radii)), 3))


def test_neighbour_counts_of_a_sparse_cloud_in_a_large_box(rng):
    """Far more cubes than points: the grid takes coarser cubes, the counts stay exact."""
    from mjca._kernels.neighbours import capped_neighbour_counts

    points = np.concatenate([rng.uniform(-50.0, 50.0, (40, 3)), rng.normal(0.0, 0.03, (30, 3))])
    d2 = ((points[:, None] - points[None]) ** 2).sum(axis=2)
    for radius, cap in ((0.05, 2), (0.05, 100), (30.0, 5)):
        out = np.empty(len(points), dtype=np.int64)
        capped_neighbour_counts(points, radius, cap, out)
        np.testing.assert_array_equal(out, np.minimum((d2 <= radius * radius).sum(axis=1) - 1, cap))


def test_shadow_offsets_are_numpys(rng):
    """The compiled shadows: numpy's formula bit for bit, zero at the viewpoint."""
    from mjca.distance import shadow_offsets

    c = np.array([1.8, -0.2, 0.9])
    points = np.concatenate([c + rng.normal(0.0, 1.0, (500, 3)), c[None], c + [[1e-200, 0.0, 0.0]]])
    rays = points - c
    norm = np.linalg.norm(rays, axis=1, keepdims=True)
    want = np.divide(0.1 * rays, norm, out=np.zeros_like(rays), where=norm > 0)
    np.testing.assert_array_equal(shadow_offsets(points, c, 0.1), want)
    assert not shadow_offsets(points, c, 0.1)[500].any()


@pytest.mark.parametrize("k", [1, 5, 20])
def test_k_smallest_selection_is_the_sorted_order(rng, k):
    """The kNN's selection (``_sum_k_smallest``, and ``_sum_k_smallest_near`` from any first
    threshold) against numpy's sort: the k-th smallest exactly, and the sum of the k smallest
    roots (ties included), at every count beyond k that picks another path (the register chains
    of 4 and 8, the chain in ``work``, the sorted k), with repeated values."""
    from mjca._kernels.knn import _sum_k_smallest, _sum_k_smallest_near

    work = np.empty(max(k, 16))
    for drop in list(range(0, 16)) + [20, 40]:
        for trial in range(4):
            m = k + drop
            buf = rng.choice(rng.uniform(0.0, 0.01, max(2, m // 2)), m) if trial % 2 else rng.uniform(0.0, 0.01, m)
            kth = np.sort(buf)[k - 1]
            expected = np.sqrt(np.sort(buf)[:k]).sum()
            total, threshold = _sum_k_smallest(buf, m, k, work)
            assert threshold == kth
            assert total == pytest.approx(expected, rel=1e-12)
            for tau in (0.0, kth, np.sort(buf)[min(m - 1, k + 2)], np.inf):
                near_total, near_threshold = _sum_k_smallest_near(buf, m, k, tau, work)
                assert (near_total, near_threshold) == (total, threshold)  # one form whatever tau
