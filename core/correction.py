"""A reviewer's corrections of a triangulated hand: joints clicked in some views, re-triangulated with the clicks kept.

A click is a person's statement of where a joint is in one view, so it is never voted out the way a detection is:
 - a joint clicked in two or more views is placed by the clicks (a DLT through them), and the detections within σ
   of that point join it;
 - a joint clicked in one view lies on that view's ray; its depth is the hypothesis (the click's ray with one other
   view's detection, as the robust solver's view pairs) with the most detection inliers, the click itself within
   2 σ of it;
then the point is refitted (DLT) over the clicks and those inlier detections, the clicks weighted above any
detection. Joints without clicks keep the solver's point and inliers. Every array is vectorised over the clicked
joints and the hypotheses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Rig
from core.reprojection import mean_error, reprojection_error
from core.triangulate import triangulate_dlt

CLICK_WEIGHT = 10.0  # a click against a detection (weight = its confidence, at most 1) in the refit


@dataclass
class CorrectedHand:
    """One hand after corrections. points3d (21, 3) world units; inliers (V, 21) (clicked views always);
    residuals (V, 21) px of the point against each view's click, else its detection; reproj_error (21,) mean over
    the inliers; clicks (V, 21, 2) px, NaN where none; changed (21,) joints re-triangulated from clicks;
    unresolved (21,) joints clicked but not placeable (one click and no detection to give its depth)."""

    points3d: np.ndarray
    inliers: np.ndarray
    residuals: np.ndarray
    reproj_error: np.ndarray
    clicks: np.ndarray
    changed: np.ndarray
    unresolved: np.ndarray

    @property
    def click_views(self) -> np.ndarray:
        """(21,) how many views each joint was clicked in."""
        return np.isfinite(self.clicks[..., 0]).sum(axis=0)


def correct_hand(rig: Rig, points3d: np.ndarray, inliers: np.ndarray, detections: np.ndarray | None,
                 confidence: np.ndarray | None, clicks: np.ndarray, *, sigma: float = 4.0,
                 conf_threshold: float = 0.2) -> CorrectedHand:
    """Re-triangulate the joints of a hand (points3d (21, 3), inliers (V, 21)) that a reviewer clicked: clicks
    (V, 21, 2) distorted pixels, NaN where not clicked; detections (V, 21, 2) and confidence (V, 21) of the round's
    model (None: clicks only). See the module docstring."""
    rig = Rig.of(rig)
    V = len(rig)
    X0 = np.array(points3d, dtype=np.float64).reshape(-1, 3)
    P = len(X0)
    clicks = np.asarray(clicks, dtype=np.float64)
    if clicks.shape != (V, P, 2):
        raise ValueError(f"clicks must be (V, P, 2) = ({V}, {P}, 2), got {clicks.shape}")
    inl0 = np.asarray(inliers, bool)
    if inl0.shape != (V, P):
        raise ValueError(f"inliers must be (V, P) = ({V}, {P}), got {inl0.shape}")
    det = np.full((V, P, 2), np.nan) if detections is None else np.asarray(detections, dtype=np.float64)
    conf = np.zeros((V, P)) if confidence is None else np.nan_to_num(np.asarray(confidence, np.float64))
    if det.shape != (V, P, 2) or conf.shape != (V, P):
        raise ValueError(f"detections must be (V, P, 2) and confidence (V, P) = ({V}, {P}), got {det.shape}, "
                         f"{conf.shape}")
    clicked = np.isfinite(clicks).all(axis=-1)  # (V, P)
    usable = np.isfinite(det).all(axis=-1) & (conf > conf_threshold) & ~clicked  # detections that may join
    joints = np.flatnonzero(clicked.any(axis=0))
    X = X0.copy()
    inl = inl0.copy()
    changed = np.zeros(P, bool)
    unresolved = np.zeros(P, bool)
    if len(joints):
        Xj, ok = _place_clicked(rig, clicks[:, joints], clicked[:, joints], det[:, joints], usable[:, joints],
                                sigma)
        Xj, inl_j = _refit(rig, Xj, ok, clicks[:, joints], clicked[:, joints], det[:, joints], usable[:, joints],
                           conf[:, joints], sigma)
        good = joints[ok]
        X[good] = Xj[ok]
        inl[:, good] = inl_j[:, ok]
        changed[good] = True
        unresolved[joints[~ok]] = True
    obs = np.where(clicked[..., None], clicks, det)
    residuals = reprojection_error(rig, X[None], obs[None])[0]
    return CorrectedHand(X, inl, residuals, mean_error(residuals[None], inl[None])[0], clicks, changed,
                         unresolved)


def _place_clicked(rig: Rig, clicks, clicked, det, usable, sigma):
    """Initial points (J, 3) of J clicked joints, and which could be placed (J,). Inputs are (V, J, ...)."""
    V, J = clicked.shape
    n_clicks = clicked.sum(axis=0)
    # hypotheses: the DLT of all clicks, and each click's ray paired with each other view's click or detection
    obs = np.where(clicked[..., None], clicks, det)
    present = clicked | usable
    a, b = np.meshgrid(np.arange(V), np.arange(V), indexing="ij")
    pair_a, pair_b = a[a != b], b[a != b]  # ordered pairs: a is the clicked view
    pw = np.zeros((len(pair_a) + 1, V, J))
    pw[0] = clicked  # hypothesis 0: every click
    rows = np.arange(len(pair_a)) + 1
    pw[rows, pair_a] = 1.0
    pw[rows, pair_b] = 1.0
    valid = np.zeros((len(pair_a) + 1, J), bool)
    valid[0] = n_clicks >= 2
    valid[1:] = clicked[pair_a] & present[pair_b]
    H = triangulate_dlt(np.broadcast_to(obs, (len(pw), V, J, 2)), rig, weights=pw * valid[:, None, :])  # (H, J, 3)
    err = reprojection_error(rig, H, np.broadcast_to(obs, (len(pw), V, J, 2)))  # (H, V, J)
    err = np.where(np.isfinite(err), err, np.inf)
    clicks_fit = np.all(np.where(clicked[None], err <= 2.0 * sigma, True), axis=1)  # every click within 2σ
    support = np.sum(usable[None] & (err <= sigma), axis=1)  # detection inliers
    mean_click = np.sum(np.where(clicked[None], np.minimum(err, 1e6), 0.0), axis=1) / np.maximum(n_clicks, 1)
    ok = valid & clicks_fit & np.isfinite(H).all(axis=-1)
    # two or more clicks: the clicks' own point first; otherwise the most detection inliers, then the closest clicks
    rank = np.where(ok, support * 1e3 - np.minimum(mean_click, 999.0), -np.inf)
    rank[0] = np.where(ok[0], np.inf, -np.inf)
    best = np.argmax(rank, axis=0)
    placed = rank[best, np.arange(J)] > -np.inf
    return H[best, np.arange(J)], placed


def _refit(rig: Rig, X, placed, clicks, clicked, det, usable, conf, sigma, passes: int = 2):
    """The clicks and the detections within σ of X (J, 3), refitted `passes` times (the inliers re-evaluated at
    each refitted point, as the solver does): points (J, 3) and inliers (V, J)."""
    obs = np.where(clicked[..., None], clicks, det)
    for _ in range(passes):
        err = reprojection_error(rig, X[None], obs[None])[0]  # (V, J)
        inl = clicked | (usable & (err <= sigma))
        w = np.where(clicked, CLICK_WEIGHT, np.where(inl, np.clip(conf, 1e-3, 1.0), 0.0))
        X_new = triangulate_dlt(obs, rig, weights=w)
        two_views = inl.sum(axis=0) >= 2
        X = np.where((placed & two_views & np.isfinite(X_new).all(axis=-1))[:, None], X_new, X)
    err = reprojection_error(rig, X[None], obs[None])[0]
    return X, clicked | (usable & (err <= sigma))
