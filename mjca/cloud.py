"""Cloud filtering, SPEC section 2: workspace crop, voxel grid, statistical outlier removal.

The reference order is crop, then voxel, then outlier removal, all on the base-frame cloud
before the robot is removed (the paper's Fig. 2). Open3D does the voxel grid and the
one-sided outlier rule; the mean neighbour distances d_i of the paper's two-sided rule come
from a scipy KD-tree with exactly Open3D's definition (a test holds the two together).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from .distance import check_points

__all__ = [
    "crop_mask",
    "voxel_downsample",
    "mean_neighbor_distances",
    "statistical_outlier_mask",
    "isolated_point_mask",
]


def _as_o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def crop_mask(points_base: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(N,) True for the points inside the axis-aligned box [lower, upper] (inclusive).

    Args:
        points_base: (N, 3) points, base frame, m.
        lower, upper: (3,) box corners, base frame, m, lower < upper.
    """
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (lo < hi).all():
        raise ValueError(f"crop box needs lower < upper, each (3,), got lower={lo}, upper={hi}")
    points = check_points(points_base, "points_base")
    return np.all((points >= lo) & (points <= hi), axis=1)


def voxel_downsample(
    points: np.ndarray, voxel_size: float, anchor: np.ndarray | None = None
) -> np.ndarray:
    """One point per occupied voxel, the centroid of the points in it (Open3D).

    Args:
        points: (N, 3) points, m.
        voxel_size: voxel edge, m (> 0).
        anchor: (3,) corner of the grid, m: voxel (i, j, k) spans anchor + [i, i+1) *
            voxel_size along each axis. Points below the anchor are dropped (crop first).
            With ``None`` the grid is Open3D's own ``voxel_down_sample`` grid, anchored at
            the cloud's minimum bound minus half a voxel, which moves with the cloud.

    Returns:
        (M, 3) voxel centroids, m, in Open3D's (unspecified) order.
    """
    pts = check_points(points, "points")
    if not np.isfinite(voxel_size) or voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0 (m), got {voxel_size!r}")
    if pts.shape[0] == 0:
        return np.empty((0, 3))
    cloud = _as_o3d(pts)
    if anchor is None:
        return np.asarray(cloud.voxel_down_sample(voxel_size).points)
    lo = np.asarray(anchor, dtype=np.float64)
    if lo.shape != (3,) or not np.isfinite(lo).all():
        raise ValueError(f"anchor must be a finite (3,) point, got {anchor!r}")
    hi = np.maximum(pts.max(axis=0), lo) + voxel_size
    down, _, _ = cloud.voxel_down_sample_and_trace(voxel_size, lo, hi, False)
    return np.asarray(down.points)


def mean_neighbor_distances(points: np.ndarray, neighbors: int) -> np.ndarray:
    """(N,) d_i, m: mean Euclidean distance from each of the (N, 3) ``points`` (m) to its
    ``neighbors`` nearest points.

    The point itself is counted among them (at distance 0), as Open3D's KNN search returns
    it; a cloud of fewer points uses all of them.
    """
    pts = check_points(points, "points")
    if neighbors < 1:
        raise ValueError(f"neighbors must be >= 1, got {neighbors!r}")
    if pts.shape[0] == 0:
        return np.empty(0)
    k = min(int(neighbors), pts.shape[0])
    dist, _ = cKDTree(pts).query(pts, k=k)
    dist = np.asarray(dist).reshape(pts.shape[0], k)
    return dist.mean(axis=1)


def statistical_outlier_mask(
    points: np.ndarray, neighbors: int = 20, std_ratio: float = 3.0, two_sided: bool = False
) -> np.ndarray:
    """(N,) True for the points that statistical outlier removal keeps, eq. (2).

    With d_i from ``mean_neighbor_distances`` and mu_d, sigma_d their mean and standard
    deviation (Bessel's correction), the one-sided rule (Open3D's and PCL's, the default) keeps
    0 < d_i < mu_d + k sigma_d; the paper's two-sided rule also drops d_i <= mu_d - k sigma_d.
    The default is one-sided because a point unusually close to its neighbours lies on a dense
    surface, not off it: the lower cut removes real points (the paper gives no reason for it).

    The one-sided mask is Open3D's ``remove_statistical_outlier`` exactly.

    Args:
        points: (N, 3) points, m. neighbors: m in SPEC 2 (>= 1). std_ratio: k (>= 0).
    """
    pts = check_points(points, "points")
    if neighbors < 1:
        raise ValueError(f"neighbors must be >= 1, got {neighbors!r}")
    if not np.isfinite(std_ratio) or std_ratio < 0:
        raise ValueError(f"std_ratio must be >= 0, got {std_ratio!r}")
    n = pts.shape[0]
    keep = np.zeros(n, dtype=bool)
    if n < 2:
        # Open3D drops a lone point (its only neighbour is itself, d_i = 0).
        return keep
    if not two_sided:
        _, index = _as_o3d(pts).remove_statistical_outlier(int(neighbors), float(std_ratio))
        keep[np.asarray(index, dtype=np.int64)] = True
        return keep
    d = mean_neighbor_distances(pts, neighbors)
    mu, sigma = _open3d_statistics(d)
    return (d > 0) & (d < mu + std_ratio * sigma) & (d > mu - std_ratio * sigma)


def _open3d_statistics(d: np.ndarray) -> tuple[float, float]:
    """mu_d and sigma_d exactly as Open3D forms them: points with d_i = 0 (duplicates) add
    nothing to the sums but still count in N and N - 1."""
    positive = d > 0
    n = d.shape[0]
    mu = float(d[positive].sum() / n)
    sigma = float(np.sqrt(((d[positive] - mu) ** 2).sum() / (n - 1)))
    return mu, sigma


def isolated_point_mask(points: np.ndarray, radius: float = 0.05, min_neighbors: int = 2) -> np.ndarray:
    """(N,) True for the points with at least ``min_neighbors`` other points within ``radius``.

    Run on the obstacle space after the self-filter (mjca's addition to SPEC 2-3): statistical
    outlier removal judges a point among all the cloud's points, the robot's included, so a
    stray point next to the robot's surface passes it, and once the robot's points are removed
    it stands alone as an "obstacle" of one point (seen in simulation: a mixed pixel 4 cm behind
    the Panda's base sent the controller into avoidance). A real obstacle at a 2 cm voxel grid
    has a dozen points or more within 5 cm of each other.

    Args:
        points: (N, 3) points, m. radius: m (> 0). min_neighbors: >= 0 (0 keeps every point).
    """
    pts = check_points(points, "points")
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"radius must be > 0 (m), got {radius!r}")
    if isinstance(min_neighbors, bool) or int(min_neighbors) != min_neighbors or min_neighbors < 0:
        raise ValueError(f"min_neighbors must be an integer >= 0, got {min_neighbors!r}")
    if min_neighbors == 0 or pts.shape[0] == 0:
        return np.ones(pts.shape[0], dtype=bool)
    counts = cKDTree(pts).query_ball_point(pts, r=radius, return_length=True) - 1
    return np.asarray(counts) >= min_neighbors
