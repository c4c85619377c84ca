"""`mvboot demo`: the main job on a fresh machine, idempotent (a rerun reuses what exists).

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

from db.store import RoundStatus

ROOT = Path(__file__).resolve().parents[2]
STATIC_D0 = ROOT / "static" / "d0.pt"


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


def step(i: int, text: str, t0: float) -> None:
    print(f"[{i}/5 {time.time() - t0:5.1f} s] {text}", flush=True)


def run_demo(args) -> dict:
    from app.commands.common import TqdmProgress, loop_errors
    from app.loop.detectors import resolve_model
    from app.loop.models_home import models_dir
    from app.loop.start import start_round
    from core.synth.capture import write_capture, write_singles
    from db.panoptic import import_panoptic
    from db.singles import import_singles
    from db.store import Store

    t0 = time.time()
    work = Path(args.dir).expanduser().resolve()
    work.mkdir(parents=True, exist_ok=True)
    w, h = (int(x) for x in str(args.resolution).lower().split("x"))
    bars = TqdmProgress(leave=True)

    cap_dir = work / "capture"
    if (cap_dir / "meta.json").exists() and (cap_dir / "gt" / "hands2d.npz").exists():
        step(1, f"capture: reusing {cap_dir}", t0)
    else:
        step(1, f"capture: rendering {args.rig} × {args.frames} frames at {w}x{h} into {cap_dir}", t0)
        write_capture(cap_dir, rig=args.rig, frames=args.frames, seed=args.seed, width=w, height=h, views=args.views,
                      force=True, progress=bars.iterate)
    t0_dir = work / "t0_singles"
    if args.t0 > 0 and not (t0_dir / "labels.json").exists():
        write_singles(t0_dir, count=args.t0, seed=args.seed + 100, size=128, force=True, progress=bars.iterate)

    step(2, f"store: {work / 'mvboot.db'}", t0)
    store = Store.open(work / "mvboot.db")
    if args.models_dir is not None:
        with loop_errors():
            models_dir(store, args.models_dir)  # where the UI's Retrain writes d1, recorded in the store
    rep = import_panoptic(store, cap_dir)
    print("  " + rep.summary(), flush=True)
    if args.t0 > 0:
        import_singles(store, t0_dir, created_by="demo")

    if args.model:
        d0 = args.model
        step(3, f"d0: {d0}", t0)
    else:
        from app.models import FetchError, resolve_pretrained

        try:
            d0 = str(resolve_pretrained("mediapipe", log=lambda m: print("  " + m, flush=True)))
            step(3, "d0: MediaPipe's hand landmark network, converted to torch (fine-tunable)", t0)
        except FetchError as exc:
            d0 = str(STATIC_D0)
            step(3, f"d0: {d0}, the paper's CPM (MediaPipe's network could not be fetched: {exc})", t0)

    latest = store.get_round()
    if latest is not None and latest.status == RoundStatus.FINISHED:
        step(4, f"round {latest.index} is finished: the UI offers the next round", t0)
        rnd = latest
    else:
        model = None
        if latest is None:
            model = resolve_model(store, d0).id
            if args.simulate:
                from app.ui.sample import fake_detections

                model = store.add_model("simulated-d0", path=str(STATIC_D0), architecture="simulated",
                                        training_set={"note": "--simulate: detections are ground truth + noise"}).id
                n = fake_detections(store, rep.capture_id, model, seed=args.seed)
                print(f"  --simulate: {n} detections from ground truth + 1.5 px noise + 5 % outliers", flush=True)
        step(4, "round 0: detect on every view, triangulate per finger, filter, score, queue", t0)
        rnd = start_round(store, model=model, params={"window": args.window, "n_best": args.n_best,
                                                      "sigma": args.sigma, "min_avg_inliers": args.min_avg_inliers},
                          progress=bars)
    cands = store.candidates(rnd.id)
    open_n = sum(c.decision is None for c in cands)
    print(f"  round {rnd.index}: {len(cands)} frames in the queue ({open_n} to review); "
          f"counts {dict(rnd.counts or {})}", flush=True)
    if not cands:
        print(f"  the queue is empty: d0 ({d0}) does not triangulate within σ = {args.sigma:g} px in enough views "
              f"(rejected by filter: {dict((rnd.counts or {}).get('rejected_by', {}))}). Try a better d0, or see "
              "the UI with `mvboot demo --dir demo-sim --simulate` (detections = ground truth + noise)", flush=True)
    out = {"store": store, "round": rnd, "queue": len(cands), "open": open_n, "seconds": time.time() - t0,
           "dir": work, "d0": d0}
    return out


def cmd_demo(args) -> int:
    out = run_demo(args)
    t0 = time.time() - out["seconds"]
    if args.no_serve:
        step(5, f"ready in {out['seconds']:.1f} s (--no-serve): `mvboot serve --db {out['dir'] / 'mvboot.db'}`", t0)
        out["store"].close()
        return 0
    from app.ui.launch import serve

    step(5, f"serving the UI (queue ready in {out['seconds']:.1f} s)", t0)
    serve(out["store"], args.host, args.port, epochs=args.epochs)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cmd_demo(argparse.Namespace()))
