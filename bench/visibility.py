"""Agreement of the labels' visibility with the renderer's truth on synthetic captures.

Each joint of a bootstrap label is visible in a view when the triangulated hand itself does not hide it
(core.visibility: rays against finger, palm and forearm capsules) and it projects inside the image; the truth is
the renderer's depth test (gt/hands2d.npz `visible`, which includes `in_image`). Two captures, rendered once into
the work folder and reused:

- demo: the `mvboot demo` capture (dome31, 60 frames, 320×240, seed 0);
- bench: the shadow-mode bench's bootstrap capture (bench/bootstrap.py: dome31, 150 frames, 320×240, seed 11);
- seed23: a third capture (dome31, 60 frames, 320×240, seed 23), kept out of every choice of the model's
  parameters, to show the numbers hold on a capture nothing was tuned on.

Three sources of 3D hands:

- truth: the renderer's 3D joints (what the geometry itself gets right);
- noise: the true 2D joints plus detector-like noise (`--noise-px` on visible joints, 2.5× on hidden ones,
  `--outliers` of the detections replaced by random points near the hand at low confidence), triangulated as a
  round does (core.triangulate, λ, σ and 3 inliers), every frame;
- d0: a real round 0 through the store (`--model`, default MediaPipe's network: detect every view, triangulate,
  filter, queue, `review --auto`, build the labels) — the labels exactly as training and the COCO export see them.

Agreement is counted on the labels' weighted joints (weight > 0: triangulated, kept and inside the image) and,
for the noise source, also on every triangulated joint. "all visible" is the old labels' rule (every weighted
joint visible).

    .venv/bin/python bench/visibility.py --work runs/vis                       # noise, both captures
    .venv/bin/python bench/visibility.py --work runs/vis --source d0 --capture demo
    .venv/bin/python bench/visibility.py --work runs/vis --source d0 --capture demo --occluded-weights 1,0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.formats.calibration import read_panoptic  # noqa: E402
from core.params import BootstrapParams  # noqa: E402
from core.synth.capture import write_capture  # noqa: E402
from core.triangulate import triangulate  # noqa: E402
from core.visibility import agreement, elbows_from_body, joint_visibility  # noqa: E402

CAPTURES = {"demo": {"frames": 60, "seed": 0}, "bench": {"frames": 150, "seed": 11},
            "seed23": {"frames": 60, "seed": 23}}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def render(work: Path, name: str, rig: str, resolution: str) -> Path:
    """The capture `name` in work/name (rendered unless it is there)."""
    out = work / name
    if not (out / "gt" / "hands2d.npz").exists():
        w, h = (int(v) for v in resolution.lower().split("x"))
        log(f"rendering the {name} capture ({rig}, {CAPTURES[name]['frames']} frames, {w}x{h})")
        write_capture(out, rig=rig, width=w, height=h, force=True, **CAPTURES[name])
    return out


def load_truth(folder: Path) -> dict:
    """Rig, 2D truth (F, V, 21, 2), visible (F, V, 21) and coco19 bodies (F, 19, 4) of the right hand."""
    rig = read_panoptic(next(folder.glob("calibration_*.json")))
    g2 = np.load(folder / "gt" / "hands2d.npz")
    F = len(g2["frames"])
    body = np.full((F, 19, 4), np.nan)
    for f in range(F):
        doc = json.loads((folder / "hdPose3d_stage1_coco19" / f"body3DScene_{f:08d}.json").read_text())
        if doc.get("bodies"):
            body[f] = np.asarray(doc["bodies"][0]["joints19"], np.float64).reshape(19, 4)
    return {"rig": rig, "points": g2["points2d"][:, :, 0].astype(np.float64), "visible": g2["visible"][:, :, 0],
            "in_image": g2["in_image"][:, :, 0], "body": body}


def noisy_detections(truth: dict, noise_px: float, outliers: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Detector-like 2D joints (F, V, 21, 2) and confidences: the truth + noise, worse on hidden joints, with a
    share of outliers near the hand."""
    rng = np.random.default_rng(seed)
    pts, vis = truth["points"], truth["visible"]
    sd = np.where(vis, noise_px, 2.5 * noise_px)[..., None]
    det = pts + rng.normal(size=pts.shape) * sd
    conf = np.where(vis, rng.uniform(0.5, 1.0, vis.shape), rng.uniform(0.2, 0.8, vis.shape))
    bad = rng.random(vis.shape) < outliers
    centre = np.nanmean(pts, axis=2, keepdims=True)
    det = np.where(bad[..., None], centre + rng.uniform(-40, 40, pts.shape), det)
    conf = np.where(bad, rng.uniform(0.0, 0.6, vis.shape), conf)
    return det, conf


