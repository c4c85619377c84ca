"""Does the variety of the training data raise the hard-view ceiling? K training captures instead of one.

`bench/bootstrap_factors.py` found that one round's hard-view (side view) gain on the foreign test (core/meshrender
captures `mesh_test` + `mesh_big`, pooled) is +0.073 PCK@0.1 with the bootstrapped labels of the 30 accepted frames
of ONE training capture, and +0.069 with the renderer's true joints on the same views (the ceiling of that data).
The hypothesis tested here: 30 frames of one capture are too alike. The number of labelled views is kept (about
30 accepted frames × 31 views, 15 % of the frames held out as `round finish` holds them out) but the frames come
from K captures of the same renderer (core.synth.capture.write_capture, other seeds; rig, resolution, frames,
looks and every other setting read from the bench capture's stored metadata, `--bench`/bootstrap_cap/meta.json).

Store A holds the K captures and T0 (the bench's easy singles, the same 718 images in the same order, so the same
T0 images are held out). Round 0 runs from d0 (`resolve_model(store, 'mediapipe')`) with the bench round's stored
parameters, except the window W and N per capture, chosen so that every capture gives N/K frames, the best passing
frame of each of its windows (W = frames / (N/K): 15 for 150 frames, K = 3, N = 30); `review --auto`
(app.loop.review.auto_review); labels built as `round finish` builds them (app.loop.finish.build_labels). Store B
is a copy of A after detection whose round 0 is re-queued with the bench round's own W and N (5, 30) per capture:
K × 30 accepted frames, 3× the data. Rows (each d1 fine-tuned from d0 on T0 ∪ T1 less the held-out frames and T0
images, as bootstrap_factors.py's default row: 3 epochs, blend A = 0.5 with d0; its train_variant / label_context
/ evaluate / pooled / frame_bootstrap are imported, not copied):

- `k-boot`: bootstrapped labels of store A (a real round over K captures);
- `k-truth`: the renderer's true joints on the very same label views and joints (the ceiling of that data);
- `kx3-truth`: true joints on store B's label views (K captures × 30 frames);
- optional: `kx3-boot` (store B's bootstrapped labels), `k-boot-seed1` / `k-truth-seed1` (training seed 1: noise).

Each model is evaluated as bootstrap_factors.py evaluates (test boxes, 4-rotation search + refine) on `mesh_test`
and `mesh_big` from a copy of its store (`--factors`/store.db, so the test views are identical), pooled; d0's and
the single-capture rows' evaluations are read from its cache (`--factors`/evals), and d0 is re-evaluated on
`mesh_test` as a check that the cache matches. Intervals: 90 %, paired bootstrap over test frames, against d0 and
against the single-capture default row (`boot A=0.5`) and, for the new rows, against the single-capture ceiling
(`truth A=0.5`).

Everything goes to `--work` (captures, stores, checkpoints, evaluations, log.txt, table.md, results.json) and is
reused on a rerun; `--factors` and `--bench` are only read.

    .venv/bin/python bench/bootstrap_diversity.py --work runs/diversity        # ≈ 30-40 min on 2 shared cores
    .venv/bin/python bench/bootstrap_diversity.py --work runs/diversity --rows k-boot k-truth kx3-truth kx3-boot
    .venv/bin/python bench/bootstrap_diversity.py --help
"""

from __future__ import annotations

import argparse
import json
import shlex
import sqlite3
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.loop.detectors import resolve_model  # noqa: E402
from app.loop.finish import build_labels, samples_from_labels  # noqa: E402
from app.loop.review import auto_review  # noqa: E402
from app.loop.shadow import gt_samples  # noqa: E402
from app.loop.start import start_round  # noqa: E402
from app.loop.validate import FRAME_SHARE, held_out_labels  # noqa: E402
from bench.bootstrap import easy_singles  # noqa: E402
from bench.bootstrap_factors import (  # noqa: E402
    DEFAULT_ROW,
    blended,
    evaluate,
    frame_bootstrap,
    label_context,
    label_stats,
    pooled,
    train_variant,
)
from core.synth.capture import write_capture  # noqa: E402
from db.panoptic import import_panoptic  # noqa: E402
from db.singles import import_singles  # noqa: E402
from db.store import Store  # noqa: E402

