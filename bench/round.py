"""One turn of the loop on the demo capture: the crop-prior path against the rotation-search path, in one process.

    .venv/bin/python bench/round.py [--work runs/round] [--epochs 2] [--no-lite] [--json out.json]

The demo's capture (dome31 × 60 frames at 320×240, seed 0) and T0 (150 singles) are rendered once into `--work`.
Each path runs on a fresh store with MediaPipe's landmark network as d0 and the demo's round parameters (W 2, N 40):

- **search** (the baseline): every view cropped at 4 rotations plus the refine pass (the detector told to take no
  crop priors), frames in batches of body boxes; `round finish` trains, then measures d_i and d_{i+1} by detecting
  every ground-truth view again on test boxes (as `round finish` did before it measured from stored detections);
  the next `round start` detects every view with d_{i+1}.
- **priors**: each view cropped once from its prior (the previous frame's 3D hand, else the forearm), the search
  only without a prior or under λ presence; `round finish` measures both models on a 300-view sample from the
  detections a round makes and stores d_{i+1}'s, which the next `round start` does not repeat.
- **body prior only** (round start alone): the forearm's angle and the body's box, no hand prior.
- the same for `mediapipe-lite` (round start alone).

Printed: views/s of detection during `round start` (step a alone: decoding, cropping, the network, palm retries,
store writes and the prior path's per-frame triangulation; views detected by that call over its seconds), network
crops per view, the reference runtime's own crops/s measured in the same process (one crop a
call, the detector's threads) and each path's cost per view in those crops, seconds of `round start`, of `round
finish` (training, evaluation) and of the next `round start`, and the accuracy of round 0's stored detections on
every ground-truth view (held out: d0 never trained on this renderer), easy and hard views (|elevation| ≥ 45°).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import app.loop.detect as loop_detect  # noqa: E402
import app.loop.start as loop_start  # noqa: E402
from app.loop.detectors import load_detector, resolve_model  # noqa: E402
from app.loop.finish import finish_round, labelled_frames  # noqa: E402
from app.loop.review import auto_review  # noqa: E402
from app.loop.shadow import eval_rows, evaluate_on_captures, stored_pck  # noqa: E402
from app.loop.start import start_round  # noqa: E402
from core.detector.graph_model import LiteRTRunner  # noqa: E402
from core.detector.landmark import CropCounts  # noqa: E402
from core.synth.capture import write_capture, write_singles  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.singles import import_singles  # noqa: E402
from db.store import Store  # noqa: E402

DEMO_PARAMS = {"window": 2, "n_best": 40}


def load_average() -> str:
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def prepare(work: Path) -> tuple[Path, Path]:
    cap, t0 = work / "capture", work / "t0_singles"
    if not (cap / "gt" / "hands2d.npz").exists():
        write_capture(cap, rig="dome31", frames=60, seed=0, width=320, height=240, force=True)
    if not (t0 / "labels.json").exists():
        write_singles(t0, count=150, seed=100, size=128, force=True)
    return cap, t0


def fresh_store(work: Path, tag: str, cap: Path, t0: Path) -> tuple[Store, int]:
    folder = work / tag
    folder.mkdir(parents=True, exist_ok=True)
    for f in folder.glob("mvboot.db*"):
        f.unlink()
    for f in (folder / "models").glob("*") if (folder / "models").exists() else []:
        f.unlink()
    store = Store.open(folder / "mvboot.db")
    cid = import_panoptic(store, cap).capture_id
    import_singles(store, t0, created_by="bench")
    return store, cid


def reference_crops_per_s(model_row, seconds: float = 4.0) -> float:
    """The reference runtime alone on the model's written-back graph: one 224 px crop a call, as the detector runs."""
    det = load_detector(model_row)
    runner = LiteRTRunner(det.model.written_back(), det.model.graph, threads=getattr(det.runner, "threads", None))
    x = np.random.default_rng(0).random((1, 224, 224, 3), dtype=np.float32)
    for _ in range(10):
        runner(x)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        runner(x)
        n += 1
    return n / (time.perf_counter() - t0)


def set_path(model_row, path: str):
    """The cached detector of `model_row`, told which path to take, its counts reset."""
    det = load_detector(model_row)
    det.uses_angles = path != "search"
    det.counts = CropCounts()
    loop_detect.PRIOR_MAX_ROWS = 0 if path == "body" else 2
    return det


DETECTING = {"seconds": 0.0, "images": 0}


def _timed_detect_capture(*a, **k):
    t0 = time.perf_counter()
    n = loop_detect.detect_capture(*a, **k)
    DETECTING["seconds"] += time.perf_counter() - t0
    DETECTING["images"] += n
    return n


loop_start.detect_capture = _timed_detect_capture  # round start's step a, timed apart from steps b-d


def timed_start(store: Store, model_row, path: str, **kw) -> dict:
    det = set_path(model_row, path)
    n_views = int(store.image_grid(store.captures()[0].id).ok.sum())
    DETECTING.update(seconds=0.0, images=0)
    t0 = time.perf_counter()
    rnd = start_round(store, params=DEMO_PARAMS, **kw)
    dt = time.perf_counter() - t0
    c = det.counts.as_dict()
    det_s, n = DETECTING["seconds"], DETECTING["images"]
    return {"round": rnd, "seconds": dt, "detect_seconds": det_s, "views": n, "views_per_s": n / det_s if det_s
            else 0, "crops_per_view": c["crops_per_view"], "searched_share": c["searched"] / max(1, c["views"]),
            "refined_share": c["refined"] / max(1, c["views"]), "views_in_capture": n_views}


