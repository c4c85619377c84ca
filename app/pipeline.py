"""Bootstrapping rounds end to end: the store, the detector and core/bootstrap's pure steps wired together.

Used by the CLI (`mvboot round start|finish`, `review --auto`, `bootstrap`) and by the UI's Retrain button.
Round i takes detector d_i; its accepted frames become labels T_{i+1}; finishing it trains d_{i+1} on T0 ∪ T_{i+1}
(paper, Algorithm 1), fine-tuning from d_i. Every step is resumable and idempotent:
- detection stores its results batch by batch and skips images the model already detected;
- triangulation is redone only while no verdict exists for the round;
- labels reuse identical rows; training resumes from its own per-epoch checkpoint.

Progress callbacks are `progress(stage, done, total)`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from core.bootstrap import (
    BootstrapParams,
    boxes_from_centers,
    detect_views,
    finger_mask,
    hand_centers_from_body,
    hand_centers_from_points,
    occlusion_by_body,
    param_flag,
    reprojected_labels,
    simulated_finger_rejections,
    supported_joints,
    triangulate_and_rank,
    usable_boxes,
)
from core.detector.blend import blend_checkpoints
from core.detector.palm_boxes import with_palm_retry
from core.skeleton import FINGER_NAMES, HANDS
from core.train import ImageReadError, Sample, TrainConfig, image_problem, train, train_config_for
from core.visibility import elbows_from_body, self_occlusion
from db.models import RoundStatus
from db.store import Store, StoreError

log = logging.getLogger("mvboot.pipeline")
Progress = Callable[[str, int, int], None]

_DETECTORS: dict[tuple[str, float], Any] = {}
_PALM: list = []  # the palm detector (or None), once loaded
_DETECTOR_LOCK = threading.Lock()


class PipelineError(RuntimeError):
    """A round cannot proceed (no model, no capture, wrong state); the message says what to do."""


# -- models -------------------------------------------------------------------------------------------------------
def resolve_model(store: Store, model: int | str | None, round_index: int | None = None):
    """A model row from an id, a registered name, or a checkpoint path (registered on first use).

    None: the output model of the previous round, else the most recently registered model, else MediaPipe's
    converted landmark network (the default d0, fetched on first use)."""
    if model is None:
        prev = [r for r in store.rounds() if round_index is None or r.index < round_index]
        for r in reversed(prev):
            if r.model_out_id is not None:
                return store.get_model(int(r.model_out_id))
            if r.model_in_id is not None and round_index is None:
                return store.get_model(int(r.model_in_id))
        models = store.models()
        if not models:
            return resolve_model(store, "mediapipe")
        return models[-1]
    if isinstance(model, int) or (isinstance(model, str) and model.isdigit()):
        m = store.get_model(int(model))
        if m is None:
            raise PipelineError(f"no model with id {model}")
        return m
    m = store.get_model(str(model))
    if m is not None:
        return m
    from app.models import FetchError, resolve_pretrained

    try:
        pretrained = resolve_pretrained(str(model))  # 'mediapipe', 'mediapipe-lite': fetched on first use
    except FetchError as exc:
        raise PipelineError(str(exc)) from None
    path = pretrained or Path(str(model)).expanduser()
    if not path.is_file():
        raise PipelineError(f"{model}: neither a registered model nor a checkpoint file")
    same = [m for m in store.models() if m.path and Path(m.path) == path.resolve()]
    if same:
        return same[-1]
    from core.detector.loading import checkpoint_summary

    info = checkpoint_summary(path)  # ValueError naming the file if it is not a hand keypoint detector
    _open_cached(path)  # loaded before it is registered: a checkpoint that does not load never becomes a model
    name = path.stem
    if store.get_model(name) is not None:  # another file with the same stem
        name = f"{path.stem}-{abs(hash(str(path.resolve()))) % 10**6}"
    source = {"source": f"pretrained {model} (converted from mediapipe 0.10.21)"} if pretrained else {
        "source": "checkpoint file"}
    return store.add_model(name, path=str(path.resolve()), architecture=info["arch"], training_set=source,
                           metrics=info["metrics"] if isinstance(info["metrics"], dict) else {})


def _open_cached(path: Path, threads: int | None = None):
    """The detector in checkpoint `path`, cached by path and modification time; PipelineError naming the file
    when it does not load (a config that does not match its weights, a truncated file, ...)."""
    from core.detector.loading import open_detector

    key = (str(path.resolve()), path.stat().st_mtime)
    with _DETECTOR_LOCK:
        if key not in _DETECTORS:
            try:
                _DETECTORS[key] = open_detector(path, threads=threads)
            except Exception as exc:  # noqa: BLE001 - whatever the loader trips on, the file is the problem
                why = " ".join(str(exc).split())[:300]
                raise PipelineError(f"{path}: checkpoint does not load ({type(exc).__name__}: {why})") from None
        return _DETECTORS[key]


def load_detector(model_row, threads: int | None = None):
    """The model's detector (CPM or converted landmark network), cached by checkpoint path and modification time."""
    if not model_row.path:
        raise PipelineError(f"model {model_row.name!r} has no checkpoint path")
    path = Path(model_row.path)
    if not path.is_file():
        raise PipelineError(f"{path}: checkpoint of model {model_row.name!r} is missing")
    return _open_cached(path, threads)


