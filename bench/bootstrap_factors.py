"""Where the hard-view gain of bootstrapping is lost: one factor at a time, on a foreign test capture.

Starts from a finished `bench/bootstrap.py` run (its store, captures, T0 and d0) and re-trains d1 from d0 on
T0 ∪ T1 — the labels round `--round` produced, with the same held-out frames and T0 images `round finish` leaves
out — changing ONE setting of the defaults per row (3 epochs, blend A = 0.5 with d0, the MediaPipe augmentation):

- labels: bootstrapped (default) or the renderer's true joints on the very same label views and joints (the ceiling);
- blend A: d = (1 − A) · d0 + A · d1_tuned (core.detector.blend; A = 0 is d0 itself, A = 1 the tuned network);
- epochs 1 / 3 / 6 (the cosine schedule spans the run, so each is its own training);
- label noise: label views whose detection disagreed with the triangulation (fewer than 11 of 21 inlier joints)
  dropped; and, as a diagnostic, label joints more than σ from the truth given weight 0 (an oracle filter);
- class balance: label views of hard (side) views repeated ×2 / ×3 in training (view class from the triangulated
  3D hand: palm-plane normal against the camera ray, |elevation| < 45° is hard, as core.evaluate classes views);
- training crops: the crop jitter (rotation, centre shift, scale) none / default / wide; and the label's crop size
  2.2 × the projected hand length (as evaluation crops are) instead of 2.2 × the labels' tight box;
- more (unreviewed) frames as targets, the multiview-consistency idea: S, pseudo-labels of the round's OTHER
  triangulated frames of the training capture (not queued for review, so neither accepted nor among the held-out
  frames; no test capture), built as `round finish` builds labels (core.relabel: every view where triangulated, in
  the image, joints with ≥ `min_label_inliers` inlier views, no finger rejected), added to T0 ∪ T1 in training
  (validation stays the default's split of T0 ∪ T1): (a) `boot+S` the frames that passed the filters, weight 1;
  (b) `boot+S-w05` the same at joint weight 0.5 (core.training.tasks.LandmarkTask's coordinate loss is a weighted
  mean, so 0.5 is a soft target, not a mask); (c) `boot+S-all` every triangulated frame, filters ignored;
  (d) `truth+S` the ceiling of (a): T1 and S with the renderer's true joints on the same views and joints;
  (e) `boot+S-seed1` (a) with training seed 1 (noise);
- presence head / rotation search: every model is also run with the true upright angle as a crop prior and no
  rotation search (`LandmarkDetector(prior_min_presence=-1)`), and the share of views whose predicted wrist →
  middle-MCP direction is more than 45° off the truth (a wrong rotation won) is reported.

Every model is evaluated by view class (hard / easy: PCK@0.1, @0.2, median px, views) on the bench's foreign
capture (core/meshrender, `mesh_test`), on a bigger one rendered here (`--big-frames`, seed 21, `mesh_big`) and on
the held-out capture, exactly as app.loop.shadow.evaluate_on_captures does (test boxes, 4-rotation search + refine).
The d − d0 hard PCK@0.1 difference gets a 90 % interval from a bootstrap over test frames (1000 resamples).

The original store is never written: it is copied to `--out` first. Checkpoints and per-model evaluations are kept
in `--out` and reused on a rerun (delete them to redo).

    .venv/bin/python bench/bootstrap_factors.py --work runs/bench-mesh --out runs/factors  # ≈ 60 min, 2 shared cores
    .venv/bin/python bench/bootstrap_factors.py --only boot truth --no-held                  # the first rows only
    .venv/bin/python bench/bootstrap_factors.py --work runs/bench-mesh --out runs/factors \
        --only boot truth boot+S truth+S boot+S-w05 boot+S-all boot+S-seed1  # the S rows, ≈ 8-16 min each
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.loop.common import bodies_on_grid, grid_rows  # noqa: E402
from app.loop.finish import default_train_config, samples_from_labels  # noqa: E402
from app.loop.shadow import gt_samples  # noqa: E402
from app.loop.validate import FRAME_SHARE, held_out_labels  # noqa: E402
from core.detector.blend import blend_checkpoints  # noqa: E402
from core.detector.checkpoint import load_raw  # noqa: E402
from core.detector.landmark import LandmarkDetector, upright_angles  # noqa: E402
from core.detector.loading import open_detector  # noqa: E402
from core.evaluate import easy_views, keypoint_mask, normalized_errors, summarize  # noqa: E402
from core.fingers.geometry import palm_frames  # noqa: E402
from core.params import BootstrapParams  # noqa: E402
from core.relabel import relabel  # noqa: E402
from core.samples import Sample, load_image  # noqa: E402
from core.skeleton import (
    FINGERS,  # noqa: E402
    HANDS,  # noqa: E402
)
from core.training import Augment, split_indices, train  # noqa: E402
from core.visibility import elbows_from_body  # noqa: E402
from db.store import Store  # noqa: E402

INLIER_MIN = 11  # label views with fewer inlier joints than this are dropped by the agreement filter
WIDE = {"rotation_deg": 45.0, "translate": 0.15, "scale": (0.75, 1.33)}
NONE = {"rotation_deg": 0.0, "translate": 0.0, "scale": (1.0, 1.0)}

# training variants: name -> (labels, what changes); rows: (row, variant, blend A)
VARIANTS = {
    "boot": ("bootstrapped", "defaults"),
    "truth": ("true joints", "defaults"),
    "boot-seed1": ("bootstrapped", "training seed 1 (order, augmentation, validation split): training noise"),
    "boot-bal3": ("bootstrapped", "hard label views ×3"),
    "boot-jit0": ("bootstrapped", "no crop jitter (rotation 0, shift 0, scale 1)"),
    "boot-jitwide": ("bootstrapped", "wide crop jitter (rotation ±45°, shift ±0.15, scale 0.75-1.33)"),
    "boot-e6": ("bootstrapped", "6 epochs"),
    "boot-e1": ("bootstrapped", "1 epoch"),
    "boot-box": ("bootstrapped", "label crop 2.2 × projected hand length"),
    "boot-inl": ("bootstrapped", f"label views with < {INLIER_MIN} inlier joints dropped"),
    "boot-bal2": ("bootstrapped", "hard label views ×2"),
    "boot-oracle": ("bootstrapped", "label joints > σ from the truth weight 0 (oracle)"),
    "truth-e6": ("true joints", "6 epochs"),
    "boot+S": ("bootstrapped + S", "(a) + S: the other passed frames' pseudo-labels, weight 1"),
    "truth+S": ("true joints + S", "(d) as (a) with the true joints (its ceiling)"),
    "boot+S-w05": ("bootstrapped + S", "(b) as (a), S joint weight 0.5"),
    "boot+S-all": ("bootstrapped + S", "(c) + S of every triangulated frame (no filter), weight 1"),
    "boot+S-seed1": ("bootstrapped + S", "(e) as (a), training seed 1"),
}
BLENDS = {"boot": (0.25, 0.5, 1.0), "truth": (0.25, 0.5, 1.0)}
DEFAULT_ROW = "boot A=0.5"


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# -- labels -------------------------------------------------------------------------------------------------------
def label_context(store: Store, labels, round_index: int) -> dict[int, dict]:
    """Per bootstrap label id: its view's class from the triangulated hand (`hard`), the class from the renderer
    (`hard_gt`), the true joints (`truth`, NaN outside the image), inlier joints in that view, the true error of
    each label joint, and the test-style crop box (2.2 × projected hand length from the triangulated hand)."""
    rnd = store.get_round(round_index)
    boot = [i for i, s in enumerate(labels.sources) if s == "bootstrap"]
    tris = store.get_triangulations(rnd.index, ids=sorted({int(labels.triangulation_ids[i]) for i in boot}))
    row_of = {int(t): k for k, t in enumerate(tris.ids)}
    out: dict[int, dict] = {}
    for cid in np.unique(tris.capture_ids):
        cid = int(cid)
        grid, rig, gt = store.image_grid(cid), store.rig(cid), store.get_gt_hands2d(cid)
        pos = {int(i): (f, v) for (f, v), i in np.ndenumerate(grid.image_ids) if i >= 0}
        centres = np.stack([cam.center for cam in rig])
        fx = (rig.K[:, 0, 0] + rig.K[:, 1, 1]) / 2
        _, normal, _ = palm_frames(tris.tri.points3d)
        chain = [0] + list(FINGERS[2])
        for i in boot:
            img = int(labels.image_ids[i])
            if img not in pos:
                continue
            f, v = pos[img]
            k = row_of[int(labels.triangulation_ids[i])]
            if int(tris.capture_ids[k]) != cid:
                continue
            X = tris.tri.points3d[k]
            ray = centres[v] - X[0]
            ray /= np.linalg.norm(ray)
            el = np.degrees(np.arcsin(min(1.0, abs(float(normal[k] @ ray))))) if np.isfinite(normal[k]).all() \
                else np.nan
            h = int(labels.hands[i])
            truth = np.where(gt["in_image"][f, v, h][:, None], gt["points"][f, v, h].astype(np.float64), np.nan)
            w = labels.weight[i]
            err = np.where(w > 0, np.linalg.norm(labels.keypoints[i] - truth, axis=-1), np.nan)
            length = float(np.sum(np.linalg.norm(np.diff(X[chain], axis=0), axis=-1)))
            centre = np.nanmean(X, axis=0)
            depth = float(rig.depth(centre[None])[v, 0])
            kp = np.where(w[:, None] > 0, labels.keypoints[i], np.nan)
            ok = np.isfinite(kp).all(-1)
            c = (kp[ok].min(0) + kp[ok].max(0)) / 2 if ok.any() else np.full(2, np.nan)
            out[int(labels.label_ids[i])] = {
                "hard": bool(np.isfinite(el) and el < 45.0),
                "hard_gt": bool(not easy_views(np.array([gt["elevation_deg"][f, v, h]]))[0]),
                "truth": truth, "inliers": int(tris.tri.inliers[k, v].sum()), "err": err,
                "box": np.array([c[0], c[1], 2.2 * fx[v] * length / depth])}
    return out


def label_stats(samples: list[Sample], ctx: dict[int, dict], sigma: float) -> dict:
    """What the training labels are, by view class: counts, true error, inlier joints, crop size ratio."""
    out = {}
    boot = [s for s in samples if s.meta["source"] == "bootstrap" and s.meta["label_id"] in ctx]
    hard = np.array([ctx[s.meta["label_id"]]["hard"] for s in boot])
    hard_gt = np.array([ctx[s.meta["label_id"]]["hard_gt"] for s in boot])
    out["t0_samples"] = len(samples) - len(boot)
    out["label_views"] = len(boot)
    out["class_agreement_with_renderer"] = float(np.mean(hard == hard_gt)) if len(boot) else None
    for name, m in (("hard", hard), ("easy", ~hard)):
        sel = [s for s, k in zip(boot, m, strict=True) if k]
        e = np.concatenate([ctx[s.meta["label_id"]]["err"] for s in sel]) if sel else np.zeros(0)
        e = e[np.isfinite(e)]
        inl = np.array([ctx[s.meta["label_id"]]["inliers"] for s in sel])
        ratio = np.array([s.test_box[2] / ctx[s.meta["label_id"]]["box"][2] for s in sel])
        out[name] = {"views": len(sel), "median_err_px": float(np.median(e)) if e.size else None,
                     "share_over_sigma": float(np.mean(e > sigma)) if e.size else None,
                     "median_inlier_joints": float(np.median(inl)) if inl.size else None,
                     f"share_under_{INLIER_MIN}_inliers": float(np.mean(inl < INLIER_MIN)) if inl.size else None,
                     "label_box_over_length_box": float(np.median(ratio)) if ratio.size else None}
    return out


def pseudo_samples(store: Store, rnd, labels, exclude_captures: set[int], passed_only: bool) -> list[Sample]:
    """S: pseudo-labels of the round's triangulated frames that were not queued for review (so neither accepted
    nor held out) and are not in `exclude_captures`, built as app.loop.finish.build_labels builds labels (no
    finger rejected) and turned into samples as samples_from_labels does; `passed_only`: frames that passed the
    filters. meta: source 'pseudo', frame, view, visible, the true joints (`truth`, NaN outside the image) and
    the renderer's view class (`hard_gt`)."""
    params = BootstrapParams.from_dict(rnd.params)
    tris = store.get_triangulations(rnd.index)
    queued = {(int(c.frame_id), int(c.person), int(c.hand)) for c in store.candidates(rnd.index, active_only=False)}
    by_id = {int(t): k for k, t in enumerate(tris.ids)}
    labelled = {int(tris.frame_ids[by_id[int(t)]]) for t, s in zip(labels.triangulation_ids, labels.sources,
                                                                    strict=True)
                if s in ("bootstrap", "corrected") and int(t) in by_id}
    out: list[Sample] = []
    for cid in np.unique(tris.capture_ids):
        cid = int(cid)
        if cid in exclude_captures:
            continue
        sel = [k for k in range(len(tris.ids)) if int(tris.capture_ids[k]) == cid
               and (int(tris.frame_ids[k]), int(tris.persons[k]), int(tris.hands[k])) not in queued
               and int(tris.frame_ids[k]) not in labelled and (tris.passed[k] or not passed_only)]
        if not sel:
            continue
        sub = tris.rows(sel)
        rig, cap, grid, gt = store.rig(cid), store.get_capture(cid), store.image_grid(cid), store.get_gt_hands2d(cid)
        body = bodies_on_grid(store, cid, sub.frame_ids)
        kp, w, vis = relabel(rig, sub.tri.points3d, sub.tri.inliers, np.zeros((len(sel), 5), bool), params,
                             torso=body if cap.has_torso else None, elbows=elbows_from_body(body, sub.hands),
                             unit_m=cap.unit_m)
        rows = grid_rows(grid, sub.frame_ids)
        img = grid.image_ids[rows]
        use = (img >= 0) & grid.ok[rows] & (w.sum(axis=-1) > 0)
        for fi, vi in zip(*np.nonzero(use), strict=True):
            f, h = int(rows[fi]), int(sub.hands[fi])
            truth = np.where(gt["in_image"][f, vi, h][:, None], gt["points"][f, vi, h].astype(np.float64), np.nan)
            out.append(Sample(grid.paths[f][vi], np.where(w[fi, vi][:, None] > 0, kp[fi, vi], np.nan), w[fi, vi],
                              hand=HANDS[h], meta={
                                  "source": "pseudo", "frame": int(sub.frame_ids[fi]), "view": int(vi),
                                  "visible": vis[fi, vi], "truth": truth, "passed": bool(sub.passed[fi]),
                                  "hard_gt": bool(not easy_views(np.array([gt["elevation_deg"][f, vi, h]]))[0])}))
    return out


