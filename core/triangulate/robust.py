"""`triangulate`: robust triangulation of a batch of frames — input checks, keypoint groups, fixed-size chunks,
the per-chunk solve and the widened refit (see the package docstring for the algorithm)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from core.camera import Camera, Rig
from core.reprojection import mean_error, reprojection_error
from core.skeleton import FINGERS, NUM_KEYPOINTS
from core.triangulate.linear import normalised_rig
from core.triangulate.record import Triangulation
from core.triangulate.rows import GroupRows, LayoutFit, SolveSettings
from core.triangulate.solve import solve_groups, solve_joints
from core.triangulate.widen import widened_gate, widened_refit

_CHUNK_ELEMENTS = 4_000_000  # bound on N × H × V per chunk (memory ~ a few hundred MB at most)


def _check_inputs(keypoints, confidence, rig, groups) -> tuple[np.ndarray, np.ndarray, Rig]:
    pts = np.asarray(keypoints, dtype=np.float64)
    if pts.ndim != 4 or pts.shape[-1] != 2:
        raise ValueError(f"keypoints must have shape (F, V, P, 2), got {pts.shape}")
    c = np.asarray(confidence, dtype=np.float64)
    if c.shape != pts.shape[:-1]:
        raise ValueError(f"confidence must have shape (F, V, P) = {pts.shape[:-1]}, got {c.shape}")
    try:
        rig = Rig.of(rig)
    except TypeError:
        raise ValueError("rig must be a Rig or a sequence of Camera") from None
    if len(rig) != pts.shape[1]:
        raise ValueError(f"rig has {len(rig)} cameras but keypoints has {pts.shape[1]} views")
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


def triangulate(keypoints: np.ndarray, confidence: np.ndarray, rig: Rig | Iterable[Camera], *,
                conf_threshold: float = 0.2, sigma: float = 4.0, min_inliers: int = 3, groups: str = "fingers",
                max_hypotheses: int = 60, seed: int = 0, regate_joints: bool = True) -> Triangulation:
    """Robust triangulation of detections (F, V, P, 2) with confidences (F, V, P) in a calibrated rig.

    groups="fingers": the wrist alone and each finger's 4 keypoints together (P must be 21); the finger's consensus
    picks the views, then every joint is re-gated on its own residual and refined (`regate_joints`, the default;
    the final refit may widen the gate where σ cuts true inliers, see `Triangulation.fit_views`), or, with
    regate_joints=False, a view is an inlier of the whole finger when the finger's mean reprojection error is below
    `sigma` (the paper's rule). groups="points": every keypoint alone (any P). Non-finite detections are treated as
    missing. See the module docstring for the algorithm.
    """
    pts, conf, rig = _check_inputs(keypoints, confidence, rig, groups)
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
    settings = SolveSettings(rig, normalised_rig(rig), sigma, min_inliers, max_hypotheses, rng)
    per_joint = groups == "fingers" and regate_joints

    points3d = np.full((F, P, 3), np.nan)
    inliers = np.zeros((F, V, P), bool)
    fits = []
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
            rows = GroupRows(ug, og, dg, cand, np.where(cand, cg, 0.0).mean(-1))
            inl_out = np.zeros((N, V, G), bool)
        else:
            rows = GroupRows(ug, og, dg, np.all(fg & (cg > conf_threshold), axis=-1), cg.mean(-1))  # cand (N, V)
            inl_out = np.zeros((N, V), bool)
        solve = solve_joints if per_joint else solve_groups
        for s in range(0, N, chunk):
            sl = slice(s, min(N, s + chunk))
            X_out[sl], inl_out[sl], uv_out[sl] = solve(rows[sl], settings)
        if not per_joint:
            inl_out = np.repeat(inl_out[:, :, None], G, axis=2)
        fits.append(LayoutFit(idx, rows, X_out, inl_out, uv_out, chunk))

    fit_views, fit_gate = None, None
    if per_joint:
        fit_gate = widened_gate(fits, sigma)
        fit_views = np.zeros((F, V, P), bool)
    for fit in fits:
        n_groups, G = fit.idx.shape
        X_out, inl_out, uv_out = fit.points, fit.inliers, fit.reproj
        V_out = inl_out.copy()
        if fit_gate is not None and fit_gate > sigma:
            for s in range(0, len(X_out), fit.chunk):
                sl = slice(s, min(len(X_out), s + fit.chunk))
                X_out[sl], inl_out[sl], uv_out[sl], V_out[sl] = widened_refit(
                    fit.rows[sl], settings, X_out[sl], inl_out[sl], uv_out[sl], fit_gate)
        cols = fit.idx.ravel()
        points3d[:, cols] = X_out.reshape(F, n_groups * G, 3)
        inliers[:, :, cols] = inl_out.reshape(F, n_groups, V, G).transpose(0, 2, 1, 3).reshape(F, V, -1)
        if fit_views is not None:
            fit_views[:, :, cols] = V_out.reshape(F, n_groups, V, G).transpose(0, 2, 1, 3).reshape(F, V, -1)

    residuals = reprojection_error(rig, points3d, pts)  # NaN where failed or missing
    return Triangulation(points3d=points3d, inliers=inliers, reproj_error=mean_error(residuals, inliers),
                         n_inliers=inliers.sum(axis=1),
                         residuals=residuals, fit_views=fit_views, fit_gate=fit_gate)


def triangulate_round(keypoints: np.ndarray, confidence: np.ndarray, rig: Rig | Iterable[Camera], params
                      ) -> Triangulation:
    """`triangulate` with a round's settings: `params` has conf_threshold (λ), sigma (σ), min_inliers and groups
    (core.params.BootstrapParams)."""
    return triangulate(keypoints, confidence, rig, conf_threshold=params.conf_threshold, sigma=params.sigma,
                       min_inliers=params.min_inliers, groups=params.groups)