def load_palm():
    """The palm detector, loaded once per process (None where it cannot be fetched: a warning is logged)."""
    from app.models import open_palm

    with _DETECTOR_LOCK:
        if not _PALM:
            _PALM.append(open_palm(log=log.warning))
        return _PALM[0]


# -- images ---------------------------------------------------------------------------------------------------------
def read_rgb(path: str | None) -> np.ndarray | None:
    """An image file as RGB uint8, or None if it is missing or cannot be decoded."""
    if not path:
        return None
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if im is None else cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def _image_reader(store: Store, grid, rows: np.ndarray):
    """read_image(f, v) over grid rows `rows`, marking missing or corrupt images in the store (and skipping them)."""

    def read(f: int, v: int) -> np.ndarray | None:
        fi = int(rows[f])
        if not grid.ok[fi, v]:
            return None
        im = read_rgb(grid.paths[fi][v])
        if im is None:
            image_id = int(grid.image_ids[fi, v])
            log.warning("image %s is missing or corrupt; skipped", grid.paths[fi][v])
            store.mark_image(image_id, "corrupt", "could not be decoded when detecting")
            grid.ok[fi, v] = False
        return im

    return read


# -- a. detection ---------------------------------------------------------------------------------------------------
def _bodies_on_grid(store: Store, capture_id: int, frame_ids: np.ndarray, person: int = 0) -> np.ndarray | None:
    """coco19 bodies (F, 19, 4) on the frame axis (NaN rows where a frame has none), or None without any."""
    bodies = store.get_bodies(capture_id)
    if not bodies:
        return None
    out = np.full((len(frame_ids), 19, 4), np.nan)
    for i, fid in enumerate(frame_ids):
        got = bodies.get(int(fid))
        if got is not None and len(got[0]) > person:
            out[i] = got[1][person]
    return out


def _box_corners(boxes: np.ndarray) -> np.ndarray:
    """(cx, cy, side) → (x0, y0, x1, y1)."""
    half = boxes[..., 2:3] / 2
    return np.concatenate([boxes[..., :2] - half, boxes[..., :2] + half], axis=-1)


def detect_capture(store: Store, model_row, capture_id: int, params: BootstrapParams, *, hand: str = "right",
                   progress: Progress | None = None, batch_frames: int = 4, palm_boxes: bool = True) -> int:
    """Detect `hand` in every view of every frame of a capture with the model, storing results as it goes.

    Boxes come from the body (paper rule) where a frame has one, else from the previous frame's 3D hand
    (triangulated on the fly) with a metric hand size, else the whole image; where a view's detection has low
    hand presence (detectors whose confidence is one, as MediaPipe's), the palm detector proposes a box inside that
    one (`palm_boxes`). Frames whose views are all detected already are skipped. Returns the number of images
    detected now."""
    rig = store.rig(capture_id)
    cap = store.get_capture(capture_id)
    unit_m = cap.metres_per_unit
    grid = store.image_grid(capture_id)
    F, V = grid.image_ids.shape
    hand_i = HANDS.index(hand)
    done_ids = store.detected_image_ids(model_row.id, capture_id, hand=hand_i)
    have = np.isin(grid.image_ids, list(done_ids)) | ~grid.ok
    todo_frames = np.flatnonzero(~have.all(axis=1))
    if not len(todo_frames):
        return 0
    detector = load_detector(model_row)
    body = _bodies_on_grid(store, capture_id, grid.frame_ids)
    centers = np.full((F, 3), np.nan)
    if body is not None:
        centers = hand_centers_from_body(body, hand)
    # Where the body's or the track's box misses the hand (low presence), the palm detector proposes another.
    use_palm = palm_boxes and getattr(detector, "confidence_is_presence", False)
    detect = with_palm_retry(detector.detect, load_palm() if use_palm else None)

    n_done = 0
    prev_center = None
    total = len(todo_frames)
    i = 0
    while i < total:
        # Frames with body boxes go in batches; others are tracked one by one from the last 3D hand.
        f0 = todo_frames[i]
        if np.isfinite(centers[f0]).all():
            batch = [f for f in todo_frames[i:i + batch_frames] if np.isfinite(centers[f]).all()]
            c = centers[batch]
        else:
            batch = [f0]
            c = (prev_center if prev_center is not None else _last_known_center(store, model_row, capture_id,
                                                                                 hand_i, f0, grid, rig, params))[None]
        rows = np.array(batch)
        boxes = boxes_from_centers(rig, c, params, unit_m)  # (b, V, 3)
        if not np.isfinite(c).all():  # nothing to go on: look at the whole image
            boxes = _whole_image_boxes(rig, len(batch))
        boxes = np.where(usable_boxes(boxes, rig.sizes)[..., None], boxes, np.nan)
        boxes = np.where(have[rows][..., None], np.nan, boxes)  # skip views done before
        kp, cf, ok = detect_views(detect, _image_reader(store, grid, rows), boxes, hand)
        sel = np.argwhere(ok)
        if len(sel):
            img_ids = grid.image_ids[rows[sel[:, 0]], sel[:, 1]]
            store.bulk_add_detections(model_row.id, img_ids, kp[sel[:, 0], sel[:, 1]], cf[sel[:, 0], sel[:, 1]],
                                      _box_corners(boxes[sel[:, 0], sel[:, 1]]), hands=hand_i)
            n_done += len(sel)
        if body is None or not np.isfinite(centers[batch[-1]]).all():
            prev_center = _track_center(kp[-1:], cf[-1:], rig, params, prev_center)
        i += len(batch)
        if progress:
            progress("detect", i, total)
    return n_done


