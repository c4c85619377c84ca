"""Shadow mode for MediaPipe as d0: does a CPM trained on MediaPipe-bootstrapped labels beat MediaPipe on hard views?

    .venv/bin/python bench/mediapipe_shadow.py [--frames 60] [--test-frames 20] [--train-seconds 300] [--out DIR]

1. Two synthetic captures (dome10, 320×240; a training capture and a held-out test capture, different seeds).
2. Round 0 with MediaPipe (bench/mediapipe_detect.py in /work/mpenv) as d0 on the training capture: detect every
   view (boxes tracked from the previous frame's 3D hand; the first frame looks at the whole image), triangulate,
   filter, auto-review (accept what passes), build the reprojected labels T1.
3. Train the `cpu` CPM from scratch on T1 only (no manual labels) within a time budget.
4. PCK@0.1/0.2 and pixel error of MediaPipe and of the CPM on every ground-truth view of the test capture, easy
   (|elevation| ≥ 45°) / hard, plus the label quality against ground truth (shadow_report).
Prints a table and the ratio CPM / MediaPipe on hard views.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--test-frames", type=int, default=20)
    ap.add_argument("--train-seconds", type=float, default=300)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--out", default="/tmp/mvboot-mp-shadow")
    ap.add_argument("--python", default="/work/mpenv/bin/python")
    ap.add_argument("--eval-only", action="store_true", help="reuse the captures, store and checkpoint in --out")
    a = ap.parse_args()

    from app import pipeline
    from app.commands.video import use_mediapipe_model
    from core.synth.capture import write_capture
    from core.train import TrainConfig, train
    from db.panoptic import import_panoptic
    from db.store import Store

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.eval_only:
        store = Store(out / "m.db")
        tid = store.get_capture(str((out / "test").resolve())).id
        mp = use_mediapipe_model(store, f"mediapipe:{a.python}")
        return evaluate(store, tid, mp, out / "cpm_from_mediapipe.pt", out, {})
    t0 = time.time()
    tr = write_capture(out / "train", rig="dome10", frames=a.frames, seed=21, width=320, height=240, force=True)
    te = write_capture(out / "test", rig="dome10", frames=a.test_frames, seed=22, width=320, height=240, force=True)
    print(f"rendered in {time.time() - t0:.0f} s", flush=True)
    db = out / "m.db"
    db.unlink(missing_ok=True)
    store = Store(db)
    cid = import_panoptic(store, tr).capture_id
    tid = import_panoptic(store, te).capture_id
    mp = use_mediapipe_model(store, f"mediapipe:{a.python}")
    t1 = time.time()
    rnd = pipeline.start_round(store, model=mp.name, capture_ids=[cid], params={"window": 1, "n_best": a.frames})
    t_det = time.time() - t1
    print(f"round 0 with MediaPipe: {time.time() - t1:.0f} s, counts {rnd.counts}", flush=True)
    pipeline.auto_review(store)
    n_labels = pipeline.build_labels(store)
    report = pipeline.shadow_report(store, 0)
    labels = store.training_labels(rounds=[1], manual=False)
    samples = pipeline.samples_from_labels(labels)
    print(f"T1: {n_labels} labels, {len(samples)} samples; label median error {report.get('label_median_px')} px",
          flush=True)
    ck = out / "cpm_from_mediapipe.pt"
    t2 = time.time()
    summary = train(samples, ck, TrainConfig(epochs=a.epochs, batch_size=16, time_limit_s=a.train_seconds),
                    overwrite=True)
    t_train = time.time() - t2
    print(f"trained in {t_train:.0f} s: {({k: v for k, v in summary.items() if isinstance(v, (int, float))})}",
          flush=True)
    return evaluate(store, tid, mp, ck, out, {"labels": n_labels, "label_report": report, "detect_s": t_det,
                                             "train_s": t_train, "round_counts": rnd.counts})


def evaluate(store, tid, mp, ck, out, info) -> int:
    from app import pipeline
    from core.detector import Detector
    from core.evaluate import evaluate_detector

    test = pipeline.gt_samples(store, tid)
    res = {}
    for name, det in (("mediapipe", pipeline.load_detector(mp)), ("cpm_bootstrapped", Detector.load(ck))):
        _, s = evaluate_detector(det, test)
        res[name] = {g: {k: round(float(s["groups"][g][k]), 3) for k in ("examples", "pck@0.1", "pck@0.2",
                                                                       "mean_px_error")}
                     for g in ("easy", "hard", "all") if g in s["groups"]}
    print(f"{'detector':20s} {'group':5s} {'n':>5s} {'PCK@0.1':>8s} {'PCK@0.2':>8s} {'px err':>7s}")
    for name, r in res.items():
        for g, m in r.items():
            print(f"{name:20s} {g:5s} {int(m['examples']):5d} {m['pck@0.1']:8.3f} {m['pck@0.2']:8.3f} "
                  f"{m['mean_px_error']:7.1f}")
    h = res["cpm_bootstrapped"].get("hard", {}), res["mediapipe"].get("hard", {})
    if h[0] and h[1]:
        print(f"hard views PCK@0.2: CPM {h[0]['pck@0.2']:.3f} vs MediaPipe {h[1]['pck@0.2']:.3f} "
              f"(ratio {h[0]['pck@0.2'] / max(h[1]['pck@0.2'], 1e-9):.2f})")
    (out / "result.json").write_text(json.dumps({"results": res, **info}, default=str, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
