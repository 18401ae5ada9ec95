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
    "SENSORS",
    "default_depth_range",
    "depth_to_metres",
    "valid_depth_mask",
    "depth_to_points",
    "flying_pixel_mask",
]


#: The distortion models mjca reads, by their number of coefficients (ROS CameraInfo's D):
#: plumb_bob (k1, k2, p1, p2, k3) and rational_polynomial (k1, k2, p1, p2, k3, k4, k5, k6),
#: OpenCV's order.
DISTORTION_MODELS = {5: "plumb_bob", 8: "rational_polynomial"}


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with distortion and the sensor's valid depth range.

    Attributes:
        width, height: image size, px.
        fx, fy: focal lengths, px. cx, cy: principal point, px (pixel centres at integers).
        distortion: ROS CameraInfo's D: 5 plumb_bob coefficients (k1, k2, p1, p2, k3) or 8
            rational_polynomial ones (k1, k2, p1, p2, k3, k4, k5, k6; Azure Kinect's raw
            depth). All zeros for a rectified image (ROS ``image_rect``: take P, ignore D).
            Four are read as plumb_bob with k3 = 0; 8 whose k4-k6 are 0 as plumb_bob.
        min_depth, max_depth: the sensor's valid range, m (Kinect V2: 0.5-4.5 m; see
            ``SENSORS`` for the others and ``default_depth_range`` for a CameraInfo).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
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
        try:
            dist = tuple(float(c) for c in self.distortion)
        except (TypeError, ValueError):
            dist = ()
        if len(dist) == 4:
            dist = dist + (0.0,)
        if len(dist) == 8 and not any(dist[5:]):
            dist = dist[:5]  # a rational_polynomial without its denominator is plumb_bob
        if len(dist) not in DISTORTION_MODELS or not all(math.isfinite(c) for c in dist):
            raise InputError(
                "CameraIntrinsics.distortion must be 5 finite plumb_bob coefficients (k1, k2, p1, p2, k3) "
                f"or 8 rational_polynomial ones (k1, k2, p1, p2, k3, k4, k5, k6), got {self.distortion!r}"
            )
        object.__setattr__(self, "distortion", dist)

    @property
    def distortion_model(self) -> str:
        """"plumb_bob" or "rational_polynomial" (ROS CameraInfo's distortion_model)."""
        return DISTORTION_MODELS[len(self.distortion)]

    @classmethod
    def sensor(cls, name: str) -> "CameraIntrinsics":
        """The preset of a sensor by its name in ``SENSORS`` (e.g. "realsense_d435_1280x720")."""
        try:
            return SENSORS[name]()
        except KeyError:
            raise InputError(f"unknown sensor {name!r}; known: {', '.join(SENSORS)}") from None

    @classmethod
    def kinect_v2(cls) -> "CameraIntrinsics":
        """A typical Kinect V2 depth calibration: 512x424, fx = fy = 365.5, c = (254.9, 205.4),
        valid 0.5-4.5 m (Microsoft's Kinect for Windows v2 specification)."""
        return cls(width=512, height=424, fx=365.5, fy=365.5, cx=254.9, cy=205.4)

    @classmethod
    def realsense_d435(cls, width: int = 848, height: int = 480) -> "CameraIntrinsics":
        """Intel RealSense D435/D435i depth at 848x480 (the recommended mode) or 1280x720.

        Square pixels from the data sheet's depth field of view, 87 deg horizontal (fx = (W/2) /
        tan(43.5 deg); the vertical then comes out at 56-58 deg, the data sheet's 58); principal
        point at the centre; no distortion (the depth stream is rectified). Range: the data
        sheet's minimum depth at that resolution (about 0.28 m at 1280x720, 0.195 m at 848x480),
        and 10 m, the far end of the depth values the driver sends (their error grows as z^2:
        crop the workspace with the pipeline's box).
        """
        if (width, height) not in ((848, 480), (1280, 720)):
            raise InputError(f"realsense_d435 has presets for 848x480 and 1280x720, got {width}x{height}")
        f = (width / 2) / math.tan(math.radians(87.0 / 2))
        return cls(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2,
                   min_depth=0.28 if width == 1280 else 0.195, max_depth=10.0)

    @classmethod
    def azure_kinect_nfov(cls, binned: bool = False) -> "CameraIntrinsics":
        """Azure Kinect depth, narrow field of view: 640x576 (or 320x288 binned 2x2).

        Focal lengths from the data sheet's field of view, 75 x 65 deg; principal point at the
        centre; no distortion (a real device's CameraInfo carries its rational_polynomial D,
        which mjca reads). Operating range from the data sheet: 0.5-3.86 m (0.5-5.46 m binned).
        """
        width, height = (320, 288) if binned else (640, 576)
        return cls(width=width, height=height, fx=(width / 2) / math.tan(math.radians(37.5)),
                   fy=(height / 2) / math.tan(math.radians(32.5)), cx=(width - 1) / 2, cy=(height - 1) / 2,
                   min_depth=0.5, max_depth=5.46 if binned else 3.86)

    @classmethod
    def azure_kinect_wfov(cls, binned: bool = False) -> "CameraIntrinsics":
        """Azure Kinect depth, wide field of view: 1024x1024 (or 512x512 binned 2x2).

        A pinhole of the data sheet's 120 x 120 deg (the real lens is a fisheye whose
        rational_polynomial D a device's CameraInfo carries); operating range 0.25-2.21 m
        (0.25-2.88 m binned).
        """
        size = 512 if binned else 1024
        f = (size / 2) / math.tan(math.radians(60.0))
        return cls(width=size, height=size, fx=f, fy=f, cx=(size - 1) / 2, cy=(size - 1) / 2,
                   min_depth=0.25, max_depth=2.88 if binned else 2.21)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(c != 0.0 for c in self.distortion)

    @property
    def ray_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """((W,) (u - cx) / fx, (H,) (v - cy) / fy): the normalised distorted coordinates of the
        pixel columns and rows; without distortion, pixel (u, v)'s ray is (x[u], y[v]), the
        numbers of ``rays`` (W + H floats instead of 2 H W)."""
        u = np.arange(self.width, dtype=np.float64)
        v = np.arange(self.height, dtype=np.float64)
        return (u - self.cx) / self.fx, (v - self.cy) / self.fy

    @cached_property
    def rays(self) -> np.ndarray:
        """(H, W, 2) undistorted normalised ray (x/z, y/z) of every pixel, computed once.

        Pixel (u, v) deprojects to z * (rays[v, u, 0], rays[v, u, 1], 1) in the camera frame.
        """
        ray_x, ray_y = self.ray_axes
        xd = np.broadcast_to(ray_x[None, :], (self.height, self.width))
        yd = np.broadcast_to(ray_y[:, None], (self.height, self.width))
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


