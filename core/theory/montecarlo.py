"""Monte Carlo check of Result 1 (Simon et al., CVPR 2017, Section 5) on a real rig.

Uniform random detections are thrown into every view of a rig (`dome_rig`) and counted when the project's
triangulator accepts a point with ≥ n inliers: the empirical counterpart of `core.theory.false_triangulation`.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.camera import Camera, Rig, intrinsics, look_at
from core.reprojection import reprojection_error
from core.theory.binomial import as_int_array
from core.theory.results import check_geometry, check_views_inliers, false_triangulation


def dome_rig(views: int, width: int = 368, *, radius: float = 250.0, field: float = 40.0,
             elevation_deg: tuple[float, float] = (-20.0, 60.0), seed: int | None = 0) -> Rig:
    """V cameras on a dome of `radius` (cm) around the origin, all looking at it, with w×w images.

    The focal length makes each image span `field` cm at the origin: like the detector's hand crop (w = 368 covering
    ≈ 2.2 hand sizes) rather than a whole HD frame. Camera directions follow a Fibonacci spiral between the two
    elevations (Panoptic-like: all around, mostly above the subject); `seed` jitters them (None: none).
    """
    V = int(as_int_array(views, "views", 2))
    if radius <= 0 or field <= 0:
        raise ValueError("radius and field must be positive")
    rng = np.random.default_rng(seed)
    i = np.arange(V) + 0.5
    lo, hi = np.sin(np.radians(elevation_deg[0])), np.sin(np.radians(elevation_deg[1]))
    z = lo + (hi - lo) * i / V
    az = np.pi * (1 + 5**0.5) * i
    if seed is not None:
        az = az + rng.uniform(-0.1, 0.1, V)
    r = np.sqrt(1 - z * z)
    eyes = radius * np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)
    focal = width * radius / field
    K = intrinsics(focal, width, width)
    cams = []
    for v, eye in enumerate(eyes):
        R, t = look_at(eye, np.zeros(3), up=(0.0, 0.0, 1.0))
        cams.append(Camera(K, R, t, width=width, height=width, name=f"{v:02d}"))
    return Rig(cams)


@dataclass
class MonteCarlo:
    """Empirical false-triangulation rate: `count` of `trials` random points were accepted with ≥ n inliers."""

    count: int
    trials: int
    inliers: int
    sigma: float
    views: int
    width: int

    @property
    def rate(self) -> float:
        return self.count / self.trials

    @property
    def stderr(self) -> float:
        """Binomial standard error of `rate` (uses a Wilson-style floor so a zero count is not 'exact')."""
        r = (self.count + 0.5) / (self.trials + 1.0)
        return math.sqrt(r * (1 - r) / self.trials)

    def interval(self, z: float = 3.0) -> tuple[float, float]:
        """Wilson score interval for the rate at z standard deviations."""
        n, p = self.trials, self.rate
        den = 1 + z * z / n
        c = (p + z * z / (2 * n)) / den
        h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
        return max(0.0, c - h), min(1.0, c + h)

    @property
    def theory(self) -> float:
        return float(false_triangulation(self.views, self.inliers, self.sigma, self.width))


def random_detections(rig: Rig, trials: int, rng: np.random.Generator) -> np.ndarray:
    """(trials, V, 2) pixels uniform over each view's image (pixel-centre convention: [−0.5, w − 0.5))."""
    sizes = rig.sizes.astype(np.float64)  # (V, 2) width, height
    return rng.random((trials, len(rig), 2)) * sizes[None] - 0.5