def _whole_image_boxes(rig, n: int) -> np.ndarray:
    side = np.minimum(rig.sizes[:, 0], rig.sizes[:, 1]).astype(np.float64)
    b = np.stack([(rig.sizes[:, 0] - 1) / 2.0, (rig.sizes[:, 1] - 1) / 2.0, side], axis=-1)
    return np.broadcast_to(b, (n, len(rig), 3)).copy()


def _track_center(kp, cf, rig, params: BootstrapParams, fallback):
    from core.triangulate import triangulate

    tri = triangulate(kp, cf, rig, conf_threshold=params.conf_threshold, sigma=params.sigma,
                      min_inliers=params.min_inliers, groups=params.groups)
    c = hand_centers_from_points(tri.points3d)[0]
    return c if np.isfinite(c).all() else fallback


def _last_known_center(store, model_row, capture_id, hand_i, f0, grid, rig, params):
    """When resuming a tracked capture: the 3D hand of the frame before `f0` from stored detections."""
    if f0 == 0:
        return np.full(3, np.nan)
    det = store.get_detections(capture_id, model_row.id, hand=hand_i, frame_ids=[int(grid.frame_ids[f0 - 1])])
    c = _track_center(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig, params, None)
    return c if c is not None else np.full(3, np.nan)


# -- rounds ---------------------------------------------------------------------------------------------------------
def _capture_ids(store: Store, capture_ids: Sequence[int] | None) -> list[int]:
    caps = [c.id for c in store.captures() if c.kind in ("panoptic", "synthetic", "videos")]
    if capture_ids:
        missing = set(int(c) for c in capture_ids) - set(caps)
        if missing:
            raise PipelineError(f"no multiview capture with id {sorted(missing)}")
        caps = [int(c) for c in capture_ids]
    if not caps:
        raise PipelineError("no multiview capture in the store: run `mvboot import panoptic DIR` first")
    return caps


def _grid_rows(grid, frame_ids) -> np.ndarray:
    """Rows of the capture's (F, V) image grid for frame ids (KeyError for a frame not in it)."""
    row_of = {int(f): i for i, f in enumerate(grid.frame_ids)}
    return np.array([row_of[int(f)] for f in frame_ids], dtype=np.int64)


def _open_round(store: Store, round_index: int | None):
    if round_index is not None:
        r = store.get_round(round_index)
        if r is None:
            latest = store.get_round()
            raise PipelineError(f"no round {round_index}" + (f" (the latest is round {latest.index})" if latest
                                                              else ": run `mvboot round start`"))
        return r
    r = store.get_round()
    if r is None:
        raise PipelineError("no round yet: run `mvboot round start`")
    return r


def _round_params(existing, params: BootstrapParams | dict | None) -> BootstrapParams:
    """The round's parameters: the stored ones (a rerun) overridden by `params`, checked (ValueError naming the
    flag) before anything is written."""
    if isinstance(params, BootstrapParams):
        return params
    base = dict(existing.params or {}) if existing is not None else {}
    return BootstrapParams.from_dict({**base, **(params or {})})


