"""Robust multiview triangulation (paper §3.1): RANSAC over views, per keypoint or per finger, then refinement.

Pipeline for a batch of frames (F, V, P, 2):
1. undistort every detection once; a view is a *candidate* for a group (a keypoint, or the 4 keypoints of a finger)
   when all of the group's detections are finite and have confidence > λ;
2. hypotheses come from view pairs (all pairs for small rigs; for large rigs the pairs among the most confident
   views plus seeded random pairs), each triangulated in closed form from the two rays (midpoint);
3. a view is an inlier of a hypothesis when its (group-mean) reprojection error is below σ; the hypothesis with the
   most inliers wins (ties: lower mean error);
4. the winner's inliers are refined by Gauss–Newton on the summed squared reprojection error, distortion included,
   inliers are re-evaluated once at the refined point and refined again; fewer than `min_inliers` gives NaN.
Everything is vectorised over frames, groups, hypotheses and views; only fixed-size chunks are looped over.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from core.camera import Camera, Rig
from core.skeleton import FINGERS, NUM_KEYPOINTS

_CHUNK_ELEMENTS = 4_000_000  # bound on N × H × V per chunk (memory ~ a few hundred MB at most)
_PARALLEL_EPS = 1e-9


@dataclass
class Triangulation:
    """Result of `triangulate` for F frames, V views, P keypoints.

    points3d (F, P, 3) world units, NaN where triangulation failed; inliers (F, V, P) bool;
    reproj_error (F, P) mean reprojection error in pixels over the inlier views (NaN where failed);
    n_inliers (F, P) int; residuals (F, V, P) reprojection error in every view with a finite detection
    (NaN elsewhere, or where the point failed).
    """

    points3d: np.ndarray
    inliers: np.ndarray
    reproj_error: np.ndarray
    n_inliers: np.ndarray
    residuals: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(F, P) bool: keypoints that were triangulated."""
        return np.all(np.isfinite(self.points3d), axis=-1)

    def frames(self, rows: np.ndarray) -> Triangulation:
        """The triangulation of a subset of frames (`rows`: indices or a boolean mask over F)."""
        return Triangulation(self.points3d[rows], self.inliers[rows], self.reproj_error[rows], self.n_inliers[rows],
                             self.residuals[rows])

    def score(self, conf: np.ndarray) -> np.ndarray:
        """Eq. 7, per frame (F,): the sum of inlier detection confidences over all keypoints."""
        c = np.nan_to_num(np.asarray(conf, dtype=np.float64), nan=0.0)
        return np.sum(np.where(self.inliers, c, 0.0), axis=(1, 2))


