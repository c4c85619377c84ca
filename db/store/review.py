"""Review: claiming candidates under a lease, verdicts (a superseding chain, never deleted) and undo."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import timedelta
from typing import Any

import numpy as np
from sqlalchemy import func, select, update

from core.correction import CorrectedHand
from core.skeleton import FINGER_NAMES
from db.engine import LeaseError, StaleVerdictError, StoreError
from db.models import (
    DECISIONS,
    UNDO,
    Candidate,
    Correction,
    Meta,
    P,
    Round,
    RoundStatus,
    Triangulation,
    Verdict,
    utcnow,
)
from db.store.base import StoreCore
from db.store.records import CandidateInfo, StandingVerdict, StoredCorrection
from db.store.rounds import candidate_info, round_key, verdict_head
from db.store.values import chunks, jsonable

# A claim lasts this long without a heartbeat (`renew_lease`); a closed or frozen tab frees its frame soon after.
LEASE_SECONDS = 60.0

# Free text a reviewer types: a few sentences and a name, never megabytes (every row is kept for good).
MAX_REASON = 2000
MAX_REVIEWER = 100


def check_reviewer(reviewer: str) -> None:
    """StoreError when a reviewer name is longer than MAX_REVIEWER characters."""
    if reviewer is not None and len(reviewer) > MAX_REVIEWER:
        raise StoreError(f"reviewer name {reviewer[:20]!r}... is {len(reviewer)} characters: at most {MAX_REVIEWER} "
                         "(not stored)")


def _check_reason(what: str, reason: str | None) -> None:
    if reason is not None and len(str(reason)) > MAX_REASON:
        raise StoreError(f"{what} is {len(str(reason))} characters: at most {MAX_REASON} (not stored)")


def _check_texts(reviewer: str, reason: str | None, fingers: dict[str, Any] | None) -> None:
    check_reviewer(reviewer)
    _check_reason("verdict reason", reason)
    for name, why in (fingers.items() if isinstance(fingers, dict) else ()):
        _check_reason(f"reason for finger {name}", why)


# Verdicts after `round finish` has built a round's labels would be stored and never become labels.
CLOSED = (RoundStatus.TRAINING.value, RoundStatus.FINISHED.value)
FINISH_LOCK = "lock:round_finish:{index}"  # db.store.locks' row while `round finish` runs (before its labels)


def _correction_row(verdict_id: int, triangulation_id: int, V: int, hand: CorrectedHand, now) -> Correction:
    """The row of a corrected hand of a V-view capture, its arrays' shapes checked."""
    arrays = {"points": (hand.points3d, (P, 3)), "inliers": (hand.inliers, (V, P)),
              "residuals": (hand.residuals, (V, P)), "reproj_error": (hand.reproj_error, (P,)),
              "clicks": (hand.clicks, (V, P, 2))}
    for name, (a, shape) in arrays.items():
        if np.shape(a) != shape:
            raise StoreError(f"correction {name}: shape {np.shape(a)}, expected {shape}")
    return Correction(verdict_id=verdict_id, triangulation_id=int(triangulation_id),
                      points=np.asarray(hand.points3d, np.float64), inliers=np.asarray(hand.inliers, bool),
                      residuals=np.asarray(hand.residuals, np.float32),
                      reproj_error=np.asarray(hand.reproj_error, np.float32),
                      clicks=np.asarray(hand.clicks, np.float32), created_at=now)


def lease_free(now):
    """The condition on candidates that nobody holds at `now` (no lease, or an expired one)."""
    return (Candidate.lease_reviewer.is_(None) | Candidate.lease_expires_at.is_(None)
            | (Candidate.lease_expires_at <= now))


