"""Ceilings for shadow-mode bootstrapping: what d1 would score with perfect labels, and what full
supervision on every view buys the same network — the numbers that say whether a target is reachable at all.

Runs in the work folder of a finished `bench/bootstrap.py` run (its captures, singles, d0.pt and store):

    .venv/bin/python bench/bootstrap_ceiling.py --work runs/bench-boot6000 --truth accepted    # ≈ 3 min
    .venv/bin/python bench/bootstrap_ceiling.py --work runs/bench-boot6000 --truth every:3     # ≈ 5 min
    .venv/bin/python bench/bootstrap_ceiling.py --work runs/bench-boot6000 --full-epochs 15    # ≈ 16 min

`--truth accepted`: d1 fine-tuned from d0 exactly as `round finish` does (T0 ∪ labels, 4 epochs), but with the
renderer's true joints on the images of the frames round 0 accepted; `every:K` on every K-th frame of the capture.
`--full-epochs N`: the network trained from scratch on every view (easy and hard) of the bench's singles.
Each prints d0's and the new model's PCK on the held-out capture's hard / all views.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.loop.detectors import resolve_model  # noqa: E402
from app.loop.finish import default_train_config, samples_from_labels  # noqa: E402
from app.loop.shadow import evaluate_on_captures, gt_samples  # noqa: E402
from core.training import Sample, TrainConfig, load_singles, train  # noqa: E402
from db.store import Store  # noqa: E402


def truth_samples(store: Store, capture_id: int, round_index: int, which: str) -> list[Sample]:
    """True labels (as training samples, default boxes) on the accepted frames or every K-th frame."""
    samples = gt_samples(store, capture_id)
    if which == "accepted":
        rnd = store.get_round(round_index)
        frames = {int(v.frame_id) for v in store.standing_verdicts(rnd.index, decisions=["accept"])}
        grid = store.image_grid(capture_id)
        numbers = {int(n) for f, n in zip(grid.frame_ids, grid.frame_numbers, strict=True) if int(f) in frames}
        samples = [s for s in samples if s.meta["frame"] in numbers]
    elif which.startswith("every:"):
        k = int(which.split(":", 1)[1])
        samples = [s for s in samples if s.meta["frame"] % k == 0]
    else:
        raise SystemExit(f"--truth {which!r}: use accepted or every:K")
    # as bootstrap labels are used: the training box from the joints, not the evaluation's test box
    return [Sample(s.image, s.keypoints, s.weights, hand=s.hand) for s in samples]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", required=True, help="work folder of a finished bench/bootstrap.py run")
    ap.add_argument("--sigma", type=float, default=4.0, help="which of its stores (bench_sigma{σ}.db)")
    ap.add_argument("--truth", default=None, help="accepted | every:K")
    ap.add_argument("--epochs", type=int, default=4, help="fine-tuning epochs with --truth (round finish: 4)")
    ap.add_argument("--full-epochs", type=int, default=None)
    args = ap.parse_args()
    work = Path(args.work)
    db = work / f"bench_sigma{args.sigma:g}.db"
    if not db.exists() or not (work / "d0.pt").exists():
        raise SystemExit(f"{work}: no {db.name} or d0.pt — run bench/bootstrap.py --work {work} first")
    if (args.truth is None) == (args.full_epochs is None):
        raise SystemExit("give one of --truth or --full-epochs")
    store = Store(db)
    cid, hid = (int(c.id) for c in store.captures()[:2])  # bench order: bootstrap capture, held-out capture
    t0 = time.time()
    if args.truth:
        extra = truth_samples(store, cid, 0, args.truth)
        base = samples_from_labels(store.training_labels(rounds=[], manual=True))
        out = work / f"ceiling-truth-{args.truth.replace(':', '')}-e{args.epochs}.pt"
        what = f"truth labels on {args.truth} ({len(extra)} views) + T0 ({len(base)}), {args.epochs} epochs from d0"
        train(base + extra, out, default_train_config(args.epochs), init=work / "d0.pt", overwrite=True)
    else:
        singles = load_singles(work / "singles")
        out = work / f"ceiling-full-e{args.full_epochs}.pt"
        what = f"every view of {len(singles)} singles, {args.full_epochs} epochs from scratch"
        train(singles, out, TrainConfig(epochs=args.full_epochs, seed=0), overwrite=True)
    rows = {"d0": evaluate_on_captures(store, resolve_model(store, str(work / "d0.pt")), [hid]),
            "ceiling": evaluate_on_captures(store, resolve_model(store, str(out)), [hid])}
    print(f"\n{what}; trained in {time.time() - t0:.0f} s\n")
    print("| model | PCK@0.1 hard | PCK@0.2 hard | PCK@0.1 all | PCK@0.2 all |\n|--|--|--|--|--|")
    for name, e in rows.items():
        print(f"| {name} | {e['hard']['pck@0.1']:.3f} | {e['hard']['pck@0.2']:.3f} | {e['all']['pck@0.1']:.3f} | "
              f"{e['all']['pck@0.2']:.3f} |")
    (out.with_suffix(".json")).write_text(json.dumps({"what": what, **rows}, indent=1, default=float))
    store.close()


if __name__ == "__main__":
    main()
