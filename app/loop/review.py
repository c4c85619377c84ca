"""Verdicts without a person at the review UI: the filters alone (`auto_review`, for headless runs) and, in shadow
mode on synthetic captures, a simulated reviewer judging against the renderer's truth (`simulated_review`)."""

from __future__ import annotations

import numpy as np

from app.loop.common import PipelineError, grid_rows, open_round
from core.shadow_metrics import simulated_finger_rejections
from core.skeleton import FINGER_NAMES
from db.store import Store


def auto_review(store: Store, round_index: int | None = None, reviewer: str = "auto") -> dict[str, int]:
    """Verdicts from the filters alone for every open candidate: accept those that passed, reject the rest. An
    accepted frame's fingers flagged by the per-finger checks (its filter record's "fingers") are rejected, with
    their reasons, so its labels leave them out."""
    rnd = open_round(store, round_index)
    open_c = [c for c in store.candidates(rnd.index) if c.decision is None]
    if not open_c:
        return {"accepted": 0, "rejected": 0, "skipped": 0}
    tris = store.get_triangulations(rnd.index, ids=[c.triangulation_id for c in open_c if c.triangulation_id])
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
    kept = {v.candidate_id: v for v in store.standing_verdicts(rnd.index) if v.verdict_id in mine}
    return {"accepted": sum(v.decision == "accept" for v in kept.values()),
            "rejected": sum(v.decision == "reject" for v in kept.values()),
            "skipped": len(open_c) - len(written),
            "fingers_rejected": sum(len(v.rejected_fingers or {}) for v in kept.values() if v.decision == "accept")}


def simulated_review(store: Store, round_index: int | None = None, max_finger_px: float = 6.0,
                     reviewer: str = "simulated", max_wrong_fingers: int = 2) -> dict[str, int]:
    """Shadow mode's stand-in for the person at the review UI, on synthetic captures: every open candidate is judged
    against the renderer's truth as a person judges the drawn skeleton (simulated_finger_rejections).
    Fingers off by more than `max_finger_px` are rejected; the frame is rejected when the wrist is off or more than
    `max_wrong_fingers` fingers are. The filters are not consulted (a person sees the images)."""
    rnd = open_round(store, round_index)
    open_c = [c for c in store.candidates(rnd.index) if c.decision is None]
    if not open_c:
        return {"accepted": 0, "rejected": 0, "fingers_rejected": 0}
    tris = store.get_triangulations(rnd.index, ids=[c.triangulation_id for c in open_c if c.triangulation_id])
    verdict: dict[int, tuple[str, str, dict[str, str]]] = {}
    for cid in np.unique(tris.capture_ids):
        gt = store.get_gt_hands2d(int(cid))
        if not gt["has"].any():
            raise PipelineError(f"capture {int(cid)} has no ground truth: the simulated reviewer needs a synthetic "
                                "capture (use the review UI or `review --auto`)")
        grid = store.image_grid(int(cid))
        sub = tris.rows(tris.capture_ids == cid)
        rows = grid_rows(grid, sub.frame_ids)
        h = sub.hands.astype(int)
        g2 = gt["points"][rows, :, h].astype(np.float64)  # (n, V, 21, 2)
        vis = gt["visible"][rows, :, h] & gt["in_image"][rows, :, h]
        fingers, wrist = simulated_finger_rejections(store.rig(int(cid)), sub.tri.points3d, g2, vis, max_finger_px)
        why = f"off by > {max_finger_px:g} px (simulated reviewer)"
        for j, tid in enumerate(sub.ids.tolist()):
            bad = {FINGER_NAMES[f]: why for f in np.flatnonzero(fingers[j])}
            if wrist[j] or len(bad) > max_wrong_fingers:
                verdict[tid] = ("reject", f"{'wrist' if wrist[j] else f'{len(bad)} fingers'} {why}", {})
            else:
                verdict[tid] = ("accept", "looks right" if not bad else "some fingers wrong", bad)
    none = ("reject", "nothing triangulated", {})
    chosen = [verdict.get(int(c.triangulation_id), none) if c.triangulation_id else none for c in open_c]
    store.add_verdicts([c.id for c in open_c], reviewer, [d for d, _, _ in chosen], reasons=[r for _, r, _ in chosen],
                       rejected_fingers=[f or None for _, _, f in chosen])
    accepted = [c for c in chosen if c[0] == "accept"]
    return {"accepted": len(accepted), "rejected": len(chosen) - len(accepted),
            "fingers_rejected": sum(len(f) for _, _, f in accepted)}
