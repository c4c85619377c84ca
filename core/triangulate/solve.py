"""One chunk of groups solved: RANSAC, then refinement on the inliers and one re-evaluation of them, per group
(`_solve_groups`) or per joint (`_solve_joints`, with `_fit_and_regate`)."""

from __future__ import annotations

import numpy as np

from core.reprojection import pixel_distance
from core.triangulate.gates import _finger_gate, _joint_residuals
from core.triangulate.linear import _normalised_rig, dlt
from core.triangulate.ransac import _ransac, _ransac_joints
from core.triangulate.refine import _refine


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
