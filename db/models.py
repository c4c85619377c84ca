"""SQLAlchemy 2.0 typed models of the mvboot store (schema version `SCHEMA_VERSION`; changes go through db/migrations).

Nothing is ever deleted: verdicts are superseded by newer rows (`supersedes_id`), labels are superseded
(`supersedes_id` on the new row, `superseded` on the old), withdrawn candidates keep their row with
`active = False`. Arrays are `db.arrays.NDArray` columns (raw little-endian bytes, shape on the column).

Hands: `hand` is 0 = right, 1 = left (the hand axis of core/synth's gt/hands2d.npz); `person` is the
subject index within a frame (0 for single-subject captures).
"""

from __future__ import annotations

from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from db.arrays import NDArray

SCHEMA_VERSION = 4  # meta.schema_version at the head revision (db/migrations); 2: a label names its round;
# 3: a reviewer's corrected hand (table correction); 4: a frame labelled in several views at once (frame_label)
P = 21  # keypoints per hand

DECISIONS = ("accept", "reject", "skip")
UNDO = "undo"  # a verdict row that only withdraws the one it supersedes
LABEL_SOURCES = ("manual", "bootstrap", "corrected")
ROUND_SOURCES = ("bootstrap", "corrected")  # labels a round makes: from its accepted hands, as triangulated or as
# a reviewer corrected them (one standing label per image and hand across both)
IMAGE_STATUSES = ("ok", "missing", "corrupt", "size_mismatch", "unchecked")


class RoundStatus(StrEnum):
    """Where a round stands; it moves started → detecting → review → training → finished (training falls back
    to review when it fails)."""

    STARTED = "started"
    DETECTING = "detecting"
    REVIEW = "review"
    TRAINING = "training"
    FINISHED = "finished"


ROUND_STATUSES = tuple(s.value for s in RoundStatus)


def utcnow() -> datetime:
    """Naive UTC now (what every timestamp column holds)."""
    return datetime.now(UTC).replace(tzinfo=None)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Meta(Base):
    """Key/value facts about the database itself; `schema_version` (with alembic_version) is checked on open."""

    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Capture(Base):
    __tablename__ = "capture"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))  # sequence name (calibration_<name>.json)
    root: Mapped[str] = mapped_column(String(1000), unique=True)  # absolute directory; the import key
    kind: Mapped[str] = mapped_column(String(32))  # 'panoptic' | 'synthetic' | 'singles'
    unit: Mapped[str] = mapped_column(String(16), default="cm")  # world unit of calibration and 3D data
    unit_m: Mapped[float] = mapped_column(Float, default=0.01)  # metres per world unit
    calibration_file: Mapped[str | None] = mapped_column(String(1000))  # relative to root
    meta: Mapped[dict[str, Any]] = mapped_column(default=dict)  # e.g. synthetic meta.json
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)


class Camera(Base):
    __tablename__ = "camera"
    __table_args__ = (UniqueConstraint("capture_id", "name"), UniqueConstraint("capture_id", "index"))
    id: Mapped[int] = mapped_column(primary_key=True)
    capture_id: Mapped[int] = mapped_column(ForeignKey("capture.id"), index=True)
    index: Mapped[int] = mapped_column(Integer)  # position in the capture's Rig (view axis V)
    name: Mapped[str] = mapped_column(String(64))  # "PP_NN"
    type: Mapped[str] = mapped_column(String(16), default="hd")
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    K: Mapped[Any] = mapped_column(NDArray("<f8", (3, 3)))
    R: Mapped[Any] = mapped_column(NDArray("<f8", (3, 3)))
    t: Mapped[Any] = mapped_column(NDArray("<f8", (3,)))
    dist: Mapped[Any] = mapped_column(NDArray("<f8", (5,)))


