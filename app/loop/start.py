"""Steps a–d of a round: detect with the round's input model, triangulate per finger, filter, score, and queue the
N best frames for review. Rerunning continues an interrupted detection and recomputes the queue while no verdict
exists; a round with verdicts keeps the parameters and model its queue was made with."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.loop.common import PipelineError, bodies_on_grid, multiview_capture_ids
from app.loop.detect import detect_capture
from app.loop.detectors import registered_model, resolve_model
from core.bootstrap import triangulate_and_rank
from core.params import BootstrapParams, finger_flag, param_flag
from core.progress import Progress
from core.skeleton import hand_slot
from db.store import RoundStatus, Store

log = logging.getLogger("mvboot.loop")


def start_round(store: Store, *, round_index: int | None = None, model: int | str | None = None,
                capture_ids: Sequence[int] | None = None, params: BootstrapParams | dict | None = None,
                hands: Sequence[str] = ("right",), progress: Progress | None = None, backends=None):
    """Steps a–d for round `round_index` (default: resume the latest unfinished round, else open the next).
    `backends(model_row)`: where detection runs (app.cluster's Ray pools); None: in this process.

    Every parameter is checked before the round is written; a round with verdicts refuses new parameters."""
    round_index = _round_to_start(store, round_index)
    existing = store.get_round(round_index)
    if existing is not None and existing.status == RoundStatus.FINISHED:
        raise PipelineError(f"round {round_index} is finished; start round {round_index + 1}")
    p = round_params(existing, params)
    hands = tuple(hands)
    reviewed = existing is not None and bool(store.standing_verdicts(existing.index))
    if reviewed:
        _refuse_changes_after_verdicts(store, existing, p, hands, model)
    if existing is not None and existing.model_in_id is not None and model is None:
        model_row = store.get_model(int(existing.model_in_id))
    else:
        model_row = resolve_model(store, model, round_index)  # registers only a checkpoint that loads
    caps = multiview_capture_ids(store, capture_ids)  # validated before the round is written
    _check_views(store, caps, p)
    rnd = store.add_round(round_index, model_in_id=model_row.id, params=p.to_dict())
    before = rnd.status
    store.update_round(rnd.index, status=RoundStatus.DETECTING, model_in_id=model_row.id,
                       params={**p.to_dict(), "hands": list(hands)})
    try:
        backend = backends(model_row) if backends is not None else None
        return _detect_and_queue(store, rnd, model_row, caps, p, hands, reviewed, progress, backend)
    except (Exception, KeyboardInterrupt) as exc:
        # Not left in 'detecting' (Ctrl-C included): the round goes back to where it was, with the error; a rerun
        # resumes from the detections stored so far.
        store.update_round(rnd.index, status=before if before != RoundStatus.DETECTING else RoundStatus.STARTED,
                           metrics={"start_error": f"{type(exc).__name__}: {exc}"[:500]})
        raise


def _round_to_start(store: Store, round_index: int | None) -> int:
    """`round_index`, else the latest round while unfinished, else the next one."""
    if round_index is not None:
        return round_index
    latest = store.get_round()
    if latest is None:
        return 0
    return latest.index if latest.status != RoundStatus.FINISHED else latest.index + 1


def round_params(existing, params: BootstrapParams | dict | None) -> BootstrapParams:
    """The round's parameters: the stored ones (a rerun) overridden by `params`, checked (ValueError naming the
    flag) before anything is written."""
    if isinstance(params, BootstrapParams):
        return params
    base = dict(existing.params or {}) if existing is not None else {}
    given = dict(params or {})
    if isinstance(given.get("finger_checks"), dict):  # a threshold given: the stored others are kept
        given["finger_checks"] = {**(base.get("finger_checks") or {}), **given["finger_checks"]}
    return BootstrapParams.from_dict({**base, **given})


def _changed_params(existing, p: BootstrapParams, hands: Sequence[str]) -> list[str]:
    """'--flag old -> new' for each stored parameter of `existing` that `p` / `hands` would change."""
    known = as_stored(BootstrapParams().to_dict())  # the stored values as they are (an old round may hold a bad one)
    stored = {**known, **{k: v for k, v in (existing.params or {}).items() if k in known and v is not None}}
    stored_hands = list((existing.params or {}).get("hands") or ["right"])
    now = as_stored(p.to_dict())
    fingers = now.pop("finger_checks")
    was = {**known["finger_checks"], **(stored.pop("finger_checks", None) or {})}
    out = [f"{param_flag(k)} {stored[k]} -> {v}" for k, v in now.items() if stored.get(k) != v]
    out += [f"{finger_flag(k)} {was.get(k)} -> {v}" for k, v in fingers.items() if was.get(k) != v]
    if stored_hands != list(hands):
        out.append(f"--hands {','.join(stored_hands)} -> {','.join(hands)}")
    return out


def as_stored(params: dict) -> dict:
    """Parameters as the store gives them back (JSON: tuples are lists), so stored and new ones compare."""
    return json.loads(json.dumps(params))


def _refuse_changes_after_verdicts(store: Store, existing, p: BootstrapParams, hands: Sequence[str],
                                   model: int | str | None) -> None:
    """A round with verdicts keeps the parameters and model its queue was made with: the record must match what
    the reviewers judged."""
    changes = _changed_params(existing, p, hands)
    known = registered_model(store, model) if model is not None else None
    if model is not None and (known.id if known is not None else None) != existing.model_in_id:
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


def _detect_and_queue(store: Store, rnd, model_row, caps: Sequence[int], p: BootstrapParams,
                      hands: Sequence[str], reviewed: bool, progress: Progress | None, backend=None):
    queue: list[tuple[float, int, int, int]] = []  # (score, frame id, hand, triangulation id)
    counts: dict[str, Any] = {"frames": 0, "triangulated": 0, "passed": 0, "rejected_by": {}}
    for cid in caps:
        for hand in hands:
            detect_capture(store, model_row, cid, p, hand=hand, progress=progress, backend=backend,
                           stats=counts.setdefault("crops", {}))
            if reviewed:
                continue  # the queue is under review: keep its triangulations as they are
            res, det = triangulate_capture(store, model_row, cid, p, hand)
            if progress:
                progress("triangulate", 1, 1)
            tri_ids = store.add_triangulations(rnd.index, det.frame_ids, res.tri, res.scores, res.filters.passed,
                                               res.filters.as_records(), hands=hand)
            _count(counts, res, det)
            note = short_capture_note(p, len(det.frame_ids), f"capture {cid}")
            if note and note not in counts.setdefault("notes", []):
                counts["notes"].append(note)
                log.warning("%s", note)
            queue += [(float(res.scores[i]), int(det.frame_ids[i]), hand_slot(hand), tri_ids[i])
                      for i in res.queue]
    if not reviewed:
        queue.sort(key=lambda q: -q[0])
        store.set_candidates(rnd.index, [q[1] for q in queue], np.arange(len(queue)), hands=[q[2] for q in queue],
                             triangulation_ids=[q[3] for q in queue])
        counts["candidates"] = len(queue)
        if not counts.get("crops"):  # a detector that does not count its crops, or nothing detected now
            counts.pop("crops", None)
        store.update_round(rnd.index, counts=counts)
    return store.update_round(rnd.index, status=RoundStatus.REVIEW)


SHORT_QUEUE = 5  # fewer frames than this a round from the paper's N is not worth a retrain


def short_capture_note(p: BootstrapParams, n_frames: int, what: str) -> str | None:
    """One line when the paper's rule (N = 100 frames per 3 minutes, best per window of W) queues fewer than
    `SHORT_QUEUE` frames of an `n_frames`-frame capture, naming the flags to pass; None otherwise."""
    if p.n_best is not None or not n_frames:
        return None
    n = min(p.n_best_for(n_frames), -(-n_frames // p.window))
    if n >= SHORT_QUEUE:
        return None
    return (f"{what}: the paper's rule (N = 100 per 3 minutes at {p.fps:g} fps, best of each W = {p.window} frames) "
            f"queues at most {n} of its {n_frames} frames; for a capture of a few seconds pass --n-best and "
            f"--window, e.g. --window 2 --n-best {max(SHORT_QUEUE, n_frames // 2)}")


def _count(counts: dict[str, Any], res, det) -> None:
    """Add one capture and hand's frames, triangulations and filter rejections to the round's counts."""
    counts["frames"] += len(det.frame_ids)
    counts["triangulated"] += int((res.tri.valid.sum(axis=1) > 0).sum())
    counts["passed"] += int(res.filters.passed.sum())
    for name, ok in res.filters.ok.items():
        counts["rejected_by"][name] = counts["rejected_by"].get(name, 0) + int((~ok).sum())
    if res.filters.fingers is not None:  # fingers pre-marked rejected in frames that passed
        n_flagged = int(res.filters.fingers.flagged[res.filters.passed].sum())
        counts["fingers_flagged"] = counts.get("fingers_flagged", 0) + n_flagged


def triangulate_capture(store: Store, model_row, capture_id: int, p: BootstrapParams, hand: str):
    """Steps b–c for one capture and hand from the stored detections: (core.bootstrap's ranking, the detections)."""
    rig = store.rig(capture_id)
    cap = store.get_capture(capture_id)
    det = store.get_detections(capture_id, model_row.id, hand=hand)
    body = bodies_on_grid(store, capture_id, det.frame_ids) if cap.has_torso else None
    res = triangulate_and_rank(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig,
                               det.frame_numbers, p, cap.unit_m, body=body)
    return res, det