#: Presets by name (``CameraIntrinsics.sensor(name)``, a scenario's ``[camera] sensor``).
SENSORS = {
    "kinect_v2": CameraIntrinsics.kinect_v2,
    "realsense_d435": CameraIntrinsics.realsense_d435,
    "realsense_d435_1280x720": lambda: CameraIntrinsics.realsense_d435(1280, 720),
    "azure_kinect_nfov": CameraIntrinsics.azure_kinect_nfov,
    "azure_kinect_nfov_binned": lambda: CameraIntrinsics.azure_kinect_nfov(binned=True),
    "azure_kinect_wfov": CameraIntrinsics.azure_kinect_wfov,
    "azure_kinect_wfov_binned": lambda: CameraIntrinsics.azure_kinect_wfov(binned=True),
}

#: The valid range of a camera whose size is none of the presets', m: the union of theirs.
GENERIC_DEPTH_RANGE = (0.1, 10.0)


def default_depth_range(width: int, height: int) -> tuple[float, float]:
    """The valid depth range (m) given to a CameraInfo, which carries none: that of the preset
    sensor with this image size (512x424 Kinect V2, 848x480 and 1280x720 RealSense D435,
    640x576, 320x288, 1024x1024 and 512x512 Azure Kinect), else ``GENERIC_DEPTH_RANGE``,
    0.1-10 m, which drops nothing a depth camera sends as valid (drivers send 0 outside their
    range). An ``--intrinsics`` file's min_depth and max_depth override it."""
    for make in SENSORS.values():
        preset = make()
        if (preset.width, preset.height) == (width, height):
            return preset.min_depth, preset.max_depth
    return GENERIC_DEPTH_RANGE


def _distort_normalised(x: np.ndarray, y: np.ndarray, coeffs) -> tuple[np.ndarray, np.ndarray]:
    """The forward plumb_bob (Brown-Conrady) or rational_polynomial model on normalised
    coordinates (OpenCV's): radial (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)."""
    k1, k2, p1, p2, k3 = coeffs[:5]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if len(coeffs) == 8:
        k4, k5, k6 = coeffs[5:]
        radial = radial / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def _undistort_normalised(xd: np.ndarray, yd: np.ndarray, coeffs, iterations: int = 20):
    """Invert the distortion by fixed-point iteration (OpenCV's scheme), then Newton steps.

    The Newton steps on the 2x2 Jacobian take the residual far below 1e-3 px for the
    moderate distortion of depth cameras; it runs once per calibration, so cost is no concern.
    """
    k1, k2, p1, p2, k3 = coeffs[:5]
    k4, k5, k6 = coeffs[5:] if len(coeffs) == 8 else (0.0, 0.0, 0.0)
    x = xd.copy()
    y = yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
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