class Frame(Base):
    __tablename__ = "frame"
    __table_args__ = (UniqueConstraint("capture_id", "number"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    capture_id: Mapped[int] = mapped_column(ForeignKey("capture.id"), index=True)
    number: Mapped[int] = mapped_column(Integer)  # the frame number in file names


class Image(Base):
    """One image file. Capture images have a frame and a camera; single (T0) images have neither."""

    __tablename__ = "image"
    __table_args__ = (UniqueConstraint("capture_id", "path"), Index("ix_image_frame_camera", "frame_id",
                                                                     "camera_id"))
    id: Mapped[int] = mapped_column(primary_key=True)
    capture_id: Mapped[int] = mapped_column(ForeignKey("capture.id"), index=True)
    frame_id: Mapped[int | None] = mapped_column(ForeignKey("frame.id"))
    camera_id: Mapped[int | None] = mapped_column(ForeignKey("camera.id"))
    path: Mapped[str] = mapped_column(String(1000))  # relative to the capture root
    width: Mapped[int | None] = mapped_column(Integer)
    height: Mapped[int | None] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="ok")  # IMAGE_STATUSES
    message: Mapped[str | None] = mapped_column(Text)  # why it is not 'ok'
    checked_at: Mapped[datetime | None] = mapped_column(DateTime)
    extra: Mapped[dict[str, Any]] = mapped_column(default=dict)  # e.g. a single's hand, azimuth, hand_size_px


class Hand3D(Base):
    """3D hand keypoints of a frame from the capture's own files (Panoptic hdHand3d or synthetic gt)."""

    __tablename__ = "hand3d"
    __table_args__ = (UniqueConstraint("frame_id", "person", "hand", "source"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"), index=True)
    person: Mapped[int] = mapped_column(Integer, default=0)  # Panoptic person id; 0 for synthetic
    hand: Mapped[int] = mapped_column(Integer)  # 0 right, 1 left
    source: Mapped[str] = mapped_column(String(32))  # 'panoptic' | 'synthetic'
    points: Mapped[Any] = mapped_column(NDArray("<f8", (P, 3)))  # world units of the capture
    score: Mapped[Any | None] = mapped_column(NDArray("<f4", (P,)))  # Panoptic averageScore
    reproj_error: Mapped[Any | None] = mapped_column(NDArray("<f4", (P,)))  # Panoptic averageReproError
    extra: Mapped[dict[str, Any]] = mapped_column(default=dict)  # e.g. Panoptic visibility lists


class Body3D(Base):
    """Panoptic coco19 body joints of a frame: (19, 4) = x, y, z, confidence, as in the file."""

    __tablename__ = "body3d"
    __table_args__ = (UniqueConstraint("frame_id", "body_id"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"), index=True)
    body_id: Mapped[int] = mapped_column(Integer)
    joints: Mapped[Any] = mapped_column(NDArray("<f4", (19, 4)))


class Hand2DGT(Base):
    """Synthetic ground truth per image and hand (gt/hands2d.npz)."""

    __tablename__ = "hand2d_gt"
    __table_args__ = (UniqueConstraint("image_id", "hand"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    image_id: Mapped[int] = mapped_column(ForeignKey("image.id"), index=True)
    hand: Mapped[int] = mapped_column(Integer)
    points: Mapped[Any] = mapped_column(NDArray("<f4", (P, 2)))
    visible: Mapped[Any] = mapped_column(NDArray("|b1", (P,)))
    in_image: Mapped[Any] = mapped_column(NDArray("|b1", (P,)))
    azimuth_deg: Mapped[float | None] = mapped_column(Float)
    elevation_deg: Mapped[float | None] = mapped_column(Float)
    hand_size_px: Mapped[float | None] = mapped_column(Float)  # PCK normalising length in this view


class Model(Base):
    __tablename__ = "model"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    path: Mapped[str | None] = mapped_column(String(1000))  # checkpoint
    architecture: Mapped[str | None] = mapped_column(String(200))
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("model.id"))
    training_set: Mapped[dict[str, Any]] = mapped_column(default=dict)  # description of what it was trained on
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Round(Base):
    __tablename__ = "round"
    id: Mapped[int] = mapped_column(primary_key=True)
    index: Mapped[int] = mapped_column(Integer, unique=True)
    model_in_id: Mapped[int | None] = mapped_column(ForeignKey("model.id"))
    model_out_id: Mapped[int | None] = mapped_column(ForeignKey("model.id"))
    status: Mapped[str] = mapped_column(String(32), default=RoundStatus.STARTED.value)  # ROUND_STATUSES
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    counts: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)


class Detection(Base):
    __tablename__ = "detection"
    __table_args__ = (UniqueConstraint("model_id", "image_id", "person", "hand"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    model_id: Mapped[int] = mapped_column(ForeignKey("model.id"))
    image_id: Mapped[int] = mapped_column(ForeignKey("image.id"), index=True)
    person: Mapped[int] = mapped_column(Integer, default=0)
    hand: Mapped[int] = mapped_column(Integer, default=0)
    keypoints: Mapped[Any] = mapped_column(NDArray("<f4", (P, 2)))  # full-image pixels
    confidence: Mapped[Any] = mapped_column(NDArray("<f4", (P,)))
    box: Mapped[Any | None] = mapped_column(NDArray("<f4", (4,)))  # crop box x0, y0, x1, y1 (pixels)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Triangulation(Base):
    __tablename__ = "triangulation"
    __table_args__ = (UniqueConstraint("round_id", "frame_id", "person", "hand"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    round_id: Mapped[int] = mapped_column(ForeignKey("round.id"), index=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"), index=True)
    person: Mapped[int] = mapped_column(Integer, default=0)
    hand: Mapped[int] = mapped_column(Integer, default=0)
    points: Mapped[Any] = mapped_column(NDArray("<f8", (P, 3)))  # world units; NaN where not triangulated
    inliers: Mapped[Any] = mapped_column(NDArray("|b1", (None, P)))  # (V, 21), V = the capture's rig order
    reproj_error: Mapped[Any] = mapped_column(NDArray("<f4", (P,)))  # mean over inliers, px
    residuals: Mapped[Any | None] = mapped_column(NDArray("<f4", (None, P)))  # (V, 21) px, NaN where no detection
    score: Mapped[float] = mapped_column(Float)
    passed: Mapped[bool] = mapped_column(Boolean)  # every filter passed
    filters: Mapped[dict[str, Any]] = mapped_column(default=dict)  # {name: {"ok": bool, "value": .., "reason": ..}}
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Candidate(Base):
    """One entry of a round's N-best review queue, with a reviewer lease.

    `decision` mirrors the standing verdict (None = still to review); the verdict table is the record.
    """

    __tablename__ = "candidate"
    __table_args__ = (UniqueConstraint("round_id", "frame_id", "person", "hand"),
                      Index("ix_candidate_queue", "round_id", "active", "decision", "rank"))
    id: Mapped[int] = mapped_column(primary_key=True)
    round_id: Mapped[int] = mapped_column(ForeignKey("round.id"))
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"))
    person: Mapped[int] = mapped_column(Integer, default=0)
    hand: Mapped[int] = mapped_column(Integer, default=0)
    triangulation_id: Mapped[int | None] = mapped_column(ForeignKey("triangulation.id"))
    rank: Mapped[int] = mapped_column(Integer)  # 0 = best
    active: Mapped[bool] = mapped_column(Boolean, default=True)  # False: withdrawn by a later set_candidates
    decision: Mapped[str | None] = mapped_column(String(16))
    lease_reviewer: Mapped[str | None] = mapped_column(String(200))
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Verdict(Base):
    """A reviewer's decision on a candidate. Never deleted: a newer row supersedes it (undo = decision 'undo')."""

    __tablename__ = "verdict"
    id: Mapped[int] = mapped_column(primary_key=True)
    candidate_id: Mapped[int] = mapped_column(ForeignKey("candidate.id"), index=True)
    reviewer: Mapped[str] = mapped_column(String(200), index=True)
    decision: Mapped[str] = mapped_column(String(16))  # DECISIONS or UNDO
    rejected_fingers: Mapped[dict[str, Any]] = mapped_column(default=dict)  # {finger name: reason}
    reason: Mapped[str | None] = mapped_column(Text)
    seconds: Mapped[float | None] = mapped_column(Float)  # time the reviewer spent
    supersedes_id: Mapped[int | None] = mapped_column(ForeignKey("verdict.id"), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Correction(Base):
    """A reviewer's corrected 3D hand: the joints they clicked (view, joint, pixel) and the hand re-triangulated
    with them (core.correction), stored with the accept verdict that takes it. The candidate's triangulation and the
    detections it came from are left as they were: they are the correction's lineage."""

    __tablename__ = "correction"
    id: Mapped[int] = mapped_column(primary_key=True)
    verdict_id: Mapped[int] = mapped_column(ForeignKey("verdict.id"), unique=True)
    triangulation_id: Mapped[int] = mapped_column(ForeignKey("triangulation.id"))  # the hand it corrects
    points: Mapped[Any] = mapped_column(NDArray("<f8", (P, 3)))  # world units; NaN where not triangulated
    inliers: Mapped[Any] = mapped_column(NDArray("|b1", (None, P)))  # (V, 21): clicked views are inliers
    residuals: Mapped[Any] = mapped_column(NDArray("<f4", (None, P)))  # (V, 21) px against click or detection
    reproj_error: Mapped[Any] = mapped_column(NDArray("<f4", (P,)))
    clicks: Mapped[Any] = mapped_column(NDArray("<f4", (None, P, 2)))  # (V, 21, 2) px; NaN where not clicked
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class FrameLabel(Base):
    """A person's T0 labels of one hand on every view of a multiview frame (Annotate): the joints they clicked and
    dropped, the joints triangulated through the clicks, and the labels (one per view) that gave. A frame labelled
    again gets a new row; its labels supersede the old ones."""

    __tablename__ = "frame_label"
    id: Mapped[int] = mapped_column(primary_key=True)
    frame_id: Mapped[int] = mapped_column(ForeignKey("frame.id"), index=True)
    person: Mapped[int] = mapped_column(Integer, default=0)
    hand: Mapped[int] = mapped_column(Integer)
    points: Mapped[Any] = mapped_column(NDArray("<f8", (P, 3)))  # world units; NaN where clicked in < 2 views
    clicks: Mapped[Any] = mapped_column(NDArray("<f4", (None, P, 2)))  # (V, 21, 2) px; NaN where not clicked
    dropped: Mapped[Any] = mapped_column(NDArray("|b1", (None, P)))  # (V, 21): hidden there, says the person
    label_ids: Mapped[list[int]] = mapped_column(JSON, default=list)
    created_by: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Label(Base):
    """Training keypoints of one hand in one image. Superseded labels stay, with `superseded = True`."""

    __tablename__ = "label"
    __table_args__ = (Index("ix_label_active", "superseded", "source", "round_index"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    image_id: Mapped[int] = mapped_column(ForeignKey("image.id"), index=True)
    person: Mapped[int] = mapped_column(Integer, default=0)
    hand: Mapped[int] = mapped_column(Integer, default=0)
    keypoints: Mapped[Any] = mapped_column(NDArray("<f4", (P, 2)))
    weight: Mapped[Any] = mapped_column(NDArray("<f4", (P,)))
    visible: Mapped[Any] = mapped_column(NDArray("|b1", (P,)))
    source: Mapped[str] = mapped_column(String(16))  # LABEL_SOURCES
    round_index: Mapped[int | None] = mapped_column(Integer)  # the round k that made it (ROUND_SOURCES)
    triangulation_id: Mapped[int | None] = mapped_column(ForeignKey("triangulation.id"))
    verdict_id: Mapped[int | None] = mapped_column(ForeignKey("verdict.id"))
    created_by: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    supersedes_id: Mapped[int | None] = mapped_column(ForeignKey("label.id"))
    superseded: Mapped[bool] = mapped_column(Boolean, default=False)
    superseded_reason: Mapped[str | None] = mapped_column(Text)
