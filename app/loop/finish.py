"""Step e: the round's labels T_{i+1} from accepted frames, training d_{i+1} on T0 ∪ T_{i+1} (fine-tuned from d_i),
blending with d0, and the round's end. A failure leaves the round in review with the error recorded and d_i still in
use; a rerun resumes training from its own per-epoch checkpoint."""

from __future__ import annotations

import glob
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.loop import models_home
from app.loop.common import PipelineError, bodies_on_grid, grid_rows, open_round
from app.loop.detect import detect_capture, with_lead_in
from app.loop.shadow import EVAL_VIEWS, eval_rows, stored_pck
from app.loop.validate import FRAME_SHARE, held_out_labels, validate
from core.detector.blend import blend_checkpoints
from core.detector.checkpoint import load_raw
from core.params import BootstrapParams
from core.progress import Progress
from core.relabel import relabel
from core.skeleton import FINGER_NAMES, hand_name
from core.training import ImageReadError, Sample, TrainConfig, image_problem, split_indices, train, train_config_for
from core.visibility import elbows_from_body
from db.store import RoundStatus, Store
from db.store.locks import LockHeld, store_lock

log = logging.getLogger("mvboot.loop")


def build_labels(store: Store, round_index: int | None = None, created_by: str = "bootstrap") -> int:
    """T_{i+1}: accepted 3D hands (as a reviewer corrected them, where they did: source 'corrected') reprojected
    into every view where triangulated, in the image and not occluded by the body; rejected fingers get weight 0.
    Each joint's visibility in each view comes from the hand itself (core.visibility: rays against its finger, palm
    and forearm capsules); hidden joints keep their weight and are stored as not visible. Stored with round_index
    i, the round that produced them (its triangulations and verdicts). Labels whose verdict no longer stands are
    superseded first (kept, flagged). Idempotent. Returns the number of labels (images) written."""
    rnd = open_round(store, round_index)
    accepted = store.standing_verdicts(rnd.index, decisions=["accept"])
    # A verdict changed since the labels were built (rejected, undone, re-judged): its labels leave training.
    stale = store.supersede_stale_bootstrap_labels(rnd.index, [v.verdict_id for v in accepted])
    if stale:
        log.info("round %d: %d labels superseded (their verdicts no longer stand)", rnd.index, stale)
    if not accepted:
        return 0
    tris = store.get_triangulations(rnd.index, ids=[v.triangulation_id for v in accepted if v.triangulation_id])
    by_id = {int(t): i for i, t in enumerate(tris.ids)}
    fixes = store.corrections([v.verdict_id for v in accepted if v.corrected])
    params = BootstrapParams.from_dict(rnd.params)
    total = 0
    for cid in np.unique(tris.capture_ids):
        rig = store.rig(int(cid))
        cap = store.get_capture(int(cid))
        grid = store.image_grid(int(cid))
        sel = [(v, by_id[v.triangulation_id]) for v in accepted
               if v.triangulation_id in by_id and tris.capture_ids[by_id[v.triangulation_id]] == cid]
        if not sel:
            continue
        sub = tris.rows([i for _, i in sel])  # in the order of `sel`
        rej = np.array([[name in (v.rejected_fingers or {}) for name in FINGER_NAMES] for v, _ in sel])
        X, inliers, clicked = corrected_geometry(sub, [fixes.get(v.verdict_id) for v, _ in sel])
        body = bodies_on_grid(store, int(cid), sub.frame_ids)
        kp, w, vis = relabel(rig, X, inliers, rej, params, clicked=clicked, torso=body if cap.has_torso else None,
                             elbows=elbows_from_body(body, sub.hands), unit_m=cap.unit_m)
        rows = grid_rows(grid, sub.frame_ids)
        img = grid.image_ids[rows]  # (n, V)
        use = (img >= 0) & grid.ok[rows] & (w.sum(axis=-1) > 0)
        fixed = np.array([v.verdict_id in fixes for v, _ in sel])
        for source, part in (("bootstrap", use & ~fixed[:, None]), ("corrected", use & fixed[:, None])):
            fi, vi = np.nonzero(part)
            if not len(fi):
                continue
            store.add_labels(img[fi, vi], kp[fi, vi], w[fi, vi], vis[fi, vi], source=source,
                             round_index=rnd.index, triangulation_ids=sub.ids[fi].tolist(),
                             verdict_ids=[sel[f][0].verdict_id for f in fi], created_by=created_by,
                             hands=sub.hands[fi].tolist())
            total += len(fi)
    return total


