"""`mvboot demo`: the main job on a fresh machine, idempotent (a rerun reuses what exists; steps 1-4 are
app.loop.demo's).

1. render a small synthetic capture (default dome31 — the paper's 31 HD cameras — 60 frames, 320×240, hands about
   100 px across as in Panoptic's 1080p views) into DIR/capture;
2. import it into the store DIR/mvboot.db, with a small T0 set of synthetic singles (manual labels);
3. take d0: --model, else MediaPipe's landmark network converted to torch (`mvboot models fetch mediapipe`, done by
   ./run.sh setup), else — when it cannot be fetched — the shipped CPM static/d0.pt (bench/train_d0.sh);
4. start round 0 with d0 (detect on every view, triangulate, filter, score; window 2 so the queue has 20-40
   frames);
5. serve the UI with the queue ready (--no-serve stops after step 4, for tests and CI).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def register(subparsers) -> None:
    from app.commands.common import COUNT, EPOCHS, PORT, SEED, add_models_dir_argument, bound_type, number
    from core.params import PARAM_BOUNDS

    p = subparsers.add_parser("demo", help="synthetic capture, d0, one bootstrapping round, then the review UI")
    p.add_argument("--dir", default="demo", help="working folder (default ./demo): capture, store, models")
    # 31 views: the paper's 31 HD cameras (its filter keeps frames with >= 5 inlier views per keypoint on average).
    p.add_argument("--rig", default="dome31", help="synthetic rig preset (dome31, dome10, ring8)")
    p.add_argument("--views", type=number(int, 2, 1000), default=None, help="number of cameras (default: the preset's)")
    p.add_argument("--frames", type=number(int, 1, 100_000), default=60)
    p.add_argument("--resolution", default="320x240", help="WIDTHxHEIGHT of each view (default 320x240)")
    p.add_argument("--window", type=bound_type(PARAM_BOUNDS["window"]), default=2,
                   help="W: best frame per window of W frames (default 2)")
    p.add_argument("--n-best", type=bound_type(PARAM_BOUNDS["n_best"]), default=40,
                   help="N: queue length at most (default 40)")
    p.add_argument("--sigma", type=bound_type(PARAM_BOUNDS["sigma"]), default=4.0,
                   help="RANSAC inlier threshold in px (paper: 4)")
    p.add_argument("--min-avg-inliers", type=bound_type(PARAM_BOUNDS["min_avg_inliers"]), default=5.0,
                   help="drop frames with fewer average inlier views per keypoint (paper: 5)")
    p.add_argument("--model", default=None,
                   help="d0: a checkpoint or pretrained name (default mediapipe; static/d0.pt is the paper's CPM)")
    p.add_argument("--t0", type=COUNT, default=150, help="synthetic singles imported as T0 (default 150)")
    p.add_argument("--epochs", type=EPOCHS, default=2, help="epochs of the UI's Retrain button (default 2)")
    add_models_dir_argument(p)
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=PORT, default=8080)
    p.add_argument("--simulate", action="store_true",
                   help="detections = ground truth + noise (a stand-in for a good d0, clearly labelled in the store)")
    p.add_argument("--no-serve", action="store_true", help="stop once the queue is ready (tests, CI)")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args) -> int:
    from app.commands.common import TqdmProgress, loop_errors
    from app.loop.demo import DemoOptions, run_demo

    t0 = time.time()

    def step(i: int, text: str) -> None:
        print(f"[{i}/5 {time.time() - t0:5.1f} s] {text}", flush=True)

    w, h = (int(x) for x in str(args.resolution).lower().split("x"))
    opts = DemoOptions(Path(args.dir), rig=args.rig, views=args.views, frames=args.frames, width=w, height=h,
                       window=args.window, n_best=args.n_best, sigma=args.sigma,
                       min_avg_inliers=args.min_avg_inliers, model=args.model, t0=args.t0, seed=args.seed,
                       simulate=args.simulate, models_dir=args.models_dir)
    bars = TqdmProgress(leave=True)
    with loop_errors(bars):
        out = run_demo(opts, step, lambda text: print("  " + text, flush=True), bars)
    rnd = out.round
    print(f"  round {rnd.index}: {out.queue} frames in the queue ({out.open} to review); "
          f"counts {dict(rnd.counts or {})}", flush=True)
    if not out.queue:
        print(f"  the queue is empty: d0 ({out.d0}) does not triangulate within σ = {args.sigma:g} px in enough "
              f"views (rejected by filter: {dict((rnd.counts or {}).get('rejected_by', {}))}). Try a better d0, "
              "or see the UI with `mvboot demo --dir demo-sim --simulate` (detections = ground truth + noise)",
              flush=True)
    seconds = time.time() - t0
    if args.no_serve:
        step(5, f"ready in {seconds:.1f} s (--no-serve): `mvboot serve --db {Path(args.dir).resolve() / 'mvboot.db'}`")
        out.store.close()
        return 0
    from app.ui.launch import serve

    step(5, f"serving the UI (queue ready in {seconds:.1f} s)")
    serve(out.store, args.host, args.port, epochs=args.epochs)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cmd_demo(argparse.Namespace()))