def _refuse_closed_rounds(s, round_ids, n: int) -> None:
    """StoreError when one of the rounds is training or finished, or `round finish` holds its lock (it builds the
    labels before the round says training). Read under a share lock (PostgreSQL): a finish that sets the round
    training waits for verdicts being written, and verdicts after it see its status."""
    for rid in sorted({int(r) for r in round_ids}):
        rd = s.get(Round, rid, with_for_update={"read": True}, populate_existing=True)
        if rd is None:
            continue
        unlock = f"if that finish was killed: `mvboot round unlock --round {rd.index}`"
        if rd.status == RoundStatus.FINISHED.value:
            why = "is finished: its verdicts are closed (review the next round: `mvboot round start`)"
        elif rd.status in CLOSED:
            why = f"is training: verdicts are closed while `round finish` trains on its labels ({unlock})"
        elif s.get(Meta, FINISH_LOCK.format(index=rd.index), populate_existing=True) is not None:
            why = f"is being finished: `round finish` is building its labels, so verdicts are closed ({unlock})"
        else:
            continue
        raise StoreError(f"round {rd.index} {why}; {n} verdict(s) not stored")


class ReviewArea(StoreCore):
    """Leases, verdicts and undo."""

    def next_candidate(self, round_index: int, reviewer: str, lease_seconds: float = LEASE_SECONDS
                       ) -> CandidateInfo | None:
        """Claim the best-ranked unreviewed candidate for `reviewer` (atomic; renews the lease); once none is left,
        the skipped ones come back, best-ranked first (a skip defers a frame, it does not judge it).

        A reviewer who already holds a claim gets that same candidate back (a page reload resumes it).
        Candidates leased to someone else are passed over until their lease expires (a client keeps its lease
        alive with `renew_lease`). None when the queue is done."""
        if not reviewer:
            raise StoreError("next_candidate needs a reviewer id")
        check_reviewer(reviewer)
        reviewable = Candidate.decision.is_(None) | (Candidate.decision == "skip")
        order = (Candidate.decision.is_not(None), Candidate.rank, Candidate.id)  # unreviewed first, then skipped
        for _ in range(20):
            with self.session(write=True) as s:
                now = utcnow()
                expires = now + timedelta(seconds=lease_seconds)
                open_q = select(Candidate).where(Candidate.round_id == round_key(round_index),
                                                 Candidate.active.is_(True), reviewable)
                mine = s.scalar(open_q.where(Candidate.lease_reviewer == reviewer).order_by(*order).limit(1))
                if mine is not None:
                    mine.lease_expires_at = expires
                    s.flush()
                    return candidate_info(s, mine)
                free = lease_free(now)
                q = open_q.where(free).order_by(*order).limit(1)
                if s.get_bind().dialect.name == "postgresql":
                    q = q.with_for_update(skip_locked=True)
                cand = s.scalar(q)
                if cand is None:
                    return None
                got = s.execute(update(Candidate).where(Candidate.id == cand.id, reviewable, free)
                                .values(lease_reviewer=reviewer, lease_expires_at=expires)
                                .execution_options(synchronize_session=False)).rowcount
                if got == 1:
                    s.refresh(cand)
                    return candidate_info(s, cand)
        raise StoreError(f"round {round_index}: could not claim a candidate for {reviewer!r} (contention)")

    def renew_lease(self, candidate_id: int, reviewer: str, lease_seconds: float = LEASE_SECONDS) -> bool:
        """Heartbeat: extend `reviewer`'s claim on an undecided candidate. False when the claim is gone (it
        expired and someone else took it, or the candidate was decided meanwhile)."""
        reviewable = Candidate.decision.is_(None) | (Candidate.decision == "skip")
        with self.session(write=True) as s:
            expires = utcnow() + timedelta(seconds=lease_seconds)
            return s.execute(update(Candidate).where(Candidate.id == candidate_id, Candidate.lease_reviewer == reviewer,
                                                     reviewable)
                             .values(lease_expires_at=expires)).rowcount == 1

    def release_candidate(self, candidate_id: int, reviewer: str) -> bool:
        """Give back a claim without a verdict (e.g. the reviewer closed the page). True if it was theirs."""
        with self.session(write=True) as s:
            return s.execute(update(Candidate).where(Candidate.id == candidate_id,
                                                     Candidate.lease_reviewer == reviewer)
                             .values(lease_reviewer=None, lease_expires_at=None)).rowcount == 1

    def add_verdict(self, candidate_id: int, reviewer: str, decision: str, *,
                    rejected_fingers: dict[str, str] | Sequence[str] | None = None, reason: str | None = None,
                    seconds: float | None = None, ignore_lease: bool = False,
                    based_on: int | None | object = ..., correction: CorrectedHand | None = None) -> Verdict:
        """Record and commit a verdict ('accept', 'reject' or 'skip') before returning.

        `based_on`: the candidate's `verdict_id` when the reviewer saw it (None: no verdict yet). When given, the
        verdict is refused with StaleVerdictError if the chain moved on meanwhile (another tab or reviewer decided,
        or an undo), checked inside the write transaction.
        `rejected_fingers` ({finger name: reason} or a list of names; names from core.skeleton.FINGER_NAMES)
        marks fingers as wrong; with 'accept' the rest of the hand is accepted. A verdict on a candidate that
        already has one supersedes it. Refused while another reviewer holds an unexpired lease on it, unless
        ignore_lease. Clears the lease.
        `correction` (with 'accept' only): the hand as the reviewer corrected it (core.correction.correct_hand on
        the candidate's triangulation), stored with the verdict; the round's labels are then built from it."""
        if decision not in DECISIONS:
            raise StoreError(f"unknown decision {decision!r} (one of {DECISIONS})")
        if correction is not None and decision != "accept":
            raise StoreError(f"a corrected hand is stored with an accept, not with {decision!r}")
        fingers: dict[str, Any] = {}
        if rejected_fingers:
            fingers = (dict(rejected_fingers) if isinstance(rejected_fingers, dict)
                       else {f: "" for f in rejected_fingers})
            bad = [f for f in fingers if f not in FINGER_NAMES]
            if bad:
                raise StoreError(f"unknown finger(s) {bad} (one of {FINGER_NAMES})")
        _check_texts(reviewer, reason, fingers)
        with self.session(write=True) as s:
            # the row lock (PostgreSQL; SQLite's BEGIN IMMEDIATE already serialises writers) makes the head check
            # and the new head one step: a second verdict on the same state waits, then finds itself stale
            cand = s.get(Candidate, candidate_id, with_for_update=True)
            if cand is None:
                raise StoreError(f"no candidate with id {candidate_id}")
            _refuse_closed_rounds(s, [cand.round_id], 1)
            now = utcnow()
            if (not ignore_lease and cand.lease_reviewer not in (None, reviewer) and cand.lease_expires_at
                    and cand.lease_expires_at > now):
                raise LeaseError(f"candidate {candidate_id} is leased to {cand.lease_reviewer!r} until "
                                 f"{cand.lease_expires_at.isoformat()}Z")
            head = verdict_head(s, candidate_id)
            if based_on is not ... and head != based_on:
                latest = s.get(Verdict, head) if head is not None else None
                said = (f"{latest.decision} by {latest.reviewer} at {latest.created_at:%H:%M:%S}" if latest
                        else "its verdict was withdrawn")
                raise StaleVerdictError(f"candidate {candidate_id} changed since it was shown ({said}); "
                                        "this verdict was not stored")
            v = Verdict(candidate_id=candidate_id, reviewer=reviewer, decision=decision,
                        rejected_fingers=jsonable(fingers), reason=reason,
                        seconds=None if seconds is None else float(seconds), supersedes_id=head, created_at=now)
            s.add(v)
            cand.decision = decision
            cand.lease_reviewer, cand.lease_expires_at = None, None
            s.flush()
            if correction is not None:
                tri = s.get(Triangulation, cand.triangulation_id) if cand.triangulation_id is not None else None
                if tri is None:
                    raise StoreError(f"candidate {candidate_id}: a correction needs its triangulation")
                s.add(_correction_row(v.id, tri.id, len(tri.inliers), correction, now))
                s.flush()
            return v

    def add_verdicts(self, candidate_ids: Sequence[int], reviewer: str, decisions: Sequence[str], *,
                     reasons: Sequence[str | None] | None = None,
                     rejected_fingers: Sequence[dict[str, str] | None] | None = None,
                     only_open: bool = False) -> list[int]:
        """Many verdicts in one transaction (for `review --auto`); same rules as add_verdict, leases ignored.

        `only_open`: candidates that have a verdict by the time the transaction holds the write lock (a person's,
        or another run's) are skipped, never overridden; the ids returned are those of the verdicts written."""
        n = len(candidate_ids)
        if len(decisions) != n:
            raise StoreError(f"decisions needs {n} values")
        bad = set(decisions) - set(DECISIONS)
        if bad:
            raise StoreError(f"unknown decision(s) {sorted(bad)} (one of {DECISIONS})")
        reasons = list(reasons) if reasons is not None else [None] * n
        fingers = list(rejected_fingers) if rejected_fingers is not None else [None] * n
        for i in range(n):
            _check_texts(reviewer, reasons[i], fingers[i])
        now = utcnow()
        out = []
        with self.session(write=True) as s:
            heads, rounds = {}, set()
            for chunk in chunks(sorted({int(c) for c in candidate_ids})):  # id order: two runs cannot deadlock
                rounds.update(s.scalars(select(Candidate.round_id).where(Candidate.id.in_(chunk))
                                        .order_by(Candidate.id)
                                        .with_for_update()))  # PostgreSQL: decided rows are seen as decided
                heads.update(dict(s.execute(select(Verdict.candidate_id, func.max(Verdict.id))
                                            .where(Verdict.candidate_id.in_(chunk))
                                            .group_by(Verdict.candidate_id)).all()))
            _refuse_closed_rounds(s, rounds, n)
            for i, cid in enumerate(candidate_ids):
                cand = s.get(Candidate, int(cid))
                if cand is None:
                    raise StoreError(f"no candidate with id {cid}")
                if only_open and cand.decision is not None:
                    continue
                v = Verdict(candidate_id=int(cid), reviewer=reviewer, decision=decisions[i],
                            rejected_fingers=jsonable(fingers[i] or {}), reason=reasons[i],
                            supersedes_id=heads.get(int(cid)), created_at=now)
                s.add(v)
                s.flush()
                heads[int(cid)] = v.id
                cand.decision = decisions[i]
                cand.lease_reviewer, cand.lease_expires_at = None, None
                out.append(v.id)
        return out

    def undo_last_verdict(self, reviewer: str, round_index: int | None = None,
                          lease_seconds: float = LEASE_SECONDS) -> Verdict | None:
        """Withdraw `reviewer`'s latest standing verdict with a new 'undo' row that supersedes it. The candidate
        goes back to the queue, leased to `reviewer` (so their next_candidate returns it). Repeated undos walk
        further back. Returns the undo row, or None when there is nothing to undo."""
        with self.session(write=True) as s:
            superseding = select(Verdict.supersedes_id).where(Verdict.supersedes_id.is_not(None))
            q = select(Verdict).where(Verdict.reviewer == reviewer, Verdict.decision != UNDO,
                                      Verdict.id.not_in(superseding))
            if round_index is not None:
                q = q.join(Candidate, Candidate.id == Verdict.candidate_id).where(
                    Candidate.round_id == round_key(round_index))
            for _ in range(20):
                last = s.scalar(q.order_by(Verdict.id.desc()).limit(1))
                if last is None:
                    return None
                # PostgreSQL: lock the frame, then make sure no other verdict or undo moved its chain meanwhile
                s.get(Candidate, last.candidate_id, with_for_update=True)
                if verdict_head(s, last.candidate_id) == last.id:
                    break
            else:
                raise StoreError(f"could not undo {reviewer!r}'s last verdict (contention)")
            # an undo changes what the round's labels are built from: closed like any verdict
            _refuse_closed_rounds(s, [s.get(Candidate, last.candidate_id).round_id], 1)
            now = utcnow()
            undo = Verdict(candidate_id=last.candidate_id, reviewer=reviewer, decision=UNDO,
                           reason=f"undo of verdict {last.id}", supersedes_id=last.id, created_at=now)
            s.add(undo)
            cand = s.get(Candidate, last.candidate_id)
            # one claim per reviewer: the frame they were on goes back to the queue
            s.execute(update(Candidate).where(Candidate.lease_reviewer == reviewer, Candidate.id != cand.id,
                                              Candidate.decision.is_(None))
                      .values(lease_reviewer=None, lease_expires_at=None).execution_options(synchronize_session=False))
            cand.decision = None
            cand.lease_reviewer, cand.lease_expires_at = reviewer, now + timedelta(seconds=lease_seconds)
            s.flush()
            return undo

    def open_candidates(self, round_index: int, limit: int, exclude: int | None = None) -> list[tuple[int, int]]:
        """(candidate id, triangulation id) of the round's next `limit` unreviewed candidates nobody holds, in rank
        order, `exclude` left out (one small query: what a reviewer will likely be given next)."""
        q = (select(Candidate.id, Candidate.triangulation_id)
             .where(Candidate.round_id == round_key(round_index), Candidate.active.is_(True),
                    Candidate.decision.is_(None), Candidate.triangulation_id.is_not(None),
                    Candidate.id != (exclude or -1), lease_free(utcnow()))
             .order_by(Candidate.rank, Candidate.id).limit(int(limit)))
        with self.session() as s:
            return [(int(a), int(b)) for a, b in s.execute(q).all()]

    def queue_counts(self, round_index: int) -> dict[str, int]:
        """The round's active candidates by decision ('open': none yet), with 'total' and 'done' (one query)."""
        with self.session() as s:
            rows = s.execute(select(Candidate.decision, func.count()).where(
                Candidate.round_id == round_key(round_index), Candidate.active.is_(True))
                             .group_by(Candidate.decision)).all()
        out = {"accept": 0, "reject": 0, "skip": 0, "open": 0}
        for d, n in rows:
            out[d or "open"] = out.get(d or "open", 0) + int(n)
        out["total"] = sum(out.values())
        out["done"] = out["total"] - out["open"]
        return out

    def standing_verdicts(self, round_index: int, decisions: Sequence[str] | None = None) -> list[StandingVerdict]:
        """The standing verdict of each reviewed candidate of the round (the latest row of its chain, when that
        is not an undo), in candidate rank order."""
        latest = (select(func.max(Verdict.id).label("vid")).join(Candidate, Candidate.id == Verdict.candidate_id)
                  .where(Candidate.round_id == round_key(round_index)).group_by(Verdict.candidate_id).subquery())
        q = (select(Verdict, Candidate, Correction.id).join(latest, latest.c.vid == Verdict.id)
             .join(Candidate, Candidate.id == Verdict.candidate_id)
             .outerjoin(Correction, Correction.verdict_id == Verdict.id).where(Verdict.decision != UNDO)
             .order_by(Candidate.rank, Candidate.id))
        if decisions is not None:
            q = q.where(Verdict.decision.in_(list(decisions)))
        with self.session() as s:
            return [StandingVerdict(v.id, c.id, c.frame_id, c.person, c.hand, c.triangulation_id, v.decision,
                                     dict(v.rejected_fingers or {}), v.reason, v.reviewer, v.seconds, v.created_at,
                                     corrected=k is not None)
                    for v, c, k in s.execute(q)]

    def corrections(self, verdict_ids: Sequence[int]) -> dict[int, StoredCorrection]:
        """{verdict id: the corrected hand stored with it} for those of `verdict_ids` that carry one."""
        out: dict[int, StoredCorrection] = {}
        with self.session() as s:
            for chunk in chunks(sorted({int(v) for v in verdict_ids})):
                for row in s.scalars(select(Correction).where(Correction.verdict_id.in_(chunk))):
                    clicks = np.asarray(row.clicks, np.float64)
                    hand = CorrectedHand(np.asarray(row.points, np.float64), np.asarray(row.inliers, bool),
                                         np.asarray(row.residuals, np.float64),
                                         np.asarray(row.reproj_error, np.float64), clicks,
                                         changed=np.isfinite(clicks[..., 0]).any(axis=0),
                                         unresolved=np.zeros(clicks.shape[1], bool))
                    out[row.verdict_id] = StoredCorrection(row.verdict_id, row.triangulation_id, hand)
        return out

    def verdict_history(self, candidate_id: int) -> list[Verdict]:
        """Every verdict row of a candidate, oldest first (the audit trail)."""
        with self.session() as s:
            return list(s.scalars(select(Verdict).where(Verdict.candidate_id == candidate_id).order_by(Verdict.id)))
