"""A small review-ready store without a detector: for UI tests, the frame benchmark and screenshots.

A tiny synthetic capture (core/synth) is imported; "detections" are the 2D ground truth plus Gaussian noise (and
a few gross outliers), registered under a model named `gt-noise`; round 0 is triangulated and ranked with the
pure core steps (core.bootstrap.triangulate_and_rank) and its queue is written with the store API.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.bootstrap import BootstrapParams, triangulate_and_rank
from db.models import RoundStatus
from db.store import Store


def make_capture(out: str | Path, *, rig: str = "dome10", frames: int = 12, width: int = 240, height: int = 180,
                 seed: int = 0) -> Path:
    """Render (or reuse) a synthetic capture."""
    from core.synth.capture import write_capture

    out = Path(out)
    if (out / "meta.json").exists() and (out / "gt" / "hands2d.npz").exists():
        return out  # reused as is: the folder is ours
    return write_capture(out, rig=rig, frames=frames, width=width, height=height, seed=seed, force=True)


def build_review_store(db: str | Path, capture_dir: str | Path, *, noise_px: float = 1.5, outlier_rate: float = 0.05,
                       window: int = 1, n_best: int | None = None, seed: int = 0,
                       offset_view: int | None = None, offset_px: float = 15.0) -> dict:
    """Import `capture_dir` into the store at `db` and queue round 0 from noisy ground truth. Idempotent.

    offset_view: shift that view's detections by `offset_px` (a systematic offset, like a calibration fault).
    Returns {"store": Store, "capture_id", "round_id", "model_id", "candidates": [ids]}."""
    from db.panoptic import import_panoptic

    store = Store.open(db)
    rep = import_panoptic(store, capture_dir)
    cid = rep.capture_id
    model = store.add_model("gt-noise", architecture="ground truth + noise",
                            metrics={"note": "fake detections for UI tests"})
    rnd = store.add_round(0, model_in_id=model.id, params={"window": window, "source": "app.ui.sample"})
    existing = store.candidates(rnd.id)
    if existing:
        return {"store": store, "capture_id": cid, "round_id": rnd.id, "model_id": model.id,
                "candidates": [c.id for c in existing]}
    fake_detections(store, cid, model.id, noise_px=noise_px, outlier_rate=outlier_rate, seed=seed,
                    offset_view=offset_view, offset_px=offset_px)
    det = store.get_detections(cid, model.id)
    F = len(det.frame_ids)
    cap = store.get_capture(cid)
    params = BootstrapParams(window=window, n_best=n_best if n_best is not None else F, min_avg_inliers=3.0)
    res = triangulate_and_rank(np.where(det.found[..., None, None], det.keypoints, np.nan),
                               det.confidence, store.rig(cid), det.frame_numbers, params, cap.unit_m)
    tri = res.tri
    ids = store.add_triangulations(rnd.id, det.frame_ids, tri.points3d, tri.inliers, tri.reproj_error, res.scores,
                                   res.filters.passed, res.filters.as_records(), residuals=tri.residuals)
    q = res.queue
    cands = store.set_candidates(rnd.id, det.frame_ids[q], triangulation_ids=[ids[i] for i in q])
    store.update_round(rnd.id, status=RoundStatus.REVIEW, params=params.to_dict(),
                       counts={"frames": int(F), "passed": int(res.filters.passed.sum()), "queue": len(q)})
    return {"store": store, "capture_id": cid, "round_id": rnd.id, "model_id": model.id, "candidates": cands}


def fake_detections(store: Store, cid: int, model_id: int, *, noise_px: float = 1.5, outlier_rate: float = 0.05,
                    seed: int = 0, offset_view: int | None = None, offset_px: float = 15.0) -> int:
    """Store 'detections' for `model_id` on capture `cid`: the right hand's 2D ground truth + Gaussian noise, a share
    of gross outliers, lower confidence on hidden joints. Returns the number of detections stored."""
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
    conf = np.where(np.isfinite(noisy[..., 0]), rng.uniform(0.5, 0.95, (F, V, 21)), 0.0)
    conf = np.where(gt["visible"][:, :, 0], conf, conf * 0.3)
    noisy = np.where(np.isfinite(noisy), noisy, np.nan)
    have = (grid.image_ids >= 0) & np.isfinite(noisy[..., 0, 0])
    fi, vi = np.nonzero(have)
    kp = np.nan_to_num(noisy[fi, vi], nan=-1.0).astype(np.float32)
    store.bulk_add_detections(model_id, grid.image_ids[fi, vi], kp, conf[fi, vi].astype(np.float32))
    return len(fi)
