"""One chunk of groups solved: RANSAC, then refinement on the inliers and one re-evaluation of them, per group
(`solve_groups`) or per joint (`solve_joints`, with `fit_and_regate`)."""

from __future__ import annotations

import numpy as np

from core.reprojection import pixel_distance
from core.triangulate.gates import finger_gate, joint_residuals
from core.triangulate.linear import dlt
from core.triangulate.ransac import ransac_groups, ransac_joints
from core.triangulate.refine import refine_points
from core.triangulate.rows import GroupRows, SolveSettings


def fit_and_regate(rows: GroupRows, settings: SolveSettings, X: np.ndarray, views: np.ndarray, gate: float,
                   linear_start: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine each joint of `rows` on its views (N, V, G), re-gate at the refined points and refine the rows whose
    views changed once more. X (N, G, 3) is the start unless `linear_start` (then the DLT of the views).
    Returns points (NaN where fewer than `min_inliers` views), their views and reprojections (N, V, G, 2)."""
    u, obs, cand = rows.u, rows.obs, rows.cand
    frame, min_inliers = settings.frame, settings.min_inliers
    N, V, G, _ = obs.shape
    X = X.copy()
    uv_all = np.full((N, V, G, 2), np.nan)
    views = views.copy()
    todo = np.flatnonzero(np.any(views.sum(axis=1) >= min_inliers, axis=1))
    for _ in range(2):
        if not todo.size:
            break
        if linear_start:
            w = views[todo].transpose(0, 2, 1).astype(np.float64)
            X0 = dlt(u[todo].transpose(0, 2, 1, 3), frame.P, w) * frame.scale + frame.centre
        else:
            X0 = X[todo]
        Xr, uv = refine_points(settings.rig, X0, obs[todo], views[todo])
        new = finger_gate(joint_residuals(uv, obs[todo], cand[todo]), gate)
        changed = np.any(new != views[todo], axis=(1, 2))
        X[todo], views[todo], uv_all[todo] = Xr, new, uv
        todo = todo[changed]
    ok = (views.sum(axis=1) >= min_inliers) & np.all(np.isfinite(X), axis=-1)  # (N, G)
    X[~ok] = np.nan
    views &= ok[:, None, :]
    uv_all = np.where(ok[:, None, :, None], uv_all, np.nan)
    return X, views, uv_all


def solve_joints(rows: GroupRows, settings: SolveSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finger consensus, per-joint re-gating and refinement for one chunk of finger `rows` (candidates per joint).
    Returns points (N, G, 3), per-joint inliers (N, V, G) and reprojections (N, V, G, 2)."""
    inl = ransac_joints(rows, settings)
    X0 = np.full(rows.u.shape[:1] + rows.u.shape[2:3] + (3,), np.nan)
    return fit_and_regate(rows, settings, X0, inl, settings.sigma, linear_start=True)


def solve_groups(rows: GroupRows, settings: SolveSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RANSAC + refinement for one chunk of group `rows` (candidates per group, (N, V)).

    The final inliers are the candidate views within `sigma` of the refined point; rows whose inlier set changed at
    the refined point are refined once more on the new set. Returns points (N, G, 3), inliers (N, V) and the
    reprojections (N, V, G, 2) of the points.
    """
    u, obs, cand = rows.u, rows.obs, rows.cand
    frame, sigma, min_inliers = settings.frame, settings.sigma, settings.min_inliers
    N, V, G, _ = u.shape
    inl = ransac_groups(rows, settings)
    X = np.full((N, G, 3), np.nan)
    uv_all = np.full((N, V, G, 2), np.nan)
    ok = inl.sum(axis=1) >= min_inliers
    todo = np.flatnonzero(ok)
    for _ in range(2):
        if not todo.size:
            break
        w = np.repeat(inl[todo][:, None, :].astype(np.float64), G, axis=1)  # (n, G, V)
        X0 = dlt(u[todo].transpose(0, 2, 1, 3), frame.P, w) * frame.scale + frame.centre  # linear start on the inliers
        Xr, uv = refine_points(settings.rig, X0, obs[todo], np.broadcast_to(inl[todo][:, :, None], (todo.size, V, G)))
        err = pixel_distance(uv, obs[todo]).mean(axis=-1)  # (n, V) group-mean error
        new_inl = cand[todo] & (err < sigma)
        changed = np.any(new_inl != inl[todo], axis=1)
        X[todo], inl[todo], uv_all[todo] = Xr, new_inl, uv
        todo = todo[changed & (new_inl.sum(axis=1) >= min_inliers)]
    ok = (inl.sum(axis=1) >= min_inliers) & np.all(np.isfinite(X), axis=(1, 2))
    X[~ok] = np.nan
    inl[~ok] = False
    uv_all[~ok] = np.nan
    return X, inl, uv_all
