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

groups="fingers" with `regate_joints` (the default) keeps good joints: a view is a candidate per joint; every pair
of views (while C(V,2) ≤ max_hypotheses; else as in 2.) gives each joint a midpoint; the finger's consensus (the
hypothesis with the most joint inliers) picks the views, dropping those where the finger is off as a whole; each
joint then takes, among the finger's hypotheses, the one with most of its own inliers within those views (a joint
the consensus pair got wrong is not lost), and every joint is refined and re-gated on its own residual: a bad joint
leaves the finger's other joints in that view. A joint is an inlier of a view when its residual is below σ and its
finger is not off there, or when the finger's mean residual is below σ (the paper's rule, so every view the paper
counts still counts). A finger is off in a view when at least two of the joints that are not gross outliers there
(below 3 σ) are beyond 1.25 σ and their mean residual is at least σ: one joint far off is that joint's outlier, a
shifted or bent finger drops the finger's view as in the paper. Last, where σ cuts true inliers (the spread of the
inliers' residuals, measured over the batch, puts more than ~1 % of them beyond σ), the final refit widens the gate
to 3 spreads (at most 2 σ); `inliers` are still the views within σ of the refitted point (Eq. 7, the filters), and
the views the refit used are `fit_views`. regate_joints=False is the paper's whole-finger gate.
Everything is vectorised over frames, groups, hypotheses and views; only fixed-size chunks are looped over.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from core.camera import Camera, Rig
from core.reprojection import mean_error, pixel_distance, reprojection_error
from core.segments import line_closest
from core.skeleton import FINGERS, NUM_KEYPOINTS

_CHUNK_ELEMENTS = 4_000_000  # bound on N × H × V per chunk (memory ~ a few hundred MB at most)
_PARALLEL_EPS = 1e-9
_GROSS_GATES = 3.0  # a joint this many gates off in a view is its own outlier, not evidence against its finger
_OFF_GATES = 1.25  # a finger is off in a view when two of its joints are this many gates off (and its mean is)
_SPREAD_GATE = 3.0  # widened refit gate in residual spreads (Rayleigh scale): ~1 % of true inliers lie beyond
_MAX_WIDENING = 2.0  # the widened gate never exceeds this many σ
_MIN_SPREAD_SAMPLES = 50  # fewer inlier residuals than this: too few to measure the spread, no widening


@dataclass
class Triangulation:
    """Result of `triangulate` for F frames, V views, P keypoints.

    points3d (F, P, 3) world units, NaN where triangulation failed; inliers (F, V, P) bool;
    reproj_error (F, P) mean reprojection error in pixels over the inlier views (NaN where failed);
    n_inliers (F, P) int; residuals (F, V, P) `core.reprojection.reprojection_error` in every view with a finite
    detection (NaN elsewhere, where the point failed or lies behind the camera). `inliers` are the views within σ
    (Eq. 7 and the filters use them): the keypoint's own residual in points mode; in finger mode its own residual
    where its finger is not off as a whole, or the finger's mean residual (the paper's rule; with
    regate_joints=False only that).
    fit_views (F, V, P) bool, when set, are the views of the final refit: the inliers, plus the views within the
    widened gate `fit_gate` (px) of the returned point where the refit widened it; None: the refit used `inliers`
    (points mode, the paper's whole-finger gate).
    """

    points3d: np.ndarray
    inliers: np.ndarray
    reproj_error: np.ndarray
    n_inliers: np.ndarray
    residuals: np.ndarray
    fit_views: np.ndarray | None = None
    fit_gate: float | None = None

    @property
    def valid(self) -> np.ndarray:
        """(F, P) bool: keypoints that were triangulated."""
        return np.all(np.isfinite(self.points3d), axis=-1)

    def frames(self, rows: np.ndarray) -> Triangulation:
        """The triangulation of a subset of frames (`rows`: indices or a boolean mask over F)."""
        return Triangulation(self.points3d[rows], self.inliers[rows], self.reproj_error[rows], self.n_inliers[rows],
                             self.residuals[rows], None if self.fit_views is None else self.fit_views[rows],
                             self.fit_gate)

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