def pseudo_stats(samples: list[Sample], sigma: float) -> dict:
    """How many S samples (frames × views, joints) and how far their joints are from the truth, by the renderer's
    view class."""
    out: dict = {"frames": len({s.meta["frame"] for s in samples}), "samples": len(samples),
                 "joints": int(sum((s.weights > 0).sum() for s in samples))}
    for name, hard in (("hard", True), ("easy", False)):
        sel = [s for s in samples if s.meta["hard_gt"] == hard]
        e = np.concatenate([np.linalg.norm(s.keypoints - s.meta["truth"], axis=-1)[s.weights > 0] for s in sel]) \
            if sel else np.zeros(0)
        e = e[np.isfinite(e)]
        out[name] = {"views": len(sel), "median_err_px": float(np.median(e)) if e.size else None,
                     "share_over_sigma": float(np.mean(e > sigma)) if e.size else None}
    return out


def with_pseudo(name: str, base: list[Sample], ctx: dict, sigma: float, pseudo: dict[str, list[Sample]],
                seed: int, val_fraction: float) -> tuple[list[Sample], list[Sample], int]:
    """Training and validation samples of an S variant: the default's (or the truth variant's) split of T0 ∪ T1,
    S added to training only (as `name` changes it). Returns (train, validation, S samples used)."""
    core = variant_samples("truth" if name.startswith("truth") else "boot", base, ctx, sigma)
    tr, va = split_indices(len(core), val_fraction, seed)
    extra = []
    for s in pseudo["all" if name == "boot+S-all" else "passed"]:
        if name.startswith("truth"):
            w = s.weights * np.isfinite(s.meta["truth"]).all(-1)
            if (w > 0).any():
                extra.append(Sample(s.image, s.meta["truth"], w, hand=s.hand, meta=s.meta))
        elif name == "boot+S-w05":
            extra.append(Sample(s.image, s.keypoints, 0.5 * s.weights, hand=s.hand, box=s.box, norm=s.norm,
                                test_box=s.test_box, meta=s.meta))
        else:
            extra.append(s)
    return [core[i] for i in tr] + extra, [core[i] for i in va], len(extra)


