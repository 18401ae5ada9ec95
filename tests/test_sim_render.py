import numpy as np
import pytest
import trimesh

import mjca
from mjca.sim.noise import KinectV2Noise, to_millimetres
from mjca.sim.render import DepthRenderer
from mjca.sim.scenario import ObstacleSpec
from mjca.sim.truth import envelope_clearance, point_box_distance, segment_box_distance, segment_segment_distance


def test_renderer_against_ray_sphere_intersection():
    intr = mjca.CameraIntrinsics.kinect_v2()
    T = mjca.look_at((1.5, 0.2, 0.8), (0.3, 0.0, 0.4))
    center, radius = np.array([0.35, 0.05, 0.45]), 0.12
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=radius).apply_translation(center)
    depth, cosine = DepthRenderer(intr).render([sphere], T, with_incidence=True)
    # closed form through integer pixel centres: ray d = ((u - cx)/fx, (v - cy)/fy, 1), z = t
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    c_cam = T[:3, :3].T @ (center - T[:3, 3])
    a = (d * d).sum(-1)
    b = -2 * (d @ c_cam)
    c = c_cam @ c_cam - radius**2
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0.0)
    inner = disc > 0.05 * disc.max()  # away from the silhouette, where facets decide hit or miss
    assert inner.sum() > 500
    np.testing.assert_allclose(depth[inner], t[inner], atol=2e-4)
    assert (depth[disc < -1e-3] == 0).all()
    # head-on at the sphere's centre pixel
    assert cosine[inner].max() > 0.99


def test_renderer_points_land_on_the_surface():
    intr = mjca.CameraIntrinsics(512, 424, 365.5, 365.5, 254.9, 205.4, distortion=(0.09, -0.27, 0.001, -0.0005, 0.09))
    T = mjca.look_at((1.5, 0.0, 0.5), (0.0, 0.0, 0.5))
    box = trimesh.creation.box(extents=(0.02, 2.0, 2.0))  # a wall at x = 0 (+- 1 cm)
    depth = DepthRenderer(intr).render([box], T)
    p = mjca.transform_points(T, mjca.depth_to_points(depth.astype(np.float64), intr))
    np.testing.assert_allclose(p[:, 0], 0.01, atol=1e-5)


def test_noise_model(rng):
    z = np.full((100, 100), 2.0)
    z[:, 50:] = 3.0
    cosine = np.ones_like(z)
    noise = KinectV2Noise()
    noisy = noise.apply(z, cosine, rng)
    interior = noisy[:, 5:45]
    interior = interior[interior > 0]
    sigma = 1.5 - 0.5 * 2 + 0.3 * 4  # Fankhauser et al. at 2 m, head-on: 1.7 mm
    assert np.std(interior - 2.0) == pytest.approx(sigma * 1e-3, rel=0.1)
    edge = noisy[:, 49:51]
    mixed = (edge > 2.05) & (edge < 2.95)
    assert 0.2 < mixed.mean() < 0.8  # flying pixels at the depth edge, about half of them
    # drop-outs: a binomial count (the model's 0.3 % of the 10^4 pixels, about 30 +- 5.5)
    from scipy.stats import binom

    low, high = binom.ppf([1e-6, 1 - 1e-6], z.size, noise.dropout_probability)
    assert low <= int((noisy == 0).sum()) <= high
    grazing = noise.apply(z, np.full_like(z, 0.1), rng)
    assert (grazing == 0).all()
    mm = to_millimetres(np.array([[0.0, 1.2344, np.nan, 70.0]]))
    assert mm.dtype == np.uint16 and mm.tolist() == [[0, 1234, 0, 0]]


def test_segment_segment_distance_against_sampling(rng):
    s = np.linspace(0, 1, 2001)
    for _ in range(20):
        p0, p1, q0, q1 = rng.uniform(-1, 1, (4, 3))
        if rng.random() < 0.2:
            q1 = q0.copy()
        a = p0 + s[:, None] * (p1 - p0)
        b = q0 + s[:, None] * (q1 - q0)
        brute = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min()
        assert segment_segment_distance(p0, p1, q0, q1) == pytest.approx(brute, abs=2e-6)
    # parallel segments
    assert segment_segment_distance(np.zeros(3), np.array([1.0, 0, 0]), np.array([0.5, 0.3, 0]), np.array([2.0, 0.3, 0])) == pytest.approx(0.3)