def _changed_params(existing, p: BootstrapParams, hands: Sequence[str]) -> list[str]:
    """'--flag old -> new' for each stored parameter of `existing` that `p` / `hands` would change."""
    known = BootstrapParams().to_dict()  # the stored values as they are (an old round may hold a bad one)
    stored = {**known, **{k: v for k, v in (existing.params or {}).items() if k in known and v is not None}}
    stored_hands = list((existing.params or {}).get("hands") or ["right"])
    out = [f"{param_flag(k)} {stored[k]} -> {v}" for k, v in p.to_dict().items() if stored.get(k) != v]
    if stored_hands != list(hands):
        out.append(f"--hands {','.join(stored_hands)} -> {','.join(hands)}")
    return out


def _known_model_id(store: Store, model: int | str) -> int | None:
    """The id of an already registered model named by id, name or checkpoint path (registers nothing)."""
    if isinstance(model, int) or str(model).isdigit():
        m = store.get_model(int(model))
        return None if m is None else m.id
    m = store.get_model(str(model))
    if m is not None:
        return m.id
    path = Path(str(model)).expanduser()
    same = [m for m in store.models() if m.path and path.exists() and Path(m.path) == path.resolve()]
    return same[-1].id if same else None


def _refuse_changes_after_verdicts(store: Store, existing, p: BootstrapParams, hands: Sequence[str],
                                   model: int | str | None) -> None:
    """A round with verdicts keeps the parameters and model its queue was made with: the record must match what
    the reviewers judged."""
    changes = _changed_params(existing, p, hands)
    if model is not None and _known_model_id(store, model) != existing.model_in_id:
        changes.append(f"--model {model}")
    if changes:
        raise PipelineError(f"round {existing.index} already has verdicts, so its parameters stay as they are "
                            f"({'; '.join(changes)}); finish it and start round {existing.index + 1} with the new "
                            "values (`mvboot round finish`, then `mvboot round start`)")


def _check_views(store: Store, capture_ids: Sequence[int], p: BootstrapParams) -> None:
    """ValueError when an inlier-view count asks for more views than a capture has."""
    for cid in capture_ids:
        cap = store.get_capture(int(cid))
        p.check_views(len(store.rig(int(cid)).cameras), f"capture {cid} ({cap.name})")


def start_round(store: Store, *, round_index: int | None = None, model: int | str | None = None,
                capture_ids: Sequence[int] | None = None, params: BootstrapParams | dict | None = None,
                hands: Sequence[str] = ("right",), progress: Progress | None = None):
    """Steps a–d for round `round_index` (default: resume the latest unfinished round, else open the next).

    Detects with the round's input model, triangulates per finger, filters, scores, and sets the review queue.
    Rerunning continues an interrupted detection and recomputes the queue while no verdict exists. Every
    parameter is checked before the round is written; a round with verdicts refuses new parameters."""
    latest = store.get_round()
    if round_index is None:
        round_index = latest.index if latest is not None and latest.status != RoundStatus.FINISHED else (
            0 if latest is None else latest.index + 1)
    existing = store.get_round(round_index)
    if existing is not None and existing.status == RoundStatus.FINISHED:
        raise PipelineError(f"round {round_index} is finished; start round {round_index + 1}")
    p = _round_params(existing, params)
    hands = tuple(hands)
    reviewed = existing is not None and bool(store.effective_verdicts(existing.id))
    if reviewed:
        _refuse_changes_after_verdicts(store, existing, p, hands, model)
    if existing is not None and existing.model_in_id is not None and model is None:
        model_row = store.get_model(int(existing.model_in_id))
    else:
        model_row = resolve_model(store, model, round_index)  # registers only a checkpoint that loads
    caps = _capture_ids(store, capture_ids)  # validated before the round is written
    _check_views(store, caps, p)
    rnd = store.add_round(round_index, model_in_id=model_row.id, params=p.to_dict())
    before = rnd.status
    store.update_round(rnd.id, status=RoundStatus.DETECTING, model_in_id=model_row.id, params={**p.to_dict(),
                                                                                  "hands": list(hands)})
    try:
        return _detect_and_queue(store, rnd, model_row, caps, p, hands, reviewed, progress)
    except Exception as exc:
        # Not left in 'detecting': the round goes back to where it was, with the error; a rerun resumes.
        store.update_round(rnd.id, status=before if before != RoundStatus.DETECTING else RoundStatus.STARTED,
                           metrics={"start_error": f"{type(exc).__name__}: {exc}"[:500]})
        raise