def variant_samples(name: str, base: list[Sample], ctx: dict[int, dict], sigma: float) -> list[Sample]:
    """T0 ∪ T1 as `name` changes it (order kept, so the validation split is the default's)."""
    out = []
    for s in base:
        c = ctx.get(s.meta.get("label_id")) if s.meta["source"] == "bootstrap" else None
        if c is None:
            out.append(s)
            continue
        if name.startswith("truth"):
            w = s.weights * np.isfinite(c["truth"]).all(-1)
            if (w > 0).any():
                out.append(Sample(s.image, c["truth"], w, hand=s.hand, meta=s.meta))
        elif name == "boot-inl":
            if c["inliers"] >= INLIER_MIN:
                out.append(s)
        elif name == "boot-oracle":
            w = s.weights * ~(np.nan_to_num(c["err"], nan=0.0) > sigma)
            if (w > 0).any():
                out.append(Sample(s.image, s.keypoints, w, hand=s.hand, meta=s.meta))
        elif name == "boot-box":
            box = c["box"] if np.isfinite(c["box"]).all() else s.test_box
            out.append(Sample(s.image, s.keypoints, s.weights, hand=s.hand, box=s.box, norm=s.norm, test_box=box,
                              meta=s.meta))
        else:
            out.append(s)
    return out