def test_box_distances_against_sampling(rng):
    center, size = np.array([0.1, -0.2, 0.3]), np.array([0.2, 0.1, 0.4])
    assert point_box_distance(np.array([0.1, -0.2, 0.3]), center, size)[0] == pytest.approx(-0.05)
    assert point_box_distance(np.array([0.5, -0.2, 0.3]), center, size)[0] == pytest.approx(0.3)
    s = np.linspace(0, 1, 20001)
    for _ in range(10):
        a, b = rng.uniform(-1, 1, (2, 3))
        brute = point_box_distance(a + s[:, None] * (b - a), center, size).min()
        assert segment_box_distance(a, b, center, size) == pytest.approx(brute, abs=1e-6)


def test_envelope_clearance_of_shapes():
    skeleton = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    radii = np.array([0.1])
    path = np.array([[0.0, 0.5, 0.6, 0.0]])
    sphere = ObstacleSpec("sphere", path, radius=0.05)
    assert envelope_clearance(sphere, 0.0, skeleton, radii) == pytest.approx((0.6 - 0.1 - 0.05, 0))
    capsule = ObstacleSpec("capsule", path, radius=0.05, length=0.4, axis=np.array([0.0, 1.0, 0.0]))
    assert envelope_clearance(capsule, 0.0, skeleton, radii)[0] == pytest.approx(0.4 - 0.1 - 0.05)
    box = ObstacleSpec("box", path, size=np.array([0.2, 0.2, 0.2]))
    assert envelope_clearance(box, 0.0, skeleton, radii)[0] == pytest.approx(0.5 - 0.1, abs=1e-9)
    moving = ObstacleSpec("sphere", np.array([[0.0, 0.5, 1.0, 0.0], [1.0, 0.5, 0.2, 0.0]]), radius=0.05)
    assert moving.center(-1.0)[1] == 1.0 and moving.center(0.5)[1] == pytest.approx(0.6) and moving.center(9.0)[1] == 0.2


