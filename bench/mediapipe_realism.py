"""Realism check of the synthetic hands: does a real, pretrained hand detector (MediaPipe Hands) see them?

MediaPipe's two networks, converted and run in process (`mvboot models fetch mediapipe`), as MediaPipe Hands runs
them on a still image: the palm detector proposes hands, the landmark network places 21 keypoints in each
proposal's box.

    .venv/bin/mvboot synth capture --rig dome10 --frames 60 --out runs/cap
    .venv/bin/python bench/mediapipe_realism.py runs/cap [--every 2] [--model mediapipe-lite]

For every view of every frame (or every `--every`-th frame) and every ground-truth hand with at least 15
keypoints inside the image, it matches the detection nearest to the ground truth, and reports per view class --
palm/back-facing (|elevation| >= 45 deg) and side/fingertip views (the rest) -- the detection rate and PCK@0.2: a
keypoint is correct when it lies within 0.2 x the hand size (gt `hand_size_px`: the straight hand's
wrist-to-middle-tip length at the hand's depth) of the ground truth. PCK is given over detected hands and over all
hands (a missed hand counts as all wrong). A singles folder (labels.json) works too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.models import open_model, open_palm  # noqa: E402
from core.detector.landmark import SCALE  # noqa: E402
from core.detector.palm_boxes import MIN_SCORE  # noqa: E402


def _samples(folder: str, every: int):
    """Yield (image path, gt points (21, 2), in-image (21,), hand size px, elevation deg, azimuth deg)."""
    labels = os.path.join(folder, "labels.json")
    if os.path.isfile(labels):
        with open(labels) as fh:
            items = json.load(fh)["items"]
        for it in items[::every]:
            kp = np.array(it["keypoints"], np.float64)
            inside = (kp[:, 0] >= -0.5) & (kp[:, 0] < it["width"] - 0.5) & (kp[:, 1] >= -0.5) & \
                (kp[:, 1] < it["height"] - 0.5)
            yield os.path.join(folder, it["image"]), kp, inside, it["hand_size_px"], it["elevation_deg"], \
                it["azimuth_deg"]
        return
    gt = np.load(os.path.join(folder, "gt", "hands2d.npz"))
    names = [str(n) for n in gt["camera_names"]]
    frames = gt["frames"]
    for fi in range(0, len(frames), every):
        for v, name in enumerate(names):
            path = os.path.join(folder, "hdImgs", name, f"{name}_{int(frames[fi]):08d}.jpg")
            for h in range(gt["points2d"].shape[2]):
                p = gt["points2d"][fi, v, h].astype(np.float64)
                if np.all(np.isnan(p)):
                    continue
                if "hand_size_px" in gt.files:
                    size = float(gt["hand_size_px"][fi, v, h])
                else:
                    size = float(np.nanmax(np.nanmax(p, 0) - np.nanmin(p, 0)))
                yield path, p, gt["in_image"][fi, v, h], size, float(gt["elevation_deg"][fi, v, h]), \
                    float(gt["azimuth_deg"][fi, v, h])


def main() -> None:
    ap = argparse.ArgumentParser(description="MediaPipe Hands on synthetic captures: detection rate and PCK@0.2")
    ap.add_argument("folder", help="a synth capture (gt/hands2d.npz) or singles folder (labels.json)")
    ap.add_argument("--every", type=int, default=1, help="use every n-th frame (or item)")
    ap.add_argument("--model", default="mediapipe", help="landmark network: mediapipe, mediapipe-lite or a checkpoint")
    ap.add_argument("--min-score", type=float, default=MIN_SCORE, help="palm detector score threshold")
    ap.add_argument("--min-presence", type=float, default=0.5, help="hand presence to count a hand as detected")
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args()

    detector, palm = open_model(args.model), open_palm()
    if palm is None:
        raise SystemExit("no palm detector: run `mvboot models fetch mediapipe`")
    stats = {k: {"hands": 0, "detected": 0, "correct": 0, "keypoints_detected": 0, "keypoints_all": 0}
             for k in ("palm/back", "side", "all")}
    cache: dict[str, list] = {}
    t0 = time.perf_counter()
    n_images = 0
    for path, gt, inside, size, el, _az in _samples(args.folder, args.every):
        if inside.sum() < 15 or not np.isfinite(size) or size <= 0:
            continue
        if path not in cache:
            img = cv2.imread(path)
            if img is None:
                raise FileNotFoundError(path)
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
            rois = palm.detect([rgb], min_score=args.min_score, max_hands=2)[0]
            dets = []
            if len(rois.scores):
                boxes = np.column_stack([rois.boxes[:, :2], rois.boxes[:, 2] / SCALE])
                kp, conf = detector.detect(rgb, boxes)
                dets = [k for k, c in zip(kp, conf[:, 0], strict=True) if c >= args.min_presence]
            cache.clear()
            cache[path] = dets
            n_images += 1
        dets = cache[path]
        cls = "palm/back" if abs(el) >= 45 else "side"
        valid = inside
        best, best_err = None, np.inf
        for d in dets:
            e = np.linalg.norm(d[valid] - gt[valid], axis=1)
            if np.median(e) < best_err:
                best, best_err = e, float(np.median(e))
        detected = best is not None and best_err < 0.5 * size
        for k in (cls, "all"):
            s = stats[k]
            s["hands"] += 1
            s["keypoints_all"] += int(valid.sum())
            if detected:
                s["detected"] += 1
                s["keypoints_detected"] += int(valid.sum())
                s["correct"] += int((best < 0.2 * size).sum())
    dt = time.perf_counter() - t0
    report = {}
    print(f"MediaPipe Hands (palm detector + {args.model}, in process) on {args.folder}: "
          f"{n_images} images in {dt:.1f} s")
    for k, s in stats.items():
        if s["hands"] == 0:
            continue
        rate = s["detected"] / s["hands"]
        pck_det = s["correct"] / max(s["keypoints_detected"], 1)
        pck_all = s["correct"] / max(s["keypoints_all"], 1)
        report[k] = {"hands": s["hands"], "detection_rate": rate, "pck02_detected": pck_det, "pck02_all": pck_all}
        print(f"  {k:10s} hands {s['hands']:5d}  detected {rate:6.1%}  PCK@0.2 on detected {pck_det:6.1%}  "
              f"PCK@0.2 over all {pck_all:6.1%}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)


if __name__ == "__main__":
    main()
