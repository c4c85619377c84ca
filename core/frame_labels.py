"""T0 labels of every view of a multiview frame from a person's clicks in a few of them.

A joint clicked in two or more views is triangulated through the clicks (core.correction, clicks only) and proposed
in every other view at its projection; a view where the person dropped the proposal (the joint is hidden there)
keeps the position, stored as not visible. Each view's labels: the click where there is one, else the projection
where the joint is triangulated and inside the image; visibility from the triangulated hand itself
(core.visibility.self_occlusion, as a round's relabelling does) and the person's drops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Rig
from core.correction import correct_hand
from core.relabel import reprojected_labels
from core.visibility import self_occlusion


@dataclass
class FrameLabels:
    """points3d (21, 3) world units, NaN where fewer than two views were clicked; keypoints (V, 21, 2) px,
    weight (V, 21), visible (V, 21); proposed (V, 21) joints shown from the triangulation, not clicked;
    residuals (V, 21) px of the triangulated joint against each click (NaN elsewhere)."""

    points3d: np.ndarray
    keypoints: np.ndarray
    weight: np.ndarray
    visible: np.ndarray
    proposed: np.ndarray
    residuals: np.ndarray

    @property
    def triangulated(self) -> np.ndarray:
        """(21,) joints placed in 3D."""
        return np.isfinite(self.points3d).all(axis=-1)


def frame_labels(rig: Rig, clicks: np.ndarray, dropped: np.ndarray | None = None, *, sigma: float = 4.0
                 ) -> FrameLabels:
    """Labels (V views) of one hand from clicks (V, 21, 2) px (NaN where not clicked) and dropped (V, 21) (the
    person says the joint is hidden in that view). See the module docstring."""
    rig = Rig.of(rig)
    V = len(rig)
    clicks = np.asarray(clicks, np.float64)
    P = clicks.shape[1] if clicks.ndim == 3 else 0
    if clicks.shape != (V, P, 2) or P == 0:
        raise ValueError(f"clicks must be (V, P, 2) with V = {V}, got {clicks.shape}")
    drop = np.zeros((V, P), bool) if dropped is None else np.asarray(dropped, bool)
    if drop.shape != (V, P):
        raise ValueError(f"dropped must be (V, P) = ({V}, {P}), got {drop.shape}")
    clicked = np.isfinite(clicks).all(axis=-1)
    hand = correct_hand(rig, np.full((P, 3), np.nan), np.zeros((V, P), bool), None, None, clicks, sigma=sigma)
    X = hand.points3d
    kp, w, vis = reprojected_labels(rig, X[None], hidden=self_occlusion(rig, X[None]))
    kp, w, vis = kp[0], w[0], vis[0]
    proposed = (w > 0) & ~clicked
    kp = np.where(clicked[..., None], clicks, kp)
    w = np.where(clicked, 1.0, w).astype(np.float32)
    vis = (clicked | vis) & ~drop & (w > 0)
    residuals = np.where(clicked, hand.residuals, np.nan)
    return FrameLabels(X, kp, w, vis, proposed, residuals)
