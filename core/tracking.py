"""Hand boxes for detection, tracked from frame to frame. In a multiview capture, where a frame has no body to place
the hand, its boxes come from the previous frame's triangulated hand, else from the whole image; in a single video,
from the previous frame's confident keypoints.

Boxes are `(cx, cy, side)` squares in each view's pixels; `(..., V, 3)` with NaN where a view gets none.
"""

from __future__ import annotations

import numpy as np

from core.camera import Rig
from core.crop import square_box_of_image, training_boxes
from core.detect import boxes_from_centers, hand_centers_from_points, usable_boxes
from core.params import BootstrapParams
from core.triangulate import triangulate_round


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 3) squares (cx, cy, side) → (..., 4) corners (x0, y0, x1, y1)."""
    half = boxes[..., 2:3] / 2
    return np.concatenate([boxes[..., :2] - half, boxes[..., :2] + half], axis=-1)


def whole_image_boxes(sizes: np.ndarray, n: int) -> np.ndarray:
    """(n, V, 3): for each view of size (W, H) (`sizes` (V, 2)), the largest centred square."""
    sizes = np.asarray(sizes)
    side = np.minimum(sizes[:, 0], sizes[:, 1]).astype(np.float64)
    b = np.stack([(sizes[:, 0] - 1) / 2.0, (sizes[:, 1] - 1) / 2.0, side], axis=-1)
    return np.broadcast_to(b, (n, len(sizes), 3)).copy()


def frame_boxes(rig: Rig, centers: np.ndarray, params: BootstrapParams, unit_m: float,
                skip: np.ndarray | None = None) -> np.ndarray:
    """(b, V, 3) detection boxes for frames whose 3D hand centres are `centers` (b, 3).

    Each centre is projected with a metric hand size; when any centre is unknown (NaN) the batch looks at the whole
    image. Boxes that miss their view's image, and views marked in `skip` (b, V) (detected before, or without an
    image), are NaN."""
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    if np.isfinite(centers).all():
        boxes = boxes_from_centers(rig, centers, params, unit_m)
    else:  # nothing to go on: the whole image
        boxes = whole_image_boxes(rig.sizes, len(centers))
    boxes = np.where(usable_boxes(boxes, rig.sizes)[..., None], boxes, np.nan)
    if skip is not None:
        boxes = np.where(np.asarray(skip, bool)[..., None], np.nan, boxes)
    return boxes


def track_hand(keypoints: np.ndarray, confidence: np.ndarray, rig: Rig, params: BootstrapParams
               ) -> np.ndarray | None:
    """The 3D hand (21, 3) of one frame's detections (1, V, P, 2) / (1, V, P), triangulated with the round's settings
    (NaN joints where a finger does not triangulate); None where no joint does."""
    tri = triangulate_round(keypoints, confidence, rig, params)
    X = tri.points3d[0]
    return X if np.isfinite(X).all(axis=-1).any() else None


def track_center(keypoints: np.ndarray, confidence: np.ndarray, rig: Rig, params: BootstrapParams,
                 fallback: np.ndarray | None) -> np.ndarray | None:
    """The 3D hand centre (3,) of one frame's detections (1, V, P, 2) / (1, V, P), triangulated with the round's
    settings; `fallback` where nothing triangulates (the hand keeps its last known place)."""
    X = track_hand(keypoints, confidence, rig, params)
    return fallback if X is None else hand_centers_from_points(X)


def parse_box(text: str | None, width: int, height: int) -> np.ndarray:
    """A box 'CX,CY,SIDE' in pixels (ValueError naming --box when it is not one); empty: the whole image."""
    if not text:
        return square_box_of_image(width, height)
    try:
        b = np.array([float(x) for x in text.split(",")])
    except ValueError:
        b = np.zeros(0)
    if b.shape != (3,) or b[2] <= 0:
        raise ValueError(f"--box {text!r}: expected CX,CY,SIDE in pixels with SIDE > 0")
    return b


def next_box(keypoints: np.ndarray, confidence: np.ndarray, prev: np.ndarray, *, conf_threshold: float = 0.2,
             min_keypoints: int = 6) -> np.ndarray | None:
    """Single-view tracking: the training-box rule around the confident keypoints (P, 2) of one frame, for the next
    frame; None when fewer than `min_keypoints` are confident (the caller keeps `prev`)."""
    kp = keypoints
    ok = np.isfinite(kp).all(-1) & (confidence >= conf_threshold)
    if ok.sum() < min_keypoints:
        return None
    b = training_boxes(kp[None], ok[None])[0]
    if not np.isfinite(b).all():
        return None
    b[2] = max(b[2], 0.25 * prev[2], 24.0)  # a few keypoints bunched together must not collapse the box
    return b
