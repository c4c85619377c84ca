"""Shadow mode on synthetic captures: evaluation samples from the renderer's ground truth, a model's PCK on them,
and a round's labels and triangulations measured against the truth beside the Section 5 prediction."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from app.loop.common import grid_rows, open_round
from app.loop.detectors import load_detector
from core.evaluate import evaluate_detector
from core.samples import Sample
from core.shadow_metrics import false_triangulations, label_errors
from core.skeleton import FINGERS, NUM_KEYPOINTS, hand_name
from core.theory import predict
from db.store import Store


def gt_samples(store: Store, capture_id: int, hand: int = 0, min_visible: int = 8, stride: int = 1) -> list[Sample]:
    """Evaluation samples from a synthetic capture's ground truth: every view where the hand is in the image with at
    least `min_visible` visible joints. The PCK normaliser is the hand length (wrist → middle tip along the bones)
    projected at the hand's depth; the test box is 2.2 × that around the joints' tight-box centre."""
    gt = store.get_gt_hands2d(capture_id)
    _, hands3d, _ = store.get_hands3d(capture_id, source="synthetic")  # (F, 2, 21, 3) on the frame axis
    rig = store.rig(capture_id)
    grid = store.image_grid(capture_id)
    pts = gt["points"][:, :, hand].astype(np.float64)  # (F, V, 21, 2)
    vis = gt["visible"][:, :, hand] & gt["in_image"][:, :, hand]
    F, V = pts.shape[:2]
    X = hands3d[:, hand]
    chain = [0] + list(FINGERS[2])
    length = np.sum(np.linalg.norm(np.diff(X[:, chain], axis=1), axis=-1), axis=1)  # (F,)
    centre = np.nanmean(X, axis=1)  # (F, 3)
    depth = rig.depth(centre[:, None, :])[..., 0]  # (F, V)
    f = (rig.K[:, 0, 0] + rig.K[:, 1, 1]) / 2
    norm = f[None] * length[:, None] / depth
    out = []
    for fi in range(0, F, stride):
        for v in range(V):
            if not grid.ok[fi, v] or vis[fi, v].sum() < min_visible or not np.isfinite(norm[fi, v]):
                continue
            kp = np.where(gt["in_image"][fi, v, hand][:, None], pts[fi, v], np.nan)
            ok = np.isfinite(kp).all(-1)
            c = (np.nanmin(kp[ok], 0) + np.nanmax(kp[ok], 0)) / 2
            out.append(Sample(grid.paths[fi][v], kp, ok.astype(float), hand=hand_name(hand), norm=float(norm[fi, v]),
                              test_box=np.array([c[0], c[1], 2.2 * norm[fi, v]]),
                              meta={"azimuth_deg": float(gt["azimuth_deg"][fi, v, hand]),
                                    "elevation_deg": float(gt["elevation_deg"][fi, v, hand]),
                                    "frame": int(grid.frame_numbers[fi]), "view": v}))
    return out


def evaluate_on_captures(store: Store, model_row, capture_ids: Sequence[int], stride: int = 1,
                         exclude_frames: dict[int, set[int]] | None = None) -> dict[str, Any]:
    """PCK@0.1/@0.2 and pixel error of a model on ground-truth views of synthetic captures, easy / hard / all;
    `exclude_frames` {capture id: frame numbers} leaves out frames (e.g. those labelled for training)."""
    skip = exclude_frames or {}
    samples = [s for cid in capture_ids for s in gt_samples(store, int(cid), stride=stride)
               if s.meta["frame"] not in skip.get(int(cid), ())]
    if not samples:
        return {}
    _, summary = evaluate_detector(load_detector(model_row), samples)
    g = summary["groups"]
    return {name: {k: g[name][k] for k in ("examples", "pck@0.1", "pck@0.2", "mean_px_error", "median_px_error")}
            for name in ("easy", "hard", "all") if name in g}


EVAL_VIEWS = 300  # ground-truth views `round finish` measures d_i and d_{i+1} on, by default


def eval_rows(store: Store, capture_ids: Sequence[int], exclude_frames: dict[int, set[int]] | None = None,
              max_views: int | None = EVAL_VIEWS, seed: int = 0, hand: int = 0) -> dict[int, np.ndarray]:
    """{capture id: grid rows} of whole frames with ground-truth views (`gt_samples`), none of `exclude_frames`
    {capture id: frame numbers}: drawn at random with `seed` until they hold `max_views` views (None: every frame).
    Whole frames, so each model's detections there are made as a round makes them (crop priors from the
    neighbouring frame where it was detected too)."""
    skip = exclude_frames or {}
    cells = []  # (capture id, grid row, views)
    for cid in capture_ids:
        grid = store.image_grid(int(cid))
        row_of = {int(n): i for i, n in enumerate(grid.frame_numbers)}
        per: dict[int, int] = {}
        for smp in gt_samples(store, int(cid), hand=hand):
            if smp.meta["frame"] not in skip.get(int(cid), ()):
                r = row_of[smp.meta["frame"]]
                per[r] = per.get(r, 0) + 1
        cells += [(int(cid), r, n) for r, n in sorted(per.items())]
    order = np.random.default_rng(seed).permutation(len(cells))
    out: dict[int, list[int]] = {}
    total = 0
    for k in order:
        if max_views is not None and total >= max_views:
            break
        cid, r, n = cells[k]
        out.setdefault(cid, []).append(r)
        total += n
    return {c: np.sort(np.array(r, np.int64)) for c, r in out.items()}


def stored_pck(store: Store, model_row, rows: dict[int, np.ndarray], hand: int = 0) -> dict[str, Any]:
    """PCK@0.1/@0.2 and pixel errors of a model's stored detections against the ground truth on the views of grid
    rows `rows` {capture id: rows}, easy / hard / all (as `evaluate_on_captures` groups them); views the model has
    not detected count as missed."""
    from core.evaluate import summarize

    preds, gts, norms, elev, azim = [], [], [], [], []
    for cid, r in rows.items():
        grid = store.image_grid(int(cid))
        want = {int(grid.frame_numbers[i]) for i in r}
        det = store.get_detections(int(cid), int(model_row.id), hand=hand, frame_ids=grid.frame_ids[r])
        row_of = {int(n): i for i, n in enumerate(det.frame_numbers)}
        for smp in gt_samples(store, int(cid), hand=hand):
            f = smp.meta["frame"]
            if f not in want:
                continue
            kp = det.keypoints[row_of[f], smp.meta["view"]].astype(np.float64)
            preds.append(kp)
            gts.append(np.where(smp.weights[:, None] > 0, smp.keypoints, np.nan))
            norms.append(smp.norm)
            elev.append(smp.meta["elevation_deg"])
            azim.append(smp.meta["azimuth_deg"])
    if not preds:
        return {}
    g = summarize(np.array(preds), np.array(gts), np.array(norms), elevation_deg=np.array(elev),
                  azimuth_deg=np.array(azim))["groups"]
    return {name: {k: g[name][k] for k in ("examples", "pck@0.1", "pck@0.2", "mean_px_error", "median_px_error")}
            for name in ("easy", "hard", "all") if name in g}


def accepted_hand_errors_mm(store: Store, rnd) -> dict[str, Any]:
    """The accepted 3D hands against the renderer's: each triangulated joint's distance in mm (the capture's unit
    scaled by its metres per unit; fingers a reviewer rejected left out), median and 90th percentile, by joint count.
    The figure automatic multiview annotation is judged by."""
    from core.skeleton import FINGER_NAMES, FINGERS

    accepted = store.standing_verdicts(rnd.index, decisions=["accept"])
    ids = [v.triangulation_id for v in accepted if v.triangulation_id]
    if not ids:
        return {}
    tris = store.get_triangulations(rnd.index, ids=ids)
    by_id = {v.triangulation_id: v for v in accepted}
    errs = []
    for cid in np.unique(tris.capture_ids):
        m = tris.capture_ids == cid
        fids, truth, _ = store.get_hands3d(int(cid), source="synthetic")
        if not np.isfinite(truth).any():
            continue
        row = {int(f): i for i, f in enumerate(fids)}
        mm = 1000.0 * store.get_capture(int(cid)).unit_m
        for k in np.flatnonzero(m):
            X = tris.tri.points3d[k].copy()
            for name in (by_id[int(tris.ids[k])].rejected_fingers or {}):
                if name in FINGER_NAMES:
                    X[list(FINGERS[FINGER_NAMES.index(name)])] = np.nan
            T = truth[row[int(tris.frame_ids[k])], int(tris.hands[k])]
            d = np.linalg.norm(X - T, axis=-1) * mm
            errs.append(d[np.isfinite(d)])
    e = np.concatenate(errs) if errs else np.zeros(0)
    if not e.size:
        return {}
    return {"accepted_3d_joints": int(e.size), "accepted_3d_median_mm": float(np.median(e)),
            "accepted_3d_p90_mm": float(np.percentile(e, 90))}


def shadow_report(store: Store, round_index: int, sigma: float = 4.0) -> dict[str, Any]:
    """Shadow mode for a round on synthetic captures: accepted labels against ground truth, and the observed
    false-triangulation rate beside the Section 5 prediction for this rig and the input detector's PCK_σ."""
    rnd = open_round(store, round_index)
    report: dict[str, Any] = {"round": rnd.index}
    labels = store.training_labels(rounds=[rnd.index], manual=False)
    errs, rel, n_false, n_tri, pck_hits, pck_total, widths, views, n_points = [], [], 0, 0, 0, 0, [], 0, 0
    queued = {int(c.triangulation_id) for c in store.candidates(rnd.index) if c.triangulation_id is not None}
    q_false = q_tri = 0
    for cid in {int(c) for c in store.get_triangulations(rnd.index).capture_ids}:
        gt = store.get_gt_hands2d(cid)
        if not gt["has"].any():
            continue
        grid = store.image_grid(cid)
        pos = {int(i): (f, v) for (f, v), i in np.ndenumerate(grid.image_ids) if i >= 0}
        for i, img in enumerate(labels.image_ids):
            if int(img) in pos:
                f, v = pos[int(img)]
                h = int(labels.hands[i])
                errs.append(label_errors(labels.keypoints[i], labels.weight[i], gt["points"][f, v, h]))
                rel.append(errs[-1] / gt["hand_size_px"][f, v, h])  # in hand sizes (NaN where unknown)
        rig = store.rig(cid)
        views = len(rig)
        tris = store.get_triangulations(rnd.index, capture_id=cid)
        rows = grid_rows(grid, tris.frame_ids)
        for h in np.unique(tris.hands):
            m = tris.hands == h
            tri = tris.tri.frames(m)
            g2 = gt["points"][rows[m], :, int(h)].astype(np.float64)  # (F, V, 21, 2)
            bad, tot = false_triangulations(rig, tri, g2, sigma)
            n_false += bad
            n_tri += tot
            n_points += int(m.sum()) * NUM_KEYPOINTS
            q = np.isin(tris.ids[m], list(queued))
            if q.any():  # the same count over the frames the round queued for review
                bad, tot = false_triangulations(rig, tri.frames(q), g2[q], sigma)
                q_false += bad
                q_tri += tot
        det = store.get_detections(cid, int(rnd.model_in_id))
        g = gt["points"][:, :, 0].astype(np.float64)
        seen = gt["in_image"][:, :, 0] & (det.confidence > 0)
        e = np.linalg.norm(det.keypoints.astype(np.float64) - g, axis=-1)
        pck_hits += int((seen & (e <= sigma)).sum())
        pck_total += int(seen.sum())
        b = det.boxes
        widths += list((b[..., 2] - b[..., 0])[np.isfinite(b[..., 0])].ravel())
    report.update(accepted_hand_errors_mm(store, rnd))
    e = np.concatenate(errs) if errs else np.zeros(0)
    report["labels"] = int(len(labels.label_ids))
    report["label_keypoints"] = int(e.size)
    report["label_median_px"] = float(np.median(e)) if e.size else None
    report["label_share_over_sigma"] = float(np.mean(e > sigma)) if e.size else None
    r = np.concatenate(rel) if rel else np.zeros(0)
    r = r[np.isfinite(r)]
    report["label_share_over_0.2_hand"] = float(np.mean(r > 0.2)) if r.size else None
    report["false_triangulation_rate"] = n_false / n_tri if n_tri else None  # of triangulated keypoints
    report["queued_frames"] = len(queued)
    report["queue_false_triangulation_rate"] = q_false / q_tri if q_tri else None
    if n_points:  # per keypoint and frame, like Result 2's TP_p and FP_p
        report["observed_tp_point"] = (n_tri - n_false) / n_points
        report["observed_fp_point"] = n_false / n_points
    if pck_total and widths and views:
        pck_sigma = pck_hits / pck_total
        w = float(np.median(widths))
        p = predict(views=views, inliers=3, pck=pck_sigma, sigma=sigma, width=w, keypoints=NUM_KEYPOINTS)
        report["detector_pck_sigma_px"] = pck_sigma
        report["predicted_fp_point"] = float(p.fp_point)
        report["predicted_tp_point"] = float(p.tp_point)
        report["predicted_ft"] = float(p.ft)
        report["crop_width_px"] = w
    return report
