"""Rounds, their triangulations and their review queue (candidates)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import func, select, tuple_, update
from sqlalchemy.orm import Session

from core.triangulate import Triangulation as CoreTriangulation
from db.arrays import decode_many, encode_many, raw
from db.engine import StoreError, upsert
from db.models import ROUND_STATUSES, Candidate, Frame, P, Round, Triangulation, Verdict, utcnow
from db.store.base import StoreCore
from db.store.records import CandidateInfo, RoundInfo, StoredTriangulations, record_of
from db.store.values import check_shape, chunks, hand_slots, jsonable, optional_ids, per_row, set_fields


def verdict_head(s: Session, candidate_id: int) -> int | None:
    """The id of the candidate's latest verdict row (undo rows included), None when it has none."""
    return s.scalar(select(func.max(Verdict.id)).where(Verdict.candidate_id == candidate_id))


def round_id_of(s: Session, round_index: int) -> int:
    """The row id of round `round_index` (callers know a round by its index); StoreError when there is none."""
    rid = s.scalar(select(Round.id).where(Round.index == int(round_index)))
    if rid is None:
        raise StoreError(f"no round {round_index}")
    return int(rid)


def round_key(round_index: int):
    """The row id of round `round_index` as a scalar subquery, for conditions such as `Candidate.round_id ==
    round_key(i)` (no row matches for a round that does not exist)."""
    return select(Round.id).where(Round.index == int(round_index)).scalar_subquery()


def candidate_info(s: Session, cand: Candidate, head: int | None | object = ...) -> CandidateInfo:
    fr = s.get(Frame, cand.frame_id)
    rd = s.get(Round, cand.round_id)
    if head is ...:
        head = verdict_head(s, cand.id)
    return CandidateInfo(cand.id, rd.index, fr.capture_id, cand.frame_id, fr.number,
                         cand.person, cand.hand, cand.rank, cand.triangulation_id, cand.decision,
                         cand.lease_reviewer, cand.lease_expires_at, head)


def _decode_triangulation(round_index: int, rows) -> CoreTriangulation:
    """The geometry of `get_triangulations`' rows (points, inliers, reproj_error, residuals at 6..9); residuals
    NaN where a row has none stored."""
    lens = {len(r[7]) for r in rows}
    if len(lens) > 1:
        raise StoreError(f"round {round_index}: triangulations with different view counts; pass capture_id")
    V = lens.pop() // P if lens else 0
    inliers = decode_many([r[7] for r in rows], "|b1", (V, P))
    res = np.full((len(rows), V, P), np.nan)
    with_res = [i for i, r in enumerate(rows) if r[9] is not None]
    if with_res:
        res[with_res] = decode_many([rows[i][9] for i in with_res], "<f4", (V, P))
    return CoreTriangulation(points3d=decode_many([r[6] for r in rows], "<f8", (P, 3)), inliers=inliers,
                             reproj_error=decode_many([r[8] for r in rows], "<f4", (P,)).astype(np.float64),
                             n_inliers=inliers.sum(axis=1), residuals=res)