def monte_carlo_false_triangulation(rig: Rig, inliers: int, sigma: float, trials: int, *, seed: int = 0,
                                    triangulator: Callable | None = None, all_pairs: bool = True,
                                    batch: int = 2000) -> MonteCarlo:
    """Fraction of uniform random detections (one per view, confidence 1) that the triangulator accepts.

    The triangulator defaults to `core.triangulate.triangulate` run per point (groups="points") with
    min_inliers = n and threshold σ. With `all_pairs` every view pair is a RANSAC hypothesis (when the triangulator
    takes `max_hypotheses`), which is what Result 1 counts; all_pairs=False keeps the triangulator's default budget.
    The images must be square (w × w) for the comparison with Result 1 to make sense.
    """
    V = len(rig)
    check_views_inliers(V, inliers)
    w = int(rig.sizes[0, 0])
    if np.any(rig.sizes != w):
        raise ValueError("monte_carlo_false_triangulation: the theory needs square w×w images of one size")
    check_geometry(sigma, w)
    trials = int(as_int_array(trials, "trials", 1))
    if triangulator is None:
        from core.triangulate import triangulate as triangulator  # lazy: keeps the analytic part importable alone
    kwargs = dict(conf_threshold=0.2, sigma=float(sigma), min_inliers=int(inliers), groups="points")
    params = inspect.signature(triangulator).parameters
    if all_pairs and "max_hypotheses" in params:
        # Generous on purpose: core.triangulate tries every pair only while C(V, 2) <= max_hypotheses / 4.
        kwargs["max_hypotheses"] = 4 * (V * (V - 1) // 2)
    if "seed" in params:
        kwargs["seed"] = seed
    rng = np.random.default_rng(seed)
    count = 0
    done = 0
    while done < trials:
        m = min(batch, trials - done)
        pts = random_detections(rig, m, rng)[:, :, None, :]  # (F, V, 1, 2): one keypoint per frame
        conf = np.ones(pts.shape[:3])
        res = triangulator(pts, conf, rig, **kwargs)
        count += int(np.sum(np.all(np.isfinite(res.points3d), axis=-1)))
        done += m
    return MonteCarlo(count=count, trials=trials, inliers=int(inliers), sigma=float(sigma), views=V, width=w)


def exhaustive_false_triangulation(rig: Rig, inliers: int, sigma: float, trials: int, *, seed: int = 0,
                                   batch: int | None = None) -> MonteCarlo:
    """Reference counter independent of any RANSAC: a trial is a false triangulation when some view pair's
    linear (DLT, normalised coordinates) triangulation lies in front of both cameras and reprojects within σ in
    at least n views, the pair's own two included. Same uniform detections as `monte_carlo_false_triangulation`
    for the same seed.
    """
    V = len(rig)
    check_views_inliers(V, inliers)
    w = int(rig.sizes[0, 0])
    check_geometry(sigma, w)
    if rig.has_distortion:
        raise ValueError("exhaustive_false_triangulation supports distortion-free rigs only")
    ia, ib = np.triu_indices(V, 1)
    C = len(ia)
    batch = batch or max(1, 2_000_000 // (C * V))
    rng = np.random.default_rng(seed)
    # Normalised world frame for conditioning.
    c0 = rig.centers.mean(axis=0)
    s0 = float(np.sqrt(np.mean(np.sum((rig.centers - c0) ** 2, axis=1)))) or 1.0
    Rt = np.concatenate([rig.R, (rig.t + np.einsum("vij,j->vi", rig.R, c0))[:, :, None] / s0], axis=2)  # (V, 3, 4)
    Pn = rig.K @ Rt
    count = 0
    done = 0
    while done < trials:
        m = min(batch, trials - done)
        x = random_detections(rig, m, rng)  # (m, V, 2)
        rows = x[..., :, None] * Pn[None, :, 2:3, :] - Pn[None, :, :2, :]  # (m, V, 2, 4)
        A = np.concatenate([rows[:, ia], rows[:, ib]], axis=2)  # (m, C, 4, 4)
        _, _, vt = np.linalg.svd(A)
        Xh = vt[..., -1, :]  # (m, C, 4) in the normalised frame
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            X = Xh[..., :3] / Xh[..., 3:4] * s0 + c0  # (m, C, 3) world
        # NaN (never an inlier) where the point lies behind a camera or at infinity
        with np.errstate(invalid="ignore"):
            inl = reprojection_error(rig, X, x[:, :, None]).transpose(0, 2, 1) < sigma  # (m, C, V)
        pair_ok = inl[:, np.arange(C), ia] & inl[:, np.arange(C), ib]
        hit = np.any(pair_ok & (inl.sum(axis=-1) >= inliers), axis=1)
        count += int(hit.sum())
        done += m
    return MonteCarlo(count=count, trials=trials, inliers=int(inliers), sigma=float(sigma), views=V, width=w)
