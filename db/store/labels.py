"""Training labels: T0 (manual) and each round's bootstrap labels, superseded (never deleted) when replaced."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from db.arrays import decode_many, raw
from db.engine import StoreError
from db.models import LABEL_SOURCES, ROUND_SOURCES, Camera, Capture, FrameLabel, Image, Label, P, utcnow
from db.store.base import StoreCore
from db.store.records import LabelArrays, empty_labels
from db.store.values import check_shape, chunks, hand_slot, hand_slots, optional_ids, per_row


def _standing_labels(s: Session, image_ids: Iterable[int], source: str, round_index: int | None
                     ) -> dict[tuple[int, int, int], Label]:
    """{(image, person, hand): the standing label of that source and round} for these images; a round's labels
    (ROUND_SOURCES: as triangulated or as corrected) stand one per image and hand, whichever source."""
    standing: dict[tuple[int, int, int], Label] = {}
    sources = list(ROUND_SOURCES) if source in ROUND_SOURCES else [source]
    for chunk in chunks(sorted(set(image_ids))):
        q = select(Label).where(Label.image_id.in_(chunk), Label.superseded.is_(False), Label.source.in_(sources))
        q = q.where(Label.round_index.is_(None) if round_index is None else Label.round_index == round_index)
        standing.update({(lb.image_id, lb.person, lb.hand): lb for lb in s.scalars(q)})
    return standing


class LabelsArea(StoreCore):
    """Adding, retiring and reading labels."""

    def add_labels(self, image_ids: Sequence[int] | np.ndarray, keypoints: np.ndarray, weights: np.ndarray,
                   visible: np.ndarray | None = None, *, source: str, round_index: int | None = None,
                   triangulation_ids: Sequence[int | None] | None = None,
                   verdict_ids: Sequence[int | None] | None = None, created_by: str | None = None,
                   hands: int | Sequence[int] = 0, persons: int | Sequence[int] = 0) -> list[int]:
        """Add N labels: keypoints (N, 21, 2) pixels, weights (N, 21), visible (N, 21) (default weights > 0).

        source 'manual' (T0), or 'bootstrap' / 'corrected' (a round's: from an accepted hand as triangulated or as
        a reviewer corrected it, with round_index k). A standing label of the same image, person,
        hand, source and round is superseded by the new one (kept, flagged); an identical one is reused, so
        rerunning a step adds nothing. One transaction. Returns label ids in input order."""
        if source not in LABEL_SOURCES:
            raise StoreError(f"unknown label source {source!r} (one of {LABEL_SOURCES})")
        if source in ROUND_SOURCES and round_index is None:
            raise StoreError(f"{source} labels need round_index")
        image_ids = np.asarray(image_ids, dtype=np.int64).ravel()
        n = len(image_ids)
        kp = np.asarray(keypoints, dtype=np.float32)
        w = np.asarray(weights, dtype=np.float32)
        check_shape("keypoints", kp, (n, P, 2))
        check_shape("weights", w, (n, P))
        vis = w > 0 if visible is None else np.asarray(visible, dtype=bool)
        check_shape("visible", vis, (n, P))
        hands_a, persons_a = hand_slots(hands, n), per_row(persons, n)
        tri, ver = optional_ids(triangulation_ids, n), optional_ids(verdict_ids, n)
        keys = [(int(image_ids[i]), int(persons_a[i]), int(hands_a[i])) for i in range(n)]
        if len(set(keys)) != n:
            raise StoreError("add_labels: an (image, person, hand) appears twice")
        now = utcnow()
        with self.session(write=True) as s:
            standing = _standing_labels(s, (k[0] for k in keys), source, round_index)
            out: list[Label] = []
            replaced: list[tuple[Label, Label]] = []
            for i, key in enumerate(keys):
                old = standing.get(key)
                if old is not None and (np.array_equal(old.keypoints, kp[i], equal_nan=True)
                                        and np.array_equal(old.weight, w[i]) and np.array_equal(old.visible, vis[i])
                                        and old.triangulation_id == tri[i] and old.verdict_id == ver[i]):
                    out.append(old)
                    continue
                new = Label(image_id=key[0], person=key[1], hand=key[2], keypoints=kp[i], weight=w[i],
                            visible=vis[i], source=source, round_index=round_index, triangulation_id=tri[i],
                            verdict_id=ver[i], created_by=created_by, created_at=now,
                            supersedes_id=old.id if old is not None else None, superseded=False)
                s.add(new)
                out.append(new)
                if old is not None:
                    replaced.append((old, new))
            s.flush()
            for old, new in replaced:
                old.superseded = True
                old.superseded_reason = f"superseded by label {new.id}"
            s.flush()
            return [lb.id for lb in out]

    def add_frame_labels(self, frame_id: int, image_ids: Sequence[int], labels, clicks: np.ndarray,
                         dropped: np.ndarray, *, hand: int | str = 0, person: int = 0, created_by: str | None = None
                         ) -> list[int]:
        """T0 labels of one hand on every view of a frame (core.frame_labels.FrameLabels `labels`, views in the
        rig's order, `image_ids` (V,) -1 where a view has no image) and the frame_label row that keeps the clicks
        (V, 21, 2), the drops (V, 21) and the triangulated joints, in one transaction. Views without a weighted
        joint get no label. Returns the label ids (view order, views with a label)."""
        ids = np.asarray(image_ids, np.int64)
        V = len(ids)
        check_shape("clicks", np.asarray(clicks), (V, P, 2))
        check_shape("dropped", np.asarray(dropped), (V, P))
        check_shape("keypoints", np.asarray(labels.keypoints), (V, P, 2))
        use = (ids >= 0) & (np.asarray(labels.weight).sum(axis=-1) > 0)
        with self.transaction() as s:
            out = self.add_labels(ids[use], labels.keypoints[use], labels.weight[use], labels.visible[use],
                                  source="manual", created_by=created_by, hands=hand, persons=person)
            s.add(FrameLabel(frame_id=int(frame_id), person=int(person), hand=hand_slot(hand),
                             points=np.asarray(labels.points3d, np.float64),
                             clicks=np.asarray(clicks, np.float32), dropped=np.asarray(dropped, bool),
                             label_ids=[int(i) for i in out], created_by=created_by, created_at=utcnow()))
        return out

    def frame_label(self, frame_id: int, hand: int | str = 0, person: int = 0) -> FrameLabel | None:
        """The latest frame_label row of a frame's hand (None: never labelled in several views)."""
        with self.session() as s:
            return s.scalar(select(FrameLabel).where(FrameLabel.frame_id == int(frame_id),
                                                     FrameLabel.hand == hand_slot(hand),
                                                     FrameLabel.person == person).order_by(FrameLabel.id.desc())
                            .limit(1))

    def supersede_stale_bootstrap_labels(self, round_index: int, standing_verdict_ids: Iterable[int]) -> int:
        """Supersede (keep, flag) the standing bootstrap labels round `round_index` made whose verdict no longer
        stands — the frame was rejected, undone or judged again since the labels were built. Checked and written in
        one transaction; returns how many were superseded."""
        keep = {int(v) for v in standing_verdict_ids}
        n = 0
        with self.session(write=True) as s:
            rows = s.execute(select(Label.id, Label.verdict_id).where(
                Label.superseded.is_(False), Label.source.in_(ROUND_SOURCES),
                Label.round_index == int(round_index))).all()
            stale: dict[int, list[int]] = {}
            for lid, vid in rows:
                if vid is not None and int(vid) not in keep:
                    stale.setdefault(int(vid), []).append(int(lid))
            for vid, ids in stale.items():
                for chunk in chunks(ids):
                    n += s.execute(update(Label).where(Label.id.in_(chunk)).values(
                        superseded=True, superseded_reason=f"verdict {vid} no longer stands")).rowcount
        return n

    def supersede_labels(self, label_ids: Sequence[int], reason: str) -> int:
        """Take labels out of training without a replacement (kept, flagged superseded with `reason`)."""
        with self.session(write=True) as s:
            n = 0
            for chunk in chunks([int(i) for i in label_ids]):
                n += s.execute(update(Label).where(Label.id.in_(chunk), Label.superseded.is_(False))
                               .values(superseded=True, superseded_reason=reason)).rowcount
            return n

    def manually_labelled_image_ids(self) -> set[int]:
        """Ids of the images with a standing manual (T0) label."""
        with self.session() as s:
            return set(s.scalars(select(Label.image_id).where(Label.source == "manual", Label.superseded.is_(False))))

    def labels_for_image(self, image_id: int, include_superseded: bool = False) -> list[Label]:
        with self.session() as s:
            q = select(Label).where(Label.image_id == image_id)
            if not include_superseded:
                q = q.where(Label.superseded.is_(False))
            return list(s.scalars(q.order_by(Label.id)))

    def training_labels(self, rounds: Iterable[int] = (), *, manual: bool = True,
                        capture_ids: Sequence[int] | None = None) -> LabelArrays:
        """T0 (manual labels, when `manual`) ∪ the labels the given rounds made (bootstrap and corrected); standing
        labels on 'ok' images only. Ordered by label id."""
        rounds = [int(r) for r in rounds]
        conds = []
        if manual:
            conds.append(Label.source == "manual")
        if rounds:
            conds.append(Label.source.in_(ROUND_SOURCES) & Label.round_index.in_(rounds))
        if not conds:
            return empty_labels()
        cond = conds[0] if len(conds) == 1 else conds[0] | conds[1]
        q = (select(Label.id, Label.image_id, Capture.root, Image.path, Image.width, Image.height, Label.person,
                    Label.hand, raw(Label.keypoints), raw(Label.weight), raw(Label.visible), Label.source,
                    Label.round_index, Label.triangulation_id, Label.verdict_id, Camera.name, Image.frame_id)
             .join(Image, Image.id == Label.image_id).join(Capture, Capture.id == Image.capture_id)
             .outerjoin(Camera, Camera.id == Image.camera_id)
             .where(Label.superseded.is_(False), Image.status == "ok", cond).order_by(Label.id))
        if capture_ids is not None:
            q = q.where(Image.capture_id.in_([int(c) for c in capture_ids]))
        with self.session() as s:
            rows = s.execute(q).all()
        if not rows:
            return empty_labels()
        col = lambda k, dt, none=-1: np.array([none if r[k] is None else r[k] for r in rows], dtype=dt)  # noqa: E731
        return LabelArrays(
            label_ids=col(0, np.int64), image_ids=col(1, np.int64), paths=[str(Path(r[2]) / r[3]) for r in rows],
            sizes=np.array([[r[4] or 0, r[5] or 0] for r in rows], dtype=np.int64), persons=col(6, np.int64),
            hands=col(7, np.int64), keypoints=decode_many([r[8] for r in rows], "<f4", (P, 2)),
            weight=decode_many([r[9] for r in rows], "<f4", (P,)),
            visible=decode_many([r[10] for r in rows], "|b1", (P,)), sources=[r[11] for r in rows],
            round_index=col(12, np.int64), triangulation_ids=col(13, np.int64), verdict_ids=col(14, np.int64),
            camera_names=[r[15] for r in rows], frame_ids=col(16, np.int64))
