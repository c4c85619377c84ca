"""Shadow-mode measurement of multiview bootstrapping on synthetic dome captures.

T0 holds only easy views (palm or back within ±45° of the camera, from the synthetic singles). d0 is MediaPipe's
landmark network (`--d0 mediapipe`), a checkpoint, or (no `--d0`) a CPM trained on T0. Each round detects every view
of a bootstrap capture, triangulates per finger, filters, keeps the N best frames, reviews them (`review --auto`: the
filters alone; `--review simulated`: a stand-in for the person at the UI), reprojects them into every view as labels
T_{i+1} and fine-tunes d_{i+1} from d_i on T0 ∪ T_{i+1}. A held-out capture (another seed and, with
`--heldout-look`, a look that never appears in training) measures PCK on hard and easy views after every round;
labels are compared with the renderer's ground truth. The ceiling chain (`--ceiling`, default on) fine-tunes the
same way from the same models with the renderer's true joints on the same accepted frames.

    .venv/bin/python bench/bootstrap.py --d0 mediapipe --resolution 320x240 --heldout-look lab-noisy \
        --work runs/bench-mp                                      # docs/benchmarks.md (24–40 min on 2 cores, by load)
    .venv/bin/python bench/bootstrap.py --resolution 320x240 --singles 6000 --d0-epochs 40 \
        --work runs/bench-boot6000                                        # the CPM from scratch (about 26 min)
    .venv/bin/python bench/bootstrap.py --frames 40 --views 10 --rounds 1 --quick   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.loop.detectors import resolve_model  # noqa: E402
from app.loop.finish import (  # noqa: E402
    BLEND_DEFAULTS,
    build_labels,
    default_train_config,
    finish_round,
    samples_from_labels,
)
from app.loop.review import auto_review, simulated_review  # noqa: E402
from app.loop.shadow import evaluate_on_captures, shadow_report  # noqa: E402
from app.loop.start import start_round  # noqa: E402
from app.models import MEDIAPIPE  # noqa: E402
from bench.bootstrap_ceiling import truth_samples  # noqa: E402
from core.detector.blend import blend_checkpoints  # noqa: E402
from core.synth.capture import write_capture, write_singles  # noqa: E402
from core.synth.looks import DEFAULT, training_looks  # noqa: E402
from core.training import TrainConfig, load_singles, train  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.singles import import_singles  # noqa: E402
from db.store import Store  # noqa: E402


def easy_singles(src: Path, dst: Path, limit_deg: float = 45.0) -> int:
    """A T0 singles folder beside `src` with its palm- and back-facing singles (|elevation| >= limit): their labels,
    and their images linked in (a singles folder holds its own images)."""
    doc = json.loads((src / "labels.json").read_text())
    items = [it for it in doc["items"] if abs(float(it["elevation_deg"])) >= limit_deg]
    for it in items:
        target = dst / it["image"]
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(src / it["image"], target)
            except OSError:  # another file system: copy
                shutil.copyfile(src / it["image"], target)
    (dst / "labels.json").write_text(json.dumps({**doc, "items": items}))
    return len(items)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def fmt(x, pct=False) -> str:
    if x is None:
        return "–"
    return f"{x * 100:.1f}" if pct else f"{x:.2f}"


def sci(x) -> str:
    return "–" if x is None else f"{x:.2e}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/bench-bootstrap")
    ap.add_argument("--rig", default="dome31")
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--resolution", default="480x360",
                    help="WIDTHxHEIGHT of the views (focal length scales with the width: hands ≈ 147 px across at "
                         "480x360, ≈ 98 px at 320x240 — about their size in Panoptic's 1080p views)")
    ap.add_argument("--heldout-frames", type=int, default=40)
    ap.add_argument("--singles", type=int, default=2500)
    ap.add_argument("--d0", default=None, help="d0: a checkpoint or pretrained name (mediapipe, mediapipe-lite) "
                                               "instead of a CPM trained on easy T0")
    ap.add_argument("--heldout-look", default=None,
                    help="render the held-out capture in this look and train on every other look (core.synth.looks)")
    ap.add_argument("--heldout", default=None, metavar="DIR",
                    help="also evaluate on this capture (any renderer, Panoptic layout with 2D ground truth)")
    ap.add_argument("--mesh-test", action="store_true",
                    help="also evaluate on a capture of the second renderer (core/meshrender: 12 views × 20 frames, "
                         "seed 9, rendered into the work folder): a foreign test that training never sees")
    ap.add_argument("--no-ceiling", action="store_true", help="skip the true-label ceiling chain")
    ap.add_argument("--d0-epochs", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--blend", type=float, default=None,
                    help="d_{i+1} = (1 - A) d0 + A (d_i fine-tuned), for the bootstrapped and the ceiling chain alike "
                         "(default: the pipeline's, 0.5 for MediaPipe's networks; 1: no blend)")
    ap.add_argument("--window", type=int, default=5)
    ap.add_argument("--n-best", type=int, default=30)
    ap.add_argument("--sigma", type=float, default=4.0, help="RANSAC inlier threshold in px (paper: 4)")
    ap.add_argument("--min-avg-inliers", type=float, default=5.0, help="frame filter (paper: 5)")
    ap.add_argument("--max-avg-reproj", type=float, default=None,
                    help="frame filter in px (paper: 5 px with σ = 4 px; default 1.25 σ)")
    ap.add_argument("--min-label-inliers", type=int, default=3,
                    help="labels only for joints with at least this many inlier views (default 3: every joint)")
    ap.add_argument("--review", choices=("auto", "simulated"), default="auto",
                    help="auto: the filters alone (`review --auto`); simulated: a stand-in for the person at the UI "
                         "who rejects fingers drawn more than --reviewer-px off (judged against the truth)")
    ap.add_argument("--reviewer-px", type=float, default=6.0)
    ap.add_argument("--quick", action="store_true", help="tiny settings for a smoke run")
    args = ap.parse_args()
    if args.quick:
        args.singles, args.d0_epochs, args.epochs, args.heldout_frames = 300, 1, 1, 10
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.time()

    log("rendering captures and singles (reused when present)")
    w, h = (int(v) for v in args.resolution.lower().split("x"))
    train_look = list(training_looks(args.heldout_look)) if args.heldout_look else DEFAULT
    test_look = args.heldout_look or DEFAULT
    cap, held = work / "bootstrap_cap", work / "heldout_cap"
    for folder, frames, seed, look in ((cap, args.frames, 11, train_look), (held, args.heldout_frames, 12, test_look)):
        if not (folder / "meta.json").exists():
            write_capture(folder, rig=args.rig, frames=frames, seed=seed, views=args.views, width=w, height=h,
                          look=look)
    singles = work / "singles"
    if not (singles / "labels.json").exists():
        write_singles(singles, count=args.singles, seed=13, look=train_look)
    n_easy = easy_singles(singles, work / "t0_easy")
    log(f"T0: {n_easy} easy singles of {args.singles}; training looks {train_look}, held-out look {test_look}")

    pretrained = args.d0 in MEDIAPIPE
    d0 = args.d0 if pretrained else (Path(args.d0) if args.d0 else work / "d0.pt")
    if not pretrained and not d0.exists():
        log(f"training d0 on easy T0 ({args.d0_epochs} epochs)")
        train(load_singles(work / "t0_easy"), d0, TrainConfig(epochs=args.d0_epochs, seed=0))

    db = work / f"bench_sigma{args.sigma:g}.db"
    for f in work.glob(db.name + "*"):
        f.unlink()
    store = Store(db)
    cid = import_panoptic(store, cap).capture_id
    hid = import_panoptic(store, held).capture_id
    if args.mesh_test and not args.heldout:
        from core.meshrender.capture import write_mesh_capture

        args.heldout = str(work / "mesh_test")
        if not (Path(args.heldout) / "gt" / "hands2d.npz").exists():
            write_mesh_capture(args.heldout, views=12, frames=20, seed=9, width=w, height=h, force=True)
    extra = [import_panoptic(store, Path(args.heldout)).capture_id] if args.heldout else []
    if extra and not store.get_gt_hands2d(extra[0])["has"].any():
        raise SystemExit(f"--heldout {args.heldout}: no 2D ground truth to evaluate on (gt/hands2d.npz, "
                         "docs/conventions.md)")
    import_singles(store, work / "t0_easy")
    model = resolve_model(store, str(d0))
    params = {"window": args.window, "n_best": args.n_best, "sigma": args.sigma,
              "min_avg_inliers": args.min_avg_inliers, "min_label_inliers": args.min_label_inliers,
              "max_avg_reproj_px": args.max_avg_reproj if args.max_avg_reproj is not None else 1.25 * args.sigma}

    def evaluate(m) -> dict:
        out = {"held": evaluate_on_captures(store, m, [hid])}
        if extra:
            out["external"] = evaluate_on_captures(store, m, extra)
        return out

    rows = [{"round": "d0", "eval": evaluate(model)}]
    ceiling = model
    cfg = default_train_config(args.epochs, arch=model.architecture)
    blend = BLEND_DEFAULTS.get(model.architecture or "") if args.blend is None else args.blend
    blend = None if blend == 1 else blend
    d0_path = model.path
    base = samples_from_labels(store.training_labels(rounds=[], manual=True))  # T0
    for k in range(args.rounds):
        log(f"round {k}: detect, triangulate, rank")
        rnd = start_round(store, model=model.id if k == 0 else None, capture_ids=[cid], params=params)
        if args.review == "auto":
            auto_review(store, rnd.index)
        else:
            log(f"simulated review: {simulated_review(store, rnd.index, max_finger_px=args.reviewer_px)}")
        n_lab = build_labels(store, rnd.index)
        rep = shadow_report(store, rnd.index, sigma=args.sigma)
        log(f"round {k}: {n_lab} labels; training d{k + 1}")
        # every round's d_{i+1} is measured, whatever the validation says of it (recorded in the row)
        rnd = finish_round(store, rnd.index, epochs=args.epochs, out_dir=work, blend=blend, accept_worse=True)
        after = store.get_model(rnd.model_out_id)
        accepted = len(store.standing_verdicts(rnd.index, decisions=["accept"]))
        row = {"round": f"d{k + 1}", "eval": evaluate(after), "report": rep, "accepted": accepted,
               "counts": rnd.counts, "validation": (rnd.metrics or {}).get("validation", {}).get("verdict")}
        if not args.no_ceiling:  # the same fine-tuning from the ceiling chain's model, with true joints
            truth = truth_samples(store, cid, rnd.index, "accepted")
            out = work / f"ceiling-d{k + 1}.pt"
            log(f"ceiling c{k + 1}: {len(truth)} true-labelled views of the accepted frames + T0")
            tuned = out if blend is None else work / f"ceiling-d{k + 1}-tuned.pt"
            train(base + truth, tuned, cfg, init=ceiling.path, overwrite=True)
            if blend is not None:  # anchored to d0, as the bootstrapped chain
                blend_checkpoints(d0_path, tuned, blend, out)
            ceiling = resolve_model(store, str(out))
            row["ceiling"] = evaluate(ceiling)
        rows.append(row)
        model = after

    print(f"\nshadow-mode bootstrapping: d0 {d0}, {args.rig}{'' if not args.views else f' V={args.views}'}, "
          f"{args.frames} frames (held-out {args.heldout_frames}, look {test_look}), T0 = {n_easy} easy singles, "
          f"W = {args.window}, N = {args.n_best}, σ = {args.sigma:g} px, min average inliers "
          f"{args.min_avg_inliers:g}, review {args.review}"
          f"{f' ({args.reviewer_px:g} px)' if args.review == 'simulated' else ''}, {args.epochs} epochs a round, "
          f"blend {blend if blend is not None else 'none'}, "
          f"{time.time() - t_start:.0f} s in all\n")
    print_table(rows, "held")
    if extra:
        print(f"\nexternal capture {args.heldout}:\n")
        print_table(rows, "external")
    (work / f"result_sigma{args.sigma:g}.json").write_text(json.dumps(rows, indent=1, default=float))
    store.close()


def print_table(rows: list[dict], which: str) -> None:
    print("| model | hard PCK@0.1 | hard PCK@0.2 | hard median px | easy PCK@0.1 | easy PCK@0.2 | easy median px | "
          "ceiling hard PCK@0.1 | accepted frames | labels | label median px | labels > 0.2 hand | labels > σ |")
    print("|--|--|--|--|--|--|--|--|--|--|--|--|--|")
    for r in rows:
        e, rep = r["eval"][which], r.get("report", {})
        c = r.get("ceiling", {}).get(which, {}).get("hard", {}).get("pck@0.1")
        print(f"| {r['round']} | {fmt(e['hard']['pck@0.1'])} | {fmt(e['hard']['pck@0.2'])} | "
              f"{fmt(e['hard']['median_px_error'])} | {fmt(e['easy']['pck@0.1'])} | {fmt(e['easy']['pck@0.2'])} | "
              f"{fmt(e['easy']['median_px_error'])} | {fmt(c)} | {r.get('accepted', '–')} | "
              f"{rep.get('labels', '–')} | {fmt(rep.get('label_median_px'))} | "
              f"{fmt(rep.get('label_share_over_0.2_hand'), pct=True)} % | "
              f"{fmt(rep.get('label_share_over_sigma'), pct=True)} % |")
    d0, last = rows[0]["eval"][which], rows[-1]["eval"][which]
    gain = last["hard"]["pck@0.1"] - d0["hard"]["pck@0.1"]
    easy = last["easy"]["pck@0.1"] - d0["easy"]["pck@0.1"]
    line = f"\nhard-view PCK@0.1: {gain * 100:+.1f} points (target +10); easy views {easy * 100:+.1f} (target ≥ -1)"
    c = rows[-1].get("ceiling", {}).get(which)
    if c:
        cg = c["hard"]["pck@0.1"] - d0["hard"]["pck@0.1"]
        line += f"; ceiling {cg * 100:+.1f} points, bootstrapping gets {gain / cg * 100 if cg else float('nan'):.0f} %"
        line += " of it (target 60 %)"
    worst = max((r.get("report", {}).get("label_share_over_0.2_hand") or 0) for r in rows)
    print(line + f"; labels > 0.2 hand size: at most {worst * 100:.1f} % a round (target ≤ 2 %)")


if __name__ == "__main__":
    main()