# -- linear triangulation ---------------------------------------------------------------------------------------------
def _world_normalisation(centers: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale of a rig, so homogeneous DLT systems are well conditioned whatever the world units."""
    c = centers.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((centers - c) ** 2, axis=1)))) or 1.0
    return c, s


def dlt(points2d: np.ndarray, projections: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Confidence-weighted linear (DLT) triangulation.

    points2d (..., V, 2) ideal (undistorted) pixels; projections (V, 3, 4) or (..., V, 3, 4); weights (..., V),
    zero (or a non-finite point) drops a view. Returns (..., 3); NaN where fewer than two views have weight.
    """
    x = np.asarray(points2d, dtype=np.float64)
    Pm = np.asarray(projections, dtype=np.float64)
    if x.shape[-1] != 2:
        raise ValueError(f"dlt: points2d must end in 2 (x, y), got shape {x.shape}")
    V = x.shape[-2]
    if Pm.shape[-3:] != (V, 3, 4):
        raise ValueError(f"dlt: projections must be (..., {V}, 3, 4) for {V} views, got {Pm.shape}")
    w = np.ones(x.shape[:-1]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != x.shape[:-1]:
        raise ValueError(f"dlt: weights shape {w.shape} does not match points2d {x.shape[:-1]}")
    finite = np.all(np.isfinite(x), axis=-1) & np.isfinite(w) & (w > 0)
    w = np.where(finite, w, 0.0)
    x = np.where(finite[..., None], x, 0.0)
    # Condition: scale pixels by each camera's focal length and the world by a similarity transform.
    rows_x = x[..., 0:1] * Pm[..., 2, :] - Pm[..., 0, :]  # (..., V, 4)
    rows_y = x[..., 1:2] * Pm[..., 2, :] - Pm[..., 1, :]
    # Pixel rows scale with the focal length: divide it out so views weigh by `weights` alone.
    scale = w / np.maximum(np.linalg.norm(Pm[..., 0, :3], axis=-1), 1e-300)
    A = np.concatenate([rows_x * scale[..., None], rows_y * scale[..., None]], axis=-2)  # (..., 2V, 4)
    M = A.swapaxes(-1, -2) @ A
    _, vecs = np.linalg.eigh(M)
    X = vecs[..., :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = X[..., :3] / X[..., 3:4]
    enough = np.sum(finite, axis=-1) >= 2
    return np.where(enough[..., None], out, np.nan)


def _normalised_rig(rig: Rig) -> tuple[np.ndarray, np.ndarray, float]:
    """Projection matrices for ideal pixels in a normalised world frame, plus that frame's centre and scale."""
    c, s = _world_normalisation(rig.centers)
    T_inv = np.eye(4)
    T_inv[:3, :3] *= s
    T_inv[:3, 3] = c
    return rig.P @ T_inv, c, s


def triangulate_dlt(points2d: np.ndarray, rig: Rig | Iterable[Camera], weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted DLT of distorted pixel detections (..., V, P, 2) with weights (..., V, P) → (..., P, 3)."""
    rig = Rig.of(rig)
    u = rig.undistort_pixels(np.asarray(points2d, dtype=np.float64))
    Pn, c, s = _normalised_rig(rig)
    w = None if weights is None else np.moveaxis(np.asarray(weights, dtype=np.float64), -2, -1)
    Xn = dlt(np.moveaxis(u, -3, -2), Pn, w)
    return Xn * s + c


# -- input checks ---------------------------------------------------------------------------------------------------
def _check_inputs(points2d, conf, rig, groups) -> tuple[np.ndarray, np.ndarray, Rig]:
    pts = np.asarray(points2d, dtype=np.float64)
    if pts.ndim != 4 or pts.shape[-1] != 2:
        raise ValueError(f"points2d must have shape (F, V, P, 2), got {pts.shape}")
    c = np.asarray(conf, dtype=np.float64)
    if c.shape != pts.shape[:-1]:
        raise ValueError(f"conf must have shape (F, V, P) = {pts.shape[:-1]}, got {c.shape}")
    try:
        rig = Rig.of(rig)
    except TypeError:
        raise ValueError("rig must be a Rig or a sequence of Camera") from None
    if len(rig) != pts.shape[1]:
        raise ValueError(f"rig has {len(rig)} cameras but points2d has {pts.shape[1]} views")
    rig.validate()
    if groups == "fingers" and pts.shape[2] != NUM_KEYPOINTS:
        raise ValueError(f'groups="fingers" needs P = {NUM_KEYPOINTS} hand keypoints, got P = {pts.shape[2]}')
    if groups not in ("fingers", "points"):
        raise ValueError(f'groups must be "fingers" or "points", got {groups!r}')
    return pts, c, rig


def _group_index(groups: str, P: int) -> list[np.ndarray]:
    """Keypoint indices per group, bucketed by group size so each bucket is one dense array (n_groups, G)."""
    if groups == "points":
        return [np.arange(P)[:, None]]
    return [np.array([[0]]), np.array(FINGERS)]


# -- RANSAC ---------------------------------------------------------------------------------------------------------
def _pairs_all(V: int) -> np.ndarray:
    return np.array(list(combinations(range(V), 2)), dtype=np.int64).reshape(-1, 2)


def _pairs_top(k: int) -> np.ndarray:
    """Rank pairs (r1 < r2 < k) among the candidates sorted by confidence."""
    return _pairs_all(k)


def _pairs_random(n_cand: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n random distinct rank pairs per row (N, n, 2), uniform among each row's n_cand candidates."""
    nc = np.maximum(n_cand, 2)[:, None]
    a = np.floor(rng.random((len(n_cand), n)) * nc).astype(np.int64)
    b = (a + 1 + np.floor(rng.random((len(n_cand), n)) * (nc - 1)).astype(np.int64)) % nc
    return np.stack([a, b], axis=-1)


def _midpoints(o1, d1, o2, d2):
    """Closest points between ray pairs; NaN where the rays are (nearly) parallel or the point is behind a camera."""
    w0 = o1 - o2
    a = np.sum(d1 * d1, -1)
    b = np.sum(d1 * d2, -1)
    c = np.sum(d2 * d2, -1)
    d = np.sum(d1 * w0, -1)
    e = np.sum(d2 * w0, -1)
    den = a * c - b * b
    ok = den > _PARALLEL_EPS * a * c
    den = np.where(ok, den, 1.0)
    s = (b * e - c * d) / den
    t = (a * e - b * d) / den
    X = 0.5 * ((o1 + s[..., None] * d1) + (o2 + t[..., None] * d2))
    ok &= (s > 0) & (t > 0)
    return np.where(ok[..., None], X, np.nan)


def _score_hypotheses(u, cand, rays, centers, Pn, view_a, view_b, sigma):
    """Inlier masks (N, H, V) and keys (N, H) of the hypotheses from view pairs view_a/view_b (N, H).

    The key ranks by inlier count, ties broken by lower mean inlier error.
    """
    N, V, G, _ = u.shape
    H = view_a.shape[1]
    rows = np.arange(N)[:, None]
    pair_ok = cand[rows, view_a] & cand[rows, view_b]
    X = _midpoints(centers[view_a][:, :, None], rays[rows, view_a], centers[view_b][:, :, None], rays[rows, view_b])
    pair_ok &= np.all(np.isfinite(X), axis=(-1, -2))
    # Project every hypothesis into every view with one GEMM; float32 is ample for errors of a few pixels.
    Xh = np.concatenate([np.where(pair_ok[..., None, None], X, 0.0), np.ones(X.shape[:-1] + (1,))], axis=-1)
    h = (Xh.reshape(-1, 4).astype(np.float32) @ Pn.reshape(V * 3, 4).T.astype(np.float32)).reshape(N, H, G, V, 3)
    z = h[..., 2]
    z = np.where(z > 0, z, np.float32(np.nan))
    u32 = u.astype(np.float32).transpose(0, 2, 1, 3)[:, None]  # (N, 1, G, V, 2)
    dx = h[..., 0] / z - u32[..., 0]
    dy = h[..., 1] / z - u32[..., 1]
    if G == 1:
        err2 = (dx * dx + dy * dy)[:, :, 0]  # (N, H, V) squared error
        inl = cand[:, None, :] & (err2 < sigma * sigma)
        err = np.sqrt(err2)
    else:
        err = np.sqrt(dx * dx + dy * dy).mean(axis=2)  # (N, H, V) group-mean error
        inl = cand[:, None, :] & (err < sigma)
    inl &= pair_ok[..., None]
    count = inl.sum(axis=-1)
    mean_err = np.sum(np.where(inl, err, 0.0), -1) / np.maximum(count, 1)
    return inl, count - mean_err / (sigma * 1.0001)


def _ransac(u: np.ndarray, cand: np.ndarray, score_conf: np.ndarray, rig: Rig, Pn: np.ndarray, c0: np.ndarray,
            s0: float, rays: np.ndarray, sigma: float, max_hypotheses: int, rng: np.random.Generator) -> np.ndarray:
    """Best hypothesis inlier masks (N, V) for groups u (N, V, G, 2) of ideal pixels; rays (N, V, G, 3) unit dirs.

    Small rigs try every view pair. Large rigs first try the pairs among the most confident views; rows where that
    leaves no clear majority of the candidates as inliers go on to seeded random pairs.
    """
    N, V, G, _ = u.shape
    centers = (rig.centers - c0) / s0  # (V, 3)
    rows = np.arange(N)[:, None]
    if V * (V - 1) // 2 <= max_hypotheses // 4:
        pairs = _pairs_all(V)
        va, vb = (np.broadcast_to(pairs[:, i], (N, len(pairs))) for i in (0, 1))
        inl, key = _score_hypotheses(u, cand, rays, centers, Pn, va, vb, sigma)
        return inl[np.arange(N), np.argmax(key, axis=1)]
    order = np.argsort(-np.where(cand, score_conf, -np.inf), axis=1, kind="stable")
    n_cand = cand.sum(axis=1)
    k = 2
    while (k + 1) * k // 2 <= max_hypotheses // 4:
        k += 1
    top = _pairs_top(k)
    inl, key = _score_hypotheses(u, cand, rays, centers, Pn, order[:, top[:, 0]], order[:, top[:, 1]], sigma)
    best = np.argmax(key, axis=1)
    best_inl, best_key = inl[np.arange(N), best], key[np.arange(N), best]
    unsure = np.flatnonzero(best_inl.sum(axis=1) * 2 <= n_cand)
    if unsure.size:
        rp = _pairs_random(n_cand[unsure], max_hypotheses - len(top), rng)
        o = order[unsure]
        r = np.arange(unsure.size)[:, None]
        inl2, key2 = _score_hypotheses(u[unsure], cand[unsure], rays[unsure], centers, Pn, o[r, rp[..., 0]],
                                       o[r, rp[..., 1]], sigma)
        b2 = np.argmax(key2, axis=1)
        better = key2[np.arange(unsure.size), b2] > best_key[unsure]
        best_inl[unsure[better]] = inl2[np.arange(unsure.size), b2][better]
    del rows
    return best_inl


# -- refinement -----------------------------------------------------------------------------------------------------
def _reproject_full(rig: Rig, X: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Distorted pixels (N, V, G, 2) and, optionally, their Jacobians (N, V, G, 2, 3) for world points X (N, G, 3).

    Written out element-wise: stacks of tiny matrix products are slow in numpy.
    """
    R = rig.R[None, :, None]  # (1, V, 1, 3, 3)
    N, G, _ = X.shape
    V = len(rig)
    # One GEMM for all views: (N·G, 3) @ (3, V·3).
    Xc = (X.reshape(-1, 3) @ rig.R.transpose(2, 0, 1).reshape(3, V * 3)).reshape(N, G, V, 3).transpose(0, 2, 1, 3)
    Xc = Xc + rig.t[None, :, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = 1.0 / np.where(Xc[..., 2] > 1e-12, Xc[..., 2], np.nan)
    x, y = Xc[..., 0] * inv_z, Xc[..., 1] * inv_z
    K = rig.K[None, :, None]
    fx, skew, cx, fy, cy = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2], K[..., 1, 1], K[..., 1, 2]
    if rig.has_distortion:
        d = rig.dist[None, :, None, :]
        k1, k2, p1, p2, k3 = (d[..., i] for i in range(5))
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    else:
        xd, yd = x, y
    uv = np.stack([fx * xd + skew * yd + cx, fy * yd + cy], axis=-1)
    if not jacobian:
        return uv, None
    if rig.has_distortion:
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        j00 = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
        j01 = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        j10 = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        j11 = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
    else:
        j00 = j11 = np.ones_like(x)
        j01 = j10 = np.zeros_like(x)
    m00, m01 = fx * j00 + skew * j10, fx * j01 + skew * j11
    m10, m11 = fy * j10, fy * j11
    # d(x, y)/dX = [(R0 - x R2) / z, (R1 - y R2) / z]
    a = (R[..., 0, :] - x[..., None] * R[..., 2, :]) * inv_z[..., None]
    b = (R[..., 1, :] - y[..., None] * R[..., 2, :]) * inv_z[..., None]
    J = np.stack([m00[..., None] * a + m01[..., None] * b, m10[..., None] * a + m11[..., None] * b], axis=-2)
    return uv, J


def _refine(rig: Rig, X: np.ndarray, obs: np.ndarray, mask: np.ndarray,
            steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Newton on the summed squared reprojection error (distortion included) over masked views, per point.

    X (N, G, 3) starts from the linear solution, which is already close, so two steps converge to well below the
    detection noise. obs (N, V, G, 2) distorted pixels, mask (N, V, G). Points whose cost rose keep their start.
    Returns the refined points and their reprojections (N, V, G, 2).
    """
    X_start = X
    uv, J = _reproject_full(rig, X)
    m = mask & np.all(np.isfinite(uv), axis=-1)
    cost_start = np.sum(np.where(m[..., None], uv - obs, 0.0) ** 2, axis=(1, 3))
    uv_start = uv
    for it in range(steps):
        m = mask & np.all(np.isfinite(uv), axis=-1)
        r = np.where(m[..., None], uv - obs, 0.0)
        N, V, G = m.shape
        Jm = np.where(m[..., None, None], J, 0.0).transpose(0, 2, 1, 3, 4).reshape(N, G, V * 2, 3)
        JmT = Jm.swapaxes(-1, -2)
        JtJ = JmT @ Jm
        Jtr = (JmT @ r.transpose(0, 2, 1, 3).reshape(N, G, V * 2, 1))[..., 0]
        JtJ += 1e-9 * (np.trace(JtJ, axis1=-2, axis2=-1)[..., None, None] + 1e-12) * np.eye(3)
        X = X - np.nan_to_num(np.linalg.solve(JtJ, Jtr[..., None])[..., 0])
        uv, J = _reproject_full(rig, X, jacobian=it < steps - 1)
    m = mask & np.all(np.isfinite(uv), axis=-1)
    cost = np.sum(np.where(m[..., None], uv - obs, 0.0) ** 2, axis=(1, 3))
    worse = ~(cost <= cost_start) | np.any(m != (mask & np.all(np.isfinite(uv_start), axis=-1)), axis=1)
    if np.any(worse):  # rare: a degenerate inlier set; keep the linear solution
        X = np.where(worse[..., None], X_start, X)
        uv = np.where(worse[:, None, :, None], uv_start, uv)
    return X, uv


# -- public API -----------------------------------------------------------------------------------------------------
def triangulate(points2d: np.ndarray, conf: np.ndarray, rig: Rig | Iterable[Camera], *, conf_threshold: float = 0.2,
                sigma: float = 4.0, min_inliers: int = 3, groups: str = "fingers", max_hypotheses: int = 60,
                seed: int = 0) -> Triangulation:
    """Robust triangulation of detections (F, V, P, 2) with confidences (F, V, P) in a calibrated rig.

    groups="fingers": the wrist alone and each finger's 4 keypoints together (P must be 21), a view being an inlier
    when the finger's mean reprojection error is below `sigma`; groups="points": every keypoint alone (any P).
    Non-finite detections are treated as missing. See the module docstring for the algorithm.
    """
    pts, conf, rig = _check_inputs(points2d, conf, rig, groups)
    if sigma <= 0 or not np.isfinite(sigma):
        raise ValueError(f"sigma must be a positive number of pixels, got {sigma}")
    if min_inliers < 2:
        raise ValueError(f"min_inliers must be at least 2, got {min_inliers}")
    F, V, P, _ = pts.shape
    rng = np.random.default_rng(seed)
    finite = np.all(np.isfinite(pts), axis=-1)
    conf = np.where(np.isfinite(conf), conf, 0.0)
    xy = rig.normalized_undistorted(np.where(finite[..., None], pts, 0.0))  # (F, V, P, 2), undistorted once
    u = np.where(finite[..., None], rig.normalized_to_pixels(xy), np.nan)  # ideal pixels
    dirs = rig.normalized_to_rays(xy)  # (F, V, P, 3) unit world directions
    Pn, c0, s0 = _normalised_rig(rig)

    points3d = np.full((F, P, 3), np.nan)
    inliers = np.zeros((F, V, P), bool)
    proj = np.full((F, V, P, 2), np.nan)  # reprojections of the triangulated points
    for idx in _group_index(groups, P):
        n_groups, G = idx.shape
        # (F, V, n_groups, G, ...) → rows N = F × n_groups
        ug = u[:, :, idx].transpose(0, 2, 1, 3, 4).reshape(F * n_groups, V, G, 2)
        og = pts[:, :, idx].transpose(0, 2, 1, 3, 4).reshape(F * n_groups, V, G, 2)
        dg = dirs[:, :, idx].transpose(0, 2, 1, 3, 4).reshape(F * n_groups, V, G, 3)
        cg = conf[:, :, idx].transpose(0, 2, 1, 3).reshape(F * n_groups, V, G)
        fg = finite[:, :, idx].transpose(0, 2, 1, 3).reshape(F * n_groups, V, G)
        cand = np.all(fg & (cg > conf_threshold), axis=-1)  # (N, V)
        N = F * n_groups
        H = min(max_hypotheses, V * (V - 1) // 2)
        chunk = max(1, _CHUNK_ELEMENTS // max(1, H * V * G))
        X_out = np.full((N, G, 3), np.nan)
        inl_out = np.zeros((N, V), bool)
        uv_out = np.full((N, V, G, 2), np.nan)
        for s in range(0, N, chunk):
            sl = slice(s, min(N, s + chunk))
            X_out[sl], inl_out[sl], uv_out[sl] = _solve_groups(
                ug[sl], og[sl], dg[sl], cand[sl], cg[sl].mean(-1), rig, Pn, c0, s0, sigma, min_inliers,
                max_hypotheses, rng)
        cols = idx.ravel()
        points3d[:, cols] = X_out.reshape(F, n_groups * G, 3)
        inliers[:, :, cols] = np.repeat(inl_out.reshape(F, n_groups, V).transpose(0, 2, 1), G, axis=2)
        proj[:, :, cols] = uv_out.reshape(F, n_groups, V, G, 2).transpose(0, 2, 1, 3, 4).reshape(F, V, -1, 2)

    valid = np.all(np.isfinite(points3d), axis=-1)
    residuals = np.where(finite, np.linalg.norm(proj - pts, axis=-1), np.nan)  # NaN where failed or missing
    n_inl = inliers.sum(axis=1)
    with np.errstate(invalid="ignore"):
        reproj = np.where(valid, np.sum(np.where(inliers, residuals, 0.0), axis=1) / np.maximum(n_inl, 1), np.nan)
    return Triangulation(points3d=points3d, inliers=inliers, reproj_error=reproj, n_inliers=n_inl,
                         residuals=residuals)


def _solve_groups(u, obs, dirs, cand, mean_conf, rig, Pn, c0, s0, sigma, min_inliers, max_hypotheses, rng):
    """RANSAC + refinement for one chunk of groups: u/obs (N, V, G, 2), dirs (N, V, G, 3), cand (N, V).

    The final inliers are the candidate views within `sigma` of the refined point; rows whose inlier set changed at
    the refined point are refined once more on the new set. Returns points (N, G, 3), inliers (N, V) and the
    reprojections (N, V, G, 2) of the points.
    """
    N, V, G, _ = u.shape
    inl = _ransac(u, cand, mean_conf, rig, Pn, c0, s0, dirs, sigma, max_hypotheses, rng)
    X = np.full((N, G, 3), np.nan)
    uv_all = np.full((N, V, G, 2), np.nan)
    ok = inl.sum(axis=1) >= min_inliers
    rows = np.flatnonzero(ok)
    for _ in range(2):
        if not rows.size:
            break
        w = np.repeat(inl[rows][:, None, :].astype(np.float64), G, axis=1)  # (n, G, V)
        X0 = dlt(u[rows].transpose(0, 2, 1, 3), Pn, w) * s0 + c0  # linear start on the current inliers
        Xr, uv = _refine(rig, X0, obs[rows], np.broadcast_to(inl[rows][:, :, None], (rows.size, V, G)))
        err = np.linalg.norm(uv - obs[rows], axis=-1).mean(axis=-1)  # (n, V)
        new_inl = cand[rows] & (err < sigma)
        changed = np.any(new_inl != inl[rows], axis=1)
        X[rows], inl[rows], uv_all[rows] = Xr, new_inl, uv
        rows = rows[changed & (new_inl.sum(axis=1) >= min_inliers)]
    ok = (inl.sum(axis=1) >= min_inliers) & np.all(np.isfinite(X), axis=(1, 2))
    X[~ok] = np.nan
    inl[~ok] = False
    uv_all[~ok] = np.nan
    return X, inl, uv_all
