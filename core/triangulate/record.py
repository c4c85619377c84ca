"""The result of robust triangulation: points, inliers, residuals and the views of the final refit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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

    def score(self, confidence: np.ndarray) -> np.ndarray:
        """Eq. 7, per frame (F,): the sum of inlier detection confidences (F, V, P) over all keypoints."""
        c = np.nan_to_num(np.asarray(confidence, dtype=np.float64), nan=0.0)
        return np.sum(np.where(self.inliers, c, 0.0), axis=(1, 2))
