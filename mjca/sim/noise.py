"""A Kinect V2 (time-of-flight) depth noise model for rendered frames.

Where the numbers come from:
- Axial noise: Fankhauser et al., "Kinect v2 for Mobile Robot Navigation: Evaluation and
  Modeling" (ICAR 2015) fit the standard deviation of a Kinect V2 pixel's depth, in mm, as
  sigma_z(z, theta) = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2, z in m and
  theta the angle of incidence (about 1.3 mm at 1 m head-on, 4.3 mm at 4 m). A floor of 0.5 mm
  keeps it positive below their fitted range.
- Flying (mixed) pixels: a ToF pixel straddling a depth edge integrates both surfaces and
  reports a depth in between. Here each pixel next to a jump of more than ``edge_jump`` (m)
  towards a 4-neighbour becomes, with probability ``flying_probability``, a mix
  a d + (1 - a) d_neighbour with a ~ U(0.1, 0.9) (Fankhauser et al. and Lachat et al. 2015
  report such mixed pixels along every silhouette).
- Invalid pixels: the sensor returns 0 where the return is too weak: at grazing incidence
  (beyond ``max_incidence_deg``, 80 degrees by default, where Fankhauser's fit diverges) and as
  random drop-outs (``dropout_probability``, 0.3 %).
- Quantisation: the driver publishes uint16 millimetres; ``to_millimetres`` rounds.
Lateral noise (about one pixel) is not modelled.

``KinectV2Noise.apply`` then ``to_millimetres`` is the model as written (the reference);
``KinectV2Noise.noisy_millimetres`` gives the same uint16 image from the same generator state
in one compiled pass (``mjca.sim._sim_kernels``), drawing the same numbers in the same order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KinectV2Noise", "NoiseDraws", "NoiseTerms", "to_millimetres"]


def to_millimetres(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) uint16 mm from float m: rounded, 0 where invalid or out of the uint16 range."""
    z = np.asarray(depth_m, dtype=np.float64)
    mm = np.round(np.where(np.isfinite(z) & (z > 0), z, 0.0) * 1000.0)
    return np.where(mm <= 65535, mm, 0).astype(np.uint16)


