"""Validation inside `round finish`: which labels are held out of training (whole accepted frames, and a share of
T0), and d_i against d_{i+1} on them (core.validation), from each model's detections as a round makes them: d_i's
stored by `round start`, d_{i+1}'s made here and stored, so the next round does not repeat them."""

from __future__ import annotations

import numpy as np

from app.loop.common import grid_rows
from app.loop.detect import detect_capture, with_lead_in
from app.loop.detectors import load_detector
from core.params import BootstrapParams
from core.progress import Progress
from core.samples import Sample
from core.validation import HeldOut, compare, holdout, leave_one_view_out, view_geometry
from db.store import ROUND_SOURCES, Store

FRAME_SHARE = 0.15  # of the round's accepted frames, held out whole
MIN_HELD_FRAMES = 6  # at least (where MIN_TRAIN_FRAMES stay to train on): core.validation.MIN_CLUSTERS
T0_SHARE = 0.15  # of T0's images: labels no detector made, so unbiased (150 images give 22, enough to judge)
MIN_TRAIN_FRAMES = 3  # below this many accepted frames left to train on, nothing is held out


def t0_keys(labels) -> np.ndarray:
    """(N,) what T0 is held out and resampled by: the image for a single, the frame (a negative key, apart from
    image ids) for the views of a multiview frame, so that no view of a training frame is scored against."""
    return np.where(labels.frame_ids >= 0, -1 - labels.frame_ids, labels.image_ids)


def held_out_labels(labels, seed: int, frame_share: float = FRAME_SHARE, t0_share: float = T0_SHARE) -> np.ndarray:
    """(N,) bool over `labels` (LabelArrays): every label of a held-out accepted frame (its triangulation: all its
    views, so nothing of a held-out frame trains), and held-out T0 images and frames (`t0_keys`)."""
    boot = np.array([s in ROUND_SOURCES for s in labels.sources], bool)
    out = np.zeros(len(labels.label_ids), bool)
    if boot.any():
        out[boot] = holdout(labels.triangulation_ids[boot], frame_share, seed, MIN_TRAIN_FRAMES, MIN_HELD_FRAMES)
    if (~boot).any():
        out[~boot] = holdout(t0_keys(labels)[~boot], t0_share, seed + 1)
    return out


def validate(store: Store, rnd, model_in, model_out, labels, held: np.ndarray, params: BootstrapParams,
             progress: Progress | None = None) -> dict:
    """d_i against d_{i+1} on the held-out labels: core.validation.compare's report plus what it was measured on."""
    parts, frames, t0_images = [], 0, 0
    boot = np.array([s in ROUND_SOURCES for s in labels.sources], bool)
    tri_ids = np.unique(labels.triangulation_ids[held & boot])
    if len(tri_ids):
        tris = store.get_triangulations(rnd.index, ids=[int(t) for t in tri_ids])
        for cid in np.unique(tris.capture_ids):
            for h in np.unique(tris.hands[tris.capture_ids == cid]):
                m = (tris.capture_ids == cid) & (tris.hands == h)
                parts.append(_frames_part(store, int(cid), int(h), tris.rows(np.flatnonzero(m)), labels, held,
                                          model_in, model_out, params, progress))
                frames += int(m.sum())
    t0 = held & ~boot
    if t0.any():
        parts.append(t0_part(labels, t0, model_in, model_out))
        t0_images = int(len(np.unique(labels.image_ids[t0])))
    report = compare(HeldOut.concat(parts), seed=rnd.index)
    report["held_out"] = {"frames": frames, "t0_images": t0_images, "labels": int(held.sum())}
    return report


