"""A finger that jumps away from its own shape in the neighbouring frames: the per-finger check `unsteady`.

A detector's wrong finger (drawn on another finger, drawn flat while the real one curls) comes and goes with the
pose and the views, while a real hand changes shape smoothly at a camera's frame rate. So each finger is compared
with the same hand in the frames around it: every hand is put in its palm's frame (origin at the wrist, axes from
the knuckles, lengths in palm lengths), so moving or turning the whole hand changes nothing, and a finger's
deviation is its joints' largest distance from the median of its neighbours' joints (±`reach` frames).

How much a right finger jitters depends on the detector and the images, so a deviation counts against the capture's
own typical one (the median over every finger of every frame): flagged where it is `ratio` × that and at least
`floor` palm lengths. Where the typical one is itself large (MAX_TYPICAL: frames far apart in time, such as
independent stills), nothing is flagged. Shapes: F frames, P = 21 keypoints, 5 fingers.
"""

from __future__ import annotations

import warnings

import numpy as np

from core.fingers.geometry import CHAINS, KNUCKLES, palm_lengths

MIN_NEIGHBOURS = 2  # a median of fewer frames says nothing about which frame is off
MIN_FINGERS_FOR_SCALE = 25  # deviations needed before the capture's typical one is trusted
# Above this typical deviation (palm lengths) the frames are too far apart in time, or the detections too noisy,
# for a jump to mean anything: synthetic captures at 30 fps give 0.07-0.15, independent hands about 1.
MAX_TYPICAL = 0.25


def palm_coordinates(points3d: np.ndarray) -> np.ndarray:
    """Hands (F, 21, 3) in their palm's frame (F, 21, 3): origin at the wrist, x along the mean wrist → knuckle
    direction, y across the knuckles towards the index, z = x × y; in palm lengths. NaN where the wrist, the middle
    knuckle or the index and little knuckles are missing."""
    P = np.asarray(points3d, np.float64)
    W = P[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        x = np.nanmean(P[:, list(KNUCKLES)], axis=1) - W
        x /= np.linalg.norm(x, axis=-1, keepdims=True)
        y = P[:, 5] - P[:, 17]
        y -= np.sum(y * x, -1, keepdims=True) * x
        y /= np.linalg.norm(y, axis=-1, keepdims=True)
        z = np.cross(x, y)
        R = np.stack([x, y, z], axis=-1)  # (F, 3, 3): columns are the palm's axes
        return np.einsum("fpk,fkj->fpj", P - W[:, None], R) / palm_lengths(P)[:, None, None]


def neighbour_rows(frame_numbers: np.ndarray, reach: int) -> np.ndarray:
    """(F, 2·reach) rows of the frames within `reach` positions on either side in frame order whose frame number
    is at most `reach` × the capture's usual step away (-1 where none), for frames in any order."""
    fn = np.asarray(frame_numbers, np.int64)
    F = len(fn)
    order = np.argsort(fn, kind="stable")
    pos = np.empty(F, np.int64)
    pos[order] = np.arange(F)
    step = max(int(np.median(np.diff(fn[order]))), 1) if F > 1 else 1
    offsets = np.array([o for o in range(-reach, reach + 1) if o], np.int64)
    q = pos[:, None] + offsets[None]  # (F, 2·reach) positions in frame order
    inside = (q >= 0) & (q < F)
    rows = order[np.clip(q, 0, max(F - 1, 0))] if F else np.zeros((0, len(offsets)), np.int64)
    near = np.abs(fn[rows] - fn[:, None]) <= reach * step
    return np.where(inside & near, rows, -1)


def temporal_deviation(points3d: np.ndarray, frame_numbers: np.ndarray, reach: int = 2) -> np.ndarray:
    """(F, 5) each finger's largest joint distance (palm lengths, in the palm's frame) from the median of the same
    joint over the neighbouring frames (`neighbour_rows`); NaN with fewer than MIN_NEIGHBOURS neighbours or where
    the finger is not triangulated. Each finger's base joint is left out: a knuckle (and the thumb's CMC) moves with
    the palm, whose frame it helps define."""
    Y = palm_coordinates(points3d)  # (F, 21, 3)
    if not len(Y):
        return np.zeros((0, 5))
    rows = neighbour_rows(frame_numbers, reach)  # (F, K)
    nb = np.where((rows >= 0)[..., None, None], Y[np.maximum(rows, 0)], np.nan)  # (F, K, 21, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # joints no neighbour has: NaN
        med = np.nanmedian(nb, axis=1)  # (F, 21, 3)
        count = np.sum(np.isfinite(nb).all(-1), axis=1)  # (F, 21)
        d = np.where(count >= MIN_NEIGHBOURS, np.linalg.norm(Y - med, axis=-1), np.nan)  # (F, 21)
        joints = d[:, CHAINS[:, 1:]]  # (F, 5, 3): the three joints past each finger's base
        return np.nanmax(joints, axis=-1)


def typical_deviation(deviation: np.ndarray) -> float:
    """The capture's typical finger deviation: the median over every finger of every frame (NaN with fewer than
    MIN_FINGERS_FOR_SCALE known)."""
    d = np.asarray(deviation, np.float64)
    d = d[np.isfinite(d)]
    return float(np.median(d)) if len(d) >= MIN_FINGERS_FOR_SCALE else float("nan")


def temporal_change(points3d: np.ndarray, frame_numbers: np.ndarray, reach: int = 2
                    ) -> tuple[np.ndarray, np.ndarray, float]:
    """Each finger's deviation (F, 5, palm lengths; `temporal_deviation`), its ratio to the capture's typical one
    (F, 5; NaN where that is unknown) and the typical one itself."""
    dev = temporal_deviation(points3d, frame_numbers, reach)
    scale = typical_deviation(dev)
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = dev / scale if np.isfinite(scale) and scale > 0 else np.full(dev.shape, np.nan)
    return dev, rel, scale


def unsteady_fingers(points3d: np.ndarray, frame_numbers: np.ndarray, ratio: float, floor: float, reach: int = 2
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingers (F, 5) that jump away from their shape in the neighbouring frames: a deviation over `ratio` × the
    capture's typical one and over `floor` palm lengths. Returns flagged (F, 5), the deviation (F, 5, palm
    lengths) and its ratio to the typical one (F, 5); nothing is flagged where the typical one is unknown or over
    MAX_TYPICAL."""
    dev, rel, scale = temporal_change(points3d, frame_numbers, reach)
    with np.errstate(invalid="ignore"):
        flagged = (rel > ratio) & (dev > floor) & (scale <= MAX_TYPICAL)
    return flagged, dev, rel
