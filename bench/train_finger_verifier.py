"""Trains the per-finger verifier (core.fingers.verifier) on synthetic captures rendered for training only, and
measures it against the rule checks on captures it never saw.

Every capture is rendered, detected with d0 and triangulated as bench/finger_filters.py does (reused from --work
when present). A finger is wrong when its worst joint, in a view where it would be labelled, lies more than 0.2 ×
the hand size from the truth. The training captures use seeds 101-106 (and looks, among them lab-noisy, the
bench's held-out look) that no evaluation capture uses; the threshold is chosen on the training captures only, on
leave-one-capture-out probabilities, as the highest recall (rules or verifier) whose share of right fingers
flagged stays within --max-right. The evaluation captures are the demo, the bench (60 and 150 frames) and seeds 7,
23 and 5; each is reported on its own.

    .venv/bin/python bench/train_finger_verifier.py --write core/fingers/verifier.json
    .venv/bin/python bench/train_finger_verifier.py --model static/d0.pt --evaluate core/fingers/verifier.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from finger_filters import PRESETS, WRONG_HAND, finger_truth, log, prepare  # noqa: E402

from core.bootstrap import triangulate_and_rank  # noqa: E402
from core.fingers.checks import RULE_CHECKS, check_fingers  # noqa: E402
from core.fingers.features import finger_features  # noqa: E402
from core.fingers.rules import FingerCheckParams  # noqa: E402
from core.fingers.verifier import (  # noqa: E402
    FEATURE_NAMES,
    FEATURE_SIGNS,
    FingerVerifier,
    fit_logistic,
    load_verifier,
)
from core.relabel import supported_joints  # noqa: E402

# (name, bench preset for the capture settings and round parameters, overrides of the preset's capture)
TRAIN = (
    ("train-s101", "demo", {"seed": 101, "frames": 60}),
    ("train-s102", "bench", {"seed": 102, "frames": 60, "look": ["lab-noisy", "studio", "dim"]}),
    ("train-s103", "bench", {"seed": 103, "frames": 60}),
    ("train-s104", "demo", {"seed": 104, "frames": 60, "look": ["lab-noisy", "warm-indoor"]}),
    ("train-s105", "bench", {"seed": 105, "frames": 60}),
    ("train-s106", "demo", {"seed": 106, "frames": 60}),
)
TEST = (
    ("demo", "demo", {}),
    ("bench-60", "bench", {"frames": 60}),
    ("bench-150", "bench", {}),
    ("seed-7", "demo", {"seed": 7}),
    ("seed-23", "demo", {"seed": 23}),
    ("bench-seed-5", "bench", {"seed": 5, "frames": 60}),
)


def collect(work: Path, preset: str, overrides: dict, model: str) -> dict[str, np.ndarray]:
    """One capture's fingers: features (F, 5, K), rule flags (F, 5), truth wrong/judged (F, 5), passed/enough (F,)."""
    store, cid, model_row, p = prepare(work, preset, overrides, model)
    try:
        rig = store.rig(cid)
        det = store.get_detections(cid, model_row.id)
        res = triangulate_and_rank(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig,
                                   det.frame_numbers, p, store.get_capture(cid).unit_m)
        gt = store.get_gt_hands2d(cid)
    finally:
        store.close()
    tri = res.tri
    keep = supported_joints(tri.inliers, p.min_label_inliers)
    worst, judged = finger_truth(rig, tri.points3d, keep, gt["points"][:, :, 0].astype(np.float64),
                                 gt["hand_size_px"][:, :, 0].astype(np.float64))
    fn = np.asarray(det.frame_numbers)
    rules = check_fingers(tri.points3d, FingerCheckParams(verifier=False), frame_numbers=fn)
    X = finger_features(tri.points3d, tri.inliers, tri.residuals, {k: rules.by_check[k] for k in RULE_CHECKS}, fn)
    return {"X": X, "rules": rules.flagged, "wrong": judged & (worst > WRONG_HAND), "judged": judged,
            "passed": res.filters.passed, "enough": tri.valid.sum(1) >= p.min_keypoints}


def rows_of(d: dict[str, np.ndarray], frames: str) -> np.ndarray:
    """(F, 5) the fingers a table counts: judged fingers of passed frames, or of every frame with enough keypoints."""
    return d["judged"] & (d["passed" if frames == "passed" else "enough"])[:, None]


def fit(train: list[dict[str, np.ndarray]], l2: float, threshold: float, info: dict) -> FingerVerifier:
    """The verifier fitted on every training finger (every frame with enough keypoints)."""
    X = np.concatenate([d["X"][rows_of(d, "every")] for d in train])
    y = np.concatenate([d["wrong"][rows_of(d, "every")] for d in train]).astype(np.float64)
    low, high = np.nanpercentile(X, 1, axis=0), np.nanpercentile(X, 99, axis=0)
    fill = np.nanmedian(X, axis=0)
    Xc = np.clip(np.where(np.isfinite(X), X, fill), low, high)
    mean, scale = Xc.mean(0), Xc.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    w, b = fit_logistic((Xc - mean) / scale, y, l2=l2, signs=FEATURE_SIGNS)
    return FingerVerifier(features=FEATURE_NAMES, low=low, high=high, fill=fill, mean=mean, scale=scale, weights=w,
                          bias=b, threshold=threshold, trained_on=info)


