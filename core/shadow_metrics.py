"""Shadow mode: a round's labels and triangulations measured against ground truth (a renderer's or a
motion-capture's 2D joints), and a simulated reviewer that rejects the fingers a person would."""

from __future__ import annotations

import warnings

import numpy as np

from core.camera import Rig
from core.reprojection import mean_error, pixel_distance, reprojection_error
from core.skeleton import FINGERS
from core.triangulate import Triangulation


def label_errors(keypoints: np.ndarray, weights: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Pixel error of each labelled keypoint with weight > 0 against ground truth (flattened, NaN-free)."""
    e = pixel_distance(keypoints, gt)
    m = (np.asarray(weights) > 0) & np.isfinite(e)
    return e[m]


def simulated_finger_rejections(rig: Rig, points3d: np.ndarray, gt2d: np.ndarray, visible: np.ndarray,
                                max_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A simulated reviewer for shadow mode: which fingers (N, 5) of 3D hands (N, 21, 3) look wrong, and the
    wrist (N,) — judged against the true 2D joints (N, V, 21, 2) where `visible` (N, V, 21), as a person judges the
    drawn skeleton: a finger is wrong when, in the median view that shows it, its worst joint is > `max_px` off.
    Untriangulated joints count as wrong; a finger or wrist no view shows is left alone (False)."""
    X = np.asarray(points3d, np.float64)
    err = reprojection_error(rig, X, gt2d)  # (N, V, 21)
    err = np.where(np.isfinite(X).all(-1)[:, None, :], err, np.inf)  # untriangulated: wrong wherever it shows
    vis = np.asarray(visible, bool) & np.isfinite(np.asarray(gt2d, np.float64)).all(-1)
    err = np.where(vis, err, np.nan)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: nothing visible, nothing judged
        # per finger and view the worst joint (N, V); then wrong when the median view's is over max_px (N,)
        worst = np.stack([err[..., 0]] + [np.nanmax(err[..., list(ch)], axis=-1) for ch in FINGERS], axis=-1)
        wrong = np.nan_to_num(np.nanmedian(worst, axis=1), nan=0.0) > max_px  # (N, 1 + 5)
    return wrong[:, 1:], wrong[:, 0]


def false_triangulations(rig: Rig, tri: Triangulation, gt2d: np.ndarray, sigma: float) -> tuple[int, int]:
    """(false, triangulated) keypoint counts: a triangulated keypoint is false when its reprojection lies farther
    than σ from the true 2D joint, on average over its inlier views (the detections it rests on were wrong).
    gt2d (F, V, 21, 2) with NaN where unknown; keypoints without any known truth in their inlier views don't count."""
    valid = tri.valid
    if not valid.any():
        return 0, 0
    mean_err = mean_error(reprojection_error(rig, tri.points3d, gt2d), tri.inliers)  # (F, P), NaN: no truth
    judged = valid & np.isfinite(mean_err)
    return int((judged & (mean_err > sigma)).sum()), int(judged.sum())
