import numpy as np
import open3d as o3d
import pytest

from mjca import CameraIntrinsics, depth_to_points, flying_pixel_mask


def small_intrinsics(**kw):
    return CameraIntrinsics(width=24, height=18, fx=20.5, fy=21.5, cx=11.3, cy=8.6, **kw)


def loop_deproject(depth_m, K, lo, hi):
    """Eq. (1), one pixel at a time, row-major."""
    fx, fy, cx, cy = K
    out = []
    for v in range(depth_m.shape[0]):
        for u in range(depth_m.shape[1]):
            d = float(depth_m[v, u])
            if not np.isfinite(d) or d <= 0 or d < lo or d > hi:
                continue
            out.append(((u - cx) * d / fx, (v - cy) * d / fy, d))
    return np.array(out).reshape(-1, 3)


def test_kinect_v2_defaults():
    k = CameraIntrinsics.kinect_v2()
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (512, 424, 365.5, 365.5, 254.9, 205.4)
    assert k.distortion == (0.0,) * 5 and (k.min_depth, k.max_depth) == (0.5, 4.5)


@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.float64])
def test_depth_to_points_matches_per_pixel_loop(rng, dtype):
    intr = small_intrinsics()
    depth_m = rng.uniform(0.2, 5.0, (18, 24))
    depth_m[rng.random((18, 24)) < 0.1] = 0.0
    if dtype == np.uint16:
        depth = np.round(depth_m * 1000).astype(np.uint16)
        depth_m = depth * 1e-3
    else:
        depth_m[0, :3] = [np.nan, np.inf, -1.0]
        depth = depth_m.astype(dtype)
        depth_m = depth.astype(np.float64)
    expected = loop_deproject(depth_m, (intr.fx, intr.fy, intr.cx, intr.cy), 0.5, 4.5)
    got = depth_to_points(depth, intr)
    assert got.shape == expected.shape and len(got) > 100
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_depth_to_points_matches_open3d(rng):
    intr = CameraIntrinsics.kinect_v2()
    depth = rng.integers(500, 4500, (intr.height, intr.width)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0
    pinhole = o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy)
    ref = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth), pinhole, depth_scale=1000.0, depth_trunc=4.5
    )
    got = depth_to_points(depth, intr)
    np.testing.assert_allclose(got, np.asarray(ref.points), atol=1e-5)


def test_mask_keeps_only_selected_pixels(rng):
    intr = small_intrinsics()
    depth = np.full((18, 24), 1.0)
    mask = rng.random((18, 24)) < 0.5
    pts = depth_to_points(depth, intr, mask)
    assert len(pts) == mask.sum()
    v, u = np.nonzero(mask)
    np.testing.assert_allclose(pts[:, 0], (u - intr.cx) / intr.fx)


def test_distortion_round_trip_within_a_thousandth_of_a_pixel(rng):
    intr = CameraIntrinsics(
        512, 424, 365.5, 365.5, 254.9, 205.4, distortion=(0.09, -0.27, 0.0012, -0.0007, 0.09)
    )
    depth = rng.uniform(0.6, 4.0, (424, 512))
    pts = depth_to_points(depth, intr)
    uv = intr.project(pts)
    v, u = np.mgrid[0:424, 0:512]
    err = np.hypot(uv[:, 0] - u.ravel(), uv[:, 1] - v.ravel())
    assert err.max() < 1e-3
    np.testing.assert_allclose(pts[:, 2], depth.ravel())
    # the rays are computed once per intrinsics object
    assert intr.rays is intr.rays


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(fx=0.0), "fx"),
        (dict(fy=np.nan), "fy"),
        (dict(cx=np.inf), "cx"),
        (dict(width=0), "width"),
        (dict(min_depth=5.0), "min_depth"),
        (dict(distortion=(0.1, 0.2)), "distortion"),
    ],
)
def test_bad_intrinsics_raise(kwargs, match):
    base = dict(width=512, height=424, fx=365.5, fy=365.5, cx=254.9, cy=205.4)
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        CameraIntrinsics(**base)


def test_bad_depth_raises():
    intr = small_intrinsics()
    with pytest.raises(ValueError, match="shape"):
        depth_to_points(np.zeros((10, 10), np.uint16), intr)
    with pytest.raises(ValueError, match="dtype"):
        depth_to_points(np.zeros((18, 24), np.int32), intr)
    with pytest.raises(ValueError, match="2-D"):
        depth_to_points(np.zeros((18, 24, 1), np.uint16), intr)
    with pytest.raises(ValueError, match="mask"):
        depth_to_points(np.ones((18, 24)), intr, mask=np.ones((18, 24), dtype=np.uint8))


def test_bad_points_and_thresholds_raise_naming_them():
    from mjca.transforms import look_at, transform_points

    intr = small_intrinsics()
    for bad in ([[0.1, 0.0, 0.0]], [[np.nan, 0.0, 1.0]], [[0.0, 0.0, -1.0]]):
        with pytest.raises(ValueError, match="points_camera must be finite with z > 0"):
            intr.project(np.array(bad))
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        intr.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="abs_threshold"):
        flying_pixel_mask(np.ones((18, 24)), abs_threshold=float("nan"))
    with pytest.raises(ValueError, match="position must be 3 finite numbers"):
        look_at((np.nan, 0.0, 1.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="points_b"):
        transform_points(np.eye(4), np.zeros((3, 2)))
    T = np.eye(4)
    T[0, 3] = np.inf
    with pytest.raises(ValueError, match="T_a_b must be a finite"):
        transform_points(T, np.zeros((1, 3)))


def test_flying_pixel_mask_removes_mixed_pixels_at_an_edge():
    h, w = 40, 60
    depth = np.full((h, w), 1.0)
    depth[:, 31:] = 2.5
    # a column of mixed pixels between foreground and background, as a ToF sensor makes them
    depth[:, 30] = np.linspace(1.4, 2.1, h)
    # an isolated speckle in the middle of the background
    depth[20, 45] = 1.7
    keep = flying_pixel_mask(depth)
    assert not keep[:, 30].any(), "mixed pixels survive"
    assert not keep[20, 45]
    interior = np.ones((h, w), bool)
    interior[:, 30] = False
    interior[19:22, 44:47] = False
    assert keep[interior].all(), "good pixels removed"
    # pixels right on each true side of the edge stay
    assert keep[:, 29].all() and keep[1:-1, 31].all()


def test_flying_pixel_mask_drops_invalid_and_isolated_pixels():
    depth = np.zeros((10, 10), np.uint16)
    depth[5, 5] = 1500
    depth[1:4, 1:4] = 1200
    keep = flying_pixel_mask(depth)
    assert not keep[5, 5]  # no valid neighbour
    assert keep[1:4, 1:4].all()
    assert keep.sum() == 9