class RoundsArea(StoreCore):
    """Rounds, triangulations and candidates."""

    def add_round(self, index: int, *, model_in_id: int | None = None, params: dict[str, Any] | None = None,
                  exist_ok: bool = True) -> RoundInfo:
        """Create round `index` (or return the existing one, unchanged, with exist_ok)."""
        with self.session(write=True) as s:
            r = s.scalar(select(Round).where(Round.index == index))
            if r is not None:
                if not exist_ok:
                    raise StoreError(f"round {index} exists (status {r.status})")
                return record_of(RoundInfo, r)
            r = Round(index=index, model_in_id=model_in_id, params=jsonable(params or {}))
            s.add(r)
            s.flush()
            return record_of(RoundInfo, r)

    def get_round(self, index: int | None = None) -> RoundInfo | None:
        """Round `index`, or (None) the latest round."""
        with self.session() as s:
            if index is not None:
                return record_of(RoundInfo, s.scalar(select(Round).where(Round.index == index)))
            return record_of(RoundInfo, s.scalar(select(Round).order_by(Round.index.desc()).limit(1)))

    def rounds(self) -> list[RoundInfo]:
        with self.session() as s:
            return [record_of(RoundInfo, r) for r in s.scalars(select(Round).order_by(Round.index))]

    def update_round(self, round_index: int, *, status: str | None = None, model_in_id: int | None = None,
                     model_out_id: int | None = None, params: dict[str, Any] | None = None,
                     counts: dict[str, Any] | None = None, metrics: dict[str, Any] | None = None,
                     merge: bool = True) -> RoundInfo:
        """Set the given fields; dicts are merged into the stored ones unless merge=False."""
        if status is not None and status not in ROUND_STATUSES:
            raise StoreError(f"round status {status!r}: expected one of {', '.join(ROUND_STATUSES)}")
        with self.session(write=True) as s:
            r = s.get(Round, round_id_of(s, round_index))
            status = None if status is None else str(status)  # the plain value, not the enum member
            set_fields(r, {"status": status, "model_in_id": model_in_id, "model_out_id": model_out_id},
                        {"params": params, "counts": counts, "metrics": metrics}, merge)
            s.flush()
            return record_of(RoundInfo, r)

    def add_triangulations(self, round_index: int, frame_ids: Sequence[int] | np.ndarray, tri: CoreTriangulation,
                           scores: Sequence[float] | np.ndarray, passed: Sequence[bool] | np.ndarray,
                           filters: Sequence[dict[str, Any]] | None = None, *, hands: int | Sequence[int] = 0,
                           persons: int | Sequence[int] = 0, replace: bool = True) -> list[int]:
        """Store N triangulated hands of a round: `tri` a core Triangulation over N rows (points3d (N, 21, 3) world
        units, inliers (N, V, 21), reproj_error (N, 21) px, residuals (N, V, 21) px), one frame id, person and
        hand per row, scores (N,), passed (N,), filters: per row {filter name: {"ok": bool, "value": number,
        "reason": str}}. `get_triangulations` reads back the same. Returns ids in input order.

        An existing row for (round, frame, person, hand) is overwritten when `replace` (refused when that
        frame's candidate already has a verdict: start a new round instead), else kept."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64).ravel()
        n = len(frame_ids)
        pts = np.asarray(tri.points3d, dtype=np.float64)
        inl = np.asarray(tri.inliers, dtype=bool)
        err = np.asarray(tri.reproj_error, dtype=np.float32)
        res = np.asarray(tri.residuals, dtype=np.float32)
        sc = np.asarray(scores, dtype=np.float64).ravel()
        ok = np.asarray(passed, dtype=bool).ravel()
        check_shape("points3d", pts, (n, P, 3))
        check_shape("inliers", inl, (n, None, P))
        check_shape("reproj_error", err, (n, P))
        check_shape("residuals", res, inl.shape)
        if sc.shape != (n,) or ok.shape != (n,):
            raise StoreError(f"scores and passed need {n} values")
        filters = list(filters) if filters is not None else [{} for _ in range(n)]
        if len(filters) != n:
            raise StoreError(f"filters needs {n} entries")
        hands_a, persons_a = hand_slots(hands, n), per_row(persons, n)
        pb, ib, eb = encode_many(pts, "<f8"), encode_many(inl, "|b1"), encode_many(err, "<f4")
        rb = encode_many(res, "<f4")
        now = utcnow()
        keys = [(int(frame_ids[i]), int(persons_a[i]), int(hands_a[i])) for i in range(n)]
        with self.session(write=True) as s:
            round_id = round_id_of(s, round_index)
            rows = [{"round_id": round_id, "frame_id": int(frame_ids[i]), "person": int(persons_a[i]),
                     "hand": int(hands_a[i]), "points": pb[i], "inliers": ib[i], "reproj_error": eb[i],
                     "residuals": rb[i], "score": float(sc[i]), "passed": bool(ok[i]),
                     "filters": jsonable(filters[i]), "created_at": now} for i in range(n)]
            if replace:
                reviewed = set()
                for chunk in chunks(keys):
                    reviewed |= set(s.execute(
                        select(Candidate.frame_id, Candidate.person, Candidate.hand)
                        .where(Candidate.round_id == round_id,
                               tuple_(Candidate.frame_id, Candidate.person, Candidate.hand).in_(chunk),
                               Candidate.id.in_(select(Verdict.candidate_id)))).all())
                if reviewed:
                    raise StoreError(f"round {round_index}: {len(reviewed)} of these frames already have verdicts "
                                     f"(e.g. frame id {next(iter(reviewed))[0]}); their triangulations are kept. "
                                     "Start a new round, or pass replace=False")
            upsert(s, Triangulation, rows, ["round_id", "frame_id", "person", "hand"],
                    ["points", "inliers", "reproj_error", "residuals", "score", "passed", "filters", "created_at"]
                    if replace else [])
            have = {}
            for chunk in chunks(keys):
                have.update({(f, p, h): i for i, f, p, h in s.execute(
                    select(Triangulation.id, Triangulation.frame_id, Triangulation.person, Triangulation.hand)
                    .where(Triangulation.round_id == round_id,
                           tuple_(Triangulation.frame_id, Triangulation.person, Triangulation.hand).in_(chunk)))})
        return [have[k] for k in keys]

    def get_triangulations(self, round_index: int, *, capture_id: int | None = None, ids: Sequence[int] | None = None,
                           passed_only: bool = False) -> StoredTriangulations:
        """A round's triangulations (optionally of one capture, or by id), ordered by capture, frame, person, hand.
        All rows must share the view count V (true within one capture)."""
        q = (select(Triangulation.id, Triangulation.frame_id, Frame.number, Frame.capture_id, Triangulation.person,
                    Triangulation.hand, raw(Triangulation.points), raw(Triangulation.inliers),
                    raw(Triangulation.reproj_error), raw(Triangulation.residuals), Triangulation.score,
                    Triangulation.passed, Triangulation.filters)
             .join(Frame, Frame.id == Triangulation.frame_id).join(Round, Round.id == Triangulation.round_id)
             .where(Round.index == int(round_index)))
        if capture_id is not None:
            q = q.where(Frame.capture_id == capture_id)
        if ids is not None:
            q = q.where(Triangulation.id.in_([int(i) for i in ids]))
        if passed_only:
            q = q.where(Triangulation.passed.is_(True))
        q = q.order_by(Frame.capture_id, Frame.number, Triangulation.person, Triangulation.hand)
        with self.session() as s:
            rows = s.execute(q).all()
        col = lambda k, dt: np.array([r[k] for r in rows], dtype=dt)  # noqa: E731
        return StoredTriangulations(
            ids=col(0, np.int64), frame_ids=col(1, np.int64), frame_numbers=col(2, np.int64),
            capture_ids=col(3, np.int64), persons=col(4, np.int64), hands=col(5, np.int64),
            tri=_decode_triangulation(round_index, rows), scores=col(10, np.float64), passed=col(11, bool),
            filters=[r[12] for r in rows])

    def set_candidates(self, round_index: int, frame_ids: Sequence[int] | np.ndarray,
                       ranks: Sequence[int] | np.ndarray | None = None, *, hands: int | Sequence[int] = 0,
                       persons: int | Sequence[int] = 0,
                       triangulation_ids: Sequence[int | None] | None = None) -> list[int]:
        """Make these (frame, person, hand) the round's review queue (rank 0 first; default input order).

        Idempotent: existing candidates keep their id, verdicts and lease and get the new rank; unreviewed
        candidates not in the list are withdrawn (active = False, never deleted). Returns ids in input order."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64).ravel()
        n = len(frame_ids)
        ranks_a = np.arange(n) if ranks is None else np.asarray(ranks, dtype=np.int64).ravel()
        if ranks_a.shape != (n,):
            raise StoreError(f"ranks needs {n} values")
        hands_a, persons_a = hand_slots(hands, n), per_row(persons, n)
        tri = optional_ids(triangulation_ids, n)
        keys = [(int(frame_ids[i]), int(persons_a[i]), int(hands_a[i])) for i in range(n)]
        if len(set(keys)) != n:
            raise StoreError("set_candidates: a (frame, person, hand) appears twice")
        with self.session(write=True) as s:
            round_id = round_id_of(s, round_index)
            rows = [{"round_id": round_id, "frame_id": k[0], "person": k[1], "hand": k[2], "rank": int(ranks_a[i]),
                     "triangulation_id": tri[i], "active": True, "created_at": utcnow()} for i, k in enumerate(keys)]
            existing = {(f, p, h): i for i, f, p, h in s.execute(
                select(Candidate.id, Candidate.frame_id, Candidate.person, Candidate.hand)
                .where(Candidate.round_id == round_id))}
            withdraw = [cid for k, cid in existing.items() if k not in set(keys)]
            for chunk in chunks(withdraw):
                s.execute(update(Candidate).where(Candidate.id.in_(chunk), Candidate.decision.is_(None))
                          .values(active=False, lease_reviewer=None, lease_expires_at=None))
            upsert(s, Candidate, rows, ["round_id", "frame_id", "person", "hand"],
                    ["rank", "triangulation_id", "active"])
            have = {(f, p, h): i for i, f, p, h in s.execute(
                select(Candidate.id, Candidate.frame_id, Candidate.person, Candidate.hand)
                .where(Candidate.round_id == round_id))}
        return [have[k] for k in keys]

    def candidates(self, round_index: int, *, active_only: bool = True) -> list[CandidateInfo]:
        """The round's queue in rank order, with decision, lease and verdict head (none for a round that does not
        exist)."""
        round_id = round_key(round_index)
        with self.session() as s:
            q = select(Candidate).where(Candidate.round_id == round_id)
            if active_only:
                q = q.where(Candidate.active.is_(True))
            heads = dict(s.execute(select(Verdict.candidate_id, func.max(Verdict.id))
                                   .join(Candidate, Candidate.id == Verdict.candidate_id)
                                   .where(Candidate.round_id == round_id).group_by(Verdict.candidate_id)).all())
            return [candidate_info(s, c, heads.get(c.id))
                    for c in s.scalars(q.order_by(Candidate.rank, Candidate.id))]

    def get_candidate(self, candidate_id: int) -> CandidateInfo | None:
        with self.session() as s:
            c = s.get(Candidate, candidate_id)
            return None if c is None else candidate_info(s, c)