def row(name: str, a: dict) -> str:
    pct = lambda x: f"{100 * x:.1f} %"  # noqa: E731
    return (f"| {name} | {a['n']} | {pct(a['agreement'])} | {pct(a['on_visible'])} | {pct(a['on_hidden'])} | "
            f"{pct(a['all_visible_baseline'])} |")


HEADER = ("| capture, joints | joints | agreement | on visible truth | on hidden truth | all visible (old) |\n"
          "|--|--|--|--|--|--|")


def run_noise(folder: Path, name: str, args) -> list[str]:
    t = load_truth(folder)
    rig = t["rig"]
    p = BootstrapParams()
    det, conf = noisy_detections(t, args.noise_px, args.outliers, args.seed)
    t0 = time.time()
    tri = triangulate(det, conf, rig, conf_threshold=p.conf_threshold, sigma=p.sigma, min_inliers=p.min_inliers)
    t1 = time.time()
    pred = joint_visibility(rig, tri.points3d, elbows_from_body(t["body"], np.zeros(len(t["body"]))))
    t2 = time.time()
    log(f"{name}: triangulated {len(det)} frames in {t1 - t0:.1f} s, visibility in {t2 - t1:.2f} s")
    tri_ok = tri.valid[:, None, :] & np.ones(pred.shape, bool)
    labelled = tri_ok & rig.in_image(rig.project(tri.points3d))  # the labels' weighted joints
    return [row(f"{name}, weighted joints (noise {args.noise_px:g} px)", agreement(pred, t["visible"], labelled)),
            row(f"{name}, every triangulated joint", agreement(pred, t["visible"], tri_ok))]


def run_truth(folder: Path, name: str, args) -> list[str]:
    """The geometry's own ceiling: visibility from the true 3D joints (gt/hands3d.npz)."""
    t = load_truth(folder)
    X = np.load(folder / "gt" / "hands3d.npz")["points3d"][:, 0]
    t0 = time.time()
    pred = joint_visibility(t["rig"], X, elbows_from_body(t["body"], np.zeros(len(X))))
    log(f"{name}: visibility of {len(X)} frames × {len(t['rig'])} views in {time.time() - t0:.2f} s")
    return [row(f"{name}, true 3D joints", agreement(pred, t["visible"], t["in_image"]))]


def run_d0(folder: Path, name: str, args) -> list[str]:
    from app.loop.finish import build_labels
    from app.loop.review import auto_review
    from app.loop.start import start_round
    from db.panoptic import import_panoptic
    from db.store import Store

    # Reused: a rerun skips the detections already stored and rebuilds the labels (a changed one supersedes).
    store = Store(Path(args.work) / f"{name}-d0.db")
    cid = import_panoptic(store, folder).capture_id
    log(f"{name}: round 0 with {args.model} (detect every view, triangulate, queue)")
    rnd = start_round(store, model=args.model, capture_ids=[cid],
                               params={"window": 2, "n_best": 40, "sigma": 4.0, "min_avg_inliers": 5.0})
    auto_review(store, rnd.index)
    n = build_labels(store, rnd.index)
    labels = store.training_labels(rounds=[rnd.index], manual=False)
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    where = {int(i): fv for fv, i in np.ndenumerate(grid.image_ids) if i >= 0}
    fv = np.array([where[int(i)] for i in labels.image_ids])
    h = labels.hands.astype(int)
    truth = gt["visible"][fv[:, 0], fv[:, 1], h] & gt["in_image"][fv[:, 0], fv[:, 1], h]
    weighted = labels.weight > 0
    log(f"{name}: {n} labels, {int(weighted.sum())} weighted joints")
    lines = [row(f"{name}, weighted joints of round 0's {n} labels ({args.model})",
                 agreement(labels.visible, truth, weighted))]
    # The same labels with their visibility from the true 3D joints of their frames: what the d0's error costs.
    t = load_truth(folder)
    X = np.load(folder / "gt" / "hands3d.npz")["points3d"][:, 0]
    label_frame = np.asarray(grid.frame_numbers)[fv[:, 0]]  # the renderer's frame index
    frames = np.unique(label_frame)
    ideal = joint_visibility(t["rig"], X[frames], elbows_from_body(t["body"][frames], np.zeros(len(frames))))
    ideal = ideal[np.searchsorted(frames, label_frame), fv[:, 1]]
    lines.append(row(f"{name}, the same labels, visibility from the true 3D joints", agreement(ideal, truth, weighted)))
    if args.occluded_weights:
        lines += ["", compare_occluded_weights(store, cid, rnd, labels, args)]
    store.close()
    return lines