def _frames_part(store: Store, cid: int, hand: int, sub, labels, held, model_in, model_out,
                 params: BootstrapParams, progress) -> HeldOut:
    """Held-out frames of one capture and hand: references left-one-view-out from d_i's detections, where the
    frame's label weights a joint as visible."""
    from core.skeleton import hand_name

    rig = store.rig(cid)
    grid = store.image_grid(cid)
    rows = grid_rows(grid, sub.frame_ids)
    for model in (model_in, model_out):  # d_i's are normally stored already: nothing to detect for it
        detect_capture(store, model, cid, params, hand=hand_name(hand), rows=with_lead_in(rows),
                       progress=(lambda s, d, t, n=model.name: progress(f"validate {n}", d, t)) if progress else None)
    before = store.get_detections(cid, int(model_in.id), hand=hand, frame_ids=sub.frame_ids)
    after = store.get_detections(cid, int(model_out.id), hand=hand, frame_ids=sub.frame_ids)
    ref = leave_one_view_out(before.keypoints, before.confidence, rig, params)  # (F, V, P, 2)
    easy, norm = view_geometry(rig, sub.tri.points3d)
    # Scored only where the accepted label weights the joint as visible (fingers a reviewer rejected stay out).
    mask = np.zeros(ref.shape[:3], bool)
    pos = {int(i): (f, v) for (f, v), i in np.ndenumerate(grid.image_ids[rows])}
    for i in np.flatnonzero(held):
        at = pos.get(int(labels.image_ids[i]))
        if at is not None and labels.hands[i] == hand:
            mask[at] = (labels.weight[i] > 0) & labels.visible[i]
    ref = np.where(mask[..., None], ref, np.nan)
    return HeldOut.from_views(before.keypoints, after.keypoints, ref, easy, norm, sub.ids)


def t0_part(labels, t0: np.ndarray, model_in, model_out) -> HeldOut:
    """Held-out T0 images: both models on the label's training box (2.2 × its joints' tight box), normalised by
    that box's larger side."""
    from app.loop.detect import read_rgb
    from core.skeleton import hand_name

    idx = [i for i in np.flatnonzero(t0) if (labels.weight[i] > 0).any()]
    samples = [Sample(labels.paths[i], np.where(labels.weight[i][:, None] > 0, labels.keypoints[i], np.nan),
                      labels.weight[i], hand=hand_name(labels.hands[i])) for i in idx]
    images = [read_rgb(s.image) for s in samples]
    ok = [k for k, im in enumerate(images) if im is not None]
    if not ok:
        return HeldOut.concat([])
    boxes = np.stack([samples[k].box for k in ok])
    hands = [samples[k].hand for k in ok]
    preds = [load_detector(m).detect([images[k] for k in ok], boxes, hands)[0] for m in (model_in, model_out)]
    ref = np.stack([samples[k].keypoints for k in ok])
    keys = t0_keys(labels)  # the bootstrap resamples whole T0 frames too; clusters apart from the frames' part
    return HeldOut(preds[0], preds[1], ref, np.array([samples[k].norm for k in ok]), np.full(len(ok), "t0"),
                   -(2**40) - np.array([int(keys[idx[k]]) for k in ok], np.int64))


def validation_summary(metrics: dict) -> str | None:
    """'worse: side 0.71 → 0.52, …' from a round's metrics['validation'] (None without one)."""
    v = (metrics or {}).get("validation")
    if not isinstance(v, dict):
        return None
    key = v.get("metric", "pck@0.2")
    parts = []
    for g, r in (v.get("groups") or {}).items():
        b, a = (r.get("before") or {}).get(key), (r.get("after") or {}).get(key)
        if g != "all" and b is not None and a is not None:
            parts.append(f"{g} {b:.3f} → {a:.3f}")
    off = v.get("offset") or {}
    if off.get("verdict") == "worse":  # what made a round worse that PCK does not show
        parts.append(f"systematic offset {off['before']:.3f} → {off['after']:.3f} hand lengths")
    kept = " (not taken: the next round starts from the previous model)" if v.get("rejected") else ""
    return f"{v.get('verdict', '?')}{kept}, {key.upper()}: " + (", ".join(parts) or "nothing held out")