def choose_threshold(train: list[dict[str, np.ndarray]], l2: float, max_right: float) -> tuple[float, float, float]:
    """The threshold of highest recall (rules or verifier) with at most `max_right` of right fingers flagged, on
    leave-one-capture-out probabilities of the training fingers. Returns (threshold, recall, right share)."""
    probs, wrong, rules = [], [], []
    for i, d in enumerate(train):
        v = fit([t for j, t in enumerate(train) if j != i], l2, 0.5, {})
        m = rows_of(d, "every")
        probs.append(v.probability(d["X"][m]))
        wrong.append(d["wrong"][m])
        rules.append(d["rules"][m])
    p, w, r = (np.concatenate(a) for a in (probs, wrong, rules))
    best = (1.0, float((r & w).sum() / max(w.sum(), 1)), float((r & ~w).sum() / max((~w).sum(), 1)))
    for t in np.unique(p)[::-1]:
        f = r | (p > t)
        right = (f & ~w).sum() / max((~w).sum(), 1)
        if right > max_right:
            break
        best = (float(t), float((f & w).sum() / max(w.sum(), 1)), float(right))
    return best


def pct(a: int, b: int) -> str:
    return f"{a}/{b} = {100 * a / b:.0f} %" if b else "–"


def table(name: str, d: dict[str, np.ndarray], v: FingerVerifier) -> None:
    """Wrong and right fingers flagged by the rules, the verifier and both, on passed and on every frame."""
    p = v.probability(d["X"])
    ver = p > v.threshold
    for frames in ("passed", "every"):
        m = rows_of(d, frames)
        w, r = d["wrong"] & m, ~d["wrong"] & m
        cells = []
        for f in (d["rules"], ver, d["rules"] | ver):
            cells.append(f"{pct(int((f & w).sum()), int(w.sum()))}; {pct(int((f & r).sum()), int(r.sum()))}")
        print(f"| {name} | {frames} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="mediapipe", help="d0: mediapipe (default) or a checkpoint (static/d0.pt)")
    ap.add_argument("--work", default="runs/fv", help="folder of the captures' work folders")
    ap.add_argument("--test-work", default=None,
                    help="folder of the evaluation captures' work folders (default: --work)")
    ap.add_argument("--l2", type=float, nargs="+", default=[0.3, 1.0, 3.0, 10.0, 30.0, 100.0],
                    help="L2 penalties to try; the one of highest leave-one-capture-out recall is kept")
    ap.add_argument("--max-right", type=float, default=0.04,
                    help="most right fingers flagged (share, training captures) when choosing the threshold")
    ap.add_argument("--write", default=None, help="write the trained verifier to this JSON file")
    ap.add_argument("--evaluate", default=None, metavar="JSON",
                    help="measure this trained verifier (e.g. core/fingers/verifier.json) instead of training one")
    args = ap.parse_args()
    work = Path(args.work)
    test_work = Path(args.test_work) if args.test_work else work
    train = []
    for name, preset, ov in TRAIN:
        (work / name).mkdir(parents=True, exist_ok=True)
        train.append(collect(work / name, preset, ov, args.model))
        log(f"{name}: {int(train[-1]['wrong'].sum())} wrong of {int(train[-1]['judged'].sum())} judged fingers")
    if args.evaluate:
        v = load_verifier(args.evaluate)
        log(f"{args.evaluate}: trained with {v.trained_on.get('model')}, threshold {v.threshold:.3f}")
    else:
        v = train_verifier(train, args)
    print("\nwrong fingers flagged; right fingers flagged")
    print("| capture | frames | rules | verifier | rules or verifier |\n|--|--|--|--|--|")
    for (name, _, _), d in zip(TRAIN, train, strict=True):
        table(f"train {name}", d, v)
    for name, preset, ov in TEST:
        folder = test_work / name
        folder.mkdir(parents=True, exist_ok=True)
        table(f"test {name}", collect(folder, preset, ov, args.model), v)
    if args.write:
        v.save(args.write)
        log(f"wrote {args.write}")


def train_verifier(train: list[dict[str, np.ndarray]], args: argparse.Namespace) -> FingerVerifier:
    """Penalty and threshold by leave-one-capture-out, then the fit on every training capture, with what it was
    trained on."""
    tried = {l2: choose_threshold(train, l2, args.max_right) for l2 in args.l2}
    for l2, (t, recall, right) in tried.items():
        log(f"l2 {l2:g}: threshold {t:.3f}, leave-one-capture-out recall {recall:.1%}, right flagged {right:.1%}")
    l2 = max(tried, key=lambda k: (tried[k][1], -tried[k][2]))
    t, recall, right = tried[l2]
    captures = [{"name": n, "preset": p, **PRESETS[p]["capture"], **ov} for n, p, ov in TRAIN]
    info = {"captures": captures, "model": args.model,
            "l2": l2, "l2_tried": args.l2, "max_right": args.max_right, "wrong_hand": WRONG_HAND,
            "frames": "every frame with enough keypoints",
            "threshold_cv": {"recall": round(recall, 4), "right_flagged": round(right, 4)},
            "command": (f"bench/train_finger_verifier.py --model {args.model} "
                        f"--l2 {' '.join(f'{x:g}' for x in args.l2)} --max-right {args.max_right:g} "
                        f"--write {args.write}")}
    v = fit(train, l2, t, info)
    log(f"kept l2 {l2:g}, threshold {t:.3f}")
    order = np.argsort(-np.abs(v.weights))
    print("weights (standardised):", ", ".join(f"{FEATURE_NAMES[k]} {v.weights[k]:+.2f}" for k in order[:12]))
    return v


if __name__ == "__main__":
    main()