def _detect_and_queue(store: Store, rnd, model_row, caps: Sequence[int], p: BootstrapParams,
                      hands: Sequence[str], reviewed: bool, progress: Progress | None):
    queue: list[tuple[float, int, int, int]] = []  # (score, frame id, hand, triangulation id)
    counts: dict[str, Any] = {"frames": 0, "triangulated": 0, "passed": 0, "rejected_by": {}}
    for cid in caps:
        for hand in hands:
            detect_capture(store, model_row, cid, p, hand=hand, progress=progress)
            if reviewed:
                continue  # the queue is under review: keep its triangulations as they are
            res, det = _triangulate_capture(store, model_row, cid, p, hand)
            if progress:
                progress("triangulate", 1, 1)
            recs = res.filters.as_records()
            tri_ids = store.add_triangulations(
                rnd.id, det.frame_ids, res.tri.points3d, res.tri.inliers, res.tri.reproj_error, res.scores,
                res.filters.passed, recs, residuals=res.tri.residuals, hands=HANDS.index(hand))
            counts["frames"] += len(det.frame_ids)
            counts["triangulated"] += int((res.tri.valid.sum(axis=1) > 0).sum())
            counts["passed"] += int(res.filters.passed.sum())
            for name, ok in res.filters.ok.items():
                counts["rejected_by"][name] = counts["rejected_by"].get(name, 0) + int((~ok).sum())
            if res.filters.fingers is not None:  # fingers pre-marked rejected in frames that passed
                n_flagged = int(res.filters.fingers.flagged[res.filters.passed].sum())
                counts["fingers_flagged"] = counts.get("fingers_flagged", 0) + n_flagged
            queue += [(float(res.scores[i]), int(det.frame_ids[i]), HANDS.index(hand), tri_ids[i])
                      for i in res.queue]
    if not reviewed:
        queue.sort(key=lambda q: -q[0])
        store.set_candidates(rnd.id, [q[1] for q in queue], np.arange(len(queue)), hands=[q[2] for q in queue],
                             triangulation_ids=[q[3] for q in queue])
        counts["candidates"] = len(queue)
        store.update_round(rnd.id, counts=counts)
    return store.update_round(rnd.id, status=RoundStatus.REVIEW)


def _triangulate_capture(store: Store, model_row, capture_id: int, p: BootstrapParams, hand: str):
    rig = store.rig(capture_id)
    cap = store.get_capture(capture_id)
    det = store.get_detections(capture_id, model_row.id, hand=HANDS.index(hand))
    # The synthetic renderer draws no torso or head, so its body joints cannot occlude anything.
    body = None if cap.kind == "synthetic" else _bodies_on_grid(store, capture_id, det.frame_ids)
    res = triangulate_and_rank(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig,
                               det.frame_numbers, p, cap.metres_per_unit, body=body, hand=hand)
    return res, det


def auto_review(store: Store, round_index: int | None = None, reviewer: str = "auto") -> dict[str, int]:
    """Verdicts from the filters alone for every open candidate: accept those that passed, reject the rest. An
    accepted frame's fingers flagged by the per-finger checks (its filter record's "fingers") are rejected, with
    their reasons, so its labels leave them out."""
    rnd = _open_round(store, round_index)
    open_c = [c for c in store.candidates(rnd.id) if c.decision is None]
    if not open_c:
        return {"accepted": 0, "rejected": 0, "skipped": 0}
    tris = store.get_triangulations(rnd.id, ids=[c.triangulation_id for c in open_c if c.triangulation_id])
    passed = dict(zip(tris.ids.tolist(), tris.passed.tolist(), strict=True))
    flagged = {int(t): dict(((rec or {}).get("fingers") or {}).get("flagged") or {})
               for t, rec in zip(tris.ids.tolist(), tris.filters, strict=True)}
    decisions = ["accept" if passed.get(c.triangulation_id, False) else "reject" for c in open_c]
    reasons = ["filters passed" if d == "accept" else "filters failed" for d in decisions]
    fingers = [(flagged.get(c.triangulation_id) or None) if d == "accept" else None
               for c, d in zip(open_c, decisions, strict=True)]
    # Re-checked inside the write transaction: a verdict given meanwhile (a person, another run) stands.
    written = store.add_verdicts([c.id for c in open_c], reviewer, decisions, reasons=reasons,
                                 rejected_fingers=fingers, only_open=True)
    mine = set(written)
    kept = {v.candidate_id: v for v in store.effective_verdicts(rnd.id) if v.verdict_id in mine}
    return {"accepted": sum(v.decision == "accept" for v in kept.values()),
            "rejected": sum(v.decision == "reject" for v in kept.values()),
            "skipped": len(open_c) - len(written),
            "fingers_rejected": sum(len(v.rejected_fingers or {}) for v in kept.values() if v.decision == "accept")}