def train_variant(name: str, base: list[Sample], ctx: dict, d0_path: str, out_dir: Path, epochs: int,
                  sigma: float, pseudo=None) -> Path:
    """The fine-tuned (un-blended) checkpoint of a variant; reused when a finished one is there."""
    out = out_dir / f"{name}-tuned.pt"
    cfg = default_train_config(epochs, arch="mediapipe")
    if name.endswith("-e6"):
        cfg = dataclasses.replace(cfg, epochs=6)
    elif name.endswith("-e1"):
        cfg = dataclasses.replace(cfg, epochs=1)
    elif name.endswith("-seed1"):
        cfg = dataclasses.replace(cfg, seed=1)
    elif name in ("boot-jit0", "boot-jitwide"):
        cfg = dataclasses.replace(cfg, augment=dataclasses.replace(cfg.augment or Augment(),
                                                                   **(NONE if name == "boot-jit0" else WIDE)))
    if out.exists():
        state = load_raw(out).get("train_state") or {}
        if state.get("epoch") == cfg.epochs:
            return out
    samples = variant_samples(name, base, ctx, sigma)
    val = None
    n_extra = 0
    if "+S" in name:
        samples, val, n_extra = with_pseudo(name, base, ctx, sigma, pseudo(), cfg.seed, cfg.val_fraction)
    elif name.startswith("boot-bal"):  # the default's validation split, then hard label views repeated in training
        k = int(name[-1])
        tr, va = split_indices(len(samples), cfg.val_fraction, cfg.seed)
        val = [samples[i] for i in va]
        train_set = []
        for i in tr:
            s = samples[i]
            c = ctx.get(s.meta.get("label_id")) if s.meta["source"] == "bootstrap" else None
            train_set += [s] * (k if c is not None and c["hard"] else 1)
        samples = train_set
    log(f"training {name}: {len(samples)} samples{'' if val is None else f' (+{len(val)} validation)'}, "
        f"{cfg.epochs} epochs, augment {cfg.augment}")
    t0 = time.time()
    train(samples, out, cfg, val_samples=val, init=d0_path, overwrite=True)
    log(f"trained {name} in {time.time() - t0:.0f} s")
    out.with_suffix(".json").write_text(json.dumps({
        "train_samples": len(samples), "val_samples": None if val is None else len(val), "pseudo_samples": n_extra,
        "epochs": cfg.epochs, "seed": cfg.seed, "train_seconds": time.time() - t0}))
    return out


