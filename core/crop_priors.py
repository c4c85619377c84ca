"""Crop priors: where each view's hand is and how it is turned, from what the geometry already knows, so that a
detector that wants its hand upright (MediaPipe's landmark network) crops each view once instead of searching
rotations.

Two sources, best first:
- the 3D hand of a neighbouring frame (triangulated from this model's detections): projected into every view, the
  crop is centred on the projected joints' tight box and turned so wrist → middle MCP points up — MediaPipe's own
  tracking ROI, without a second pass;
- the body's forearm (elbow → wrist, 3D): the box from the paper's hand-centre rule, turned so the projected
  forearm points up.

A prior is `(boxes (F, V, 3), angles (F, V))`: boxes as `core.crop` squares (cx, cy, side) in pixels, angles in
degrees for `crop_matrices`; NaN where a view has none (a detector then searches). Shapes: F frames, V views.
"""

from __future__ import annotations

import numpy as np

from core.camera import Rig
from core.crop import metric_boxes
from core.detect import usable_boxes

# A direction shorter than this share of the hand size on screen points along the optical axis: its angle is noise.
# Measured on the demo capture (bench/round.py): 0.15 left 11 % of views to the rotation search, 0.05 1 %, at the
# same PCK.
MIN_DIRECTION_SHARE = 0.05


def upright_angle(direction: np.ndarray) -> np.ndarray:
    """Crop angles (...,) in degrees (`crop_matrices`' convention) that turn image directions (..., 2) to point up;
    NaN where a direction is not finite or zero."""
    d = np.asarray(direction, np.float64)
    with np.errstate(invalid="ignore"):
        a = np.degrees(np.arctan2(d[..., 0], -d[..., 1]))
    return np.where(np.isfinite(a) & (np.abs(d).sum(axis=-1) > 0), a, np.nan)


def knuckle_direction(kp: np.ndarray) -> np.ndarray:
    """Wrist → middle MCP `(..., 2)` of keypoints `(..., 21, 2)`; where the middle MCP is missing, wrist → the mean
    of the finite MCPs; NaN where the wrist or every MCP is missing."""
    kp = np.asarray(kp, np.float64)
    mcp = kp[..., [5, 9, 13, 17], :]
    ok = np.isfinite(mcp).all(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok, mcp, 0.0).sum(axis=-2) / ok.sum(axis=-2)
    target = np.where(np.isfinite(kp[..., 9, :]).all(-1, keepdims=True), kp[..., 9, :], mean)
    return target - kp[..., 0, :]


def _reliable(angles: np.ndarray, length_px: np.ndarray, hand_px: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(length_px) & (length_px >= MIN_DIRECTION_SHARE * hand_px)
    return np.where(ok, angles, np.nan)


def priors_from_hands(rig: Rig, hands3d: np.ndarray, hand_size: float, scale: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Priors from 3D hands `(F, 21, 3)` (world units, NaN joints allowed): boxes centred on each view's projected
    joints, side `scale` × `hand_size` (world units) at the hand's depth; angles from wrist → middle MCP (the mean
    of the finite MCPs where it is missing). NaN where the wrist or every MCP is missing, the hand is behind the
    camera, or the direction is foreshortened to under `MIN_DIRECTION_SHARE` of the hand size on screen."""
    X = np.asarray(hands3d, np.float64)
    F, V = X.shape[0], len(rig)
    ok = np.isfinite(X).all(axis=-1)  # (F, 21)
    uv = rig.project(np.where(ok[..., None], X, 0.0))  # (F, V, 21, 2)
    uv = np.where(ok[:, None, :, None], uv, np.nan)
    seen = np.isfinite(uv).all(axis=-1, keepdims=True)  # (F, V, 21, 1)
    lo = np.where(seen, uv, np.inf).min(axis=2)
    hi = np.where(seen, uv, -np.inf).max(axis=2)
    with np.errstate(invalid="ignore"):
        centre = np.where(seen.any(axis=2), (lo + hi) / 2, np.nan)  # (F, V, 2)
    n = ok.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean3d = np.where(ok[..., None], X, 0.0).sum(axis=1) / n[:, None]
    side = metric_boxes(rig, np.where(n[:, None] > 0, mean3d, np.nan), hand_size, scale)[..., 2]  # (F, V)
    boxes = np.concatenate([centre, side[..., None]], axis=-1)
    boxes = np.where(np.isfinite(boxes).all(axis=-1, keepdims=True), boxes, np.nan)
    d = knuckle_direction(uv)
    angles = _reliable(upright_angle(d), np.linalg.norm(d, axis=-1), side / scale)
    angles = np.where(np.isfinite(boxes).all(axis=-1), angles, np.nan)
    return boxes.reshape(F, V, 3), angles.reshape(F, V)


def forearm_angles(rig: Rig, wrist3d: np.ndarray, elbow3d: np.ndarray, boxes: np.ndarray, scale: float
                   ) -> np.ndarray:
    """Angles `(F, V)` that turn each view's projected forearm (elbow → wrist, `(F, 3)` each) upright; NaN where
    either joint is unknown or the forearm is foreshortened to under `MIN_DIRECTION_SHARE` of the hand size (the
    box side `boxes (F, V, 3)` / `scale`) on screen."""
    ends = np.stack([np.asarray(elbow3d, np.float64), np.asarray(wrist3d, np.float64)], axis=1)  # (F, 2, 3)
    ok = np.isfinite(ends).all(axis=(1, 2))
    uv = rig.project(np.where(ok[:, None, None], ends, 0.0))  # (F, V, 2, 2)
    d = uv[:, :, 1] - uv[:, :, 0]
    a = _reliable(upright_angle(d), np.linalg.norm(d, axis=-1), np.asarray(boxes, np.float64)[..., 2] / scale)
    return np.where(ok[:, None], a, np.nan)


def view_priors(rig: Rig, boxes: np.ndarray, hand_size: float, scale: float, *, arm: tuple[np.ndarray, np.ndarray]
                | None = None, hand3d: np.ndarray | None = None, use_hand: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """The crop priors of a batch of b frames: `boxes (b, V, 3)` (the body's or the tracked box, NaN where a view
    gets none) with the forearm's angles where `arm` = (wrist, elbow) `(b, 3)` is given; where `use_hand (b,)` and
    the 3D hand `hand3d (21, 3)` of a neighbouring frame is given, that hand's box and angle replace them in every
    view where its box overlaps the image. Views without a box stay without one."""
    b = np.array(boxes, np.float64)
    angles = np.full(b.shape[:2], np.nan)
    if arm is not None:
        angles = forearm_angles(rig, arm[0], arm[1], b, scale)
    if hand3d is not None and use_hand is not None and np.any(use_hand):
        hb, ha = priors_from_hands(rig, np.asarray(hand3d, np.float64)[None], hand_size, scale)
        # A wrong 3D hand (a detector gone astray) can project anywhere: its box counts only where it overlaps the
        # view's image (as any box), else the view keeps its own.
        take = (np.asarray(use_hand, bool)[:, None] & np.isfinite(ha) & np.isfinite(b).all(axis=-1)
                & usable_boxes(hb, rig.sizes))
        b = np.where(take[..., None], hb, b)
        angles = np.where(take, ha, angles)
    return b, np.where(np.isfinite(b).all(axis=-1), angles, np.nan)
