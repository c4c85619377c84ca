"""Hand boxes from MediaPipe's palm detector, for images without a body (or where the body's box missed the hand).

Palm ROIs are MediaPipe's landmark crops (about 1 × the hand length); our boxes are the paper's 2.2 × hand size, of
which the landmark detector crops `landmark.SCALE`: a ROI of side s becomes the box side s / SCALE.
Measured recall of the palm detector on easy views of synthetic singles (1,000 renders, a hand found when a box's
centre is within 0.5 × hand length of the joints' centre): 93.6 % at MediaPipe's min_score 0.5, 96.6 % at 0.2 —
hence `MIN_SCORE` 0.2 here, where every proposal is still checked by the landmark network's presence.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from core.detector.landmark import SCALE
from core.detector.palm import PalmDetector

MIN_SCORE = 0.2
RETRY_BELOW = 0.5  # mean keypoint confidence under which a body-rule box is retried with the palm detector


def palm_boxes(palm: PalmDetector, images: Sequence[np.ndarray], within: np.ndarray | None = None,
               min_score: float = MIN_SCORE) -> tuple[np.ndarray, np.ndarray]:
    """One box `(N, 3)` per image and its ROI's angle `(N,)` (degrees, `crop_matrices`' convention: wrist → middle
    MCP up), NaN where no palm: the best-scoring palm, among those whose hand centre lies inside `within` `(N, 3)`
    where that is given and finite."""
    rois = palm.detect(list(images), min_score=min_score, max_hands=4)
    out = np.full((len(rois), 3), np.nan)
    angles = np.full(len(rois), np.nan)
    for i, r in enumerate(rois):
        ok = np.ones(len(r.scores), bool)
        if within is not None and np.isfinite(within[i]).all():
            ok = np.all(np.abs(r.boxes[:, :2] - within[i, :2]) <= within[i, 2] / 2, axis=1)
        if ok.any():
            k = np.flatnonzero(ok)[np.argmax(r.scores[ok])]
            out[i] = [*r.boxes[k, :2], r.boxes[k, 2] / SCALE]
            angles[i] = r.angles_deg[k]
    return out, angles


def with_palm_retry(detect: Callable, palm: PalmDetector | None, retry_below: float = RETRY_BELOW,
                    angles: bool = False) -> Callable:
    """Wrap `detect(images, boxes, hands[, angles])`: hands whose mean confidence is under `retry_below` are
    detected again in the palm detector's box (inside the original box), and the better of the two is kept. With
    `angles` (a detector that takes crop priors) the retry passes the palm ROI's rotation as the prior."""
    if palm is None:
        return detect

    def run(images, boxes, hands=None, **kw):
        kp, conf = detect(images, boxes, hands, **kw)
        low = np.flatnonzero(conf.mean(axis=1) < retry_below) if len(conf) else np.zeros(0, int)
        if not len(low):
            return kp, conf
        imgs = [images] * len(boxes) if isinstance(images, np.ndarray) and images.ndim == 3 else list(images)
        b, a = palm_boxes(palm, [imgs[i] for i in low], within=np.atleast_2d(boxes)[low])
        found = np.isfinite(b).all(axis=1)
        if not found.any():
            return kp, conf
        idx = low[found]
        sub = hands if hands is None or isinstance(hands, str) else list(np.asarray(hands)[idx])
        extra = {"angles": a[found]} if angles else {}
        kp2, conf2 = detect([imgs[i] for i in idx], b[found], sub, **extra)
        better = conf2.mean(axis=1) > conf[idx].mean(axis=1)
        kp, conf = kp.copy(), conf.copy()
        kp[idx[better]], conf[idx[better]] = kp2[better], conf2[better]
        return kp, conf

    return run


class PalmAssisted:
    """A detector whose `detect` retries low-confidence hands in palm boxes (`with_palm_retry`); all else passes
    through to the wrapped detector."""

    def __init__(self, detector, palm: PalmDetector | None, retry_below: float = RETRY_BELOW):
        self.detector = detector
        self.detect = with_palm_retry(detector.detect, palm, retry_below,
                                      angles=getattr(detector, "uses_angles", False))

    def __getattr__(self, name: str):
        return getattr(self.detector, name)
