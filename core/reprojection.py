"""Reprojection error: one definition for triangulation, the filters, shadow mode, the UI and calibration.

A residual is the pixel distance between a view's observation and the projection of the 3D point into that view,
lens distortion included (`core.camera.Rig.project`).

NaN rule: a residual is NaN — never 0 — where the observation is missing (non-finite), where the point is missing
(non-finite), or where the point lies behind the view's camera (it has no projection). Summaries (`mean_error`,
`median_per_view`) skip NaN residuals and are NaN where nothing is left, so a missing value never counts as a
perfect fit.
"""

from __future__ import annotations

import warnings

import numpy as np

from core.camera import Rig


def pixel_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances (...) between pixels a and b (..., 2), broadcast; NaN where either is non-finite."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        d = a - b
        e = np.hypot(d[..., 0], d[..., 1])
    return np.where(np.isfinite(e), e, np.nan)  # inf - inf is NaN already; a lone inf pixel is missing too


def reprojection_error(rig: Rig, points3d: np.ndarray, points2d: np.ndarray) -> np.ndarray:
    """Residuals (..., V, P) px of world points (..., P, 3) against distorted-pixel observations (..., V, P, 2).

    Vectorised over frames (any leading shape, broadcast between the two) and views; NaN where the point or the
    observation is missing or the point is behind the camera (the module's NaN rule)."""
    X = np.asarray(points3d, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        projected = rig.project(np.where(np.isfinite(X), X, np.nan))
    return pixel_distance(projected, points2d)


def mean_error(errors: np.ndarray, mask: np.ndarray | None = None, axis: int = -2) -> np.ndarray:
    """Mean of the finite residuals where `mask` (broadcast against errors), along `axis`; NaN where none.

    Per joint over its inlier views: `mean_error(residuals (F, V, P), inliers (F, V, P))` → (F, P); per frame over
    its joints: `mean_error(reproj_error (F, P), valid (F, P), axis=-1)` → (F,)."""
    e = np.asarray(errors, dtype=np.float64)
    use = np.isfinite(e) if mask is None else np.isfinite(e) & np.asarray(mask, bool)
    n = use.sum(axis=axis)
    total = np.where(use, e, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def median_per_view(errors: np.ndarray) -> np.ndarray:
    """(V,) median of the finite residuals (..., V, P) of each view, over every other axis; NaN where none.

    One hand's residuals (V, P) give each view's median over its keypoints; a round's (N, V, P) each camera's
    median over all its triangulated keypoints."""
    e = np.asarray(errors, dtype=np.float64)
    per_view = np.moveaxis(e, -2, 0).reshape(e.shape[-2], -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a view without any residual: NaN
        return np.nanmedian(np.where(np.isfinite(per_view), per_view, np.nan), axis=1)
