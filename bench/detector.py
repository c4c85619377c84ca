"""Detector speed: batched inference crops/s and training samples/s, `cpu` vs `paper` (random weights).

    .venv/bin/python bench/detector.py [--threads 2] [--seconds 4] [--skip-paper] [--json out.json]

Inference is `Detector.detect_crops` (network + windowed bicubic decoding) at batch 32 for `cpu` (96 px, the
default, and 128 px); training is a full step (augmented crops from stick-hand singles, Gaussian targets, forward,
weighted L2 over all stages, backward, AdamW) at batch 32, and at batch 8 (the training default).
The paper network (368 px, 6 stages) is run with small batches and few repetitions.
MediaPipe's hand landmark network (fetched and converted by `mvboot models fetch mediapipe`): the reference runtime
on the original file one crop at a time is the baseline, run in the same process as a fine-tuned d_i written back
into the graph (batched), the eager torch network, and a fine-tuning step (`--only-mediapipe` times just these).
The machine is shared: the load average is printed with the numbers. OpenMP waits passively unless
OMP_WAIT_POLICY says otherwise (spinning threads collapse throughput on shared cores).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as core.detector does; OMP_WAIT_POLICY=ACTIVE to compare

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.detector import Detector, count_macs, make_config  # noqa: E402
from core.detector.toydata import make_stick_singles  # noqa: E402
from core.training import Augment, CropSet, load_singles  # noqa: E402
from core.training.tasks import CPMTask  # noqa: E402

TARGET_INFER = 250.0
TARGET_TRAIN = 60.0
TARGET_FINETUNE = 20.0  # MediaPipe landmark network, samples/s


def _load() -> str:
    try:
        return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average n/a"


def time_inference(det: Detector, batch: int, seconds: float, min_reps: int = 2) -> float:
    S = det.input_size
    crops = np.random.default_rng(0).integers(0, 255, (batch, S, S, 3), dtype=np.uint8)
    det.detect_crops(crops[:2])  # warm-up
    n, t0 = 0, time.perf_counter()
    while n < min_reps or time.perf_counter() - t0 < seconds:
        det.detect_crops(crops)
        n += 1
    return n * batch / (time.perf_counter() - t0)


def time_training(arch: str, batch: int, seconds: float, data: Path, min_reps: int = 2, **overrides) -> float:
    torch.manual_seed(0)
    task = CPMTask.new(arch, overrides)
    model = task.model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    ds = CropSet(load_singles(data), task.input_size, seed=0, augment=Augment())
    rng = np.random.default_rng(0)

    def step(k: int) -> None:
        idx = rng.integers(0, len(ds), batch)
        b = ds.batch(idx, epoch=k)
        loss, _ = task.loss(model(task.inputs(b.crops)), b.keypoints, b.weights, b.positive)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step(0)  # warm-up
    n, t0 = 0, time.perf_counter()
    while n < min_reps or time.perf_counter() - t0 < seconds:
        step(n + 1)
        n += 1
    return n * batch / (time.perf_counter() - t0)


def _rate(fn, n_per_call: int, seconds: float, min_reps: int = 3) -> float:
    fn()  # warm-up
    n, t0 = 0, time.perf_counter()
    while n < min_reps or time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n * n_per_call / (time.perf_counter() - t0)


def time_mediapipe(seconds: float, threads: int, batch: int, data: Path) -> list[dict]:
    """MediaPipe's landmark network: the reference runtime on the original file, one crop at a time (as MediaPipe
    runs it) — the baseline; a fine-tuned d_i (every weight moved) written back into the graph and run batched by
    the same runtime (what `LandmarkDetector` uses); the eager torch network; and fine-tuning samples/s."""
    from ai_edge_litert.interpreter import Interpreter

    from app.models import checkpoint_path, fetch_mediapipe, tflite_path
    from core.detector.graph_model import GraphModel, LiteRTRunner, TorchRunner
    from core.training import train_config_for
    from core.training.tasks import LandmarkTask

    fetch_mediapipe(["mediapipe"])
    torch.set_num_threads(threads)
    x = np.random.default_rng(0).random((batch, 224, 224, 3)).astype(np.float32)
    ref = Interpreter(model_path=str(tflite_path("mediapipe")), num_threads=threads)
    ref.allocate_tensors()
    inp = ref.get_input_details()[0]["index"]

    def reference():
        for i in range(batch):
            ref.set_tensor(inp, x[i:i + 1])
            ref.invoke()

    gm = GraphModel.load(checkpoint_path("mediapipe"))
    with torch.no_grad():  # stands in for a fine-tuned d_i: every weight differs from the file's
        for p in gm.net.parameters():
            p.mul_(1.001)
    lite = LiteRTRunner(gm.written_back(), gm.graph, threads=threads)
    eager = TorchRunner(gm.net, threads=threads)
    base = _rate(reference, batch, seconds)
    rows = [{"what": "reference runtime, original file, batch 1", "per_s": base},
            {"what": f"d_i written back, reference runtime, {batch} crops a call",
             "per_s": _rate(lambda: lite(x), batch, seconds)},
            {"what": f"d_i eager torch, {batch} crops a call", "per_s": _rate(lambda: eager(x), batch, seconds)}]
    cfg = train_config_for("mediapipe")
    task = LandmarkTask(gm)
    ds = CropSet(load_singles(data), 224, seed=0, augment=cfg.augment, **task.crop_options)
    opt = torch.optim.AdamW(task.model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(0)

    def step():
        b = ds.batch(rng.integers(0, len(ds), cfg.batch_size), epoch=1)
        loss, _ = task.loss(task.model(task.inputs(b.crops)), b.keypoints, b.weights, b.positive)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    task.model.train()
    rows.append({"what": f"fine-tuning step (augmented crops, batch {cfg.batch_size})",
                 "per_s": _rate(step, cfg.batch_size, seconds, min_reps=2)})
    for r in rows:
        r.update(threads=threads, vs_reference=r["per_s"] / base, load=_load())
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, nargs="+", default=[2])
    ap.add_argument("--seconds", type=float, default=4.0, help="minimum timing window per measurement")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--cpu-sizes", type=int, nargs="+", default=[96, 128], help="cpu input sizes (first: default)")
    ap.add_argument("--skip-mediapipe", action="store_true", help="do not time MediaPipe's landmark network")
    ap.add_argument("--only-mediapipe", action="store_true", help="time MediaPipe's landmark network only")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = make_stick_singles(Path(tmp) / "singles", 64, seed=0, size=160)
        specs = [] if args.only_mediapipe else [("cpu", {"input_size": size}, args.batch, args.batch)
                                                for size in args.cpu_sizes]
        if not args.only_mediapipe:
            specs.append(("cpu", {"input_size": args.cpu_sizes[0]}, args.batch, 8))  # the training default batch
        if not args.skip_paper and not args.only_mediapipe:
            specs.append(("paper", {}, 2, 2))
        for threads in args.threads:
            torch.set_num_threads(threads)
            for arch, ov, bi, bt in specs:
                cfg = make_config(arch, **ov)
                det = Detector.random(arch, **ov)
                params = sum(p.numel() for p in det.model.parameters())
                gmac = count_macs(det.model, cfg.input_size) / 1e9
                fast = arch == "cpu"
                infer = time_inference(det, bi, args.seconds if fast else 0.0, min_reps=2 if fast else 1)
                train = time_training(arch, bt, args.seconds if fast else 0.0, data, min_reps=2 if fast else 1, **ov)
                rows.append({"arch": arch, "threads": threads, "input": cfg.input_size, "stages": cfg.stages,
                             "params_M": params / 1e6, "gmac": gmac, "infer_batch": bi, "infer_per_s": infer,
                             "train_batch": bt, "train_per_s": train, "load": _load()})
                r = rows[-1]
                print(f"{arch:6s} threads={threads} {r['input']}px T={r['stages']} {r['params_M']:.2f}M params "
                      f"{gmac:.3f} GMAC: infer {infer:.1f} crops/s (bs {bi}), train {train:.1f} samples/s "
                      f"(bs {bt})  [{r['load']}]", flush=True)
        mp_rows = [] if args.skip_mediapipe else [r for t in args.threads
                                                  for r in time_mediapipe(args.seconds, t, args.batch, data)]

    print()
    print(f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}")
    if rows:
        print("| arch | threads | input | params | GMAC | infer crops/s | train samples/s | load |")
        print("|--|--|--|--|--|--|--|--|")
    for r in rows:
        print(f"| {r['arch']} | {r['threads']} | {r['input']} | {r['params_M']:.2f} M | {r['gmac']:.3f} | "
              f"{r['infer_per_s']:.1f} (bs {r['infer_batch']}) | {r['train_per_s']:.1f} (bs {r['train_batch']}) | "
              f"{r['load'].replace('load average ', '')} |")
    for threads in args.threads if rows else []:
        cpu = next(r for r in rows if r["arch"] == "cpu" and r["threads"] == threads and r["train_batch"] == args.batch)
        print(f"threads={threads}: cpu infer {cpu['infer_per_s']:.0f}/s = {cpu['infer_per_s'] / TARGET_INFER:.2f}× "
              f"target {TARGET_INFER:.0f}; train {cpu['train_per_s']:.0f}/s = "
              f"{cpu['train_per_s'] / TARGET_TRAIN:.2f}× target {TARGET_TRAIN:.0f}")
        paper = next((r for r in rows if r["arch"] == "paper" and r["threads"] == threads), None)
        if paper:
            print(f"threads={threads}: cpu vs paper: infer {cpu['infer_per_s'] / paper['infer_per_s']:.0f}×, "
                  f"train {cpu['train_per_s'] / paper['train_per_s']:.0f}×, "
                  f"MACs {paper['gmac'] / cpu['gmac']:.0f}× fewer")
    if mp_rows:
        print()
        print("| MediaPipe hand landmark (224 px) | threads | per s | vs reference (same process) | load |")
        print("|--|--|--|--|--|")
        for r in mp_rows:
            print(f"| {r['what']} | {r['threads']} | {r['per_s']:.1f} | {r['vs_reference']:.2f}× | "
                  f"{r['load'].replace('load average ', '')} |")
        for r in mp_rows:
            if r["what"].startswith("d_i written back"):
                print(f"threads={r['threads']}: d_i inference {r['vs_reference']:.2f}× the reference runtime "
                      f"(target 0.80×)")
            if r["what"].startswith("fine-tuning"):
                print(f"threads={r['threads']}: fine-tuning {r['per_s']:.1f} samples/s (target {TARGET_FINETUNE:.0f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "mediapipe": mp_rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
