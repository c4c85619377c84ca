"""The store's plain results: numpy arrays on the capture's (F, V) grid and small records, free of any session
(safe to keep after the transaction that read them has ended)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from datetime import datetime
from typing import Any

import numpy as np

from core.correction import CorrectedHand
from core.triangulate import Triangulation
from db.models import P


@dataclass
class ImageGrid:
    """The images of a capture on its (F, V) grid. `image_ids` is -1 where no row exists."""

    frame_ids: np.ndarray  # (F,)
    frame_numbers: np.ndarray  # (F,)
    camera_names: list[str]  # (V,)
    image_ids: np.ndarray  # (F, V) int64
    ok: np.ndarray  # (F, V) bool: status 'ok'
    paths: list[list[str | None]]  # [F][V] absolute paths
    status: list[list[str | None]]  # [F][V]


def record_of(cls, row):
    """The storage-free record `cls` of an ORM row (None stays None): its fields copied by name."""
    return None if row is None else cls(**{f.name: getattr(row, f.name) for f in fields(cls)})


@dataclass
class CaptureInfo:
    """A capture as stored: its images live under `root`; `unit_m` metres per world unit (`unit` its name)."""

    id: int
    name: str
    root: str
    kind: str  # 'panoptic' | 'synthetic' | 'singles' | 'images'
    unit: str
    unit_m: float
    calibration_file: str | None
    meta: dict[str, Any]
    created_at: datetime
    updated_at: datetime

    def __post_init__(self) -> None:
        self.unit_m = float(self.unit_m or 0.01)  # a capture stored without a scale is taken to be in centimetres

    @property
    def has_torso(self) -> bool:
        """Whether the people in it have a torso and head that can hide a hand (`meta["has_torso"]`, else every
        kind but 'synthetic': the synthetic renderer draws the forearm and no body)."""
        value = (self.meta or {}).get("has_torso")
        return bool(value) if isinstance(value, bool) else self.kind != "synthetic"


@dataclass
class ModelInfo:
    """A registered detector: its checkpoint `path`, what it was trained on (with the file's sha256) and its
    metrics."""

    id: int
    name: str
    path: str | None
    architecture: str | None
    parent_id: int | None
    training_set: dict[str, Any]
    metrics: dict[str, Any]
    created_at: datetime


@dataclass
class RoundInfo:
    """One round of the loop: the model it detects with, the model it made, its status, parameters, counts and
    metrics. Rounds are known by their `index` everywhere (the store's methods take it)."""

    index: int
    model_in_id: int | None
    model_out_id: int | None
    status: str
    params: dict[str, Any]
    counts: dict[str, Any]
    metrics: dict[str, Any]
    created_at: datetime
    updated_at: datetime


@dataclass
class ImageRow:
    id: int
    capture_id: int
    frame_id: int | None
    frame_number: int | None
    camera_index: int | None
    camera_name: str | None
    path: str  # absolute
    width: int | None
    height: int | None
    status: str
    message: str | None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class DetectionArrays:
    """Detections of one model on a capture's (F, V) grid; NaN keypoints/boxes and 0 confidence where missing."""

    frame_ids: np.ndarray  # (F,)
    frame_numbers: np.ndarray  # (F,)
    image_ids: np.ndarray  # (F, V), -1 where no image row
    keypoints: np.ndarray  # (F, V, 21, 2) float32
    confidence: np.ndarray  # (F, V, 21) float32
    boxes: np.ndarray  # (F, V, 4) float32
    found: np.ndarray  # (F, V) bool: a detection row exists


@dataclass
class StoredTriangulations:
    """N triangulated hands of a round as stored: the keys of each row, the geometry (a core `Triangulation` over
    the N rows, V the capture's views; n_inliers derived from the inliers, no refit views) and the paper's scores.
    Reprojection errors and residuals are stored as float32 and read back as float64."""

    ids: np.ndarray  # (N,) triangulation ids
    frame_ids: np.ndarray  # (N,)
    frame_numbers: np.ndarray  # (N,)
    capture_ids: np.ndarray  # (N,)
    persons: np.ndarray  # (N,)
    hands: np.ndarray  # (N,) index into core.skeleton.HANDS
    tri: Triangulation  # points3d (N, 21, 3), inliers (N, V, 21), reproj_error (N, 21), residuals (N, V, 21)
    scores: np.ndarray  # (N,) Eq. 7
    passed: np.ndarray  # (N,) bool: every filter passed
    filters: list[dict[str, Any]]  # per row {filter name: {"ok", "value", "reason"}}

    def __len__(self) -> int:
        return len(self.ids)

    def rows(self, sel: np.ndarray | Sequence[int]) -> StoredTriangulations:
        """The same record for a subset of rows (`sel`: indices or a boolean mask over N), in `sel`'s order."""
        sel = np.asarray(sel)
        if sel.dtype == bool and sel.shape != (len(self),):
            raise ValueError(f"rows: a mask needs {len(self)} values, got shape {sel.shape}")
        idx = np.flatnonzero(sel) if sel.dtype == bool else sel.astype(np.int64).ravel()
        return StoredTriangulations(self.ids[idx], self.frame_ids[idx], self.frame_numbers[idx],
                                    self.capture_ids[idx], self.persons[idx], self.hands[idx], self.tri.frames(idx),
                                    self.scores[idx], self.passed[idx], [self.filters[i] for i in idx])


@dataclass
class CandidateInfo:
    id: int
    round_index: int
    capture_id: int
    frame_id: int
    frame_number: int
    person: int
    hand: int
    rank: int
    triangulation_id: int | None
    decision: str | None
    lease_reviewer: str | None
    lease_expires_at: datetime | None
    verdict_id: int | None = None  # head of the verdict chain (undo rows included): the state a verdict is based on


@dataclass
class StandingVerdict:
    verdict_id: int
    candidate_id: int
    frame_id: int
    person: int
    hand: int
    triangulation_id: int | None
    decision: str
    rejected_fingers: dict[str, Any]
    reason: str | None
    reviewer: str
    seconds: float | None
    created_at: datetime
    corrected: bool = False  # the reviewer corrected the hand: `Store.corrections` gives it


@dataclass
class StoredCorrection:
    """A reviewer's corrected hand as stored with its accept verdict; `triangulation_id` the hand it corrects."""

    verdict_id: int
    triangulation_id: int
    hand: CorrectedHand


@dataclass
class LabelArrays:
    """Training labels (not superseded, on 'ok' images)."""

    label_ids: np.ndarray  # (N,)
    image_ids: np.ndarray  # (N,)
    paths: list[str]  # absolute
    sizes: np.ndarray  # (N, 2) width, height
    persons: np.ndarray
    hands: np.ndarray
    keypoints: np.ndarray  # (N, 21, 2)
    weight: np.ndarray  # (N, 21)
    visible: np.ndarray  # (N, 21) bool
    sources: list[str]
    round_index: np.ndarray  # (N,), -1 for manual labels
    triangulation_ids: np.ndarray  # (N,), -1 where none
    verdict_ids: np.ndarray  # (N,), -1 where none
    camera_names: list[str | None] = field(default_factory=list)
    frame_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (N,), -1: a single image


def empty_labels() -> LabelArrays:
    z = np.zeros(0, dtype=np.int64)
    return LabelArrays(z, z, [], np.zeros((0, 2), np.int64), z, z, np.zeros((0, P, 2), np.float32),
                       np.zeros((0, P), np.float32), np.zeros((0, P), bool), [], z, z, z, [], z)