def blended(tuned: Path, d0_path: str, alpha: float) -> Path:
    if alpha >= 1.0:
        return tuned
    out = tuned.with_name(tuned.name.replace("-tuned.pt", f"-A{alpha:g}.pt"))
    if not out.exists() or out.stat().st_mtime < tuned.stat().st_mtime:
        blend_checkpoints(d0_path, tuned, alpha, out)
    return out


# -- evaluation ---------------------------------------------------------------------------------------------------
def evaluate(path: str, samples: list[Sample], oracle: bool = False, batch: int = 64) -> dict:
    """As evaluate_on_captures (test boxes, 4-rotation search + refine), keeping per-view hits for the bootstrap;
    `oracle`: one crop at the true upright angle, no rotation search."""
    det = open_detector(path)
    if oracle:
        det = LandmarkDetector(det.model, prior_min_presence=-1.0, source=str(path))
    preds = []
    for i in range(0, len(samples), batch):
        chunk = samples[i:i + batch]
        images = [load_image(s.image, s.name) for s in chunk]
        boxes = np.stack([s.test_box for s in chunk])
        angles = upright_angles(np.stack([s.keypoints for s in chunk])) if oracle else None
        kp, _ = det.detect(images, boxes, [s.hand for s in chunk], angles=angles)
        preds.append(kp)
    pred = np.concatenate(preds)
    gt = np.stack([s.keypoints for s in samples])
    mask = keypoint_mask(gt, np.stack([s.weights for s in samples]))
    norm = np.array([s.norm for s in samples])
    el = np.array([s.meta["elevation_deg"] for s in samples])
    az = np.array([s.meta["azimuth_deg"] for s in samples])
    g = summarize(pred, gt, norm, mask, az, el)["groups"]
    err = normalized_errors(pred, gt, norm)
    hit = np.where(mask, np.nan_to_num(err, nan=np.inf) < 0.1, False).sum(1)
    turn = np.abs((upright_angles(pred) - upright_angles(gt) + 180.0) % 360.0 - 180.0)
    easy = easy_views(el)
    res = {k: {m: g[k][m] for m in ("examples", "pck@0.1", "pck@0.2", "median_px_error")} for k in ("hard", "easy")}
    for k, sel in (("hard", ~easy), ("easy", easy)):
        res[k]["wrong_rotation"] = float(np.mean(turn[sel] > 45.0)) if sel.any() else None
    res["per_view"] = {"frame": [int(s.meta["frame"]) for s in samples], "easy": easy.tolist(),
                       "hits": hit.astype(int).tolist(), "total": mask.sum(1).astype(int).tolist()}
    res["counts"] = det.counts.as_dict()
    return res


