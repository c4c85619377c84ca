"""Step a of Algorithm 1: hand boxes from the body (paper rule) or from the previous frame's 3D hand, and
detection in every view. Shapes: F frames, V views, 21 keypoints."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.body import COCO19
from core.camera import Rig
from core.crop import hand_center_from_arm, metric_boxes
from core.params import BootstrapParams
from core.progress import Progress
from core.skeleton import NUM_KEYPOINTS


def hand_centers_from_body(body: np.ndarray, hand: str = "right") -> np.ndarray:
    """3D hand centres (..., 3) from coco19 bodies (..., 19, 4): 0.15 × forearm beyond the wrist (paper §4).

    NaN where the wrist or elbow is missing (confidence <= 0 or non-finite).
    """
    wrist, elbow = forearm_from_body(body, hand)
    return hand_center_from_arm(wrist, elbow)  # NaN in, NaN out


def forearm_from_body(body: np.ndarray, hand: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """(wrist, elbow) 3D points (..., 3) each of coco19 bodies (..., 19, 4); NaN where either is missing."""
    b = np.asarray(body, dtype=np.float64)
    side = "r" if hand == "right" else "l"
    wrist, elbow = b[..., COCO19[f"{side}_wrist"], :], b[..., COCO19[f"{side}_elbow"], :]
    ok = (wrist[..., 3] > 0) & (elbow[..., 3] > 0) & np.all(np.isfinite(wrist[..., :3] + elbow[..., :3]), axis=-1)
    return np.where(ok[..., None], wrist[..., :3], np.nan), np.where(ok[..., None], elbow[..., :3], np.nan)


def hand_centers_from_points(points3d: np.ndarray) -> np.ndarray:
    """Centres (..., 3) of 3D hands (..., 21, 3): the mean of the triangulated joints (NaN where none)."""
    pts = np.asarray(points3d, dtype=np.float64)
    ok = np.all(np.isfinite(pts), axis=-1)
    n = ok.sum(axis=-1)
    with np.errstate(invalid="ignore"):
        c = np.where(ok[..., None], pts, 0.0).sum(axis=-2) / n[..., None]
    return np.where((n > 0)[..., None], c, np.nan)


def boxes_from_centers(rig: Rig, centers3d: np.ndarray, params: BootstrapParams, unit_m: float) -> np.ndarray:
    """Crop boxes (..., V, 3) = (cx, cy, side): hand centres projected, side = crop_scale × metric hand size."""
    return metric_boxes(rig, centers3d, params.hand_size_m / unit_m, scale=params.crop_scale)


def usable_boxes(boxes: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(..., V) bool: boxes that are finite, positive and overlap their view's image (sizes (V, 2))."""
    b = np.asarray(boxes, dtype=np.float64)
    w, h = sizes[:, 0].astype(np.float64), sizes[:, 1].astype(np.float64)
    half = b[..., 2] / 2
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(b), axis=-1) & (b[..., 2] > 1)
                & (b[..., 0] + half > -0.5) & (b[..., 0] - half < w - 0.5)
                & (b[..., 1] + half > -0.5) & (b[..., 1] - half < h - 0.5))


def detect_views(detect: Callable[[list[np.ndarray], np.ndarray, str], tuple[np.ndarray, np.ndarray]],
                 read_image: Callable[[int, int], np.ndarray | None], boxes: np.ndarray, hand: str = "right", *,
                 angles: np.ndarray | None = None, batch_size: int = 64, progress: Progress | None = None,
                 stage: str = "detect") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run a detector on every usable (frame, view) box.

    detect(images, boxes (n, 3), hand[, angles=(n,)]) -> (keypoints (n, 21, 2) image px, conf (n, 21)); read_image(f,
    v) returns an RGB uint8 image or None when it is missing or unreadable. boxes (F, V, 3) with NaN where there is
    none; `angles` (F, V) crop priors (core.crop_priors), passed only when given.
    Returns keypoints (F, V, 21, 2) NaN and conf (F, V, 21) 0 where nothing was detected, and done (F, V) bool.
    """
    b = np.asarray(boxes, dtype=np.float64)
    F, V = b.shape[:2]
    kp = np.full((F, V, NUM_KEYPOINTS, 2), np.nan)
    cf = np.zeros((F, V, NUM_KEYPOINTS))
    done = np.zeros((F, V), bool)
    todo = np.argwhere(np.all(np.isfinite(b), axis=-1))
    total = len(todo)
    for start in range(0, total, batch_size):
        chunk = todo[start:start + batch_size]
        images, keep = [], []
        for f, v in chunk:
            im = read_image(int(f), int(v))
            if im is not None:
                images.append(im)
                keep.append((f, v))
        if keep:
            idx = np.array(keep)
            extra = {} if angles is None else {"angles": np.asarray(angles)[idx[:, 0], idx[:, 1]]}
            k, c = detect(images, b[idx[:, 0], idx[:, 1]], hand, **extra)
            kp[idx[:, 0], idx[:, 1]] = k
            cf[idx[:, 0], idx[:, 1]] = c
            done[idx[:, 0], idx[:, 1]] = True
        if progress:
            progress(stage, min(start + batch_size, total), total)
    return kp, cf, done
