"""A stand-in for a good detector on synthetic captures: "detections" that are the renderer's 2D ground truth plus
noise, stored as a model's detections (`mvboot demo --simulate`, the UI's tests and benchmarks). The store's
model row says what they are."""

from __future__ import annotations

import numpy as np

from db.store import Store


def simulated_detections(store: Store, cid: int, model_id: int, *, noise_px: float = 1.5, outlier_rate: float = 0.05,
                         seed: int = 0, offset_view: int | None = None, offset_px: float = 15.0,
                         noisy_view: int | None = None, noisy_px: float = 20.0) -> int:
    """Store 'detections' for `model_id` on every image of capture `cid`: the right hand's 2D ground truth + Gaussian
    noise, a share of gross outliers, lower confidence on hidden joints. Returns the number of detections stored.

    offset_view: shift that view's detections by `offset_px` (a systematic offset, like a calibration fault);
    noisy_view: add `noisy_px` of Gaussian noise to that view's detections (a view the detector is bad at)."""
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    rng = np.random.default_rng(seed)
    pts = gt["points"][:, :, 0].astype(np.float64)  # right hand (F, V, 21, 2)
    F, V = pts.shape[:2]
    noisy = pts + rng.normal(0, noise_px, pts.shape)
    bad = rng.random((F, V, 21)) < outlier_rate
    noisy[bad] += rng.normal(0, 40, (int(bad.sum()), 2))
    if offset_view is not None:
        noisy[:, offset_view] += offset_px / np.sqrt(2)
    if noisy_view is not None:
        noisy[:, noisy_view] += rng.normal(0, noisy_px, noisy[:, noisy_view].shape)
    conf = np.where(np.isfinite(noisy[..., 0]), rng.uniform(0.5, 0.95, (F, V, 21)), 0.0)
    conf = np.where(gt["visible"][:, :, 0], conf, conf * 0.3)
    # Every readable image gets a row (NaN and confidence 0 where the hand is not in it), as a detector's run leaves
    # them: the loop then finds nothing left to detect.
    fi, vi = np.nonzero((grid.image_ids >= 0) & grid.ok)
    store.bulk_add_detections(model_id, grid.image_ids[fi, vi], noisy[fi, vi].astype(np.float32),
                              conf[fi, vi].astype(np.float32))
    return len(fi)
