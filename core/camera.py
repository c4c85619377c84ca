"""Pinhole cameras with OpenCV's 5-coefficient distortion, and rigs of them.

A world point X maps to pixels as x = K · distort(R·X + t) (world → camera, like Panoptic and OpenCV).
Every routine is vectorised over points; `Rig` stacks the parameters so it is vectorised over cameras too.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

_EPS_DEPTH = 1e-9
# Bounds no real camera comes near; beyond them a value is a typo or garbage, and projecting with it overflows.
MAX_PIXELS = 1e6  # focal lengths and principal point, px
MAX_TRANSLATION = 1e12  # world units


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from axis-angle vectors (..., 3)."""
    r = np.asarray(rvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    k = np.where(theta > 1e-12, r / np.maximum(theta, 1e-300), 0.0)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    kmat = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], axis=-1).reshape(r.shape[:-1] + (3, 3))
    s, c = np.sin(theta)[..., None], np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), kmat.shape)
    return eye + s * kmat + (1.0 - c) * (kmat @ kmat)


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of a rotation matrix (3, 3); exact near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    if theta < 1e-8:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        sym = (R + np.eye(3)) / 2.0
        axis = sym[np.argmax(np.diag(sym))]
        axis = axis / np.linalg.norm(axis)
        return axis * theta
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w * (theta / (2.0 * np.sin(theta)))


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV distortion (k1, k2, p1, p2, k3) to normalised coordinates (..., 2).

    `dist` is (5,) or broadcastable as (..., 5) against xy's leading axes.
    """
    d = np.asarray(dist, dtype=np.float64)
    k1, k2, p1, p2, k3 = (d[..., i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray, tol: float = 1e-12, max_newton: int = 8) -> np.ndarray:
    """Invert `distort_normalized`: two fixed-point steps (OpenCV's method) for a start, then Newton's method until
    the distortion of the estimate matches the input within `tol` (normalised units; 1e-12 ≈ 1e-9 px).
    Written out element-wise on x and y: this runs on every detection of every view.
    """
    d = np.asarray(dist, dtype=np.float64)
    xy_d = np.asarray(xy_d, dtype=np.float64)
    if not np.any(d):
        return xy_d.copy()
    k1, k2, p1, p2, k3 = (d[..., i] for i in range(5))
    xd, yd = xy_d[..., 0], xy_d[..., 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(2):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = ((xd - 2.0 * p1 * x * y - p2 * (r2 + 2.0 * x * x)) / radial,
                (yd - p1 * (r2 + 2.0 * y * y) - 2.0 * p2 * x * y) / radial)
    for _ in range(max_newton):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        if not np.nanmax(np.abs(fx) + np.abs(fy), initial=0.0) > tol:
            break
        a = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
        b = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
        c = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * c - b * b  # the Jacobian is symmetric
        det = np.where(np.abs(det) > 1e-12, det, np.inf)  # singular: no step
        x, y = x - (c * fx - b * fy) / det, y - (a * fy - b * fx) / det
    return np.stack([x, y], axis=-1)


@dataclass
class Camera:
    """One calibrated camera. R, t map world to camera coordinates; dist is (k1, k2, p1, p2, k3)."""

    K: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 0
    height: int = 0
    name: str = ""

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size > 5:
            raise ValueError(f"camera {self.name!r}: {dist.size} distortion coefficients; only 5 are supported")
        self.dist = np.pad(dist, (0, 5 - dist.size))
        self.width, self.height = int(self.width), int(self.height)

    # -- validation -------------------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise ValueError if the parameters cannot describe a real camera."""
        who = f"camera {self.name!r}"
        for label, arr in (("K", self.K), ("R", self.R), ("t", self.t), ("dist", self.dist)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{who}: {label} has non-finite values")
        if np.abs(self.K[:2]).max() > MAX_PIXELS:
            raise ValueError(f"{who}: K has a focal length or principal point beyond {MAX_PIXELS:g} px "
                             f"({np.abs(self.K[:2]).max():.3g})")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or abs(np.linalg.det(self.K)) < 1e-12:
            raise ValueError(f"{who}: K is singular or has a non-positive focal length")
        if np.abs(self.t).max() > MAX_TRANSLATION:
            raise ValueError(f"{who}: t is beyond {MAX_TRANSLATION:g} world units ({np.abs(self.t).max():.3g})")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-5) or np.linalg.det(self.R) < 0:
            raise ValueError(f"{who}: R is not a rotation matrix")
        if self.width < 0 or self.height < 0:
            raise ValueError(f"{who}: negative image size {self.width}x{self.height}")

    # -- geometry ---------------------------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, -Rᵀt."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """3x4 projection matrix K[R|t] (for undistorted pixels)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    @property
    def rvec(self) -> np.ndarray:
        return matrix_to_rodrigues(self.R)

    def _via_rig(self, method: str, arr: np.ndarray, out_dim: int) -> np.ndarray:
        """Apply a vectorised Rig method to (..., d) inputs of this one camera."""
        arr = np.asarray(arr, dtype=np.float64)
        flat = arr.reshape(1, -1, arr.shape[-1])  # (V=1, P, d)
        out = getattr(Rig([self]), method)(flat)
        return out.reshape(arr.shape[:-1] + (out_dim,))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (..., 2) of world points (..., 3), distortion included; NaN behind the camera."""
        arr = np.asarray(points, dtype=np.float64)
        return Rig([self]).project(arr.reshape(-1, 3))[0].reshape(arr.shape[:-1] + (2,))

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Remove lens distortion: distorted pixels (..., 2) -> ideal pinhole pixels (..., 2)."""
        return self._via_rig("undistort_pixels", pixels, 2)

    def distort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Inverse of `undistort_pixels`."""
        return self._via_rig("distort_pixels", pixels, 2)

    def scaled(self, factor: float) -> Camera:
        """The same camera with images resized by `factor` (pixel-centre convention)."""
        K = self.K.copy()
        K[:2] *= factor
        K[0, 2] = (self.K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * factor - 0.5
        return Camera(K, self.R, self.t, self.dist, round(self.width * factor), round(self.height * factor),
                      self.name)


class Rig(Sequence[Camera]):
    """An ordered set of cameras with their parameters stacked, for vectorised geometry over views.

    Shapes: K (V, 3, 3), R (V, 3, 3), t (V, 3), dist (V, 5), sizes (V, 2) as (width, height).
    """

    def __init__(self, cameras: Iterable[Camera]):
        self.cameras: list[Camera] = list(cameras)
        if not self.cameras:
            raise ValueError("a rig needs at least one camera")
        self.K = np.stack([c.K for c in self.cameras])
        self.R = np.stack([c.R for c in self.cameras])
        self.t = np.stack([c.t for c in self.cameras])
        self.dist = np.stack([c.dist for c in self.cameras])
        self.sizes = np.array([(c.width, c.height) for c in self.cameras], dtype=np.int64)
        with np.errstate(invalid="ignore", over="ignore"):  # non-finite cameras are reported by validate()
            self.P = self.K @ np.concatenate([self.R, self.t[:, :, None]], axis=2)  # (V, 3, 4)
            self.centers = -np.einsum("vji,vj->vi", self.R, self.t)  # (V, 3)
        self.has_distortion = bool(np.any(self.dist))

    @classmethod
    def of(cls, cameras: Rig | Iterable[Camera]) -> Rig:
        return cameras if isinstance(cameras, Rig) else cls(cameras)

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return Rig(self.cameras[i])
        return self.cameras[i]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def subset(self, indices: Sequence[int]) -> Rig:
        return Rig([self.cameras[i] for i in indices])

    def validate(self) -> None:
        if getattr(self, "_valid", False):  # the stacked arrays are made once, at construction: so is the check
            return
        for cam in self.cameras:
            cam.validate()
        self._valid = True

    # -- geometry ---------------------------------------------------------------------------------------
    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """Camera coordinates (..., V, P, 3) of world points (..., P, 3)."""
        X = np.asarray(points, dtype=np.float64)
        return np.einsum("vij,...pj->...vpi", self.R, X) + self.t[:, None, :]

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixels (..., V, P, 2) of world points (..., P, 3) in every view; NaN behind a camera."""
        Xc = self.to_camera(points)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = Xc[..., :2] / np.where(z > _EPS_DEPTH, z, np.nan)[..., None]
        if self.has_distortion:
            xy = distort_normalized(xy, self.dist[:, None, :])
        return self._normalized_to_pixels(xy)

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Depth along each optical axis (..., V, P) of world points (..., P, 3)."""
        return self.to_camera(points)[..., 2]

    def _normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        K = self.K[:, None]  # (V, 1, 3, 3) broadcasting over points
        u = K[..., 0, 0] * xy[..., 0] + K[..., 0, 1] * xy[..., 1] + K[..., 0, 2]
        v = K[..., 1, 1] * xy[..., 1] + K[..., 1, 2]
        return np.stack([u, v], axis=-1)

    def _pixels_to_normalized(self, pixels: np.ndarray) -> np.ndarray:
        K = self.K[:, None]
        y = (pixels[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
        x = (pixels[..., 0] - K[..., 0, 2] - K[..., 0, 1] * y) / K[..., 0, 0]
        return np.stack([x, y], axis=-1)

    def normalized_undistorted(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal normalised image coordinates (..., V, P, 2) (z = 1 plane) of distorted pixels (..., V, P, 2)."""
        xy = self._pixels_to_normalized(np.asarray(pixels, dtype=np.float64))
        return undistort_normalized(xy, self.dist[:, None, :]) if self.has_distortion else xy

    def normalized_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Ideal pixels (..., V, P, 2) of normalised image coordinates (..., V, P, 2)."""
        return self._normalized_to_pixels(np.asarray(xy, dtype=np.float64))

    def normalized_to_rays(self, xy: np.ndarray) -> np.ndarray:
        """Unit world directions (..., V, P, 3) of normalised image coordinates (..., V, P, 2)."""
        d_cam = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)
        d_world = d_cam @ self.R  # row vectors: (Rᵀ d)ᵀ = dᵀ R, batched over views
        return d_world / np.sqrt(np.sum(d_world * d_world, axis=-1, keepdims=True))

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels (..., V, P, 2) from distorted pixels (..., V, P, 2)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        if not self.has_distortion:
            return pixels.copy()
        return self._normalized_to_pixels(self.normalized_undistorted(pixels))

    def distort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., V, P, 2) from ideal pinhole pixels (..., V, P, 2)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        if not self.has_distortion:
            return pixels.copy()
        xy = distort_normalized(self._pixels_to_normalized(pixels), self.dist[:, None, :])
        return self._normalized_to_pixels(xy)

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(..., V, P) bool: pixels inside each view's image (finite and within its width and height)."""
        w = self.sizes[:, 0][:, None].astype(np.float64)
        h = self.sizes[:, 1][:, None].astype(np.float64)
        x, y = pixels[..., 0], pixels[..., 1]
        with np.errstate(invalid="ignore"):
            return (x >= -0.5 - margin) & (x < w - 0.5 + margin) & (y >= -0.5 - margin) & (y < h - 0.5 + margin)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """R, t (world → camera, OpenCV axes: +z forward, +y down) for a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along `up`: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """K with square pixels and the principal point at the image centre (pixel-centre convention)."""
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
