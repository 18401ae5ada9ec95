"""Depth camera model: intrinsics, distortion, flying pixels, depth image to points (SPEC 1).

Conventions: the camera frame is the optical frame (x right, y down, z forward, as in ROS);
pixel centres lie at integer (u, v), column u and row v counted from 0 (ROS and OpenCV).
Depth images are either ``uint16`` millimetres (0 = invalid) or floating-point metres; the two
are told apart by dtype and converted to metres once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .errors import InputError

__all__ = [
    "CameraIntrinsics",
    "depth_to_metres",
    "valid_depth_mask",
    "depth_to_points",
    "flying_pixel_mask",
]


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with plumb_bob distortion and the sensor's valid depth range.

    Attributes:
        width, height: image size, px.
        fx, fy: focal lengths, px. cx, cy: principal point, px (pixel centres at integers).
        distortion: plumb_bob (k1, k2, p1, p2, k3), as ROS CameraInfo's D. All zeros for a
            rectified image (ROS ``image_rect``: take P, ignore D).
        min_depth, max_depth: the sensor's valid range, m (Kinect V2: 0.5-4.5 m).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    min_depth: float = 0.5
    max_depth: float = 4.5

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value <= 0:
                raise InputError(f"CameraIntrinsics.{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy", "min_depth", "max_depth"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise InputError(f"CameraIntrinsics.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise InputError(f"CameraIntrinsics.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.min_depth < self.max_depth:
            raise InputError(
                "CameraIntrinsics needs 0 <= min_depth < max_depth, got "
                f"min_depth={self.min_depth!r}, max_depth={self.max_depth!r}"
            )
        dist = tuple(float(c) for c in self.distortion)
        if len(dist) == 4:
            dist = dist + (0.0,)
        if len(dist) != 5 or not all(math.isfinite(c) for c in dist):
            raise InputError(
                f"CameraIntrinsics.distortion must be 5 finite plumb_bob coefficients "
                f"(k1, k2, p1, p2, k3), got {self.distortion!r}"
            )
        object.__setattr__(self, "distortion", dist)

    @classmethod
    def kinect_v2(cls) -> "CameraIntrinsics":
        """A typical Kinect V2 depth calibration: 512x424, fx = fy = 365.5, c = (254.9, 205.4)."""
        return cls(width=512, height=424, fx=365.5, fy=365.5, cx=254.9, cy=205.4)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    @cached_property
    def rays(self) -> np.ndarray:
        """(H, W, 2) undistorted normalised ray (x/z, y/z) of every pixel, computed once.

        Pixel (u, v) deprojects to z * (rays[v, u, 0], rays[v, u, 1], 1) in the camera frame.
        """
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        xd = np.broadcast_to(((u - self.cx) / self.fx)[None, :], (self.height, self.width))
        yd = np.broadcast_to(((v - self.cy) / self.fy)[:, None], (self.height, self.width))
        if self.has_distortion:
            x, y = _undistort_normalised(xd, yd, self.distortion)
        else:
            x, y = xd, yd
        out = np.stack([x, y], axis=-1)
        out.setflags(write=False)
        return out

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Project (N, 3) camera-frame points (m, z > 0) to (N, 2) pixels (u, v), distortion applied.

        Raises ``ValueError`` for a wrong shape, a non-finite point or one with z <= 0.
        """
        p = np.asarray(points_camera, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_camera must have shape (N, 3), got {p.shape}")
        bad = ~np.isfinite(p).all(axis=1) | ~(p[:, 2] > 0)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ValueError(f"points_camera must be finite with z > 0; row {row} is {p[row].tolist()}")
        x = p[:, 0] / p[:, 2]
        y = p[:, 1] / p[:, 2]
        xd, yd = _distort_normalised(x, y, self.distortion)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)


def _distort_normalised(x: np.ndarray, y: np.ndarray, coeffs) -> tuple[np.ndarray, np.ndarray]:
    """The forward plumb_bob (Brown-Conrady) model on normalised coordinates."""
    k1, k2, p1, p2, k3 = coeffs
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def _undistort_normalised(xd: np.ndarray, yd: np.ndarray, coeffs, iterations: int = 20):
    """Invert plumb_bob by fixed-point iteration (OpenCV's scheme), then Newton steps.

    The Newton steps on the 2x2 Jacobian take the residual far below 1e-3 px for the
    moderate distortion of depth cameras; it runs once per calibration, so cost is no concern.
    """
    k1, k2, p1, p2, k3 = coeffs
    x = xd.copy()
    y = yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    eps = 1e-7
    for _ in range(5):
        fx, fy = _distort_normalised(x, y, coeffs)
        ex, ey = fx - xd, fy - yd
        fxx, fyx = _distort_normalised(x + eps, y, coeffs)
        fxy, fyy = _distort_normalised(x, y + eps, coeffs)
        j11, j21 = (fxx - fx) / eps, (fyx - fy) / eps
        j12, j22 = (fxy - fx) / eps, (fyy - fy) / eps
        det = j11 * j22 - j12 * j21
        det = np.where(np.abs(det) > 1e-12, det, 1e-12)
        x = x - (j22 * ex - j12 * ey) / det
        y = y - (-j21 * ex + j11 * ey) / det
    return x, y


