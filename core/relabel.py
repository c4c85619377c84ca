"""Step e of Algorithm 1: training labels from accepted 3D hands — reprojected into every view where they were
triangulated, in the image and not occluded, with rejected fingers and weakly supported joints left out."""

from __future__ import annotations

import numpy as np

from core.body import occlusion_by_body
from core.camera import Rig
from core.skeleton import FINGERS, NUM_KEYPOINTS
from core.visibility import self_occlusion


def finger_mask(rejected_fingers: np.ndarray) -> np.ndarray:
    """Keypoint mask (..., 21) False for the keypoints of rejected fingers (..., 5)."""
    rej = np.asarray(rejected_fingers, bool)
    keep = np.ones(rej.shape[:-1] + (NUM_KEYPOINTS,), bool)
    for f, chain in enumerate(FINGERS):
        keep[..., list(chain)] &= ~rej[..., f:f + 1]
    return keep


def supported_joints(inliers: np.ndarray, min_views: int) -> np.ndarray:
    """(N, 21) bool: joints whose triangulation has at least `min_views` inlier views (inliers (N, V, 21))."""
    return np.asarray(inliers, bool).sum(axis=-2) >= int(min_views)


def relabel(rig: Rig, points3d: np.ndarray, inliers: np.ndarray, rejected_fingers: np.ndarray, params, *,
            clicked: np.ndarray | None = None, torso: np.ndarray | None = None, elbows: np.ndarray | None = None,
            unit_m: float = 0.01) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step e of the paper's Algorithm 1 for N accepted hands (N, 21, 3) with their inliers (N, V, 21): labels in
    every view, as reprojected_labels gives them (keypoints (N, V, 21, 2), weights, visibility), where

    - the body's torso and head (`torso`, coco19 bodies (N, 19, 4), None: none that can hide the hand) occlude,
    - rejected fingers (N, 5) and joints with fewer than `params.min_label_inliers` inlier views are left out,
      except a joint a reviewer clicked in two views (`clicked` (N, 21): the number of views),
    - the hand hides its own joints (core.visibility.self_occlusion, with the forearm from `elbows` (N, 3)).
    `params` a core.params.BootstrapParams; `unit_m` metres per world unit."""
    X = np.asarray(points3d, np.float64)
    occ = occlusion_by_body(rig, X, torso, unit_m, params)
    support = supported_joints(inliers, params.min_label_inliers)
    if clicked is not None:
        support |= np.asarray(clicked) >= 2
    keep = finger_mask(rejected_fingers) & support
    return reprojected_labels(rig, X, occ, keep, self_occlusion(rig, X, elbows))


def reprojected_labels(rig: Rig, points3d: np.ndarray, occluded: np.ndarray | None = None,
                       keep: np.ndarray | None = None, hidden: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training labels from accepted 3D hands (N, 21, 3): keypoints (N, V, 21, 2) in every view, weights (N, V, 21)
    1 where the joint was triangulated, kept (`keep` (N, 21)), inside the image and not occluded by the body
    (`occluded` (N, V, 21)), and visibility (N, V, 21): weighted and not hidden by the hand itself (`hidden`
    (N, V, 21), core.visibility.self_occlusion). A self-occluded joint keeps its weight (the paper labels the
    views where a joint is hidden: that is what bootstrapping is for) and is stored as not visible."""
    X = np.asarray(points3d, dtype=np.float64)
    N = len(X)
    V = len(rig)
    kp = rig.project(X)  # (N, V, 21, 2)
    valid = np.all(np.isfinite(X), axis=-1)[:, None, :]
    occ = np.zeros((N, V, NUM_KEYPOINTS), bool) if occluded is None else np.asarray(occluded, bool)
    k = np.ones((N, NUM_KEYPOINTS), bool) if keep is None else np.asarray(keep, bool)
    w = valid & k[:, None, :] & rig.in_image(kp) & ~occ
    vis = w if hidden is None else w & ~np.asarray(hidden, bool)
    kp = np.where(valid[..., None], kp, np.nan)
    return kp, w.astype(np.float32), vis
