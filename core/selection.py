"""Step d of Algorithm 1: Eq. 7 scores and the review queue — the best passing frame per window of W frames,
sorted, the N best."""

from __future__ import annotations

import numpy as np

from core.triangulate import Triangulation


def frame_scores(tri: Triangulation, confidence: np.ndarray) -> np.ndarray:
    """Eq. 7 per frame (F,): the sum over keypoints of the inlier views' detection confidences (F, V, P)."""
    return tri.score(confidence)


def select_candidates(scores: np.ndarray, passed: np.ndarray, frame_numbers: np.ndarray, window: int,
                      n_best: int) -> np.ndarray:
    """Indices of the review queue: per window of `window` frame numbers the passing frame with the best score,
    then the `n_best` best of those, best first."""
    scores = np.asarray(scores, dtype=np.float64)
    fn = np.asarray(frame_numbers, dtype=np.int64)
    ok = np.asarray(passed, bool) & np.isfinite(scores)
    idx = np.flatnonzero(ok)
    if idx.size == 0 or n_best <= 0:
        return np.zeros(0, dtype=np.int64)
    win = (fn[idx] - fn.min()) // max(1, int(window))
    order = np.lexsort((-scores[idx], win))  # by window, best score first
    first = np.ones(order.size, bool)
    first[1:] = win[order][1:] != win[order][:-1]
    best = idx[order[first]]
    best = best[np.argsort(-scores[best], kind="stable")]
    return best[:n_best]
