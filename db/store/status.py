"""What `mvboot status` shows: counts per capture, model, round and label source."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select

from db.models import (
    ROUND_SOURCES,
    SCHEMA_VERSION,
    Body3D,
    Camera,
    Candidate,
    Capture,
    Detection,
    Frame,
    Hand2DGT,
    Hand3D,
    Image,
    Label,
    Model,
    Round,
    Triangulation,
    Verdict,
    utcnow,
)
from db.store.base import StoreCore


class StatusArea(StoreCore):
    """Store-wide counts."""

    def status(self) -> dict[str, Any]:
        """Counts for `mvboot status`: per capture, per model, per round, per label source."""
        with self.session() as s:
            def count(q) -> int:
                return int(s.scalar(q) or 0)

            caps = []
            for cap in s.scalars(select(Capture).order_by(Capture.id)):
                img_status = dict(s.execute(select(Image.status, func.count()).where(Image.capture_id == cap.id)
                                            .group_by(Image.status)).all())
                caps.append({
                    "id": cap.id, "name": cap.name, "kind": cap.kind, "root": cap.root, "unit": cap.unit,
                    "cameras": count(select(func.count()).select_from(Camera).where(Camera.capture_id == cap.id)),
                    "frames": count(select(func.count()).select_from(Frame).where(Frame.capture_id == cap.id)),
                    "images": sum(img_status.values()), "images_by_status": img_status,
                    "hands3d": count(select(func.count()).select_from(Hand3D).join(Frame)
                                     .where(Frame.capture_id == cap.id)),
                    "bodies3d": count(select(func.count()).select_from(Body3D).join(Frame)
                                      .where(Frame.capture_id == cap.id)),
                    "hands2d_gt": count(select(func.count()).select_from(Hand2DGT).join(Image)
                                        .where(Image.capture_id == cap.id)),
                })
            models = []
            for m in s.scalars(select(Model).order_by(Model.id)):
                models.append({"id": m.id, "name": m.name, "architecture": m.architecture, "parent_id": m.parent_id,
                               "path": m.path, "metrics": m.metrics,
                               "detections": count(select(func.count()).select_from(Detection)
                                                   .where(Detection.model_id == m.id))})
            rounds = []
            for r in s.scalars(select(Round).order_by(Round.index)):
                # grouped on the column itself: PostgreSQL does not match two bound coalesce(…, 'open') expressions
                cand_by = {d or "open": int(n) for d, n in s.execute(
                    select(Candidate.decision, func.count())
                    .where(Candidate.round_id == r.id, Candidate.active.is_(True))
                    .group_by(Candidate.decision))}
                now = utcnow()
                leased = count(select(func.count()).select_from(Candidate).where(
                    Candidate.round_id == r.id, Candidate.decision.is_(None), Candidate.lease_expires_at > now))
                rounds.append({
                    "id": r.id, "index": r.index, "status": r.status, "model_in_id": r.model_in_id,
                    "model_out_id": r.model_out_id,
                    "triangulations": count(select(func.count()).select_from(Triangulation)
                                            .where(Triangulation.round_id == r.id)),
                    "passed": count(select(func.count()).select_from(Triangulation)
                                    .where(Triangulation.round_id == r.id, Triangulation.passed.is_(True))),
                    "candidates": sum(cand_by.values()), "by_decision": cand_by, "leased": leased,
                    "verdict_rows": count(select(func.count()).select_from(Verdict).join(Candidate)
                                          .where(Candidate.round_id == r.id)),
                    "labels": count(select(func.count()).select_from(Label).where(
                        Label.source.in_(ROUND_SOURCES), Label.round_index == r.index, Label.superseded.is_(False))),
                    "counts": r.counts, "metrics": r.metrics})
            labels = []
            for src, rnd, sup, n in s.execute(select(Label.source, Label.round_index, Label.superseded, func.count())
                                              .group_by(Label.source, Label.round_index, Label.superseded)
                                              .order_by(Label.source, Label.round_index)):
                labels.append({"source": src, "round_index": rnd, "superseded": bool(sup), "count": int(n)})
            return {"db": self.url, "schema_version": SCHEMA_VERSION, "captures": caps, "models": models,
                    "rounds": rounds, "labels": labels}