TESTS = ("mesh_test", "mesh_big")  # pooled in this order, as bootstrap_factors.py pools them
# row -> (store: "a" = K × N/K frames, "b" = K × 30 frames; bootstrap_factors variant; what it is)
ROWS = {
    "k-boot": ("a", "boot", "bootstrapped labels, K captures (a real round)"),
    "k-truth": ("a", "truth", "true joints on the same label views and joints (ceiling of that data)"),
    "kx3-truth": ("b", "truth", "true joints, K captures × 30 accepted frames (3× the data)"),
    "kx3-boot": ("b", "boot", "bootstrapped labels, K captures × 30 accepted frames (3× the data)"),
    "k-boot-seed1": ("a", "boot-seed1", "k-boot with training seed 1 (training noise)"),
    "k-truth-seed1": ("a", "truth-seed1", "k-truth with training seed 1 (training noise)"),
}
# the single-capture rows of bootstrap_factors.py, read from its cache
CACHED = {
    "d0": "d0 (MediaPipe)",
    DEFAULT_ROW: "1 capture, bootstrapped (the default row)",
    "truth A=0.5": "1 capture, true joints (its ceiling)",
    "truth+S A=0.5": "1 capture, true joints + S (the round's other passing frames: ≈ 6× the views)",
}
CEILING_ROW = "truth A=0.5"  # the single capture's true-label ceiling: what variety is measured against
LOG: list[Path] = []


def log(msg: str) -> None:
    line = f"[{time.strftime('%H:%M:%S')}] {msg}"
    print(line, file=sys.stderr, flush=True)
    for f in LOG:
        with f.open("a") as fh:
            fh.write(line + "\n")


def copy_db(src: Path, dst: Path) -> None:
    """A consistent copy of a SQLite store (the source is only read)."""
    with sqlite3.connect(f"file:{src}?mode=ro", uri=True) as a, sqlite3.connect(dst) as b:
        a.backup(b)


def round_summary(store: Store) -> dict:
    rnd = store.get_round(0)
    acc = store.standing_verdicts(rnd.index, decisions=["accept"])
    tris = store.get_triangulations(rnd.index, ids=[v.triangulation_id for v in acc if v.triangulation_id])
    per = {int(c): int((tris.capture_ids == c).sum()) for c in np.unique(tris.capture_ids)}
    return {"params": {k: rnd.params.get(k) for k in ("window", "n_best")}, "accepted": len(acc),
            "accepted_per_capture": per, "counts": {k: (rnd.counts or {}).get(k) for k in
                                                    ("frames", "triangulated", "passed", "candidates")}}


