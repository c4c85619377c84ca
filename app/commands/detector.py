"""`mvboot train`, `mvboot eval`, `mvboot detect`: hand keypoint detectors (the CPM of paper §4, MediaPipe's).

    mvboot train --data DIR [--data DIR ...] --arch cpu --epochs N --out model.pt [--seed 0] [--resume]
    mvboot eval --model model.pt --data DIR --plot pck.png [--json metrics.json]
    mvboot detect --model model.pt IMAGE... [--out DIR] [--box CX,CY,SIDE] [--hand left]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from app.commands.common import EPOCHS, POSITIVE_INT, SEED, THREADS, number
from core.skeleton import HANDS

# Before torch is imported (lazily, below): see core/detector/__init__.py.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a CPM hand keypoint detector on singles folders",
                              description="Train a Convolutional Pose Machine (Simon et al. 2017, §4) on synthetic "
                                          "singles folders (labels.json + images/). Writes a checkpoint after every "
                                          "epoch; --resume continues a killed run.")
    p.add_argument("--data", action="append", required=True, metavar="DIR", help="singles folder (repeatable)")
    p.add_argument("--arch", choices=("cpu", "paper", "mediapipe", "mediapipe-lite"), default=None,
                   help="network (default cpu, or that of --init); mediapipe[-lite] fine-tunes MediaPipe's "
                        "converted landmark network (fetched on first use)")
    p.add_argument("--epochs", type=EPOCHS, default=10)
    p.add_argument("--out", required=True, help="checkpoint to write (after every epoch)")
    p.add_argument("--batch-size", type=number(int, 1, 4096), default=None,
                   help="default 8 (cpu, paper) or 16 (mediapipe)")
    p.add_argument("--lr", type=number(float, 0.0, 10.0, lo_open=True), default=None,
                   help="default 2e-3 (cpu, paper) or 2e-4 (mediapipe)")
    p.add_argument("--foreground-weight", type=number(float, 0.0, 1e6), default=10.0,
                   help="extra L2 weight k·target on keypoint-map pixels (0 = the paper's loss; default 10)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--val-fraction", type=number(float, 0.0, 1.0, hi_open=True), default=0.1,
                   help="held-out fraction for validation (default 0.1)")
    p.add_argument("--val-data", action="append", metavar="DIR", help="separate validation singles folder(s)")
    p.add_argument("--patience", type=POSITIVE_INT, default=None,
                   help="early stopping after this many epochs without gain")
    p.add_argument("--limit", type=POSITIVE_INT, default=None, help="use only the first N samples")
    p.add_argument("--input-size", type=number(int, 16, 4096, unit="px"), default=None,
                   help="network input side in pixels")
    p.add_argument("--out-stride", type=int, choices=(4, 8), default=None,
                   help="cpu arch: stride of the final maps (default 4: a head refines the stride-8 stages' maps)")
    p.add_argument("--threads", type=THREADS, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--max-minutes", type=number(float, 0.0, 1e6, lo_open=True), default=None,
                   help="stop after the last epoch that fits")
    p.add_argument("--no-augment", action="store_true", help="train on plain crops")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="fine-tune from this checkpoint (or a pretrained name: mediapipe, mediapipe-lite)")
    p.add_argument("--vgg19", default=None, metavar="PT", help="paper arch: local VGG-19 state dict for the backbone")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--export", default=None, metavar="FILE",
                   help="also write a small fp16 inference copy here (a .tflite file for mediapipe networks)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)

    p = subparsers.add_parser("eval", help="PCK curves, per-joint PCK, pixel errors and outliers by view angle",
                              description="Evaluate a detector on singles folders (paper §6): PCK@σ normalised by "
                                          "each example's hand_size_px, PCK per joint type, mean pixel error, "
                                          "outliers binned by view azimuth/elevation; easy (|elevation| >= 45°) "
                                          "vs hard views.")
    p.add_argument("--model", required=True)
    p.add_argument("--data", action="append", required=True, metavar="DIR")
    p.add_argument("--plot", default=None, metavar="PNG", help="write the plots here")
    p.add_argument("--json", default=None, metavar="FILE", help="write all numbers here")
    p.add_argument("--box", choices=("test", "train"), default="test",
                   help="test: 2.2 × hand_size_px (default); train: 2.2 × tight box of the joints")
    p.add_argument("--limit", type=POSITIVE_INT, default=None)
    p.add_argument("--threads", type=THREADS, default=None)
    p.set_defaults(func=run_eval)

    p = subparsers.add_parser("detect", help="detect hand keypoints in images; writes drawn images and JSON",
                              description="Run a detector on images. Without --box the hand's box comes from "
                                          "MediaPipe's palm detector (the best palm), else the whole image.")
    p.add_argument("--model", required=True)
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--out", default="detections", help="output folder (default ./detections)")
    p.add_argument("--box", default=None, metavar="CX,CY,SIDE", help="hand box in pixels (same for every image)")
    p.add_argument("--hand", choices=HANDS, default="right")
    p.add_argument("--threads", type=THREADS, default=None)
    p.set_defaults(func=run_detect)


def _load_samples(dirs: list[str], limit: int | None):
    from core.training import load_singles

    samples = []
    for d in dirs:
        samples += load_singles(d)
    return samples[:limit] if limit else samples


def run_train(args: argparse.Namespace) -> int:
    from core.training import train

    samples = _load_samples(args.data, args.limit)
    val = _load_samples(args.val_data, None) if args.val_data else None
    init = _init_checkpoint(args)
    cfg = _train_config(args, init)
    log, done = _epoch_printer(args.quiet)
    t0 = time.perf_counter()
    try:
        result = train(samples, args.out, cfg, val_samples=val, log=log, resume=args.resume, init=init,
                       overwrite=args.force)
    finally:
        done()
    if args.export:
        _export(args.out, args.export)
    last = result["metrics"][-1] if result["metrics"] else {}
    print(json.dumps({"out": result["out"], "epochs_done": result["epochs_done"], "best_epoch": result["best_epoch"],
                      "stopped": result["stopped"], "wall_s": round(time.perf_counter() - t0, 1),
                      "train_samples": len(samples), "last": {k: v for k, v in last.items()
                                                              if not isinstance(v, list)}}, indent=1))
    return 0


def _init_checkpoint(args: argparse.Namespace) -> str | None:
    """The checkpoint training starts from: --init (a pretrained name or a file), else MediaPipe's converted
    weights for --arch mediapipe[-lite] (fine-tuned, not trained afresh), else None."""
    from app.models import MEDIAPIPE, resolve_pretrained

    if args.init:
        return str(resolve_pretrained(args.init, log=print) or args.init)
    if args.arch in MEDIAPIPE and not args.resume:
        return str(resolve_pretrained(args.arch, log=print))
    return None


def _train_config(args: argparse.Namespace, init: str | None):
    """The training settings of the flags, on the defaults of the network being trained (that of --init if any)."""
    from core.detector.loading import checkpoint_summary
    from core.training import NO_AUGMENT, train_config_for

    model = {"input_size": args.input_size} if args.input_size else {}
    if args.out_stride == 8:
        model.update(out_stride=None, sigma=1.0)  # no head: the paper's maps at the stages' stride
    elif args.out_stride:
        model["out_stride"] = args.out_stride
    arch_of_init = checkpoint_summary(init)["arch"] if init and Path(init).is_file() else args.arch
    cfg = train_config_for(arch_of_init, arch=args.arch, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                           seed=args.seed, val_fraction=args.val_fraction, patience=args.patience,
                           threads=args.threads, foreground_weight=args.foreground_weight,
                           time_limit_s=args.max_minutes * 60 if args.max_minutes else None, model=model)
    if args.no_augment:
        cfg.augment = NO_AUGMENT
    if args.vgg19:
        if (args.arch or "cpu") != "paper":
            raise ValueError("--vgg19 needs --arch paper")
        cfg.model["vgg19"] = args.vgg19
    return cfg


def _epoch_printer(quiet: bool):
    """(log(info), close()): training's log drawn as a tqdm bar over each epoch's batches and one line per epoch
    (no bar if quiet)."""
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="batch", dynamic_ncols=True)

    def log(info: dict) -> None:
        if info["kind"] == "step" and bar is not None:
            if info["step"] == 1:
                bar.reset(total=info["steps"])
                bar.set_description(f"epoch {info['epoch']}/{info['epochs']}")
            bar.update(1)
            bar.set_postfix(loss=f"{info['loss']:.3g}", sps=f"{info['samples_per_s']:.0f}")
        elif info["kind"] == "epoch":
            (bar.write if bar is not None else print)(_epoch_line(info))

    return log, (bar.close if bar is not None else lambda: None)


def _epoch_line(info: dict) -> str:
    m = info["metrics"]
    val = f" val PCK@0.2 {m['val_pck@0.2']:.3f} @0.1 {m['val_pck@0.1']:.3f}" if "val_pck@0.2" in m else ""
    return (f"epoch {m['epoch']}: loss {m['train_loss']:.3g}{val} ({m['train_samples_per_s']:.0f} samples/s, "
            f"{m['epoch_s']:.0f} s)" + (" *best*" if info["best"] else "")
            + (f" stopped ({info['stopped']})" if info["stopped"] else ""))


def _export(checkpoint: str, out: str) -> None:
    """A small inference copy: the original graph with the fine-tuned weights (.tflite) for MediaPipe's networks,
    an fp16 checkpoint otherwise."""
    from app.models import MEDIAPIPE
    from core.detector.checkpoint import export_checkpoint
    from core.detector.graph_model import export_tflite
    from core.detector.loading import checkpoint_summary

    if checkpoint_summary(checkpoint)["arch"] in MEDIAPIPE:
        export_tflite(checkpoint, out)
    else:
        export_checkpoint(checkpoint, out)


def run_eval(args: argparse.Namespace) -> int:
    from app.models import open_model
    from core.evaluate import evaluate_detector, plot_summary, write_json

    det = open_model(args.model, threads=args.threads)
    samples = _load_samples(args.data, args.limit)
    if not samples:
        raise ValueError(f"no samples in {', '.join(args.data)}")
    t0 = time.perf_counter()
    _, summary = evaluate_detector(det, samples, box=args.box)
    summary["model"] = str(args.model)
    summary["data"] = list(args.data)
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    if args.json:
        write_json(summary, args.json)
    if args.plot:
        names = ", ".join(Path(d).name for d in args.data)
        plot_summary(summary, args.plot, title=f"{Path(args.model).name} on {names}")
    print(f"{len(samples)} hands, {summary['seconds']} s ({args.box} boxes)")
    print(f"{'views':8s} {'hands':>6s} {'PCK@0.1':>8s} {'PCK@0.2':>8s} {'AUC':>6s} {'px err':>7s}")
    for name, g in summary["groups"].items():
        def f(v):
            return "   –" if v is None else f"{v:.3f}"
        print(f"{name:8s} {g['examples']:6d} {f(g['pck@0.1']):>8s} {f(g['pck@0.2']):>8s} {f(g['auc']):>6s} "
              f"{(g['mean_px_error'] or float('nan')):7.2f}")
    jt = summary["groups"]["all"]["pck@0.2_per_joint_type"]
    print("PCK@0.2 per joint type: " + ", ".join(f"{k} {('–' if v is None else f'{v:.3f}')}" for k, v in jt.items()))
    return 0


def run_detect(args: argparse.Namespace) -> int:
    import cv2

    from app.models import open_model, open_palm
    from core.crop import square_box_of_image
    from core.detector.palm_boxes import palm_boxes
    from core.draw import draw_hand
    from core.training import load_image

    det = open_model(args.model, threads=args.threads)
    box = None
    if args.box:
        try:
            box = np.array([float(v) for v in args.box.split(",")])
        except ValueError:
            raise ValueError(f"--box {args.box!r}: expected CX,CY,SIDE") from None
        if box.shape != (3,):
            raise ValueError(f"--box {args.box!r}: expected CX,CY,SIDE")
    images = [(p, load_image(p)) for p in args.images]  # all readable before any work
    palm = open_palm(log=print) if box is None else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for path, img in images:
        b, extra = box, {}
        if b is None:  # the palm detector's box (and its rotation as the crop prior), else the whole image
            found, angle = palm_boxes(palm, [img]) if palm is not None else (np.full((1, 3), np.nan), None)
            b = found[0] if np.isfinite(found[0]).all() else square_box_of_image(img.shape[1], img.shape[0])
            if getattr(det, "uses_angles", False) and angle is not None and np.isfinite(found[0]).all():
                extra = {"angles": angle}
        try:
            kp, conf = det.detect(img, b[None], args.hand, **extra)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        stem = Path(path).stem
        drawn = draw_hand(img.copy(), kp[0], radius=max(2, round(img.shape[0] / 80)),
                          thickness=max(1, round(img.shape[0] / 120)))
        cv2.imwrite(str(out / f"{stem}.jpg"), cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
        (out / f"{stem}.json").write_text(json.dumps({
            "image": str(path), "model": str(args.model), "hand": args.hand, "box": b.tolist(),
            "keypoints": kp[0].round(3).tolist(), "confidence": conf[0].round(4).tolist()}, indent=1))
        print(f"{path}: mean confidence {conf[0].mean():.3f} -> {out / (stem + '.jpg')}")
    return 0