def simulated_review(store: Store, round_index: int | None = None, max_finger_px: float = 6.0,
                     reviewer: str = "simulated", max_wrong_fingers: int = 2) -> dict[str, int]:
    """Shadow mode's stand-in for the person at the review UI, on synthetic captures: every open candidate is judged
    against the renderer's truth as a person judges the drawn skeleton (core.bootstrap.simulated_finger_rejections).
    Fingers off by more than `max_finger_px` are rejected; the frame is rejected when the wrist is off or more than
    `max_wrong_fingers` fingers are. The filters are not consulted (a person sees the images)."""
    rnd = _open_round(store, round_index)
    open_c = [c for c in store.candidates(rnd.id) if c.decision is None]
    if not open_c:
        return {"accepted": 0, "rejected": 0, "fingers_rejected": 0}
    tris = store.get_triangulations(rnd.id, ids=[c.triangulation_id for c in open_c if c.triangulation_id])
    verdict: dict[int, tuple[str, str, dict[str, str]]] = {}
    for cid in np.unique(tris.capture_ids):
        gt = store.get_gt_hands2d(int(cid))
        if not gt["has"].any():
            raise PipelineError(f"capture {int(cid)} has no ground truth: the simulated reviewer needs a synthetic "
                                "capture (use the review UI or `review --auto`)")
        grid = store.image_grid(int(cid))
        m = np.flatnonzero(tris.capture_ids == cid)
        rows = _grid_rows(grid, tris.frame_ids[m])
        h = tris.hands[m].astype(int)
        g2 = gt["points"][rows, :, h].astype(np.float64)  # (n, V, 21, 2)
        vis = gt["visible"][rows, :, h] & gt["in_image"][rows, :, h]
        fingers, wrist = simulated_finger_rejections(store.rig(int(cid)), tris.points[m], g2, vis, max_finger_px)
        why = f"off by > {max_finger_px:g} px (simulated reviewer)"
        for j, i in enumerate(m):
            bad = {FINGER_NAMES[f]: why for f in np.flatnonzero(fingers[j])}
            if wrist[j] or len(bad) > max_wrong_fingers:
                verdict[int(tris.ids[i])] = ("reject", f"{'wrist' if wrist[j] else f'{len(bad)} fingers'} {why}", {})
            else:
                verdict[int(tris.ids[i])] = ("accept", "looks right" if not bad else "some fingers wrong", bad)
    none = ("reject", "nothing triangulated", {})
    chosen = [verdict.get(int(c.triangulation_id), none) if c.triangulation_id else none for c in open_c]
    store.add_verdicts([c.id for c in open_c], reviewer, [d for d, _, _ in chosen], reasons=[r for _, r, _ in chosen],
                       rejected_fingers=[f or None for _, _, f in chosen])
    accepted = [c for c in chosen if c[0] == "accept"]
    return {"accepted": len(accepted), "rejected": len(chosen) - len(accepted),
            "fingers_rejected": sum(len(f) for _, _, f in accepted)}


# -- e. labels and training -----------------------------------------------------------------------------------------
def build_labels(store: Store, round_index: int | None = None, created_by: str = "bootstrap") -> int:
    """T_{i+1}: accepted 3D hands reprojected into every view where triangulated, in the image and not occluded
    by the body; rejected fingers get weight 0. Each joint's visibility in each view comes from the hand itself
    (core.visibility: rays against its finger, palm and forearm capsules); hidden joints keep their weight and are
    stored as not visible. Stored with round_index i, the round that produced them (its triangulations and
    verdicts). Labels whose verdict no longer stands are retired first (kept, flagged).
    Idempotent. Returns the number of labels (images) written."""
    rnd = _open_round(store, round_index)
    accepted = store.effective_verdicts(rnd.id, decisions=["accept"])
    # A verdict changed since the labels were built (rejected, undone, re-judged): its labels leave training.
    retired = store.retire_stale_bootstrap_labels(rnd.index, [v.verdict_id for v in accepted])
    if retired:
        log.info("round %d: %d labels retired (their verdicts no longer stand)", rnd.index, retired)
    if not accepted:
        return 0
    tris = store.get_triangulations(rnd.id, ids=[v.triangulation_id for v in accepted if v.triangulation_id])
    by_id = {int(t): i for i, t in enumerate(tris.ids)}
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
        idx = np.array([i for _, i in sel])
        rej = np.array([[name in (v.rejected_fingers or {}) for name in FINGER_NAMES] for v, _ in sel])
        body = _bodies_on_grid(store, int(cid), tris.frame_ids[idx])
        # The synthetic renderer draws the forearm but no torso or head: only its elbows take part there.
        torso = None if cap.kind == "synthetic" else body
        occ = occlusion_by_body(rig, tris.points[idx], torso, "right", cap.metres_per_unit, params)
        keep = finger_mask(rej) & supported_joints(tris.inliers[idx], params.min_label_inliers)
        hidden = self_occlusion(rig, tris.points[idx], elbows_from_body(body, tris.hands[idx]))
        kp, w, vis = reprojected_labels(rig, tris.points[idx], occ, keep, hidden)
        rows = _grid_rows(grid, tris.frame_ids[idx])
        img = grid.image_ids[rows]  # (n, V)
        use = (img >= 0) & grid.ok[rows] & (w.sum(axis=-1) > 0)
        n, V = img.shape
        fi, vi = np.nonzero(use)
        if not len(fi):
            continue
        store.add_labels(img[fi, vi], kp[fi, vi], w[fi, vi], vis[fi, vi], source="bootstrap",
                         round_index=rnd.index, triangulation_ids=[int(tris.ids[idx[f]]) for f in fi],
                         verdict_ids=[sel[f][0].verdict_id for f in fi], created_by=created_by,
                         hands=[int(tris.hands[idx[f]]) for f in fi])
        total += len(fi)
    return total


