"""Does `round finish`'s validation on held-out labels call a round as the ground truth would?

    .venv/bin/python bench/validation_agreement.py [--work runs/agree] [--seeds 1,2,3] [--json out.json]

For each rig (dome31 × 60 frames; a 12-view ring of 30 frames, the size of a small lab's first capture) and seed, a
training capture and a held-out capture of another seed are rendered at 320×240; d0 is MediaPipe's network. Each
setting runs one round on a fresh store — `round start` (demo parameters W 2, N 40; N 15 on the small rig),
`review --auto`, `round finish` with 2 epochs — under one of:

- `plain`: the loop as it is;
- `few`: at most 120 training labels (`max_samples`);
- `shifted`: every bootstrap label moved 12 px (a broken relabelling); `nudged` (not run unless named): 6 px;
- `wrecked`: a learning rate of 0.03 (fine-tuning that destroys the network).

The round's own verdict (validation: held-out frames and T0, by view class, bootstrap interval over frames) is set
beside the truth's: d0 and d1 detect every view of the held-out capture as a round does, and the same comparison
(core.validation.compare: by easy / side class, 95 % bootstrap interval over frames) runs against the renderer's
joints, at the validation's metric and at PCK@0.1. Printed: a row per round, the agreement rates, and the rounds
called better (or not worse) while the truth found a class worse by more than 0.02 PCK@0.1. How often a verdict
made on other frames than the truth's can agree with it at all: bench/validation_ceiling.py, on these rounds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import app.loop.finish as loop_finish  # noqa: E402
from app.loop.detect import detect_capture  # noqa: E402
from app.loop.detectors import resolve_model  # noqa: E402
from app.loop.review import auto_review  # noqa: E402
from app.loop.shadow import gt_samples  # noqa: E402
from app.loop.start import start_round  # noqa: E402
from core.params import BootstrapParams  # noqa: E402
from core.synth.capture import write_capture, write_singles  # noqa: E402
from core.training import TrainConfig, train_config_for  # noqa: E402
from core.validation import HeldOut, compare  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.singles import import_singles  # noqa: E402
from db.store import Store  # noqa: E402

RIGS = {"dome31": {"rig": "dome31", "frames": 60, "n_best": 40},
        "ring12": {"rig": "dome31", "views": 12, "frames": 30, "n_best": 15}}
SETTINGS = ("plain", "few", "shifted", "wrecked")  # and "nudged"
SHIFT_PX = {"shifted": 12.0, "nudged": 6.0}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def captures(work: Path, rig: str, seed: int) -> tuple[Path, Path, Path]:
    spec = RIGS[rig]
    out = []
    for tag, s in (("train", seed), ("held", 1000 + seed)):
        d = work / f"{rig}-{tag}-s{s}"
        if not (d / "gt" / "hands2d.npz").exists():
            write_capture(d, rig=spec["rig"], views=spec.get("views"), frames=spec["frames"], seed=s, width=320,
                          height=240, force=True)
        out.append(d)
    t0 = work / "t0"
    if not (t0 / "labels.json").exists():
        write_singles(t0, count=150, seed=100, size=128, force=True)
    return out[0], out[1], t0


def truth_examples(store: Store, cid: int, d0, d1) -> HeldOut:
    """Every ground-truth view of the held-out capture: each model's detections as a round makes them."""
    params = BootstrapParams()
    for m in (d0, d1):
        detect_capture(store, m, cid, params)
    grid = store.image_grid(cid)
    det = [store.get_detections(cid, m.id) for m in (d0, d1)]
    rows = {int(n): i for i, n in enumerate(grid.frame_numbers)}
    b, a, ref, norm, group, cl = [], [], [], [], [], []
    for s in gt_samples(store, cid):
        f, v = rows[s.meta["frame"]], s.meta["view"]
        b.append(det[0].keypoints[f, v])
        a.append(det[1].keypoints[f, v])
        ref.append(np.where(s.weights[:, None] > 0, s.keypoints, np.nan))
        norm.append(s.norm)
        group.append("easy" if abs(s.meta["elevation_deg"]) >= 45 else "side")
        cl.append(f)
    return HeldOut(np.array(b, np.float64), np.array(a, np.float64), np.array(ref), np.array(norm), np.array(group),
                   np.array(cl))