def frame_bootstrap(a: dict, b: dict, n: int = 1000, seed: int = 0, cls: str = "hard") -> tuple[float, float]:
    """90 % interval of the PCK@0.1 difference b − a on `cls` views, over test frames resampled with replacement
    (paired: both models on the same draws)."""
    pa, pb = a["per_view"], b["per_view"]
    frames = np.array(pa["frame"])
    sel = np.array(pa["easy"]) if cls == "easy" else ~np.array(pa["easy"])
    uf = np.unique(frames)
    idx = np.searchsorted(uf, frames)
    sums = np.zeros((3, len(uf)))
    for j, arr in enumerate((pa["hits"], pb["hits"], pa["total"])):
        np.add.at(sums[j], idx[sel], np.array(arr)[sel])
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(uf), (n, len(uf)))
    w = np.stack([np.bincount(d, minlength=len(uf)) for d in draws])  # (n, frames)
    tot = w @ sums[2]
    diff = (w @ sums[1] - w @ sums[0]) / np.maximum(tot, 1)
    lo, hi = np.percentile(diff, [5, 95])
    return float(lo), float(hi)


def pooled(parts: list[dict]) -> dict:
    """PCK@0.1 by view class over several test captures' views (frames kept apart), with their per-view hits."""
    pv = {"frame": [], "easy": [], "hits": [], "total": []}
    for k, r in enumerate(parts):
        pv["frame"] += [100_000 * k + f for f in r["per_view"]["frame"]]
        for key in ("easy", "hits", "total"):
            pv[key] += r["per_view"][key]
    easy, hits, total = (np.array(pv[k]) for k in ("easy", "hits", "total"))
    out: dict = {"per_view": pv}
    for name, sel in (("hard", ~easy), ("easy", easy)):
        out[name] = {"examples": int(sel.sum()), "pck@0.1": float(hits[sel].sum() / max(1, total[sel].sum()))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/bench-mesh", help="a finished bench/bootstrap.py folder")
    ap.add_argument("--sigma", type=float, default=4.0, help="which of its stores (bench_sigma{σ}.db)")
    ap.add_argument("--round", type=int, default=0, help="use this round's labels (d0 as init)")
    ap.add_argument("--epochs", type=int, default=3, help="the default fine-tuning epochs (the bench run's)")
    ap.add_argument("--out", default="runs/factors")
    ap.add_argument("--big-frames", type=int, default=60, help="frames of the bigger foreign test (0: none)")
    ap.add_argument("--no-held", action="store_true", help="skip the held-out capture (the slowest evaluation)")
    ap.add_argument("--only", nargs="*", default=None, help=f"train only these variants ({', '.join(VARIANTS)})")
    args = ap.parse_args()
    t_start = time.time()
    work, out = Path(args.work), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    db = out / "store.db"
    if not db.exists():  # the original store is never written
        shutil.copyfile(work / f"bench_sigma{args.sigma:g}.db", db)
    store = Store(db)
    caps = {Path(c.root).name: int(c.id) for c in store.captures()}
    hid = int(store.captures()[1].id)  # bench order: bootstrap capture, held-out capture, mesh_test, T0
    tests = {"mesh_test": caps["mesh_test"]}
    if args.big_frames:
        big = out / "mesh_big"
        if not (big / "gt" / "hands2d.npz").exists():
            from core.meshrender.capture import write_mesh_capture

            log(f"rendering {big} ({args.big_frames} frames, seed 21)")
            write_mesh_capture(big, views=12, frames=args.big_frames, seed=21, width=320, height=240, force=True)
        if big.name not in caps:
            from db.panoptic import import_panoptic

            caps[big.name] = int(import_panoptic(store, big).capture_id)
        tests["mesh_big"] = caps[big.name]
    if not args.no_held:
        tests["heldout_cap"] = hid
    test_samples = {k: gt_samples(store, c) for k, c in tests.items()}
    log("test views: " + ", ".join(f"{k} {len(v)}" for k, v in test_samples.items()))

    rnd = store.get_round(args.round)
    d0_path = store.get_model(int(rnd.model_in_id)).path
    labels = store.training_labels(rounds=[rnd.index], manual=True)
    held = held_out_labels(labels, seed=rnd.index, frame_share=FRAME_SHARE)
    held_ids = {int(i) for i in labels.label_ids[held]}
    base = [s for s in samples_from_labels(labels) if s.meta["label_id"] not in held_ids]
    ctx = label_context(store, labels, rnd.index)
    stats = label_stats(base, ctx, args.sigma)
    log(f"T0 ∪ T1: {len(base)} samples (the run trained on {(rnd.counts or {}).get('train_samples')}); "
        f"labels {json.dumps(stats, default=float)}")

    names = [n for n in VARIANTS if args.only is None or n in args.only]
    s_cache: dict[str, list[Sample]] = {}
    s_stats: dict[str, dict] = {}

    def pseudo() -> dict[str, list[Sample]]:  # built on first use (the S rows only)
        if not s_cache:
            for mode in ("passed", "all"):
                s_cache[mode] = pseudo_samples(store, rnd, labels, set(tests.values()), mode == "passed")
                s_stats[mode] = pseudo_stats(s_cache[mode], args.sigma)
            log(f"S: {json.dumps(s_stats)}")
        return s_cache

    rows = [("d0", None, 0.0)]
    for n in names:
        rows += [(f"{n} A={a:g}", n, a) for a in BLENDS.get(n, (0.5,))]
    cache = out / "evals"
    cache.mkdir(exist_ok=True)
    results: dict[str, dict] = {}
    tuned: dict[str, Path] = {}
    for row, var, alpha in rows:
        if var is not None and var not in tuned:
            tuned[var] = train_variant(var, base, ctx, d0_path, out, args.epochs, args.sigma, pseudo)
        path = d0_path if var is None else str(blended(tuned[var], d0_path, alpha))
        results[row] = {}
        for test, smp in test_samples.items():
            modes = ("search", "oracle") if test.startswith("mesh") else ("search",)
            for mode in modes:
                f = cache / f"{row.replace(' ', '_')}__{test}__{mode}.json"
                if f.exists() and f.stat().st_mtime >= Path(path).stat().st_mtime:
                    r = json.loads(f.read_text())
                else:
                    t0 = time.time()
                    r = evaluate(path, smp, oracle=mode == "oracle")
                    f.write_text(json.dumps(r, default=float))
                    log(f"{row} on {test} ({mode}): hard {r['hard']['pck@0.1']:.3f} easy {r['easy']['pck@0.1']:.3f} "
                        f"in {time.time() - t0:.0f} s")
                results[row][f"{test}/{mode}"] = r
    meshes = [k for k in next(iter(results.values())) if k.startswith("mesh") and k.endswith("/search")]
    if len(meshes) > 1:  # both foreign captures together
        for row in results:
            results[row]["mesh_all/search"] = pooled([results[row][k] for k in meshes])
    for row in results:
        for key, r in results[row].items():
            for cls in ("hard", "easy"):
                r[cls]["delta_ci90"] = frame_bootstrap(results["d0"][key], r, cls=cls) if row != "d0" else None
                if DEFAULT_ROW in results:  # against the default row, paired the same way
                    r[cls]["vs_default_ci90"] = frame_bootstrap(results[DEFAULT_ROW][key], r, cls=cls)

    print(f"\nd1 variants from d0 ({d0_path}) on T0 ∪ T1 of round {rnd.index} ({len(base)} samples: "
          f"{stats['t0_samples']} T0, {stats['label_views']} label views, {stats['hard']['views']} hard / "
          f"{stats['easy']['views']} easy by the triangulated hand); A: d = (1 − A) · d0 + A · d1_tuned; "
          f"{time.time() - t_start:.0f} s\n")
    print_table(results, rows, [k for k in next(iter(results.values())) if k != "mesh_all/search"])
    if "mesh_all/search" in results["d0"]:
        print_pooled(results, rows, "mesh_all/search")
    print("\nlabels: " + json.dumps(stats, default=float))
    if any("+S" in n for n in names):
        pseudo()
        print("S (pseudo-labels of the unreviewed frames): " + json.dumps(s_stats, default=float))
    training = {}
    for var, p in tuned.items():
        f = p.with_suffix(".json")
        training[var] = json.loads(f.read_text()) if f.exists() else None
        if "+S" in var and training[var]:
            t = training[var]
            print(f"{var}: {t['train_samples']} training samples ({t['pseudo_samples']} of S) + "
                  f"{t['val_samples']} validation, trained in {t['train_seconds']:.0f} s")
    doc = {"rows": [{"row": r, "variant": v, "labels": VARIANTS.get(v, ("–",))[0] if v else "d0",
                     "change": VARIANTS[v][1] if v else "d0", "blend": a, "eval": {
                         k: {c: val for c, val in e.items() if c not in ("per_view",)}
                         for k, e in results[r].items()}} for r, v, a in rows],
           "label_stats": stats, "pseudo_stats": s_stats, "training": training, "seconds": time.time() - t_start}
    (out / "factors.json").write_text(json.dumps(doc, indent=1, default=float))
    store.close()


def print_table(results: dict, rows: list, keys: list[str]) -> None:
    for key in keys:
        test, mode = key.split("/")
        d0 = results["d0"][key]
        print(f"\n{test}, {'4-rotation search + refine' if mode == 'search' else 'true upright angle, no search'} "
              f"({d0['hard']['examples']} hard / {d0['easy']['examples']} easy views):\n")
        print("| row | labels | change | A | hard PCK@0.1 | Δ hard vs d0 (90 % CI) | hard PCK@0.2 | hard med px | "
              "easy PCK@0.1 | Δ easy (90 % CI) | easy PCK@0.2 | easy med px | wrong rotation hard / easy |")
        print("|--|--|--|--|--|--|--|--|--|--|--|--|--|")
        for row, var, a in rows:
            e = results[row][key]
            h, z = e["hard"], e["easy"]
            ci, cz = h.get("delta_ci90"), z.get("delta_ci90")
            dh = h["pck@0.1"] - d0["hard"]["pck@0.1"]
            dz = z["pck@0.1"] - d0["easy"]["pck@0.1"]
            print(f"| {row} | {VARIANTS[var][0] if var else 'd0'} | {VARIANTS[var][1] if var else '–'} | {a:g} | "
                  f"{h['pck@0.1']:.3f} | {dh:+.3f}" + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "") +
                  f" | {h['pck@0.2']:.3f} | {h['median_px_error']:.2f} | {z['pck@0.1']:.3f} | {dz:+.3f}"
                  + (f" [{cz[0]:+.3f}, {cz[1]:+.3f}]" if cz else "") +
                  f" | {z['pck@0.2']:.3f} | {z['median_px_error']:.2f} | "
                  f"{h['wrong_rotation'] * 100:.1f} % / {z['wrong_rotation'] * 100:.1f} % |")


