"""How often *can* a verdict on held-out data agree with the truth's? The ceiling of bench/validation_agreement.py.

    .venv/bin/python bench/validation_ceiling.py [--work runs/agree] [--draws 5] [--frames 6,10,15]
        [--rigs R] [--seeds S] [--settings S] [--truth-frames N] [--json out.json]

Reads the rounds that bench/validation_agreement.py left in `--work` (their stores: d0, d1, the truth capture H1
with both models' detections). For each round, a second held-out capture H2 (same rig and renderer, seed 2000 + the
round's seed) is rendered, imported and detected by d0 and d1 as a round does; `--truth-frames N` renders both H1
and H2 N frames long instead (seeds 3000 + s and 4000 + s), to see what longer held-out captures change. Every
verdict is core.validation's compare (by easy / side class, 95 % bootstrap interval over frames, margin, offset
check), set beside the truth's verdict on H1, the one bench/validation_agreement.py scores the round's validation
against:

- `truth on H2`: the renderer's joints of every view of another capture of H1's size: how well the truth's verdict
  reproduces from one capture to the next, however well labelled. A less powerful measurement can agree more often
  only by calling *same* more often.
- `truth, half of H1 vs the other half`: the same, on H1's frames split at random (each half half the size).
- `k frames of H2`: what the round's validation would say with k held-out frames that no training frame is near:
  references left-one-view-out from d0's detections in the other views (as `round finish` makes them), view classes
  from d0's triangulated hand, plus the round's held-out T0 images; and with the renderer's joints as the
  references instead (`perfect labels`: a person who labelled those views). `--draws` random draws of k frames.
- `the round's validation`: its verdict by the current rule, from its stored detections (6 held-out frames of the
  training capture and T0), against the truth on H1, on H2 and on both.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from app.loop.detect import detect_capture  # noqa: E402
from app.loop.validate import held_out_labels, t0_part, validate  # noqa: E402
from bench.validation_agreement import RIGS, truth_examples  # noqa: E402
from core.params import BootstrapParams  # noqa: E402
from core.synth.capture import write_capture  # noqa: E402
from core.triangulate import triangulate_round  # noqa: E402
from core.validation import HeldOut, compare, leave_one_view_out, view_geometry  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.store import ROUND_SOURCES, Store  # noqa: E402

FIELDS = ("before", "after", "reference", "norm", "group", "cluster")


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def subset(data: HeldOut, keep: np.ndarray) -> HeldOut:
    return HeldOut(*(getattr(data, k)[keep] for k in FIELDS))


def consensus_examples(store: Store, cid: int, d0, d1, params: BootstrapParams) -> HeldOut:
    """Every view of a capture with d0's leave-one-view-out consensus as the reference (the round's validation
    without a reviewer's visibility: joints count where they triangulate); clusters are frame rows."""
    for m in (d0, d1):
        detect_capture(store, m, cid, params)
    rig = store.rig(cid)
    b, a = (store.get_detections(cid, int(m.id)) for m in (d0, d1))
    ref = leave_one_view_out(b.keypoints, b.confidence, rig, params)  # (F, V, P, 2)
    tri = triangulate_round(b.keypoints.astype(np.float64), b.confidence.astype(np.float64), rig, params)
    easy, norm = view_geometry(rig, tri.points3d)
    return HeldOut.from_views(b.keypoints, a.keypoints, ref, easy, norm, np.arange(len(ref)))


def round_validation(store: Store, rnd, d0, d1) -> tuple[str, HeldOut]:
    """The round's validation verdict by the current rule (from its stored detections) and the T0 images it held
    out, detected by both models."""
    labels = store.training_labels(rounds=[rnd.index], manual=True)
    held = held_out_labels(labels, seed=rnd.index)
    boot = np.array([s in ROUND_SOURCES for s in labels.sources], bool)
    verdict = validate(store, rnd, d0, d1, labels, held, BootstrapParams.from_dict(rnd.params))["verdict"]
    return verdict, t0_part(labels, held & ~boot, d0, d1) if (held & ~boot).any() else HeldOut.concat([])


def truth_capture(work: Path, rig: str, seed: int, frames: int | None) -> Path:
    """A held-out capture of `rig`'s size (or `frames` long) rendered with `seed`."""
    spec = RIGS[rig]
    frames = int(frames or spec["frames"])
    out = work / (f"{rig}-held2-s{seed}" if frames == spec["frames"] else f"{rig}-held-f{frames}-s{seed}")
    if not (out / "gt" / "hands2d.npz").exists():
        write_capture(out, rig=spec["rig"], views=spec.get("views"), frames=frames, seed=seed, width=320,
                      height=240, force=True)
    return out


def round_name(folder: Path) -> tuple[str, int, str]:
    rig, rest = folder.name.split("-s", 1)
    return rig, int(rest.split("-")[0]), rest.split("-", 1)[1]