def depth_to_metres(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth as float64 metres: ``uint16`` is millimetres, a float dtype is metres."""
    arr = np.asarray(depth)
    if arr.ndim != 2:
        raise ValueError(f"depth must be a 2-D (H, W) image, got shape {arr.shape}")
    if arr.dtype == np.uint16:
        return arr.astype(np.float64) * 1e-3
    if np.issubdtype(arr.dtype, np.floating):
        return arr.astype(np.float64, copy=False)
    raise ValueError(f"depth must be uint16 millimetres or float metres, got dtype {arr.dtype}")


def _check_image(depth: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    z = depth_to_metres(depth)
    if z.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"depth has shape {z.shape}, but the intrinsics are for "
            f"(height, width) = ({intrinsics.height}, {intrinsics.width})"
        )
    return z


def valid_depth_mask(depth_m: np.ndarray, min_depth: float, max_depth: float) -> np.ndarray:
    """(H, W) True where depth (m) is finite and inside [min_depth, max_depth] (0 is invalid)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m >= min_depth) & (depth_m <= max_depth) & (depth_m > 0)


def depth_to_points(
    depth: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray | None = None
) -> np.ndarray:
    """Deproject a depth image into camera-frame points, eq. (1).

    x = (u - cx) d / fx, y = (v - cy) d / fy, z = d (with the undistorted ray where the
    intrinsics carry distortion).

    Args:
        depth: (H, W) ``uint16`` mm or float m. Pixels that are 0, NaN, inf or outside
            [min_depth, max_depth] are dropped.
        intrinsics: the camera's ``CameraIntrinsics``; (H, W) must match.
        mask: optional (H, W) bool, True for pixels to keep (e.g. ``flying_pixel_mask``).

    Returns:
        (N, 3) float64 points, camera frame, m, in row-major pixel order.
    """
    z = _check_image(depth, intrinsics)
    keep = valid_depth_mask(z, intrinsics.min_depth, intrinsics.max_depth)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != z.shape or mask.dtype != np.bool_:
            raise ValueError(f"mask must be a bool array of shape {z.shape}, got {mask.dtype} {mask.shape}")
        keep &= mask
    zs = z[keep]
    rays = intrinsics.rays[keep]
    return np.column_stack([rays[:, 0] * zs, rays[:, 1] * zs, zs])


def flying_pixel_mask(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics | None = None,
    *,
    abs_threshold: float = 0.015,
    rel_threshold: float = 0.015,
    max_fraction: float = 0.5,
) -> np.ndarray:
    """Image-space filter for flying (mixed) pixels at depth discontinuities; True = keep.

    A time-of-flight pixel that straddles a depth edge reports a depth between foreground and
    background, a point floating in free space that statistical outlier removal can miss (on
    a rendered Kinect V2 frame it left a phantom point 6.5 cm off the robot's outline). A valid
    pixel is dropped when more than ``max_fraction`` of its valid 8-neighbours differ from it
    by more than ``max(abs_threshold, rel_threshold * depth)``, or when it has no valid
    neighbour at all. A pixel on an edge's true side has at most 3 of 8 neighbours across the
    edge and stays; a mixed pixel differs from both sides and goes.

    The defaults, max(1.5 cm, 1.5 %), were measured on rendered Kinect V2 frames of a hand in
    front of the Panda (``mjca.sim``): with max(2 cm, 3 %) a pixel mixed 90:10 between the arm
    and a hand 40 cm in front of it stays (it is 4 cm off the arm, within 3 % of 1.8 m) and
    becomes a phantom obstacle 3-6 cm from the arm, beyond the self-filter's padding; at
    1.5 cm / 1.5 % no phantom was left in 24 frames and no more good pixels were lost
    (5.4 % of a noise-free frame, nearly all on the far floor at grazing incidence).

    Args:
        depth: (H, W) ``uint16`` mm or float m.
        intrinsics: optional; where given, its valid depth range decides which pixels (and
            neighbours) are valid, and the shape is checked. Otherwise any depth > 0 is valid.
        abs_threshold: m. rel_threshold: fraction of the pixel's depth. max_fraction: in [0, 1].

    Returns:
        (H, W) bool, True for valid pixels to keep; invalid pixels are False.
    """
    if not (abs_threshold >= 0 and rel_threshold >= 0 and 0.0 <= max_fraction <= 1.0):  # NaN fails too
        raise ValueError(
            "flying_pixel_mask needs abs_threshold >= 0, rel_threshold >= 0 and "
            f"0 <= max_fraction <= 1, got {abs_threshold!r}, {rel_threshold!r}, {max_fraction!r}"
        )
    if intrinsics is not None:
        z = _check_image(depth, intrinsics)
        valid = valid_depth_mask(z, intrinsics.min_depth, intrinsics.max_depth)
    else:
        z = depth_to_metres(depth)
        valid = valid_depth_mask(z, 0.0, np.inf)
    h, w = z.shape
    zp = np.zeros((h + 2, w + 2))
    vp = np.zeros((h + 2, w + 2), dtype=bool)
    zc = np.where(valid, z, 0.0)
    zp[1:-1, 1:-1] = zc
    vp[1:-1, 1:-1] = valid
    threshold = np.maximum(abs_threshold, rel_threshold * zc)
    n_valid = np.zeros((h, w), dtype=np.int16)
    n_differ = np.zeros((h, w), dtype=np.int16)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv == 0 and du == 0:
                continue
            zn = zp[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
            vn = vp[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
            n_valid += vn
            n_differ += vn & (np.abs(zn - zc) > threshold)
    return valid & (n_valid > 0) & (n_differ <= max_fraction * n_valid)