def print_pooled(results: dict, rows: list, key: str) -> None:
    d0 = results["d0"][key]
    print(f"\nboth foreign captures pooled ({d0['hard']['examples']} hard / {d0['easy']['examples']} easy views, "
          "4-rotation search + refine), PCK@0.1 with paired 90 % frame-bootstrap intervals of the difference:\n")
    print("| row | labels | change | A | hard PCK@0.1 | Δ hard vs d0 (90 % CI) | Δ hard vs default (90 % CI) | "
          "easy PCK@0.1 | Δ easy vs d0 (90 % CI) | Δ easy vs default (90 % CI) |")
    print("|--|--|--|--|--|--|--|--|--|--|")
    base = results.get(DEFAULT_ROW, {}).get(key)
    for row, var, a in rows:
        h, z = results[row][key]["hard"], results[row][key]["easy"]
        cells = []
        for cls, e in (("hard", h), ("easy", z)):
            ci, cd = e.get("delta_ci90"), e.get("vs_default_ci90")
            dd = f"{e['pck@0.1'] - base[cls]['pck@0.1']:+.3f}" if base else "–"
            cells.append(f"{e['pck@0.1']:.3f} | {e['pck@0.1'] - d0[cls]['pck@0.1']:+.3f}"
                         + (f" [{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else "") + f" | {dd}"
                         + (f" [{cd[0]:+.3f}, {cd[1]:+.3f}]" if cd and row != DEFAULT_ROW else ""))
        print(f"| {row} | {VARIANTS[var][0] if var else 'd0'} | {VARIANTS[var][1] if var else '–'} | {a:g} | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