def _pairs_within(budget: int) -> np.ndarray:
    """Pairs among the k most confident views, k the largest (at least 2) whose k (k - 1) / 2 pairs fit `budget`."""
    k = 2
    while (k + 1) * k // 2 <= budget:
        k += 1
    return _pairs_all(k)  # rank pairs (r1 < r2 < k) among the candidates sorted by confidence


def _pairs_random(n_cand: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n random distinct rank pairs per row (N, n, 2), uniform among each row's n_cand candidates."""
    nc = np.maximum(n_cand, 2)[:, None]
    a = np.floor(rng.random((len(n_cand), n)) * nc).astype(np.int64)
    b = (a + 1 + np.floor(rng.random((len(n_cand), n)) * (nc - 1)).astype(np.int64)) % nc
    return np.stack([a, b], axis=-1)


def _midpoints(o1, d1, o2, d2):
    """Midpoints of the closest points between ray pairs; NaN where the rays are (nearly) parallel or the point is
    behind a camera."""
    s, t, ok = line_closest(o1, d1, o2, d2, parallel_eps=_PARALLEL_EPS)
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
    # Project every hypothesis into every view with one GEMM; float32 is ample for errors of a few pixels. This is
    # RANSAC's scoring kernel (ideal pixels, no distortion); the residuals returned are core.reprojection's.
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
    if V * (V - 1) // 2 <= max_hypotheses // 4:
        pairs = _pairs_all(V)
        va, vb = (np.broadcast_to(pairs[:, i], (N, len(pairs))) for i in (0, 1))
        inl, key = _score_hypotheses(u, cand, rays, centers, Pn, va, vb, sigma)
        return inl[np.arange(N), np.argmax(key, axis=1)]
    order = np.argsort(-np.where(cand, score_conf, -np.inf), axis=1, kind="stable")
    n_cand = cand.sum(axis=1)
    top = _pairs_within(max_hypotheses // 4)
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
    return best_inl


# -- RANSAC that keeps good joints (groups="fingers", regate_joints) ----------------------------------------------
def _finger_gate(err: np.ndarray, gate: float) -> np.ndarray:
    """Joint inliers (..., V, G) from residuals err (..., V, G) (inf where a joint has no candidate or no point).

    A joint is an inlier of a view when its own residual is below `gate` and the finger is not off as a whole
    there (`_finger_disagrees`), or when the finger's mean residual over all its joints is below the gate (the
    paper's per-finger rule: every view it counts still counts, noisy joints of a good finger included).
    """
    own = ~_finger_disagrees(err, gate)[..., None] & (err < gate)
    return own | (err.mean(axis=-1) < gate)[..., None]


def _finger_disagrees(err: np.ndarray, gate: float) -> np.ndarray:
    """(..., V) views where the finger is off as a whole: the joints that are not gross outliers there (below
    `_GROSS_GATES` gates) have a mean residual of at least `gate`, and at least two of them are beyond
    `_OFF_GATES` gates (one joint off is that joint's error, or its estimate's; two just beyond the gate are
    often noise where the gate is tight). A view whose joints are all gross outliers (or missing) says nothing
    against the finger."""
    near = err < _GROSS_GATES * gate
    n_near = near.sum(axis=-1)
    mean_near = np.sum(np.where(near, err, 0.0), axis=-1) / np.maximum(n_near, 1)
    n_off = np.sum(near & (err >= _OFF_GATES * gate), axis=-1)
    return (n_off >= 2) & (mean_near >= gate)


def _joint_hypothesis_errors(u, cand, rays, centers, Pn, view_a, view_b):
    """Residuals (N, H, V, G) float32 of each joint's midpoint from view pairs view_a/view_b (N, H) in every view.

    u (N, V, G, 2) ideal pixels, cand (N, V, G) per-joint candidates. inf where the joint is no candidate in the
    view or its pair gives no point (a non-candidate in either view, parallel rays, behind a camera).
    """
    N, V, G, _ = u.shape
    H = view_a.shape[1]
    rows = np.arange(N)[:, None]
    X = _midpoints(centers[view_a][:, :, None], rays[rows, view_a], centers[view_b][:, :, None], rays[rows, view_b])
    ok = cand[rows, view_a] & cand[rows, view_b] & np.all(np.isfinite(X), axis=-1)  # (N, H, G)
    Xh = np.concatenate([np.where(ok[..., None], X, 0.0), np.ones(X.shape[:-1] + (1,))], axis=-1)
    h = (Xh.reshape(-1, 4).astype(np.float32) @ Pn.reshape(V * 3, 4).T.astype(np.float32)).reshape(N, H, G, V, 3)
    z = h[..., 2]
    z = np.where(z > 0, z, np.float32(np.nan))
    u32 = u.astype(np.float32).transpose(0, 2, 1, 3)[:, None]  # (N, 1, G, V, 2)
    err = np.hypot(h[..., 0] / z - u32[..., 0], h[..., 1] / z - u32[..., 1]).transpose(0, 1, 3, 2)  # (N, H, V, G)
    good = ok[:, :, None, :] & cand[:, None] & np.isfinite(err)
    return np.where(good, err, np.float32(np.inf))


def _select_joint_hypotheses(err: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint inliers (N, V, G) and a row key (N,) from hypothesis residuals err (N, H, V, G).

    The finger's consensus is the hypothesis with the most joint inliers (ties: lower mean error); the views that
    agree with it are the finger's views. Each joint then takes, among the finger's hypotheses, the one with the
    most of its own inliers within those views: a joint the consensus pair got wrong (an outlier in one of its two
    views) is not lost. The key ranks rows' results by their joint inliers, ties broken by lower mean error.
    """
    N = err.shape[0]
    gated = _finger_gate(err, sigma)  # (N, H, V, G)
    count = gated.sum(axis=(-1, -2))
    mean_err = np.sum(np.where(gated, err, 0.0), axis=(-1, -2)) / np.maximum(count, 1)
    best = np.argmax(count - mean_err / (sigma * 1.0001), axis=1)
    finger_views = ~_finger_disagrees(err[np.arange(N), best], sigma)  # (N, V)
    own = finger_views[:, None, :, None] & (err < sigma)  # (N, H, V, G)
    n_own = own.sum(axis=2)  # (N, H, G)
    own_err = np.sum(np.where(own, err, 0.0), axis=2) / np.maximum(n_own, 1)
    key = n_own - own_err / (sigma * 1.0001)
    pick = np.argmax(key, axis=1)  # (N, G)
    inl = np.take_along_axis(own, pick[:, None, None, :], axis=1)[:, 0]  # (N, V, G)
    return inl, np.take_along_axis(key, pick[:, None, :], axis=1)[:, 0].sum(axis=-1)


def _ransac_joints(u: np.ndarray, cand: np.ndarray, score_conf: np.ndarray, rig: Rig, Pn: np.ndarray,
                   c0: np.ndarray, s0: float, rays: np.ndarray, sigma: float, max_hypotheses: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Per-joint inlier masks (N, V, G) for finger rows u (N, V, G, 2) with per-joint candidates cand (N, V, G).

    The same hypotheses as `_ransac` (every pair for small rigs; the most confident views' pairs, then seeded
    random pairs where fewer than half of the joint candidates are inliers), scored per joint and finger.
    """
    N, V, G, _ = u.shape
    centers = (rig.centers - c0) / s0
    view_cand = cand.any(axis=-1)
    # Every pair while they fit the budget: a joint needs a pair that is right for it, which the most confident
    # views' pairs often lack when joints are wrong on their own.
    if V * (V - 1) // 2 <= max_hypotheses:
        pairs = _pairs_all(V)
        va, vb = (np.broadcast_to(pairs[:, i], (N, len(pairs))) for i in (0, 1))
        return _select_joint_hypotheses(_joint_hypothesis_errors(u, cand, rays, centers, Pn, va, vb), sigma)[0]
    order = np.argsort(-np.where(view_cand, score_conf, -np.inf), axis=1, kind="stable")
    n_cand = view_cand.sum(axis=1)
    top = _pairs_within(max_hypotheses // 4)
    err = _joint_hypothesis_errors(u, cand, rays, centers, Pn, order[:, top[:, 0]], order[:, top[:, 1]])
    inl, key = _select_joint_hypotheses(err, sigma)
    unsure = np.flatnonzero(inl.sum(axis=(1, 2)) * 2 <= cand.sum(axis=(1, 2)))
    if unsure.size:
        rp = _pairs_random(n_cand[unsure], max_hypotheses - len(top), rng)
        o = order[unsure]
        r = np.arange(unsure.size)[:, None]
        err2 = _joint_hypothesis_errors(u[unsure], cand[unsure], rays[unsure], centers, Pn, o[r, rp[..., 0]],
                                        o[r, rp[..., 1]])
        inl2, key2 = _select_joint_hypotheses(err2, sigma)
        better = key2 > key[unsure]
        inl[unsure[better]] = inl2[better]
    return inl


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
                seed: int = 0, regate_joints: bool = True) -> Triangulation:
    """Robust triangulation of detections (F, V, P, 2) with confidences (F, V, P) in a calibrated rig.

    groups="fingers": the wrist alone and each finger's 4 keypoints together (P must be 21); the finger's consensus
    picks the views, then every joint is re-gated on its own residual and refined (`regate_joints`, the default;
    the final refit may widen the gate where σ cuts true inliers, see `Triangulation.fit_views`), or, with
    regate_joints=False, a view is an inlier of the whole finger when the finger's mean reprojection error is below
    `sigma` (the paper's rule). groups="points": every keypoint alone (any P). Non-finite detections are treated as
    missing. See the module docstring for the algorithm.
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
    per_joint = groups == "fingers" and regate_joints

    points3d = np.full((F, P, 3), np.nan)
    inliers = np.zeros((F, V, P), bool)
    buckets = []
    for idx in _group_index(groups, P):
        n_groups, G = idx.shape
        # (F, V, n_groups, G, ...) → rows N = F × n_groups
        ug = u[:, :, idx].transpose(0, 2, 1, 3, 4).reshape(F * n_groups, V, G, 2)
        og = pts[:, :, idx].transpose(0, 2, 1, 3, 4).reshape(F * n_groups, V, G, 2)
        dg = dirs[:, :, idx].transpose(0, 2, 1, 3, 4).reshape(F * n_groups, V, G, 3)
        cg = conf[:, :, idx].transpose(0, 2, 1, 3).reshape(F * n_groups, V, G)
        fg = finite[:, :, idx].transpose(0, 2, 1, 3).reshape(F * n_groups, V, G)
        N = F * n_groups
        H = min(max_hypotheses, V * (V - 1) // 2)
        chunk = max(1, _CHUNK_ELEMENTS // max(1, H * V * G))
        X_out = np.full((N, G, 3), np.nan)
        uv_out = np.full((N, V, G, 2), np.nan)
        if per_joint:
            cand = fg & (cg > conf_threshold)  # (N, V, G): a view is a candidate per joint
            view_conf = np.where(cand, cg, 0.0).mean(-1)
            inl_out = np.zeros((N, V, G), bool)
        else:
            cand = np.all(fg & (cg > conf_threshold), axis=-1)  # (N, V)
            view_conf = cg.mean(-1)
            inl_out = np.zeros((N, V), bool)
        solve = _solve_joints if per_joint else _solve_groups
        for s in range(0, N, chunk):
            sl = slice(s, min(N, s + chunk))
            X_out[sl], inl_out[sl], uv_out[sl] = solve(
                ug[sl], og[sl], dg[sl], cand[sl], view_conf[sl], rig, Pn, c0, s0, sigma, min_inliers,
                max_hypotheses, rng)
        if not per_joint:
            inl_out = np.repeat(inl_out[:, :, None], G, axis=2)
        buckets.append((idx, ug, og, cand, X_out, inl_out, uv_out, chunk))

    fit_views, fit_gate = None, None
    if per_joint:
        fit_gate = _widened_gate(buckets, sigma)
        fit_views = np.zeros((F, V, P), bool)
    for idx, ug, og, cand, X_out, inl_out, uv_out, chunk in buckets:
        n_groups, G = idx.shape
        V_out = inl_out.copy()
        if fit_gate is not None and fit_gate > sigma:
            for s in range(0, len(X_out), chunk):
                sl = slice(s, min(len(X_out), s + chunk))
                X_out[sl], inl_out[sl], uv_out[sl], V_out[sl] = _widened_refit(
                    rig, ug[sl], og[sl], cand[sl], X_out[sl], inl_out[sl], uv_out[sl], fit_gate, sigma, min_inliers)
        cols = idx.ravel()
        points3d[:, cols] = X_out.reshape(F, n_groups * G, 3)
        inliers[:, :, cols] = inl_out.reshape(F, n_groups, V, G).transpose(0, 2, 1, 3).reshape(F, V, -1)
        if fit_views is not None:
            fit_views[:, :, cols] = V_out.reshape(F, n_groups, V, G).transpose(0, 2, 1, 3).reshape(F, V, -1)

    residuals = reprojection_error(rig, points3d, pts)  # NaN where failed or missing
    return Triangulation(points3d=points3d, inliers=inliers, reproj_error=mean_error(residuals, inliers),
                         n_inliers=inliers.sum(axis=1),
                         residuals=residuals, fit_views=fit_views, fit_gate=fit_gate)


# -- per-joint solve, refit and the widened gate ---------------------------------------------------------------------
def _joint_residuals(uv: np.ndarray, obs: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Reprojection errors (N, V, G) of reprojections uv against detections obs (N, V, G, 2); inf off candidates."""
    e = pixel_distance(uv, obs)
    return np.where(cand & np.isfinite(e), e, np.inf)


def _fit_and_regate(rig, u, obs, cand, X, views, gate, min_inliers, linear_start):
    """Refine each joint on its views (N, V, G), re-gate at the refined points and refine the rows whose views
    changed once more. X (N, G, 3) is the start unless `linear_start` (then the DLT of the views).
    Returns points (NaN where fewer than `min_inliers` views), their views and reprojections (N, V, G, 2)."""
    N, V, G, _ = obs.shape
    Pn, c0, s0 = _normalised_rig(rig)
    X = X.copy()
    uv_all = np.full((N, V, G, 2), np.nan)
    views = views.copy()
    rows = np.flatnonzero(np.any(views.sum(axis=1) >= min_inliers, axis=1))
    for _ in range(2):
        if not rows.size:
            break
        if linear_start:
            X0 = dlt(u[rows].transpose(0, 2, 1, 3), Pn, views[rows].transpose(0, 2, 1).astype(np.float64)) * s0 + c0
        else:
            X0 = X[rows]
        Xr, uv = _refine(rig, X0, obs[rows], views[rows])
        new = _finger_gate(_joint_residuals(uv, obs[rows], cand[rows]), gate)
        changed = np.any(new != views[rows], axis=(1, 2))
        X[rows], views[rows], uv_all[rows] = Xr, new, uv
        rows = rows[changed]
    ok = (views.sum(axis=1) >= min_inliers) & np.all(np.isfinite(X), axis=-1)  # (N, G)
    X[~ok] = np.nan
    views &= ok[:, None, :]
    uv_all = np.where(ok[:, None, :, None], uv_all, np.nan)
    return X, views, uv_all


def _solve_joints(u, obs, dirs, cand, view_conf, rig, Pn, c0, s0, sigma, min_inliers, max_hypotheses, rng):
    """Finger consensus, per-joint re-gating and refinement for one chunk: u/obs (N, V, G, 2), dirs (N, V, G, 3),
    cand (N, V, G). Returns points (N, G, 3), per-joint inliers (N, V, G) and reprojections (N, V, G, 2)."""
    inl = _ransac_joints(u, cand, view_conf, rig, Pn, c0, s0, dirs, sigma, max_hypotheses, rng)
    X0 = np.full(u.shape[:1] + u.shape[2:3] + (3,), np.nan)
    return _fit_and_regate(rig, u, obs, cand, X0, inl, sigma, min_inliers, linear_start=True)


def _residual_spread(r: np.ndarray, gate: float) -> float:
    """Rayleigh scale of residuals r seen only below `gate` (the inliers of a σ gate): the scale whose distribution
    truncated at the gate has the observed median. inf when the median is too close to the gate for any (the gate
    cuts the bulk of them); NaN with fewer than `_MIN_SPREAD_SAMPLES` residuals."""
    r = r[np.isfinite(r) & (r < gate)]
    if r.size < _MIN_SPREAD_SAMPLES:
        return float("nan")
    m = float(np.median(r))
    if m >= gate / np.sqrt(2.0) * (1 - 1e-9):
        return float("inf")
    lo, hi = 1e-6 * gate, 1e3 * gate  # truncated median / gate falls from 1/√2 (scale ∞) to 0 (scale 0)
    for _ in range(80):
        s = np.sqrt(lo * hi)
        median_at_s = s * np.sqrt(-2.0 * np.log(0.5 * (1.0 + np.exp(-gate * gate / (2.0 * s * s)))))
        lo, hi = (s, hi) if median_at_s < m else (lo, s)
    return float(np.sqrt(lo * hi))


def _widened_gate(buckets, sigma: float) -> float:
    """The final refit's gate: σ, or more where σ cuts true inliers — `_SPREAD_GATE` residual spreads of the σ
    inliers over the whole batch, at most `_MAX_WIDENING` σ."""
    r = np.concatenate([_joint_residuals(uv, og, inl)[inl] for _, _, og, _, _, inl, uv, _ in buckets])
    spread = _residual_spread(r, sigma)
    if not np.isfinite(spread) and not np.isinf(spread):
        return sigma
    return float(min(max(sigma, _SPREAD_GATE * spread), _MAX_WIDENING * sigma))


def _widened_refit(rig, u, obs, cand, X, inl, uv, gate, sigma, min_inliers):
    """Refit triangulated joints on the views within the widened `gate`; the inliers stay the views within σ of
    the refitted point. A joint left with fewer than `min_inliers` of those keeps its σ fit.
    Returns points (N, G, 3), σ inliers (N, V, G), reprojections (N, V, G, 2) and the refit's views (N, V, G)."""
    valid = np.all(np.isfinite(X), axis=-1)  # (N, G)
    cand = cand & valid[:, None, :]
    views = _finger_gate(_joint_residuals(uv, obs, cand), gate) | inl
    Xw, views, uvw = _fit_and_regate(rig, u, obs, cand, X, views, gate, min_inliers, linear_start=False)
    inl_w = _finger_gate(_joint_residuals(uvw, obs, cand), sigma)
    keep = (inl_w.sum(axis=1) >= min_inliers) & np.all(np.isfinite(Xw), axis=-1)  # (N, G)
    k3, k4 = keep[..., None], keep[:, None, :]
    return (np.where(k3, Xw, X), np.where(k4, inl_w, inl), np.where(k4[..., None], uvw, uv),
            np.where(k4, views | inl_w, inl))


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
        err = pixel_distance(uv, obs[rows]).mean(axis=-1)  # (n, V) group-mean error
        new_inl = cand[rows] & (err < sigma)
        changed = np.any(new_inl != inl[rows], axis=1)
        X[rows], inl[rows], uv_all[rows] = Xr, new_inl, uv
        rows = rows[changed & (new_inl.sum(axis=1) >= min_inliers)]
    ok = (inl.sum(axis=1) >= min_inliers) & np.all(np.isfinite(X), axis=(1, 2))
    X[~ok] = np.nan
    inl[~ok] = False
    uv_all[~ok] = np.nan
    return X, inl, uv_all