def test_scattered_hits_are_the_reference_formulas(rng):
    """The compiled scatter of the rays' hits: numpy's formulas (float64 product rounded to
    float32, einsum's dot of float32 normals and float64 directions), bit for bit."""
    from mjca.sim._sim_kernels import gather_rays, scatter_hits

    n_pixels, n_cast = 5000, 3000
    directions = rng.normal(size=(n_pixels, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    z_per_range = rng.uniform(0.6, 1.0, n_pixels)
    index = np.sort(rng.choice(n_pixels, n_cast, replace=False))
    t_hit = rng.uniform(0.1, 5.0, n_cast).astype(np.float32)
    t_hit[::7] = np.inf  # misses
    normals = rng.normal(size=(n_cast, 3)).astype(np.float32)
    depth, cosine = np.full(n_pixels, -1.0, np.float32), np.full(n_pixels, -1.0, np.float32)
    scatter_hits(t_hit, normals, index, directions, z_per_range, depth, cosine)
    t64 = t_hit.astype(np.float64)
    hit = np.isfinite(t64)
    expected_depth = np.where(hit, t64 * z_per_range[index], 0.0).astype(np.float32)
    expected_cos = np.where(hit, np.abs(np.einsum("ij,ij->i", normals, directions[index])), 0.0).astype(np.float32)
    np.testing.assert_array_equal(depth[index], expected_depth)
    np.testing.assert_array_equal(cosine[index], expected_cos)
    untouched = np.setdiff1d(np.arange(n_pixels), index)
    assert (depth[untouched] == -1.0).all() and (cosine[untouched] == -1.0).all()
    rays = rng.random((n_pixels, 6)).astype(np.float32)
    out = np.zeros((n_pixels, 6), np.float32)
    gather_rays(rays, index, out)
    np.testing.assert_array_equal(out[:n_cast], rays[index])


@pytest.mark.parametrize("nthreads", [1, 2, 0])
def test_scene_renderer_casts_the_same_image_on_any_thread_count(nthreads):
    """Each ray's hit does not depend on the threads casting it: a sphere before a wall, with
    one, two or every core, against the reference."""
    from mjca.sim.render import MeshGroup, SceneRenderer

    intrinsics = mjca.CameraIntrinsics.kinect_v2()
    T = np.eye(4)
    wall = trimesh.creation.box(extents=(8.0, 8.0, 0.01))
    wall.apply_translation((0.0, 0.0, 3.0))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    sphere.apply_translation((0.1, -0.05, 1.5))
    depth, cosine = DepthRenderer(intrinsics).render([sphere, wall], T, with_incidence=True)
    renderer = SceneRenderer(intrinsics, T, [wall], static_index=1, nthreads=nthreads)
    fast_depth, fast_cosine = renderer.render([MeshGroup([np.asarray(sphere.vertices)], [np.asarray(sphere.faces)])])
    assert 0 < renderer.cast.size < intrinsics.width * intrinsics.height
    assert (fast_depth > 0).all() and ((fast_depth > 1.0) & (fast_depth < 1.5)).sum() > 1000
    np.testing.assert_array_equal(fast_depth, depth)
    np.testing.assert_array_equal(fast_cosine, cosine)


def test_meshes_across_or_behind_the_camera_plane_cast_only_the_rays_that_can_reach_them(rng):
    """A mesh that crosses the camera plane (a person walking past the camera) or lies behind
    it: the image is the reference's, every ray cast, and a mesh off to one side or behind
    casts only part of the image's rays (before, every ray)."""
    from mjca.sim.render import MeshGroup, SceneRenderer

    intrinsics = mjca.CameraIntrinsics.kinect_v2()
    T = np.eye(4)
    wall = trimesh.creation.box(extents=(8.0, 8.0, 0.01))
    wall.apply_translation((0.0, 0.0, 3.0))
    renderer = SceneRenderer(intrinsics, T, [wall], static_index=1, nthreads=1)
    reference = DepthRenderer(intrinsics)
    n_pixels = intrinsics.width * intrinsics.height
    behind = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    behind.apply_translation((0.2, -0.1, -0.8))
    partial = crossing = 0
    for k in range(12):
        shape = (trimesh.creation.capsule(height=float(rng.uniform(0.3, 0.8)), radius=float(rng.uniform(0.05, 0.2)))
                 if k % 2 else trimesh.creation.box(extents=rng.uniform(0.1, 0.6, 3)))
        shape.apply_transform(trimesh.transformations.random_rotation_matrix(rng.random(3)))
        shape.apply_translation((rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3)))
        crossing += shape.vertices[:, 2].min() < 0.0 < shape.vertices[:, 2].max()
        depth, cosine = reference.render([wall, shape, behind], T, with_incidence=True)
        groups = [MeshGroup([np.asarray(shape.vertices)], [np.asarray(shape.faces)]),
                  MeshGroup([np.asarray(behind.vertices)], [np.asarray(behind.faces)])]
        groups = [MeshGroup([], [])] + groups  # the static wall comes second, as in the reference
        fast_depth, fast_cosine = renderer.render(groups)
        np.testing.assert_array_equal(fast_depth, depth)
        np.testing.assert_array_equal(fast_cosine, cosine)
        partial += renderer.cast.size < n_pixels
    assert crossing >= 8  # most of them across the camera plane
    assert partial >= 6  # and off to a side: part of the image left alone
    # wholly behind the camera: no ray at all
    only_behind = renderer.render([MeshGroup([], []), MeshGroup([np.asarray(behind.vertices)], [np.asarray(behind.faces)])])
    assert renderer.cast.size == 0
    np.testing.assert_array_equal(only_behind[0], reference.render([wall, behind], T))