def run(work: Path, cap: Path, t0: Path, model: str, path: str, finish: bool, epochs: int) -> dict:
    store, cid = fresh_store(work, f"{model}-{path}", cap, t0)
    d0 = resolve_model(store, model)
    out: dict = {"model": model, "path": path}
    s = timed_start(store, d0, path, model=d0.id)
    rows_all = eval_rows(store, [cid], max_views=None)
    out.update({k: v for k, v in s.items() if k != "round"}, accuracy=stored_pck(store, d0, rows_all),
               queued=len(store.candidates(s["round"].index)))
    if finish:
        auto_review(store)
        t1 = time.perf_counter()
        if path == "search":
            rnd = finish_round(store, epochs=epochs, holdout_share=0.0)  # no validation: it did not exist
            train_s = time.perf_counter() - t1
            d1 = store.get_model(int(rnd.model_out_id))
            labels = store.training_labels(rounds=[rnd.index], manual=True)
            used = labelled_frames(store, labels.image_ids, [cid])
            set_path(d1, path)
            t2 = time.perf_counter()
            before = evaluate_on_captures(store, d0, [cid], exclude_frames=used)
            after = evaluate_on_captures(store, d1, [cid], exclude_frames=used)
            eval_s = time.perf_counter() - t2
            out["pck_before_after"] = {"before": before, "after": after}
        else:
            # The detector of d_{i+1} is loaded inside finish_round: its path is the default (priors).
            rnd = finish_round(store, epochs=epochs, eval_capture_ids=[cid])
            d1 = store.get_model(int(rnd.model_out_id))
            train_s, eval_s = rnd.metrics["train_seconds"], rnd.metrics["eval_seconds"]
            out["validation_s"] = rnd.metrics["validation_seconds"]
            out["validation"] = {"verdict": rnd.metrics["validation"]["verdict"],
                                 "held_out": rnd.metrics["validation"]["held_out"]}
            out["pck_before_after"] = {"before": rnd.metrics["pck_before"], "after": rnd.metrics["pck_after"],
                                       "on": rnd.metrics["pck_measured_on"]}
        out["finish_s"] = time.perf_counter() - t1
        out["train_s"], out["eval_s"] = train_s, eval_s
        nxt = timed_start(store, d1, path)
        out["next_start_s"] = nxt["seconds"]
        out["next_views_detected"] = nxt["views"]
        out["next_accuracy"] = stored_pck(store, d1, rows_all)
    store.close()
    return out


def fmt_acc(a: dict) -> str:
    e, h = a.get("easy", {}), a.get("hard", {})
    return (f"{e.get('pck@0.1', float('nan')):.3f} / {e.get('pck@0.2', float('nan')):.3f} / "
            f"{e.get('median_px_error', float('nan')):.2f} | {h.get('pck@0.1', float('nan')):.3f} / "
            f"{h.get('pck@0.2', float('nan')):.3f} / {h.get('median_px_error', float('nan')):.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/round")
    ap.add_argument("--epochs", type=int, default=2, help="epochs of round finish (the demo's Retrain: 2)")
    ap.add_argument("--no-lite", action="store_true", help="leave out mediapipe-lite")
    ap.add_argument("--no-finish", action="store_true", help="round start alone")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    cap, t0 = prepare(work)
    print(f"load average before: {load_average()}", flush=True)
    results = []
    plan = [("mediapipe", "search", not args.no_finish), ("mediapipe", "priors", not args.no_finish),
            ("mediapipe", "body", False)]
    if not args.no_lite:
        plan += [("mediapipe-lite", "search", False), ("mediapipe-lite", "priors", False)]
    refs = {}
    for model, path, finish in plan:
        r = run(work, cap, t0, model, path, finish, args.epochs)
        if model not in refs:
            with Store.open(work / f"{model}-{path}" / "mvboot.db") as store:
                refs[model] = reference_crops_per_s(resolve_model(store, model))
        r["reference_crops_per_s"] = refs[model]
        r["reference_crops_per_view"] = refs[model] / r["views_per_s"] if r["views_per_s"] else None
        results.append(r)
        print(json.dumps({k: v for k, v in r.items() if k not in ("pck_before_after",)}, default=str), flush=True)
    print(f"load average after: {load_average()}\n")
    print("| model | path | views/s | × search | crops/view | reference crops/view | searched | round start s | "
          "easy PCK@0.1 / @0.2 / median px | hard PCK@0.1 / @0.2 / median px |")
    print("|--|--|--|--|--|--|--|--|--|--|")
    base = {r["model"]: r for r in results if r["path"] == "search"}
    for r in results:
        ratio = r["views_per_s"] / base[r["model"]]["views_per_s"] if r["model"] in base else float("nan")
        print(f"| {r['model']} | {r['path']} | {r['views_per_s']:.1f} | {ratio:.2f}× | {r['crops_per_view']:.2f} | "
              f"{r['reference_crops_per_view']:.2f} | {100 * r['searched_share']:.1f} % | {r['seconds']:.1f} | "
              f"{fmt_acc(r['accuracy'])} |")
    fin = [r for r in results if "finish_s" in r]
    if fin:
        print("\n| path | round finish s | training s | evaluation s | evaluation / training | validation s | "
              "next round start s | views detected by the next start | d1 easy | d1 hard |")
        print("|--|--|--|--|--|--|--|--|--|--|")
        for r in fin:
            val = f"{r['validation_s']:.1f}" if "validation_s" in r else "–"
            print(f"| {r['path']} | {r['finish_s']:.1f} | {r['train_s']:.1f} | {r['eval_s']:.1f} | "
                  f"{100 * r['eval_s'] / r['train_s']:.0f} % | {val} | {r['next_start_s']:.1f} | "
                  f"{r['next_views_detected']} | {fmt_acc(r['next_accuracy'])} |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
