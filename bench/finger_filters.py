"""Per-finger filters against the truth: which wrong fingers of the frames that pass the frame filters are flagged.

Renders a synthetic capture (reused when present), detects every view with d0 through the round's own detection
step (cached in a store in --work, so a rerun only analyses), triangulates and filters as `mvboot round start` does
(core.bootstrap.triangulate_and_rank), and compares each finger of each passed frame with the renderer's truth.
A finger is wrong when its worst joint, reprojected into any view where it would be labelled, lies more than 0.2 ×
the view's hand size from the true joint.

    .venv/bin/python bench/finger_filters.py --preset demo --work runs/ff-demo
    .venv/bin/python bench/finger_filters.py --preset bench --frames 60 --work runs/ff-bench
    .venv/bin/python bench/finger_filters.py --preset demo --verifier   # with the learned verifier as a check
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.loop.detect import detect_capture  # noqa: E402
from app.loop.detectors import resolve_model  # noqa: E402
from core.bootstrap import triangulate_and_rank  # noqa: E402
from core.fingers.checks import FINGER_CHECKS, check_fingers  # noqa: E402
from core.fingers.rules import FingerCheckParams  # noqa: E402
from core.params import BootstrapParams  # noqa: E402
from core.relabel import finger_mask, reprojected_labels, supported_joints  # noqa: E402
from core.skeleton import FINGER_NAMES, FINGERS  # noqa: E402
from core.synth.capture import write_capture  # noqa: E402
from core.synth.looks import training_looks  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.store import Store  # noqa: E402

# Capture settings of `mvboot demo` (app/commands/demo.py) and of the shadow-mode bench (bench/bootstrap.py with
# --heldout-look lab-noisy, as in the README table), and the round parameters each uses.
PRESETS = {
    "demo": {"capture": {"rig": "dome31", "frames": 60, "seed": 0, "width": 320, "height": 240, "look": None},
             "params": {"window": 2, "n_best": 40, "sigma": 4.0, "min_avg_inliers": 5.0}},
    "bench": {"capture": {"rig": "dome31", "frames": 150, "seed": 11, "width": 320, "height": 240,
                          "look": list(training_looks("lab-noisy"))},
              "params": {"window": 5, "n_best": 30, "sigma": 4.0, "min_avg_inliers": 5.0, "max_avg_reproj_px": 5.0,
                         "min_label_inliers": 3}},
}
WRONG_HAND = 0.2  # a finger is wrong when its worst joint is this many hand sizes off in a labelled view


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def prepare(work: Path, preset: str, overrides: dict, model: str):
    """The capture rendered (the preset's settings with `overrides`: frames, seed, rig), imported and detected with
    `model` (all reused when present)."""
    spec = dict(PRESETS[preset]["capture"])
    spec.update({k: v for k, v in overrides.items() if v is not None})
    cap = work / "capture"
    if not (cap / "meta.json").exists():
        log(f"rendering {spec['rig']} × {spec['frames']} frames at {spec['width']}x{spec['height']}")
        write_capture(cap, force=True, **spec)
    store = Store(work / "ff.db")
    cid = import_panoptic(store, cap).capture_id
    model_row = resolve_model(store, model)
    p = BootstrapParams.from_dict(PRESETS[preset]["params"])
    t = time.time()
    n = detect_capture(store, model_row, cid, p)
    if n:
        log(f"detected {n} views in {time.time() - t:.0f} s")
    return store, cid, model_row, p


def finger_truth(rig, points3d: np.ndarray, keep: np.ndarray, gt2d: np.ndarray, hand_px: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per finger (N, 5): its worst joint error in hand sizes over the views where it would be labelled, and
    whether it is judged at all (some joint labelled in some view with known truth)."""
    kp, w, _ = reprojected_labels(rig, points3d, None, keep)
    err = np.linalg.norm(kp - gt2d, axis=-1) / hand_px[..., None]  # (N, V, 21)
    err = np.where((w > 0) & np.isfinite(err), err, -np.inf)
    worst = np.stack([err[..., list(ch)].max(axis=(1, 2)) for ch in FINGERS], axis=-1)
    return np.where(np.isfinite(worst), worst, np.nan), np.isfinite(worst)


def label_stats(rig, points3d, keep, gt2d, hand_px) -> tuple[int, float, float]:
    """(labelled joints, median px error, share > WRONG_HAND hand sizes) of the labels these 3D hands give."""
    kp, w, _ = reprojected_labels(rig, points3d, None, keep)
    e = np.linalg.norm(kp - gt2d, axis=-1)
    m = (w > 0) & np.isfinite(e) & np.isfinite(hand_px)[..., None]
    if not m.any():
        return 0, float("nan"), float("nan")
    rel = (e / hand_px[..., None])[m]
    return int(m.sum()), float(np.median(e[m])), float(np.mean(rel > WRONG_HAND))


def pct(a: int, b: int) -> str:
    return f"{a}/{b} = {100 * a / b:.0f} %" if b else "–"


SEVERITY_BINS = (0.0, 0.1, 0.15, 0.2, 0.25, 0.3, np.inf)  # worst joint error, hand sizes


def report(name: str, rows: np.ndarray, wrong: np.ndarray, judged: np.ndarray, flags, rig, X, keep, gt2d, hand_px,
           checks: tuple[str, ...], worst: np.ndarray) -> None:
    """Print flagged shares of wrong and right fingers (overall and per check) and label errors before/after."""
    w, j = wrong[rows], judged[rows]
    right = j & ~w
    f = flags.flagged[rows]
    print(f"\n{name}: {len(rows)} frames, {int(j.sum())} fingers judged, {int(w.sum())} wrong "
          f"(worst joint > {WRONG_HAND:g} × hand size in a labelled view)")
    print(f"  wrong fingers flagged: {pct(int((f & w).sum()), int(w.sum()))};  "
          f"right fingers flagged: {pct(int((f & right).sum()), int(right.sum()))}")
    for c in checks:
        fc = flags.by_check[c][rows]
        print(f"    {c:13s} wrong {pct(int((fc & w).sum()), int(w.sum()))}, "
              f"right {pct(int((fc & right).sum()), int(right.sum()))}")
    sev = worst[rows]
    cells = []
    for lo, hi in zip(SEVERITY_BINS[:-1], SEVERITY_BINS[1:], strict=True):
        b = j & (sev >= lo) & (sev < hi)
        cells.append(f"{lo:g}-{hi:g}: {int((f & b).sum())}/{int(b.sum())}")
    print("  flagged by the finger's worst joint error (hand sizes): " + ", ".join(cells))
    for i, finger in enumerate(FINGER_NAMES):
        if w[:, i].any() or f[:, i].any():
            print(f"    {finger:7s} wrong {int(w[:, i].sum()):3d}, flagged {int(f[:, i].sum()):3d} "
                  f"(of them wrong {int((f & w)[:, i].sum())})")
    before = label_stats(rig, X[rows], keep[rows], gt2d[rows], hand_px[rows])
    after = label_stats(rig, X[rows], keep[rows] & finger_mask(f), gt2d[rows], hand_px[rows])
    for tag, (n, med, share) in (("before", before), ("after", after)):
        print(f"  labels {tag:6s}: {n} joint labels, median {med:.2f} px, "
              f"{100 * share:.1f} % > {WRONG_HAND:g} hand")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=tuple(PRESETS), default="demo")
    ap.add_argument("--frames", type=int, default=None, help="frames to render (default: the preset's)")
    ap.add_argument("--seed", type=int, default=None, help="capture seed (default: the preset's)")
    ap.add_argument("--rig", default=None, help="rig preset (core.synth.rigs; default: the preset's)")
    ap.add_argument("--model", default="mediapipe", help="d0: mediapipe (default), or a checkpoint (static/d0.pt)")
    ap.add_argument("--verifier", action=argparse.BooleanOptionalAction, default=FingerCheckParams().verifier,
                    help="run the learned verifier (core.fingers.verifier) as one more check")
    ap.add_argument("--work", default=None, help="folder for the capture and the store (default runs/ff-PRESET)")
    args = ap.parse_args()
    work = Path(args.work or f"runs/ff-{args.preset}")
    work.mkdir(parents=True, exist_ok=True)
    overrides = {"frames": args.frames, "seed": args.seed, "rig": args.rig}
    store, cid, model_row, p = prepare(work, args.preset, overrides, args.model)
    rig = store.rig(cid)
    cap = store.get_capture(cid)
    det = store.get_detections(cid, model_row.id)
    t = time.time()
    res = triangulate_and_rank(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig,
                               det.frame_numbers, p, cap.unit_m)
    log(f"triangulated and filtered {len(det.frame_ids)} frames in {time.time() - t:.1f} s")
    gt = store.get_gt_hands2d(cid)
    gt2d = gt["points"][:, :, 0].astype(np.float64)
    hand_px = gt["hand_size_px"][:, :, 0].astype(np.float64)
    X = res.tri.points3d
    keep = supported_joints(res.tri.inliers, p.min_label_inliers)
    worst, judged = finger_truth(rig, X, keep, gt2d, hand_px)
    wrong = judged & (worst > WRONG_HAND)
    flags = check_fingers(X, FingerCheckParams(verifier=args.verifier), tri=res.tri,
                         frame_numbers=np.asarray(det.frame_numbers))
    print(f"per-finger checks: {args.preset} capture ({len(det.frame_ids)} frames, {len(rig)} views), d0 "
          f"{model_row.name}")
    passed = np.flatnonzero(res.filters.passed)
    report("frames that pass the frame filters", passed, wrong, judged, flags, rig, X, keep, gt2d, hand_px,
           FINGER_CHECKS, worst)
    report("the review queue (what `review --auto` accepts)", res.queue, wrong, judged, flags, rig, X, keep, gt2d,
           hand_px, FINGER_CHECKS, worst)
    # More wrong fingers to measure the checks on: every frame with enough keypoints, passed or not.
    enough = np.flatnonzero(res.tri.valid.sum(axis=1) >= p.min_keypoints)
    report(f"every frame with >= {p.min_keypoints} triangulated keypoints", enough, wrong, judged, flags, rig, X,
           keep, gt2d, hand_px, FINGER_CHECKS, worst)
    store.close()


if __name__ == "__main__":
    main()