def compare_occluded_weights(store, cid: int, rnd, labels, args) -> str:
    """Fine-tune d0 on the round's labels once per occluded-joint weight and score each model on the capture's
    frames without labels: PCK@0.1 of the hand length on joints the truth shows and on those it hides."""
    from app.loop.detectors import load_detector, resolve_model
    from app.loop.finish import default_train_config, samples_from_labels
    from app.loop.shadow import gt_samples
    from core.evaluate import evaluate_detector
    from core.training import train

    labelled = {int(f) for f in np.asarray(store.image_grid(cid).frame_numbers)[
        np.isin(store.image_grid(cid).image_ids, labels.image_ids).any(axis=1)]}
    test = [s for s in gt_samples(store, cid, stride=args.eval_stride) if s.meta["frame"] not in labelled]
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    rows = {int(n): i for i, n in enumerate(grid.frame_numbers)}
    shown = np.stack([gt["visible"][rows[s.meta["frame"]], s.meta["view"], 0] for s in test])
    truth = np.stack([s.keypoints for s in test])
    norm = np.array([s.norm for s in test])
    d0 = store.get_model(int(rnd.model_in_id))
    out = ["| occluded weight | labelled joints weighted | PCK@0.1 shown joints | PCK@0.1 hidden joints | all |",
           "|--|--|--|--|--|"]
    candidates = [("d0 (no fine-tuning)", None)] + [(f"{w:g}", w) for w in args.occluded_weights]
    for tag, w in candidates:
        model = d0
        share = "–"
        if w is not None:
            samples = samples_from_labels(labels, occluded_weight=w)
            ws = np.concatenate([s.weights for s in samples])
            share = f"{100 * np.mean(ws > 0):.0f} %"
            ckpt = Path(args.work) / f"occluded-weight-{w:g}.pt"
            log(f"fine-tuning d0 for {args.epochs} epochs on {len(samples)} labels, occluded weight {w:g}")
            train(samples, ckpt, default_train_config(args.epochs, arch=d0.architecture), init=d0.path,
                  overwrite=True)
            model = resolve_model(store, str(ckpt))
        pred, _ = evaluate_detector(load_detector(model), test)
        ok = np.linalg.norm(pred - truth, axis=-1) / norm[:, None] <= 0.1
        seen = np.isfinite(truth).all(-1)
        out.append(f"| {tag} | {share} | {ok[seen & shown].mean():.3f} | {ok[seen & ~shown].mean():.3f} | "
                   f"{ok[seen].mean():.3f} |")
    log(f"scored on {len(test)} views of unlabelled frames")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="folder for the rendered captures (reused) and stores")
    ap.add_argument("--capture", choices=(*CAPTURES, "both"), default="both", help="both: demo and bench")
    ap.add_argument("--source", choices=("noise", "truth", "d0"), default="noise")
    ap.add_argument("--rig", default="dome31")
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--noise-px", type=float, default=2.0, help="detection noise on visible joints (px)")
    ap.add_argument("--outliers", type=float, default=0.1, help="share of detections replaced by outliers")
    ap.add_argument("--model", default="mediapipe", help="d0 for --source d0 (a checkpoint or pretrained name)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--occluded-weights", default="",
                    help="with --source d0: comma-separated weights of hidden joints to fine-tune d0 with and compare "
                         "on the capture's unlabelled frames (e.g. 1,0)")
    ap.add_argument("--epochs", type=int, default=2, help="fine-tuning epochs for --occluded-weights")
    ap.add_argument("--eval-stride", type=int, default=2, help="every n-th unlabelled frame scores the models")
    args = ap.parse_args(argv)
    if args.noise_px < 0 or not 0 <= args.outliers < 1:
        ap.error("--noise-px must be >= 0 and --outliers within 0..1")
    try:
        args.occluded_weights = [float(w) for w in args.occluded_weights.split(",") if w.strip()]
    except ValueError:
        ap.error(f"--occluded-weights {args.occluded_weights!r}: expected numbers separated by commas")
    if any(not w >= 0 for w in args.occluded_weights):
        ap.error("--occluded-weights: every weight must be >= 0")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    names = ("demo", "bench") if args.capture == "both" else (args.capture,)
    lines = [HEADER]
    for name in names:
        folder = render(work, name, args.rig, args.resolution)
        lines += {"noise": run_noise, "truth": run_truth, "d0": run_d0}[args.source](folder, name, args)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