def one_round(work: Path, rig: str, seed: int, setting: str, epochs: int) -> dict:
    train_cap, held_cap, t0 = captures(work, rig, seed)
    folder = work / f"{rig}-s{seed}-{setting}"
    folder.mkdir(parents=True, exist_ok=True)
    for f in list(folder.glob("mvboot.db*")) + list((folder / "models").glob("*") if (folder / "models").exists()
                                                     else []):
        f.unlink()
    store = Store.open(folder / "mvboot.db")
    cid = import_panoptic(store, train_cap).capture_id
    hid = import_panoptic(store, held_cap).capture_id
    import_singles(store, t0, created_by="bench")
    d0 = resolve_model(store, "mediapipe")
    rnd = start_round(store, model=d0.id, capture_ids=[cid], params={"window": 2, "n_best": RIGS[rig]["n_best"]})
    auto_review(store)
    cfg = train_config_for("mediapipe", epochs=epochs)
    kw: dict = {}
    real_samples = loop_finish.samples_from_labels
    if setting == "few":
        kw["max_samples"] = 120
    elif setting == "wrecked":
        cfg = TrainConfig(**{**cfg.__dict__, "lr": 0.03})
    elif setting in SHIFT_PX:
        def shifted(labels, occluded_weight=1.0):
            out = real_samples(labels, occluded_weight)
            for s in out:
                if s.meta.get("source") == "bootstrap":
                    s.keypoints = s.keypoints + SHIFT_PX[setting]
            return out

        loop_finish.samples_from_labels = shifted
    try:
        r = loop_finish.finish_round(store, rnd.index, config=cfg, accept_worse=True, **kw)
    finally:
        loop_finish.samples_from_labels = real_samples
    val = r.metrics["validation"]
    d1 = store.get_model(int(r.model_out_id))
    ex = truth_examples(store, hid, d0, d1)
    truth = compare(ex, seed=0)  # at the validation's own metric
    truth01 = compare(ex, seed=0, metric="pck@0.1")
    store.close()
    diffs = {g: v["difference"] for g, v in truth01["groups"].items() if g != "all"}
    return {"rig": rig, "seed": seed, "setting": setting, "validation": val["verdict"], "truth": truth["verdict"],
            "truth_pck@0.1": truth01["verdict"], "metric": val["metric"],
            "validation_groups": {g: {"before": v["before"][val["metric"]], "after": v["after"][val["metric"]],
                                      "interval": v["interval_95"], "verdict": v["verdict"],
                                      "views": v["before"]["examples"]} for g, v in val["groups"].items()},
            "truth_groups": {g: {"before": v["before"][val["metric"]], "after": v["after"][val["metric"]],
                                 "interval": v["interval_95"], "verdict": v["verdict"]}
                             for g, v in truth["groups"].items()},
            "validation_offset": val.get("offset"), "truth_offset": truth.get("offset"),
            "truth_worst_difference": min(diffs.values()) if diffs else None,
            "held_out": val["held_out"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/agree")
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--rigs", default="dome31,ring12")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for rig in args.rigs.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            for setting in args.settings.split(","):
                log(f"{rig} seed {seed} {setting}")
                rows.append(one_round(work, rig, seed, setting, args.epochs))
                r = rows[-1]
                log(f"  validation {r['validation']}, truth {r['truth']}")
    metric = rows[0]["metric"].upper() if rows else ""
    print(f"| rig | seed | setting | held-out frames / T0 | validation: easy, side, T0 ({metric} before → after) | "
          "offset growth, lower bound | verdict | truth: easy, side | offset growth, lower bound | verdict | "
          "truth at PCK@0.1 |")
    print("|--|--|--|--|--|--|--|--|--|--|--|")
    for r in rows:
        def cell(groups):
            return ", ".join(f"{g} {v['before']:.3f} → {v['after']:.3f}" for g, v in groups.items()
                             if g != "all" and v["before"] is not None and v["after"] is not None)
        def off(o):
            return "–" if not o or o.get("growth") is None else f"{o['growth']:+.3f}, {o['interval_95'][0]:+.3f}"
        print(f"| {r['rig']} | {r['seed']} | {r['setting']} | {r['held_out']['frames']} / {r['held_out']['t0_images']}"
              f" | {cell(r['validation_groups'])} | {off(r['validation_offset'])} | {r['validation']} | "
              f"{cell(r['truth_groups'])} | {off(r['truth_offset'])} | {r['truth']} | {r['truth_pck@0.1']} |")
    agree = [r["validation"] == r["truth"] for r in rows]
    agree01 = [r["validation"] == r["truth_pck@0.1"] for r in rows]
    missed = [r for r in rows if r["validation"] in ("better", "same", "too few") and r["truth_worst_difference"]
              is not None and r["truth_worst_difference"] < -0.02]
    called_better_truth_worse = [r for r in rows if r["validation"] == "better" and r["truth_worst_difference"]
                                 is not None and r["truth_worst_difference"] < -0.02]
    print(f"\nagreement with the truth at {metric}: {sum(agree)} of {len(rows)} rounds ({100 * np.mean(agree):.0f} %); "
          f"with the truth at PCK@0.1: {sum(agree01)} ({100 * np.mean(agree01):.0f} %)")
    print(f"called better while the truth finds a class worse by more than 0.02: {len(called_better_truth_worse)}")
    print(f"not called worse while the truth finds a class worse by more than 0.02: {len(missed)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