def samples_from_labels(labels, occluded_weight: float = 1.0) -> list[Sample]:
    """core.train samples from the store's LabelArrays. The loss mask is the label's weight (0 = missing: not
    triangulated, rejected, outside the image, behind the body), × `occluded_weight` on labelled joints stored as
    not visible — 1 by default: the detector learns to place hidden joints too, as T0's singles teach it
    (core.train.load_singles). The visibility travels in `meta["visible"]`."""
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
        out.append(Sample(labels.paths[i], kp, w, hand=HANDS[int(labels.hands[i])],
                          meta={"label_id": int(labels.label_ids[i]), "source": labels.sources[i], "visible": vis}))
    return out


def default_train_config(epochs: int = 4, arch: str | None = None, **kw) -> TrainConfig:
    """Fine-tuning settings for d_{i+1} from a d_i of architecture `arch` (see `core.train_tasks`)."""
    return train_config_for(arch, epochs=epochs, **kw)


def finish_round(store: Store, round_index: int | None = None, *, epochs: int = 4, out_dir: str | Path | None = None,
                 config: TrainConfig | None = None, progress: Progress | None = None,
                 eval_capture_ids: Sequence[int] | None = None, max_samples: int | None = None,
                 blend: float | None | str = "auto"):
    """Step e: build T_{i+1} and train d_{i+1} on T0 ∪ T_{i+1}, fine-tuning from d_i. The round is finished only
    when training succeeded; a failure leaves it in review with the error recorded and d_i still in use.

    `blend` α ∈ (0, 1]: d_{i+1} = (1 − α) · d0 + α · (d_i fine-tuned), anchored to the chain's first model d0
    (core.detector.blend; the fine-tuned checkpoint is kept beside it as `…-tuned.pt`); None or 1: the fine-tuned
    network itself; "auto": the architecture's default (`BLEND_DEFAULTS`).

    One finish per round at a time (a lock row in the store; a second is refused). Training images that are missing
    or cannot be decoded are marked in the store, counted in the round's `counts` and left out."""
    _check_epochs(config.epochs if config is not None else epochs)
    rnd = _open_round(store, round_index)
    if rnd.status == RoundStatus.FINISHED:
        return rnd
    if blend == "auto":
        blend = BLEND_DEFAULTS.get(store.get_model(int(rnd.model_in_id)).architecture or "")
    check_blend(blend)
    from app.locks import LockHeld, store_lock

    try:
        with store_lock(store, f"round_finish:{rnd.index}", f"`round finish` of round {rnd.index}"):
            return _finish_locked(store, rnd.index, epochs=epochs, out_dir=out_dir, config=config,
                                  progress=progress, eval_capture_ids=eval_capture_ids, max_samples=max_samples,
                                  blend=None if blend == 1 else blend)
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