def prepare(args, work: Path, factors_store: Store) -> tuple[Path, Path, dict]:
    """Render the K captures, run round 0 over them in store A (W, N per capture), copy A to B and re-queue its
    round 0 with the bench round's W and N; auto review and labels in both. Reused when done."""
    done = work / "prepare.json"
    a_db, b_db = work / f"k{args.captures}.db", work / f"k{args.captures}x30.db"
    if done.exists() and a_db.exists() and b_db.exists():
        info = json.loads(done.read_text())
        if info.get("seeds") == args.seeds[:args.captures]:
            return a_db, b_db, info
    for f in (a_db, b_db):
        f.unlink(missing_ok=True)
    meta = json.loads((Path(args.bench) / "bootstrap_cap" / "meta.json").read_text())
    p = meta["params"]
    bench_params = dict(factors_store.get_round(0).params)
    hands = bench_params.pop("hands", ["right"])
    per = args.n_total // args.captures
    window = args.window or max(1, p["frames"] // per)
    info: dict = {"seeds": args.seeds[:args.captures], "capture_params": p, "bench_seed": meta["seed"],
                  "round_a": {"window": window, "n_best_per_capture": per},
                  "round_b": {"window": bench_params["window"], "n_best_per_capture": bench_params["n_best"]},
                  "seconds": {}}
    t0 = time.time()
    folders = []
    for seed in args.seeds[:args.captures]:
        folder = work / "caps" / f"synth_{p['rig']}_{seed}"
        if not (folder / "gt" / "hands2d.npz").exists():
            log(f"rendering {folder} ({p['frames']} frames, seed {seed}, {p['width']}x{p['height']}, "
                f"looks {p.get('look')})")
            write_capture(folder, rig=p["rig"], frames=p["frames"], seed=seed, width=p["width"], height=p["height"],
                          focal=p["focal"], views=p["views"], distortion=p["distortion"], occluders=p["occluders"],
                          hands=p["hands"], distance=p["distance"], motion_radius=p["motion_radius"],
                          look=p.get("look"), force=True, workers=2)
        folders.append(folder)
    info["seconds"]["render"] = time.time() - t0
    log(f"captures ready in {info['seconds']['render']:.0f} s")

    t0 = time.time()
    store = Store(a_db)
    cids = [int(import_panoptic(store, f).capture_id) for f in folders]
    t0_dir = work / "t0_easy"
    n_t0 = easy_singles(Path(args.bench) / "singles", t0_dir)  # hard links to the bench's singles
    import_singles(store, t0_dir)
    d0 = resolve_model(store, "mediapipe")
    info["d0"] = d0.path
    log(f"store A: captures {cids}, T0 {n_t0} easy singles, d0 {d0.path}; round 0 W {window}, N {per} a capture")
    start_round(store, model=d0.id, capture_ids=cids, params={**bench_params, "window": window, "n_best": per},
                hands=hands)
    info["seconds"]["round_start_a"] = time.time() - t0
    store.close()
    copy_db(a_db, b_db)
    t0 = time.time()
    store_b = Store(b_db)
    start_round(store_b, round_index=0, params={**bench_params}, hands=hands)  # detections reused, queue remade
    info["seconds"]["round_start_b"] = time.time() - t0
    for name, db in (("a", a_db), ("b", b_db)):
        store = store_b if name == "b" else Store(db)
        rev = auto_review(store, 0)
        n = build_labels(store, 0)
        info[f"round_{name}"].update(review=rev, labels=n, **round_summary(store))
        log(f"store {name.upper()}: review {rev}, {n} labels, {info[f'round_{name}']}")
        store.close()
    done.write_text(json.dumps(info, indent=1, default=float))
    return a_db, b_db, info


def training_set(db: Path, sigma: float):
    """T0 ∪ T1 of round 0 less the held-out frames and T0 images, as `round finish` (and bootstrap_factors.py)
    builds it, with bootstrap_factors.label_context's per-label truth."""
    store = Store(db)
    labels = store.training_labels(rounds=[0], manual=True)
    held = held_out_labels(labels, seed=0, frame_share=FRAME_SHARE)
    held_ids = {int(i) for i in labels.label_ids[held]}
    base = [s for s in samples_from_labels(labels) if s.meta["label_id"] not in held_ids]
    ctx = label_context(store, labels, 0)
    stats = label_stats(base, ctx, sigma)
    boot = np.array([s == "bootstrap" for s in labels.sources])
    stats["held_out_frames"] = int(len(np.unique(labels.triangulation_ids[held & boot])))
    stats["train_frames"] = int(len(np.unique(labels.triangulation_ids[~held & boot])))
    store.close()
    return base, ctx, stats


def cached_eval(path: str, samples, f: Path, times: dict, key: str) -> dict:
    if f.exists() and f.stat().st_mtime >= Path(path).stat().st_mtime:
        return json.loads(f.read_text())
    t0 = time.time()
    r = evaluate(path, samples)
    f.write_text(json.dumps(r, default=float))
    times[key] = times.get(key, 0.0) + time.time() - t0
    log(f"{key}: hard {r['hard']['pck@0.1']:.3f} easy {r['easy']['pck@0.1']:.3f} in {time.time() - t0:.0f} s")
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[1:]))
    ap.add_argument("--work", default="runs/diversity", help="everything this bench writes (reused on a rerun)")
    ap.add_argument("--factors", default="runs/factors",
                    help="bootstrap_factors.py's --out: its store (mesh_test, mesh_big, round 0's parameters) and "
                         "cached evaluations of d0 and the single-capture rows (only read)")
    ap.add_argument("--bench", default="runs/bench-mesh",
                    help="the bench/bootstrap.py run: bootstrap_cap/meta.json (capture settings), singles (T0)")
    ap.add_argument("--captures", type=int, default=3, help="K training captures")
    ap.add_argument("--seeds", type=int, nargs="+", default=[31, 32, 33, 34, 35, 36],
                    help="their seeds (the first K); the bench used 11 (training), 12 (held-out), 13 (singles)")
    ap.add_argument("--n-total", type=int, default=30, help="accepted frames over the K captures (the bench's 30)")
    ap.add_argument("--window", type=int, default=None, help="store A's window W (default frames / (N/K))")
    ap.add_argument("--rows", nargs="+", default=["k-boot", "k-truth", "kx3-truth"], choices=list(ROWS),
                    help="rows to train (in this order)")
    ap.add_argument("--epochs", type=int, default=3, help="fine-tuning epochs (bootstrap_factors.py's default)")
    ap.add_argument("--blend", type=float, default=0.5, help="A: d = (1 − A) · d0 + A · tuned (the default row's)")
    ap.add_argument("--sigma", type=float, default=4.0)
    args = ap.parse_args()
    t_start = time.time()
    work, factors = Path(args.work), Path(args.factors)
    work.mkdir(parents=True, exist_ok=True)
    LOG.append(work / "log.txt")
    command = ".venv/bin/python " + " ".join(shlex.quote(a) for a in ["bench/bootstrap_diversity.py", *sys.argv[1:]])
    log(f"start: {command}")

    eval_db = work / "eval_store.db"  # a copy of bootstrap_factors.py's store: the same test views
    if not eval_db.exists():
        copy_db(factors / "store.db", eval_db)
    estore = Store(eval_db)
    caps = {Path(c.root).name: int(c.id) for c in estore.captures()}
    test_samples = {k: gt_samples(estore, caps[k]) for k in TESTS}
    log("test views: " + ", ".join(f"{k} {len(v)}" for k, v in test_samples.items()))
    a_db, b_db, info = prepare(args, work, estore)
    d0_path = info["d0"]

    times_f = work / "times.json"
    times: dict = json.loads(times_f.read_text()) if times_f.exists() else {}
    results: dict[str, dict] = {}
    for row in CACHED:
        results[row] = {t: json.loads((factors / "evals" / f"{row.replace(' ', '_')}__{t}__search.json").read_text())
                        for t in TESTS}
    check = evaluate(d0_path, test_samples["mesh_test"])  # the cache measures what this evaluation measures
    same = check["per_view"] == results["d0"]["mesh_test"]["per_view"]
    log(f"d0 on mesh_test now: hard {check['hard']['pck@0.1']:.3f} (cache "
        f"{results['d0']['mesh_test']['hard']['pck@0.1']:.3f}), per-view hits identical: {same}")

    sets, stats = {}, {}
    for row in args.rows:
        which, var, _ = ROWS[row]
        if which not in sets:
            sets[which] = training_set(a_db if which == "a" else b_db, args.sigma)
            stats[which] = sets[which][2]
            log(f"store {which.upper()} T0 ∪ T1: {len(sets[which][0])} samples; labels {json.dumps(stats[which])}")
        base, ctx, _ = sets[which]
        out_dir = work / f"models-{which}"
        out_dir.mkdir(exist_ok=True)
        t0 = time.time()
        tuned = train_variant(var, base, ctx, d0_path, out_dir, args.epochs, args.sigma)
        if time.time() - t0 > 5:
            times[f"{row}/train"] = time.time() - t0
        path = str(blended(tuned, d0_path, args.blend))
        train_info = json.loads(tuned.with_suffix(".json").read_text())
        results[row] = {}
        (work / "evals").mkdir(exist_ok=True)
        for t in TESTS:
            results[row][t] = cached_eval(path, test_samples[t], work / "evals" / f"{row}__{t}__search.json",
                                          times, f"{row}/eval")
        results[row]["train"] = train_info
        times_f.write_text(json.dumps(times, indent=1))

    for r in results.values():
        r["pooled"] = pooled([r[t] for t in TESTS])
    for row, r in results.items():
        for cls in ("hard", "easy"):
            e = r["pooled"][cls]
            e["vs_d0"] = frame_bootstrap(results["d0"]["pooled"], r["pooled"], cls=cls) if row != "d0" else None
            e["vs_default"] = frame_bootstrap(results[DEFAULT_ROW]["pooled"], r["pooled"], cls=cls) \
                if row != DEFAULT_ROW else None
            e["vs_ceiling"] = frame_bootstrap(results[CEILING_ROW]["pooled"], r["pooled"], cls=cls) \
                if row not in CACHED else None

    table = render_table(results, args, info, stats, times, command, time.time() - t_start)
    print(table)
    (work / "table.md").write_text(table)
    doc = {"command": command, "prepare": info, "label_stats": stats, "times": times,
           "rows": {row: {"pooled": {c: {k: v for k, v in r["pooled"][c].items()} for c in ("hard", "easy")},
                          **{t: {c: {k: v for k, v in r[t][c].items()} for c in ("hard", "easy")} for t in TESTS},
                          "train": r.get("train")} for row, r in results.items()},
           "d0_cache_check": {"mesh_test_hard_now": check["hard"]["pck@0.1"], "per_view_identical": same},
           "seconds": time.time() - t_start}
    (work / "results.json").write_text(json.dumps(doc, indent=1, default=float))
    log(f"done in {time.time() - t_start:.0f} s; table in {work / 'table.md'}")
    estore.close()


