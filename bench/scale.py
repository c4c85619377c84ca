"""Detection throughput on Ray actors against the single-process path, and the store's write rate for detections.

    OMP_NUM_THREADS=1 .venv/bin/python bench/scale.py [--model mediapipe] [--rig dome10] [--frames 12]
        [--width 640 --height 360] [--workers 1,2] [--write-rows 20000] [--json out.json]

One synthetic capture is rendered and imported once; each run detects all of it into its own copy of the store with
the loop's `detect_capture` (boxes from the body): first in process (the baseline), then through `RayBackend` with
1 and 2 actors on a local Ray instance. Images/s counts detection and the driver's store writes, not Ray's start or
the actors' detector loading (printed apart). The write rate is `Store.bulk_add_detections` of random detections in
batches of what one call to the largest pool returns (`--write-batch`). One run each, bounded by the capture's size;
the machine is shared, so the load average is printed with the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from app.cluster.ray_pool import CHUNK, RayBackend  # noqa: E402
from app.cluster.work import DetectorSpec  # noqa: E402
from app.loop.detect import detect_capture  # noqa: E402
from app.loop.detectors import resolve_model  # noqa: E402
from core.params import BootstrapParams  # noqa: E402
from core.synth.capture import write_capture  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.store import Store  # noqa: E402


def load_average() -> str:
    try:
        return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load average n/a"


def prepared_store(folder: Path, args) -> tuple[Path, int, int]:
    """A store holding one rendered capture and the model: (store file, capture id, images)."""
    cap = write_capture(folder / "cap", rig=args.rig, frames=args.frames, seed=5, width=args.width,
                        height=args.height)
    db = folder / "base.db"
    with Store(db) as store:
        cid = import_panoptic(store, cap).capture_id
        resolve_model(store, args.model)
        n = int(store.image_grid(cid).ok.sum())
    return db, cid, n


def timed_detection(db: Path, copy: Path, cid: int, model: str, backend_of=None) -> tuple[float, int]:
    """Seconds to detect the whole capture into a fresh copy of the store, and the images detected."""
    shutil.copyfile(db, copy)
    with Store(copy) as store:
        row = resolve_model(store, model)
        backend = backend_of(row) if backend_of else None
        try:
            t0 = time.perf_counter()
            n = detect_capture(store, row, cid, BootstrapParams(), backend=backend)
            return time.perf_counter() - t0, n
        finally:
            if backend is not None:
                backend.close()


def ray_backend_factory(workers: int, started: dict):
    def open_backend(row):
        t0 = time.perf_counter()
        backend = RayBackend(DetectorSpec.of_model(row), None, workers=workers)
        started[workers] = time.perf_counter() - t0
        return backend

    return open_backend


def store_write_rate(folder: Path, rows: int, batch: int) -> float:
    """Detections per second written by `bulk_add_detections` in batches of `batch` (SQLite file store)."""
    db = folder / "writes.db"
    with Store(db) as store:
        cap = store.add_capture("bench", folder / "writes", kind="images")
        image_ids = np.array(store.add_images(cap.id, [f"im{i}.jpg" for i in range(rows)]))
        model = store.add_model("bench", path=str(folder / "none.pt"), architecture="cpu")
        rng = np.random.default_rng(0)
        kp = rng.uniform(0, 64, (rows, 21, 2))
        cf = rng.uniform(0, 1, (rows, 21))
        boxes = np.tile([0.0, 0.0, 64.0, 64.0], (rows, 1))
        t0 = time.perf_counter()
        for s in range(0, rows, batch):
            store.bulk_add_detections(model.id, image_ids[s:s + batch], kp[s:s + batch], cf[s:s + batch],
                                      boxes[s:s + batch])
        return rows / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="mediapipe", help="model: pretrained name or checkpoint (default mediapipe)")
    ap.add_argument("--rig", default="dome10")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--workers", default="1,2", help="Ray actor counts to run, comma separated")
    ap.add_argument("--write-rows", type=int, default=20000, help="detections written for the store's rate")
    ap.add_argument("--write-batch", type=int, default=None, help="detections per write (default: one Ray call's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",") if w.strip()]

    import ray

    result: dict = {"model": args.model, "rig": args.rig, "frames": args.frames, "size": [args.width, args.height]}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        db, cid, n_images = prepared_store(folder, args)
        result["images"] = n_images
        secs, n = timed_detection(db, folder / "single.db", cid, args.model)
        base = n / secs
        result["single_process"] = {"images_per_s": base, "seconds": secs}
        print(f"{n_images} images ({args.rig}, {args.frames} frames, {args.width}x{args.height}), model {args.model}; "
              f"{load_average()}")
        print(f"single process      {base:7.1f} images/s  ({n} in {secs:.1f} s)  1.00x")
        t0 = time.perf_counter()
        ray.init(num_cpus=max(counts), include_dashboard=False, log_to_driver=False)
        result["ray_init_s"] = time.perf_counter() - t0
        started: dict = {}
        try:
            for w in counts:
                secs, n = timed_detection(db, folder / f"ray{w}.db", cid, args.model, ray_backend_factory(w, started))
                rate = n / secs
                result[f"ray_{w}"] = {"images_per_s": rate, "per_worker": rate / w, "seconds": secs,
                                      "actors_start_s": started[w]}
                print(f"Ray, {w} worker{'s' if w > 1 else ' '}     {rate:7.1f} images/s  ({n} in {secs:.1f} s)  "
                      f"{rate / base:.2f}x   (actors ready in {started[w]:.1f} s)")
        finally:
            ray.shutdown()
        print(f"Ray start {result['ray_init_s']:.1f} s")
        batch = args.write_batch or 2 * max(counts) * CHUNK  # what one call to the largest pool returns
        rate = store_write_rate(folder, args.write_rows, batch)
        result["store_writes_per_s"] = rate
        print(f"store writes        {rate:7.0f} detections/s (SQLite, batches of {batch})  {load_average()}")
    if args.json:
        out = Path(args.json)
        tmp_out = out.with_name(out.name + ".tmp")
        tmp_out.write_text(json.dumps(result, indent=1))
        tmp_out.replace(out)


if __name__ == "__main__":
    main()
