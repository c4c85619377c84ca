"""A small review-ready store without a detector: for the UI's tests, the frame benchmark and screenshots.

A tiny synthetic capture (core/synth) is imported; "detections" are the 2D ground truth plus Gaussian noise (and
a few gross outliers), stored for every image under a model named `gt-noise`; round 0 is then started by the loop
itself (app.loop.start.start_round), which finds every view detected and goes on to triangulate, filter, score and
queue exactly as a real round does.
"""

from __future__ import annotations

from pathlib import Path

from app.loop.simulated import simulated_detections
from db.store import Store


def make_capture(out: str | Path, *, rig: str = "dome10", frames: int = 12, width: int = 240, height: int = 180,
                 seed: int = 0) -> Path:
    """Render (or reuse) a synthetic capture."""
    from core.synth.capture import is_rendered, write_capture

    out = Path(out)
    if is_rendered(out):
        return out  # reused as is: the folder is ours
    return write_capture(out, rig=rig, frames=frames, width=width, height=height, seed=seed, force=True)


def build_review_store(db: str | Path, capture_dir: str | Path, *, noise_px: float = 1.5, outlier_rate: float = 0.05,
                       window: int = 1, n_best: int | None = None, seed: int = 0,
                       offset_view: int | None = None, offset_px: float = 15.0, noisy_view: int | None = None,
                       noisy_px: float = 20.0) -> dict:
    """Import `capture_dir` into the store at `db` and queue round 0 from noisy ground truth. Idempotent.

    offset_view, noisy_view: as app.loop.simulated.simulated_detections.
    Returns {"store": Store, "capture_id", "round_index", "model_id", "candidates": [ids]}."""
    from app.loop.start import start_round
    from db.panoptic import import_panoptic

    store = Store.open(db)
    cid = import_panoptic(store, capture_dir).capture_id
    model = store.add_model("gt-noise", architecture="ground truth + noise",
                            metrics={"note": "fake detections for UI tests"})
    rnd = store.get_round(0)
    if rnd is None or not store.candidates(rnd.index):
        simulated_detections(store, cid, model.id, noise_px=noise_px, outlier_rate=outlier_rate, seed=seed,
                        offset_view=offset_view, offset_px=offset_px, noisy_view=noisy_view, noisy_px=noisy_px)
        frames = len(store.image_grid(cid).frame_ids)
        rnd = start_round(store, round_index=0, model=model.id, capture_ids=[cid],
                          params={"window": window, "n_best": n_best if n_best is not None else frames,
                                  "min_avg_inliers": 3.0})
    return {"store": store, "capture_id": cid, "round_index": rnd.index, "model_id": model.id,
            "candidates": [c.id for c in store.candidates(rnd.index)]}