def one_round(work: Path, folder: Path, ks: list[int], draws: int, truth_frames: int | None) -> dict:
    rig, seed, setting = round_name(folder)
    h2_dir = truth_capture(work, rig, (4000 if truth_frames else 2000) + seed, truth_frames)
    store = Store.open(folder / "mvboot.db")
    try:
        rnd = store.get_round(0)
        val = rnd.metrics["validation"]
        d0, d1 = store.get_model(int(rnd.model_in_id)), store.get_model(val["model"])
        h1 = (import_panoptic(store, truth_capture(work, rig, 3000 + seed, truth_frames)).capture_id if truth_frames
              else next(c.id for c in store.captures() if f"{rig}-held-s" in c.root))
        h2 = import_panoptic(store, h2_dir).capture_id
        params = BootstrapParams()
        t1, t2 = truth_examples(store, h1, d0, d1), truth_examples(store, h2, d0, d1)
        c2 = consensus_examples(store, h2, d0, d1, params)
        validation, t0 = round_validation(store, rnd, d0, d1)
    finally:
        store.close()
    truth = compare(t1)["verdict"]
    at01 = compare(t1, metric="pck@0.1")["groups"]
    F1, F2 = int(t1.cluster.max()) + 1, int(t2.cluster.max()) + 1
    both = HeldOut.concat([t1, HeldOut(*(getattr(t2, k) for k in FIELDS[:-1]), t2.cluster + F1)])
    row = {"rig": rig, "seed": seed, "setting": setting, "truth": truth, "validation": validation,
           "truth_h2": compare(t2)["verdict"], "truth_h1_h2": compare(both)["verdict"], "half": [], "frames": {},
           "truth_worst_pck01": min(v["difference"] for g, v in at01.items() if g != "all")}
    for d in range(draws):
        rng = np.random.default_rng(d)
        half = np.isin(t1.cluster, rng.choice(F1, F1 // 2, replace=False))
        row["half"].append(compare(subset(t1, half))["verdict"] == compare(subset(t1, ~half))["verdict"])
        for k in ks:
            pick = rng.choice(F2, min(k, F2), replace=False)
            cons = HeldOut.concat([subset(c2, np.isin(c2.cluster, pick)), t0])
            perfect = HeldOut.concat([subset(t2, np.isin(t2.cluster, pick)), t0])
            got = row["frames"].setdefault(str(k), {"consensus": [], "perfect": []})
            got["consensus"].append(compare(cons)["verdict"] == truth)
            got["perfect"].append(compare(perfect)["verdict"] == truth)
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/agree")
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--frames", default="6,10,15")
    ap.add_argument("--rigs", default=None, help="only these rigs (comma-separated)")
    ap.add_argument("--seeds", default=None, help="only these seeds (comma-separated)")
    ap.add_argument("--settings", default=None, help="only these settings (comma-separated)")
    ap.add_argument("--truth-frames", type=int, default=None,
                    help="H1 and H2 rendered this long (seeds 3000 + s and 4000 + s) instead of the rig's length")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    work = Path(args.work).resolve()
    ks = [int(k) for k in args.frames.split(",")]
    folders = [f for f in sorted(p.parent for p in work.glob("*-s*-*/mvboot.db"))
               if (not args.rigs or round_name(f)[0] in args.rigs.split(","))
               and (not args.seeds or str(round_name(f)[1]) in args.seeds.split(","))
               and (not args.settings or round_name(f)[2] in args.settings.split(","))]
    if not folders:
        print(f"--work {work}: no rounds of bench/validation_agreement.py there", file=sys.stderr)
        return 2
    rows = []
    for folder in folders:
        log(folder.name)
        rows.append(one_round(work, folder, ks, args.draws, args.truth_frames))
    print("| rig | rounds | the round's validation | the round's validation against the truth on H2 · on H1 ∪ H2 | "
          "truth on H2 (another capture) | the guard's action (worse or not): the validation · the truth on H2 | "
          "truth, half vs half of H1 | "
          + " | ".join(f"{k} frames of H2: consensus / perfect labels" for k in ks) + " |")
    print("|--|--|--|--|--|--|--|" + "--|" * len(ks))
    for rig in [*dict.fromkeys(r["rig"] for r in rows), "all"]:
        rs = [r for r in rows if rig in ("all", r["rig"])]

        def pct(vals):
            return f"{100 * np.mean(vals):.0f} %"
        cells = [pct([r["validation"] == r["truth"] for r in rs]),
                 f"{pct([r['validation'] == r['truth_h2'] for r in rs])} · "
                 f"{pct([r['validation'] == r['truth_h1_h2'] for r in rs])}",
                 pct([r["truth_h2"] == r["truth"] for r in rs]),
                 " · ".join(pct([(r[k] == "worse") == (r["truth"] == "worse") for r in rs])
                            for k in ("validation", "truth_h2")),
                 pct([x for r in rs for x in r["half"]])]
        cells += [f"{pct([x for r in rs for x in r['frames'][str(k)]['consensus']])} / "
                  f"{pct([x for r in rs for x in r['frames'][str(k)]['perfect']])}" for k in ks]
        print(f"| {rig} | {len(rs)} | " + " | ".join(cells) + " |")
    print("\nagreement with the truth's verdict on H1 (better / same / worse; where not said otherwise), over rounds "
          "(and draws)")
    for key, what in (("validation", "the round's validation"), ("truth_h2", "the truth on H2")):
        n = sum(r[key] == "better" and r["truth_worst_pck01"] < -0.02 for r in rows)
        print(f"{what} calls better a round whose PCK@0.1 on H1 fell by more than 0.02 on a class: {n} of {len(rows)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
