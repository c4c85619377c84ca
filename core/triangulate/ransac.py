"""RANSAC over views: hypotheses from view pairs (every pair for small rigs; the most confident views' pairs, then
seeded random pairs, for large ones), each the midpoint of two rays, scored per group (`ransac_groups`) or per joint
within a finger's consensus (`ransac_joints`)."""

from __future__ import annotations

from itertools import combinations

import numpy as np

from core.segments import line_closest
from core.triangulate.gates import finger_disagrees, finger_gate
from core.triangulate.rows import GroupRows, SolveSettings

_PARALLEL_EPS = 1e-9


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


def midpoints(o1, d1, o2, d2):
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
    X = midpoints(centers[view_a][:, :, None], rays[rows, view_a], centers[view_b][:, :, None], rays[rows, view_b])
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


def ransac_groups(rows: GroupRows, settings: SolveSettings) -> np.ndarray:
    """Best hypothesis inlier masks (N, V) for the groups of `rows` (candidates per group, (N, V)).

    Small rigs try every view pair. Large rigs first try the pairs among the most confident views; rows where that
    leaves no clear majority of the candidates as inliers go on to seeded random pairs.
    """
    u, cand, score_conf, rays = rows.u, rows.cand, rows.view_conf, rows.dirs
    Pn, centers, sigma = settings.frame.P, settings.frame.centers, settings.sigma
    max_hypotheses, rng = settings.max_hypotheses, settings.rng
    N, V, G, _ = u.shape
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


def _joint_hypothesis_errors(u, cand, rays, centers, Pn, view_a, view_b):
    """Residuals (N, H, V, G) float32 of each joint's midpoint from view pairs view_a/view_b (N, H) in every view.

    u (N, V, G, 2) ideal pixels, cand (N, V, G) per-joint candidates. inf where the joint is no candidate in the
    view or its pair gives no point (a non-candidate in either view, parallel rays, behind a camera).
    """
    N, V, G, _ = u.shape
    H = view_a.shape[1]
    rows = np.arange(N)[:, None]
    X = midpoints(centers[view_a][:, :, None], rays[rows, view_a], centers[view_b][:, :, None], rays[rows, view_b])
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
    gated = finger_gate(err, sigma)  # (N, H, V, G)
    count = gated.sum(axis=(-1, -2))
    mean_err = np.sum(np.where(gated, err, 0.0), axis=(-1, -2)) / np.maximum(count, 1)
    best = np.argmax(count - mean_err / (sigma * 1.0001), axis=1)
    finger_views = ~finger_disagrees(err[np.arange(N), best], sigma)  # (N, V)
    own = finger_views[:, None, :, None] & (err < sigma)  # (N, H, V, G)
    n_own = own.sum(axis=2)  # (N, H, G)
    own_err = np.sum(np.where(own, err, 0.0), axis=2) / np.maximum(n_own, 1)
    key = n_own - own_err / (sigma * 1.0001)
    pick = np.argmax(key, axis=1)  # (N, G)
    inl = np.take_along_axis(own, pick[:, None, None, :], axis=1)[:, 0]  # (N, V, G)
    return inl, np.take_along_axis(key, pick[:, None, :], axis=1)[:, 0].sum(axis=-1)


def ransac_joints(rows: GroupRows, settings: SolveSettings) -> np.ndarray:
    """Per-joint inlier masks (N, V, G) for finger `rows` with per-joint candidates (N, V, G).

    The same hypotheses as `ransac_groups` (every pair for small rigs; the most confident views' pairs, then seeded
    random pairs where fewer than half of the joint candidates are inliers), scored per joint and finger.
    """
    u, cand, score_conf, rays = rows.u, rows.cand, rows.view_conf, rows.dirs
    Pn, centers, sigma = settings.frame.P, settings.frame.centers, settings.sigma
    max_hypotheses, rng = settings.max_hypotheses, settings.rng
    N, V, G, _ = u.shape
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