def _finish_locked(store: Store, round_index: int, *, epochs: int, out_dir: str | Path | None,
                   config: TrainConfig | None, progress: Progress | None, eval_capture_ids: Sequence[int] | None,
                   max_samples: int | None, blend: float | None):
    rnd = _open_round(store, round_index)
    if rnd.status == RoundStatus.FINISHED:  # finished by another process while this one waited
        return rnd
    open_c = [c for c in store.candidates(rnd.id) if c.decision is None]
    n_labels = build_labels(store, rnd.index)
    model_in = store.get_model(int(rnd.model_in_id))
    labels = store.training_labels(rounds=[rnd.index], manual=True)  # T_{i+1}: the labels round i produced
    samples, n_unreadable = _readable_samples(store, samples_from_labels(labels), labels)
    if max_samples is not None and len(samples) > max_samples:
        keep = np.random.default_rng(rnd.index).choice(len(samples), max_samples, replace=False)
        samples = [samples[i] for i in np.sort(keep)]
    if not samples:
        raise PipelineError(f"round {rnd.index}: no training labels (accept some frames, or import T0)")
    out_dir = Path(out_dir) if out_dir else (Path(store.url.split(":///", 1)[-1]).parent / "models"
                                             if store.url.startswith("sqlite:///") else Path("models"))
    out_dir.mkdir(parents=True, exist_ok=True)
    # Named after the store too: a checkpoint left by another store's round must never be resumed as ours.
    tag = Path(store.url.split(":///", 1)[-1]).stem if store.url.startswith("sqlite:///") else "store"
    out = out_dir / f"{tag}-d{rnd.index + 1}.pt"
    tuned = out if blend is None else out.with_name(f"{out.stem}-tuned.pt")  # what training writes and resumes
    anchor = chain_root(store, model_in)
    cfg = config or default_train_config(epochs, arch=model_in.architecture)
    store.update_round(rnd.id, status=RoundStatus.TRAINING, counts={"labels": n_labels, "train_samples": len(samples),
                                                           "open_candidates": len(open_c),
                                                           "unreadable_images": n_unreadable})
    resume = tuned.exists() and _resumable(tuned, cfg, len(samples))

    def on_train(info: dict) -> None:
        if progress and info.get("kind") == "step":
            total = info.get("steps", 1) * info.get("epochs", 1)
            done = (info.get("epoch", 1) - 1) * info.get("steps", 1) + info.get("step", 0)
            progress("train", int(done), int(max(total, 1)))

    t0 = time.time()
    try:
        summary = train(samples, tuned, cfg, init=model_in.path, resume=resume, progress=on_train,
                        overwrite=not resume)
        if blend is not None:
            blend_checkpoints(anchor.path, tuned, blend, out)
    except Exception as exc:
        if isinstance(exc, ImageReadError):  # unreadable since the check: marked, so a rerun leaves it out
            _mark_unreadable(store, labels, exc.path, "missing" if exc.missing else "corrupt", str(exc))
        store.update_round(rnd.id, status=RoundStatus.REVIEW, metrics={"train_error": f"{type(exc).__name__}: {exc}"})
        raise
    model_out = store.add_model(f"{Path(out).stem}-r{rnd.index}", path=str(out.resolve()),
                                architecture=model_in.architecture, parent_id=model_in.id,
                                training_set={"T0": "manual labels", "bootstrap_round": rnd.index,
                                              "samples": len(samples),
                                              **({} if blend is None else
                                                 {"blend": {"alpha": blend, "with": anchor.name,
                                                            "tuned": str(tuned.resolve())}})},
                                metrics={"train": _small(summary)})
    metrics: dict[str, Any] = {"train_seconds": round(time.time() - t0, 1)}
    if eval_capture_ids:
        from app.shadow import evaluate_on_captures

        # Measured on frames not used for training: every frame of T_{i+1} is left out.
        used = _labelled_frames(store, labels.image_ids, eval_capture_ids)
        metrics["pck_before"] = evaluate_on_captures(store, model_in, eval_capture_ids, exclude_frames=used)
        metrics["pck_after"] = evaluate_on_captures(store, model_out, eval_capture_ids, exclude_frames=used)
        n_left = sum(len(v) for v in used.values())
        metrics["pck_measured_on"] = (f"ground-truth views of capture(s) {', '.join(str(c) for c in eval_capture_ids)}"
                                      f" without the {n_left} frame(s) labelled for training")
    # Replaces the metrics (not merged): a train_error of an earlier failed try does not describe this round.
    earlier = {k: v for k, v in (store.get_round(rnd.index).metrics or {}).items() if k != "train_error"}
    return store.update_round(rnd.id, status=RoundStatus.FINISHED, model_out_id=model_out.id,
                              metrics={**earlier, **metrics}, merge=False)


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
    from core.detector.checkpoint import load_raw
    from core.train import split_indices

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


def _labelled_frames(store: Store, image_ids, capture_ids: Sequence[int]) -> dict[int, set[int]]:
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


__all__ = ["PipelineError", "StoreError", "auto_review", "build_labels", "detect_capture", "finish_round",
           "load_detector", "resolve_model", "samples_from_labels", "simulated_review", "start_round"]