def render_table(results: dict, args, info: dict, stats: dict, times: dict, command: str, seconds: float) -> str:
    d0, base, ceil = (results[k]["pooled"] for k in ("d0", DEFAULT_ROW, CEILING_ROW))
    lines = [f"Reproduce: `{command}`", "",
             f"d1 fine-tuned from d0 ({args.epochs} epochs, blend A = {args.blend:g}, T0 ∪ T1 less the held-out "
             f"frames and T0 images, as bootstrap_factors.py's default row), measured on `mesh_test` + `mesh_big` "
             f"pooled ({d0['hard']['examples']} hard / {d0['easy']['examples']} easy views, 4-rotation search + "
             "refine); Δ with paired 90 % frame-bootstrap intervals; the first four rows are bootstrap_factors.py's "
             "cached evaluations. K = "
             f"{args.captures} captures, seeds {info['seeds']} ({info['capture_params']['rig']}, "
             f"{info['capture_params']['frames']} frames, {info['capture_params']['width']}x"
             f"{info['capture_params']['height']}, looks {info['capture_params'].get('look')}, as the bench's seed "
             f"{info['bench_seed']}). Store A: W {info['round_a']['window']}, "
             f"N {info['round_a']['n_best_per_capture']} "
             f"a capture, {info['round_a'].get('accepted')} accepted {info['round_a'].get('accepted_per_capture')}; "
             f"store B: W {info['round_b']['window']}, N {info['round_b']['n_best_per_capture']} a capture, "
             f"{info['round_b'].get('accepted')} accepted {info['round_b'].get('accepted_per_capture')}.", "",
             "| row | data | label views trained (hard) | hard PCK@0.1 | Δ hard vs d0 [90 % CI] | "
             "Δ vs 1-capture default [90 % CI] | Δ vs 1-capture ceiling [90 % CI] | easy PCK@0.1 | "
             "mesh_test hard | mesh_big hard | wall s (train + eval) |",
             "|--|--|--|--|--|--|--|--|--|--|--|"]
    single = {DEFAULT_ROW: "744 (518)", "truth A=0.5": "744 (518)", "d0": "–"}
    for row, r in results.items():
        h, z = r["pooled"]["hard"], r["pooled"]["easy"]
        what = CACHED.get(row) or ROWS[row][2]
        if row in CACHED:
            views = single.get(row)
            if views is None:
                f = Path(args.factors) / f"{row.split(' ')[0]}-tuned.json"  # the +S row: 744 + S views
                views = f"744 + {json.loads(f.read_text())['pseudo_samples']} S" if f.exists() else "–"
            wall = "cached"
        else:
            which = ROWS[row][0]
            tr = r.get("train") or {}
            n_lab = (tr.get("train_samples") or 0) - stats[which]["t0_samples"]
            views = f"{n_lab} ({stats[which]['hard']['views']}), {stats[which]['train_frames']} frames"
            wall = f"{times.get(f'{row}/train', tr.get('train_seconds', 0)):.0f} + {times.get(f'{row}/eval', 0):.0f}"
        dv = "–" if h["vs_d0"] is None else f"{h['pck@0.1'] - d0['hard']['pck@0.1']:+.3f} " \
            f"[{h['vs_d0'][0]:+.3f}, {h['vs_d0'][1]:+.3f}]"
        dd = "0" if h["vs_default"] is None else f"{h['pck@0.1'] - base['hard']['pck@0.1']:+.3f} " \
            f"[{h['vs_default'][0]:+.3f}, {h['vs_default'][1]:+.3f}]"
        dc = "–" if h.get("vs_ceiling") is None else f"{h['pck@0.1'] - ceil['hard']['pck@0.1']:+.3f} " \
            f"[{h['vs_ceiling'][0]:+.3f}, {h['vs_ceiling'][1]:+.3f}]"
        lines.append(f"| {row} | {what} | {views} | {h['pck@0.1']:.3f} | {dv} | {dd} | {dc} | {z['pck@0.1']:.3f} | "
                     f"{r['mesh_test']['hard']['pck@0.1']:.3f} | {r['mesh_big']['hard']['pck@0.1']:.3f} | {wall} |")
    prep = info.get("seconds", {})
    lines += ["", "Preparation: " + ", ".join(f"{k} {v:.0f} s" for k, v in prep.items())
              + f"; this invocation {seconds:.0f} s in all."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