@dataclass(frozen=True)
class KinectV2Noise:
    """Kinect V2 noise; ``apply`` turns an exact rendered depth image into a noisy one."""

    flying_probability: float = 0.5
    edge_jump: float = 0.05
    dropout_probability: float = 0.003
    max_incidence_deg: float = 80.0
    scale: float = 1.0

    @classmethod
    def heavy(cls, scale: float) -> "KinectV2Noise":
        """Noise ``scale`` times worse: axial sigma and drop-outs times scale, mixed pixels
        at min(1, 0.5 scale) of the edges (a dirty lens, sunlight, a worn sensor)."""
        if not scale > 0:
            raise ValueError(f"noise scale must be > 0, got {scale!r}")
        return cls(
            flying_probability=min(1.0, 0.5 * scale),
            dropout_probability=min(0.5, 0.003 * scale),
            scale=float(scale),
        )

    def axial_sigma(self, depth_m: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
        """(H, W) standard deviation of the depth, m (Fankhauser et al. 2015)."""
        z = np.asarray(depth_m, dtype=np.float64)
        theta = np.arccos(np.clip(cos_incidence, 0.0, 1.0))
        theta = np.minimum(theta, np.deg2rad(self.max_incidence_deg))
        sigma_mm = 1.5 - 0.5 * z + 0.3 * z**2 + 0.1 * z**1.5 * theta**2 / (np.pi / 2 - theta) ** 2
        return self.scale * np.maximum(sigma_mm, 0.5) * 1e-3

    def apply(self, depth_m: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float64 noisy depth, m (0 = invalid), from exact depth and incidence cosines."""
        z = np.asarray(depth_m, dtype=np.float64)
        hit = z > 0
        noisy = np.where(hit, z + rng.standard_normal(z.shape) * self.axial_sigma(z, cos_incidence), 0.0)
        # mixed pixels: mix with the 4-neighbour across the largest jump
        best_jump = np.zeros_like(z)
        partner = np.zeros_like(z)
        padded = np.pad(z, 1, mode="edge")
        h, w = z.shape
        for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            neighbour = padded[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]
            jump = np.where(neighbour > 0, np.abs(neighbour - z), 0.0)
            better = jump > best_jump
            best_jump = np.where(better, jump, best_jump)
            partner = np.where(better, neighbour, partner)
        flying = hit & (best_jump > self.edge_jump) & (rng.random(z.shape) < self.flying_probability)
        mix = rng.uniform(0.1, 0.9, z.shape)
        noisy = np.where(flying, mix * noisy + (1.0 - mix) * partner, noisy)
        grazing = cos_incidence < np.cos(np.deg2rad(self.max_incidence_deg))
        dropped = rng.random(z.shape) < self.dropout_probability
        return np.where(hit & ~grazing & ~dropped, noisy, 0.0)

    def transcendentals(self, depth_m: np.ndarray, cos_incidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta, z^1.5), float64 of the shape given: the incidence angle (rad, capped at
        ``max_incidence_deg``) and the depth (m) to the power 1.5, computed as ``apply``
        computes them (numpy's own functions, its dtypes; element by element, so that a part
        of an image gives the very numbers of the whole)."""
        theta = np.minimum(np.arccos(np.clip(cos_incidence, 0.0, 1.0)), np.deg2rad(self.max_incidence_deg))
        return np.asarray(theta, dtype=np.float64), np.asarray(depth_m, dtype=np.float64) ** 1.5

    def noisy_millimetres(self, depth_m: np.ndarray, cos_incidence: np.ndarray, rng,
                          terms: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(H, W) uint16 mm: ``to_millimetres(self.apply(depth_m, cos_incidence, rng))``, the
        same numbers from the same draws, faster.

        Args:
            depth_m: (H, W) exact depth, m (0: nothing hit). cos_incidence: (H, W) |cos| of
                the incidence angle.
            rng: the generator (advanced as ``apply`` advances it), or a ``NoiseDraws`` of it
                (its draws made ahead, in the same order).
            terms: ``transcendentals(depth_m, cos_incidence)`` where known already (e.g. from
                ``NoiseTerms``); computed here otherwise.
        """
        from ._sim_kernels import noisy_millimetres

        z = np.asarray(depth_m, dtype=np.float64)
        if np.shape(cos_incidence) != z.shape or z.ndim != 2:
            raise ValueError(f"depth and cosines must be (H, W) alike, got {z.shape} and {np.shape(cos_incidence)}")
        draws = rng if isinstance(rng, NoiseDraws) else NoiseDraws(rng, z.shape, ahead=False)
        normal, fly, mix, drop = draws.next(z.shape)
        theta, z15 = self.transcendentals(z, cos_incidence) if terms is None else terms
        if np.shape(theta) != z.shape or np.shape(z15) != z.shape:
            raise ValueError(f"terms must be (H, W) like the depth {z.shape}, got {np.shape(theta)}, {np.shape(z15)}")
        out = np.empty(z.shape, dtype=np.uint16)
        noisy_millimetres(z, np.ascontiguousarray(cos_incidence), np.ascontiguousarray(theta, dtype=np.float64),
                          np.ascontiguousarray(z15, dtype=np.float64),
                          normal, fly, mix, drop, float(self.scale), float(self.edge_jump),
                          float(self.flying_probability), float(self.dropout_probability),
                          float(np.cos(np.deg2rad(self.max_incidence_deg))), out)
        return out


class NoiseDraws:
    """The generator's draws for ``KinectV2Noise`` frame after frame, made one frame ahead.

    A frame takes, in ``apply``'s order, ``standard_normal``, ``random``, ``uniform(0.1, 0.9)``
    and ``random`` of its shape. With ``ahead`` the next frame's four are drawn in a thread
    while the caller works on the present one (numpy's generators release the GIL while they
    fill arrays), so the stream is the very one ``apply`` would take; the generator then runs
    one frame ahead of what was consumed.

    The draws are made into arrays of this object's own, two sets taken in turn with ``ahead``
    (one filled while the caller reads the other): a fresh 1.7 MB array a draw is mostly the
    kernel's page faults, half the drawing's time. So the arrays ``next`` returns hold their
    numbers until its next call. The uniform
    draw is ``random`` scaled as numpy's ``uniform`` scales it (low + (high - low) u, one
    double each): the same numbers.

    Args:
        rng: the generator, used by nothing else meanwhile. shape: (H, W) of the frames.
    """

    _LOW, _HIGH = 0.1, 0.9  # KinectV2Noise.apply's uniform(0.1, 0.9) of the mixed pixels

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], *, ahead: bool = True):
        self.rng = rng
        self.shape = tuple(shape)
        self.ahead = bool(ahead)
        self._thread = None
        self._result: list = []
        self._sets = [tuple(np.empty(self.shape) for _ in range(4)) for _ in range(2 if self.ahead else 1)]
        self._turn = 0
        if self.ahead:
            self._start()

    def _draw(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rng = self.rng
        normal, fly, mix, drop = self._sets[self._turn]
        self._turn = (self._turn + 1) % len(self._sets)
        rng.standard_normal(out=normal)
        rng.random(out=fly)
        rng.random(out=mix)  # Generator.uniform's one double each, scaled as it scales them
        mix *= self._HIGH - self._LOW
        mix += self._LOW
        rng.random(out=drop)
        return normal, fly, mix, drop

    def _start(self) -> None:
        import threading

        result = self._result = []
        self._thread = threading.Thread(target=lambda: result.append(self._draw()), daemon=True)
        self._thread.start()

    def next(self, shape) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(normal, flying, mix, dropout) draws of the next frame, each (H, W) float64 (see the
        class for how long they hold)."""
        if tuple(shape) != self.shape:
            raise ValueError(f"these draws are for frames of shape {self.shape}, got {tuple(shape)}")
        if not self.ahead:
            return self._draw()
        self._thread.join()
        if not self._result:
            raise RuntimeError("drawing the noise failed")
        draws = self._result[0]
        self._start()
        return draws


class NoiseTerms:
    """``KinectV2Noise.transcendentals`` of a fixed camera's frames, whose pixels mostly see
    the static scene: the static image's terms are computed once, a frame's only at the pixels
    that may differ from it (``SceneRenderer.render``'s ``cast``). The same numbers as for the
    whole frame (element by element: the equivalence test holds them).

    Args:
        noise: the model. depth_static, cos_static: (H, W) the static scene's exact depth (m)
            and incidence cosines, as the frames hold them where nothing moving is seen.
    """

    def __init__(self, noise: KinectV2Noise, depth_static: np.ndarray, cos_static: np.ndarray):
        self.noise = noise
        self._theta, self._z15 = noise.transcendentals(depth_static, cos_static)
        # the frames' terms, in arrays of this object's own: each call puts back the static
        # terms at the last frame's pixels only (two full-image copies a frame otherwise)
        self._out = (self._theta.copy(), self._z15.copy())
        self._last = np.zeros(0, dtype=np.intp)

    def of(self, depth_m: np.ndarray, cos_incidence: np.ndarray, changed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta, z^1.5) of a frame that equals the static image except at the flat pixel
        indices ``changed`` (ascending); arrays of this object's own, valid until its next call."""
        from ._sim_kernels import gather_pixels, put_terms

        theta, z15 = self._out
        changed = np.array(changed, dtype=np.intp)
        depth = np.ascontiguousarray(depth_m).reshape(-1)
        cosine = np.ascontiguousarray(cos_incidence).reshape(-1)
        if depth.shape != theta.reshape(-1).shape or cosine.shape != depth.shape:
            raise ValueError(f"images of shape {theta.shape} expected, got {np.shape(depth_m)} and "
                             f"{np.shape(cos_incidence)}")
        if len(changed) and (changed.min() < 0 or changed.max() >= depth.size):
            raise ValueError(f"changed pixels must lie in 0..{depth.size - 1}, got {changed.min()}..{changed.max()}")
        d, c = np.empty(len(changed), depth.dtype), np.empty(len(changed), cosine.dtype)
        gather_pixels(depth, cosine, changed, d, c)
        t, z = self.noise.transcendentals(d, c)
        put_terms(theta.reshape(-1), z15.reshape(-1), self._theta.reshape(-1), self._z15.reshape(-1), self._last,
                  changed, np.ascontiguousarray(t, dtype=np.float64), np.ascontiguousarray(z, dtype=np.float64))
        self._last = changed
        return theta, z15