def corrected_geometry(tris, fixes: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The accepted hands' points (N, 21, 3) and inliers (N, V, 21), with a reviewer's corrected hand in place of the
    triangulation where `fixes[i]` (a StoredCorrection) is given, and how many views each joint was clicked in
    (N, 21)."""
    X, inliers = tris.tri.points3d.copy(), tris.tri.inliers.copy()
    clicked = np.zeros(X.shape[:2], np.int64)
    for i, fix in enumerate(fixes):
        if fix is not None:
            X[i], inliers[i], clicked[i] = fix.hand.points3d, fix.hand.inliers, fix.hand.click_views
    return X, inliers, clicked


def samples_from_labels(labels, occluded_weight: float = 1.0) -> list[Sample]:
    """core.training samples from the store's LabelArrays. The loss mask is the label's weight (0 = missing: not
    triangulated, rejected, outside the image, behind the body), × `occluded_weight` on labelled joints stored as
    not visible — 1 by default: the detector learns to place hidden joints too, as T0's singles teach it
    (core.training.load_singles). The visibility travels in `meta["visible"]`."""
    if not occluded_weight >= 0:
        raise ValueError(f"occluded_weight {occluded_weight}: must be a number >= 0")
    out = []
    for i in range(len(labels.label_ids)):
        kp = np.where(labels.weight[i][:, None] > 0, labels.keypoints[i], np.nan)
        if not np.isfinite(kp).any():
            continue
        vis = np.asarray(labels.visible[i], bool)
        w = np.where(vis, 1.0, float(occluded_weight)) * labels.weight[i]
        if not (w > 0).any():
            continue
        out.append(Sample(labels.paths[i], kp, w, hand=hand_name(labels.hands[i]),
                          meta={"label_id": int(labels.label_ids[i]), "source": labels.sources[i], "visible": vis}))
    return out


def default_train_config(epochs: int = 4, arch: str | None = None, **kw) -> TrainConfig:
    """Fine-tuning settings for d_{i+1} from a d_i of architecture `arch` (see `core.training.tasks`)."""
    return train_config_for(arch, epochs=epochs, **kw)


def finish_round(store: Store, round_index: int | None = None, *, epochs: int = 4, out_dir: str | Path | None = None,
                 models_dir: str | Path | None = None, config: TrainConfig | None = None,
                 progress: Progress | None = None, eval_capture_ids: Sequence[int] | None = None,
                 max_samples: int | None = None, blend: float | None | str = "auto",
                 eval_views: int | None = EVAL_VIEWS, accept_worse: bool = False,
                 holdout_share: float = FRAME_SHARE):
    """Step e: build T_{i+1} and train d_{i+1} on T0 ∪ T_{i+1}, fine-tuning from d_i. The round is finished only
    when training succeeded; a failure leaves it in review with the error recorded and d_i still in use.

    The checkpoint goes to `out_dir` when given, else to the store's models folder (`models_dir` sets it on first
    use: app.loop.models_home). `blend` α ∈ (0, 1]: d_{i+1} = (1 − α) · d0 + α · (d_i fine-tuned), anchored to the
    chain's first model d0 (core.detector.blend; the fine-tuned checkpoint is kept beside it as `…-tuned.pt`); None
    or 1: the fine-tuned network itself; "auto": the architecture's default (`BLEND_DEFAULTS`).

    Validation (app.loop.validate): `holdout_share` of the accepted frames (whole frames) and a share of T0 are
    held out of training, and d_i and d_{i+1} are measured on them by view class. Where d_{i+1} is worse beyond
    the bootstrap interval on any class, it is registered with its figures but the round's output stays d_i (the
    next round starts from it), and a warning says so; `accept_worse` takes d_{i+1} all the same.

    With `eval_capture_ids` (captures with ground truth), d_i and d_{i+1} are measured on `eval_views` of their views
    (whole frames not labelled for training, drawn with the round's index as seed; None: every such view), from the
    detections each model makes in a round: d_{i+1}'s are stored, so the next `round start` skips those views.

    One finish per round at a time (a lock row in the store; a second is refused). Training images that are missing
    or cannot be decoded are marked in the store, counted in the round's `counts` and left out."""
    _check_epochs(config.epochs if config is not None else epochs)
    rnd = open_round(store, round_index)
    if rnd.status == RoundStatus.FINISHED:
        return rnd
    if blend == "auto":
        blend = BLEND_DEFAULTS.get(store.get_model(int(rnd.model_in_id)).architecture or "")
    check_blend(blend)
    if isinstance(holdout_share, bool) or not isinstance(holdout_share, int | float) or not 0 <= holdout_share < 1:
        raise PipelineError(f"--holdout-share {holdout_share}: must be a number in [0, 1)")
    folder = Path(out_dir) if out_dir else models_home.models_dir(store, models_dir)
    # Before training, not after it: a folder that cannot take the checkpoint wastes the whole run.
    models_home.check_writable(folder.resolve(), "checkpoint folder" if out_dir else "the store's models folder")
    try:
        with store_lock(store, f"round_finish:{rnd.index}", f"`round finish` of round {rnd.index}"):
            return _finish_locked(store, rnd.index, epochs=epochs, out_dir=folder, config=config,
                                  progress=progress, eval_capture_ids=eval_capture_ids, max_samples=max_samples,
                                  blend=None if blend == 1 else blend, eval_views=eval_views,
                                  accept_worse=accept_worse, holdout_share=holdout_share)
    except LockHeld as exc:
        raise PipelineError(str(exc)) from None


# Fine-tuned pretrained networks are blended with d0 (measured in docs/bootstrap.md, "Blending"); a CPM
# trained from scratch on synthetic data has no robustness of its own to keep.
BLEND_DEFAULTS: dict[str, float] = {"mediapipe": 0.5, "mediapipe-lite": 0.5}


def chain_root(store: Store, model):
    """The first model of `model`'s lineage (parent links up to d0): what blends are anchored to, so the rounds'
    fine-tunes do not drift ever further from the pretrained weights."""
    seen = {model.id}
    while model.parent_id is not None and model.parent_id not in seen:
        parent = store.get_model(int(model.parent_id))
        if parent is None or not parent.path or parent.architecture != model.architecture:
            break
        seen.add(parent.id)
        model = parent
    return model


def check_blend(blend) -> None:
    if blend is not None and (isinstance(blend, bool) or not isinstance(blend, int | float)
                              or not 0.0 < float(blend) <= 1.0):
        raise PipelineError(f"--blend {blend}: must be a number in (0, 1] (1 = the fine-tuned network alone)")


def _check_epochs(epochs) -> None:
    if isinstance(epochs, bool) or not isinstance(epochs, int | np.integer) or epochs < 1:
        raise PipelineError(f"--epochs {epochs}: must be a whole number of at least 1")


def _finish_locked(store: Store, round_index: int, **kw):
    rnd = open_round(store, round_index)
    if rnd.status == RoundStatus.FINISHED:  # finished by another process while this one waited
        return rnd
    # Training from here on: verdicts are refused (the store checks the status inside their transaction) before the
    # labels are read, so no accept arrives that the labels would miss. Any failure puts the round back in review.
    store.update_round(rnd.index, status=RoundStatus.TRAINING)
    try:
        return _finish_training(store, rnd, **kw)
    except BaseException:
        if store.get_round(rnd.index).status == RoundStatus.TRAINING:
            store.update_round(rnd.index, status=RoundStatus.REVIEW)
        raise


def _finish_training(store: Store, rnd, *, epochs: int, out_dir: Path, config: TrainConfig | None,
                     progress: Progress | None, eval_capture_ids: Sequence[int] | None, max_samples: int | None,
                     blend: float | None, eval_views: int | None, accept_worse: bool, holdout_share: float):
    open_c = [c for c in store.candidates(rnd.index) if c.decision is None]
    n_labels = build_labels(store, rnd.index)
    model_in = store.get_model(int(rnd.model_in_id))
    labels = store.training_labels(rounds=[rnd.index], manual=True)  # T_{i+1}: the labels round i produced
    held = held_out_labels(labels, seed=rnd.index, frame_share=holdout_share)  # whole accepted frames, a share of T0
    held_ids = {int(i) for i in labels.label_ids[held]}
    samples = [smp for smp in samples_from_labels(labels) if smp.meta["label_id"] not in held_ids]
    samples, n_unreadable = _readable_samples(store, samples, labels)
    samples = _subsample(samples, max_samples, seed=rnd.index)
    if not samples:
        raise PipelineError(f"round {rnd.index}: no training labels (accept some frames, or import T0)")
    out = checkpoint_path(store, out_dir, rnd.index + 1)
    tuned = out if blend is None else out.with_name(f"{out.stem}-tuned.pt")  # what training writes and resumes
    anchor = chain_root(store, model_in)
    cfg = config or default_train_config(epochs, arch=model_in.architecture)
    store.update_round(rnd.index, status=RoundStatus.TRAINING, counts={
        "labels": n_labels, "train_samples": len(samples), "open_candidates": len(open_c),
        "unreadable_images": n_unreadable, "held_out_labels": len(held_ids)})
    resume = tuned.exists() and _resumable(tuned, cfg, len(samples))
    t0 = time.time()
    try:
        summary = train(samples, tuned, cfg, init=model_in.path, resume=resume, log=_train_progress(progress),
                        overwrite=not resume)
        if blend is not None:
            blend_checkpoints(anchor.path, tuned, blend, out)
    except Exception as exc:
        if isinstance(exc, ImageReadError):  # unreadable since the check: marked, so a rerun leaves it out
            _mark_unreadable(store, labels, exc.path, "missing" if exc.missing else "corrupt", str(exc))
        store.update_round(rnd.index, status=RoundStatus.REVIEW,
                           metrics={"train_error": f"{type(exc).__name__}: {exc}"})
        raise
    model_out = _register_output(store, rnd, model_in, out, tuned, anchor, blend, len(samples), summary)
    metrics: dict[str, Any] = {"train_seconds": round(time.time() - t0, 1)}
    t1 = time.time()
    params = BootstrapParams.from_dict(rnd.params)
    report = validate(store, rnd, model_in, model_out, labels, held, params, progress)
    metrics["validation_seconds"] = round(time.time() - t1, 1)
    rejected = report["verdict"] == "worse" and not accept_worse
    report.update(rejected=rejected, model=model_out.name, compared_with=model_in.name)
    store.update_model(model_out.id, metrics={"validation": report})
    metrics["validation"] = report
    model_next = model_out
    if rejected:  # d_i stays the model the next round starts from; d_{i+1} stays registered, with its figures
        metrics["rejected_model_id"] = model_out.id
        model_next = model_in
        log.warning("round %d: %s", rnd.index, validation_line(report))
    if eval_capture_ids:
        t1 = time.time()
        metrics.update(_before_after(store, rnd, model_in, model_out, labels.image_ids, eval_capture_ids, eval_views,
                                     progress))
        metrics["eval_seconds"] = round(time.time() - t1, 1)
    # Replaces the metrics (not merged): a train_error of an earlier failed try does not describe this round.
    earlier = {k: v for k, v in (store.get_round(rnd.index).metrics or {}).items() if k != "train_error"}
    return store.update_round(rnd.index, status=RoundStatus.FINISHED, model_out_id=model_next.id,
                              metrics={**earlier, **metrics}, merge=False)


def validation_line(report: dict) -> str:
    """One line for a round's validation: the verdict, each judged group's PCK before → after with its interval."""
    parts = []
    for g, v in report.get("groups", {}).items():
        if g == "all":
            continue
        b, a = v["before"].get(report["metric"]), v["after"].get(report["metric"])
        if b is None or a is None:
            continue
        lo, hi = v["interval_95"]
        parts.append(f"{g} {b:.3f} -> {a:.3f} ({v['before']['examples']} views, difference 95 % in "
                     f"[{lo:+.3f}, {hi:+.3f}]: {v['verdict']})")
    off = report.get("offset") or {}
    if off.get("growth") is not None:
        lo, hi = off["interval_95"]
        parts.append(f"systematic offset {off['before']:.3f} -> {off['after']:.3f} hand lengths (growth 95 % in "
                     f"[{lo:+.3f}, {hi:+.3f}]: {off['verdict']})")
    held = report.get("held_out", {})
    what = (f"{report.get('model')} against {report.get('compared_with')} on held-out labels "
            f"({held.get('frames', 0)} frames, {held.get('t0_images', 0)} T0 images), {report['metric']}: "
            + ("; ".join(parts) or "nothing to compare"))
    if report.get("rejected"):
        return (f"{report.get('model')} is WORSE than {report.get('compared_with')} and was not taken: the next "
                f"round starts from {report.get('compared_with')} (`round finish --accept-worse` takes it). " + what)
    return f"validation {report['verdict']}: " + what


def checkpoint_path(store: Store, folder: Path, model_index: int) -> Path:
    """`folder/<store>-<store id>-d<i>.pt` (the folder made on the way). Named after the store's file or database
    and its identity (`models_home.store_id`): a checkpoint of another store in a shared folder, even one of the
    same name, is never written over nor resumed as ours. A name that a model row of this store registers (its
    file, or the fine-tuned file beside it) is never reused: `.2`, `.3`, ... are tried in turn. The temporary
    files a kill left while this checkpoint was written go (only this store's finish of this round writes it)."""
    folder.mkdir(parents=True, exist_ok=True)
    base = f"{store.name}-{models_home.store_id(store)}-d{model_index}"
    registered = {Path(m.path).resolve() for m in store.models() if m.path}
    for k in range(1, 10_000):
        out = folder / (f"{base}.pt" if k == 1 else f"{base}.{k}.pt")
        tuned = out.with_name(f"{out.stem}-tuned.pt")  # what _finish_locked trains into before a blend
        if out.resolve() not in registered and tuned.resolve() not in registered:
            break
    for f in (out, tuned):  # core.formats.atomic's temporary names: .<name>.<random>.tmp.pt
        for orphan in folder.glob(f".{glob.escape(f.name)}.*.tmp{f.suffix}"):
            log.info("removing %s, left by a write of %s that did not finish", orphan, f.name)
            orphan.unlink(missing_ok=True)
    return out


def _subsample(samples: list[Sample], max_samples: int | None, seed: int) -> list[Sample]:
    if max_samples is None or len(samples) <= max_samples:
        return samples
    keep = np.random.default_rng(seed).choice(len(samples), max_samples, replace=False)
    return [samples[i] for i in np.sort(keep)]


def _train_progress(progress: Progress | None):
    """core.training's log of the run (its per-step reports) as progress("train", done, total)."""

    def on_train(info: dict) -> None:
        if progress and info.get("kind") == "step":
            total = info.get("steps", 1) * info.get("epochs", 1)
            done = (info.get("epoch", 1) - 1) * info.get("steps", 1) + info.get("step", 0)
            progress("train", int(done), int(max(total, 1)))

    return on_train


def _register_output(store: Store, rnd, model_in, out: Path, tuned: Path, anchor, blend: float | None,
                     n_samples: int, summary: dict):
    """d_{i+1} as a model row: its lineage (parent d_i, the round, the blend) and training summary."""
    blended = {} if blend is None else {"blend": {"alpha": blend, "with": anchor.name, "tuned": str(tuned.resolve())}}
    return store.add_model(f"{out.stem}-r{rnd.index}", path=str(out.resolve()), architecture=model_in.architecture,
                           parent_id=model_in.id, training_set={"T0": "manual labels", "bootstrap_round": rnd.index,
                                                                "samples": n_samples, **blended},
                           metrics={"train": _small(summary)})


def _before_after(store: Store, rnd, model_in, model_out, label_image_ids, capture_ids: Sequence[int],
                  eval_views: int | None, progress: Progress | None) -> dict[str, Any]:
    """PCK of d_i and d_{i+1} on ground-truth views of frames not used for training (T_{i+1}'s are left out), a
    sample of `eval_views` views in whole frames (None: all), from each model's detections as a round makes them:
    d_i's are those `round start` stored; d_{i+1}'s are made here (with the frame before each, for its crop
    prior: `with_lead_in`) and stored, so the next round does not repeat them."""
    used = labelled_frames(store, label_image_ids, capture_ids)
    rows = eval_rows(store, capture_ids, used, max_views=eval_views, seed=rnd.index)
    params = BootstrapParams.from_dict({k: v for k, v in (rnd.params or {}).items() if k != "hands"})
    n_views = sum(int(store.image_grid(c).ok[r].sum()) for c, r in rows.items())
    detect_rows = {c: with_lead_in(r) for c, r in rows.items()}
    n_detect = 2 * sum(len(r) for r in detect_rows.values())
    done = [0]

    def counted(model):
        def step(stage: str, i: int, total: int) -> None:
            if progress:
                progress(f"evaluate {model}", min(done[0] + i, n_detect), n_detect)
        return step

    for model in (model_in, model_out):  # d_i's are normally all stored by round start: nothing to detect
        for cid, r in detect_rows.items():
            detect_capture(store, model, cid, params, rows=r, progress=counted(model.name))
            done[0] += len(r)
    n_left = sum(len(v) for v in used.values())
    n_frames = sum(len(r) for r in rows.values())
    return {"pck_before": stored_pck(store, model_in, rows), "pck_after": stored_pck(store, model_out, rows),
            "pck_measured_on": f"{n_views} views in {n_frames} frame(s) of capture(s) "
                               f"{', '.join(str(c) for c in rows)} (ground truth; without the {n_left} frame(s) "
                               "labelled for training), from the detections a round makes"}


def _readable_samples(store: Store, samples: list[Sample], labels) -> tuple[list[Sample], int]:
    """The samples whose image decodes, and the number of images left out. Each missing or corrupt image is marked
    in the store (so later label queries skip it) and warned about once, as detection does."""
    problems: dict[str, tuple[str, str] | None] = {}
    for s in samples:
        path = str(s.image)
        if path not in problems:
            problems[path] = image_problem(path)
            if problems[path] is not None:
                status, why = problems[path]
                _mark_unreadable(store, labels, path, status, f"{why} when training")
    return [s for s in samples if problems[str(s.image)] is None], sum(p is not None for p in problems.values())


def _mark_unreadable(store: Store, labels, path: str | None, status: str, message: str) -> None:
    ids = {p: int(i) for p, i in zip(labels.paths, labels.image_ids, strict=True)}
    if path is None or path not in ids:
        return
    log.warning("training image %s is %s (%s); left out", path, status, message)
    store.mark_image(ids[path], status, message)


def _resumable(out: Path, cfg: TrainConfig, n_samples: int) -> bool:
    """Whether the checkpoint at `out` is a run of this very training set (seed and sample count); one of another
    set (images left out since, a changed --max-samples) cannot be resumed and is trained afresh."""
    try:
        state = load_raw(out).get("train_state") or {}
    except ValueError as exc:
        log.warning("%s; training afresh", exc)
        return False
    n_train = len(split_indices(n_samples, cfg.val_fraction, cfg.seed)[0])
    if state.get("seed") == cfg.seed and state.get("n_train") == n_train:
        return True
    log.warning("%s was trained on %s samples (seed %s), not %d (seed %d); training afresh", out,
                state.get("n_train"), state.get("seed"), n_train, cfg.seed)
    return False


def labelled_frames(store: Store, image_ids, capture_ids: Sequence[int]) -> dict[int, set[int]]:
    """{capture id: frame numbers} of the frames whose images carry training labels."""
    ids = {int(i) for i in np.asarray(image_ids).ravel()}
    out: dict[int, set[int]] = {}
    for cid in capture_ids:
        grid = store.image_grid(int(cid))
        hit = np.isin(grid.image_ids, list(ids)).any(axis=1)
        out[int(cid)] = {int(n) for n in grid.frame_numbers[hit]}
    return out


def _small(summary: dict) -> dict:
    return {k: v for k, v in (summary or {}).items() if isinstance(v, (int, float, str, bool)) or v is None}
