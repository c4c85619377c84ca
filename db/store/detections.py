"""Detectors (models: checkpoints and their lineage) and their detections on the capture's (F, V) grid."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from db.arrays import decode_many, encode_many, raw
from db.engine import StoreError, upsert
from db.models import Detection, Image, Model, P, utcnow
from db.store.captures import CapturesArea
from db.store.records import DetectionArrays, ModelInfo, record_of
from db.store.values import check_shape, hand_slot, hand_slots, jsonable, per_row, set_fields

SHA256_KEY = "sha256"  # in model.training_set: the checkpoint file's digest when it was registered


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _with_digest(training_set: dict[str, Any] | None, path: str | None) -> dict[str, Any]:
    """`training_set` with the sha256 of the file at `path` (when there is one), so a file changed after its
    registration is told apart at load."""
    out = dict(training_set or {})
    if path and Path(path).is_file():
        out[SHA256_KEY] = file_sha256(path)
    return out


class DetectionsArea(CapturesArea):
    """Models and detections."""

    def add_model(self, name: str, *, path: str | None = None, architecture: str | None = None,
                  parent_id: int | None = None, training_set: dict[str, Any] | None = None,
                  metrics: dict[str, Any] | None = None, exist_ok: bool = True) -> ModelInfo:
        """Register a detector checkpoint (its file's sha256 goes into `training_set["sha256"]`). With exist_ok,
        an existing model of that name is returned unchanged."""
        digest = _with_digest(training_set, path)  # read before the write transaction
        with self.session(write=True) as s:
            m = s.scalar(select(Model).where(Model.name == name))
            if m is not None:
                if not exist_ok:
                    raise StoreError(f"a model named {name!r} exists (id {m.id})")
                return record_of(ModelInfo, m)
            m = Model(name=name, path=path, architecture=architecture, parent_id=parent_id,
                      training_set=jsonable(digest), metrics=jsonable(metrics or {}))
            s.add(m)
            s.flush()
            return record_of(ModelInfo, m)

    def get_model(self, key: int | str) -> ModelInfo | None:
        with self.session() as s:
            if isinstance(key, int):
                return record_of(ModelInfo, s.get(Model, key))
            return record_of(ModelInfo, s.scalar(select(Model).where(Model.name == key)))

    def models(self) -> list[ModelInfo]:
        with self.session() as s:
            return [record_of(ModelInfo, m) for m in s.scalars(select(Model).order_by(Model.id))]

    def update_model(self, model_id: int, *, path: str | None = None, architecture: str | None = None,
                     training_set: dict[str, Any] | None = None, metrics: dict[str, Any] | None = None,
                     merge: bool = True) -> ModelInfo:
        """Set the given fields; dicts are merged into the stored ones unless merge=False. A new `path` records its
        file's sha256 anew."""
        if path is not None:
            training_set = _with_digest(training_set, path)
        with self.session(write=True) as s:
            m = s.get(Model, model_id)
            if m is None:
                raise StoreError(f"no model with id {model_id}")
            if path is not None and SHA256_KEY not in training_set:
                training_set = {**training_set, SHA256_KEY: None}  # a path without a file: no stale digest
            set_fields(m, {"path": path, "architecture": architecture},
                        {"training_set": training_set, "metrics": metrics}, merge)
            s.flush()
            return record_of(ModelInfo, m)

    def bulk_add_detections(self, model_id: int, image_ids: Sequence[int] | np.ndarray, keypoints: np.ndarray,
                            confidence: np.ndarray, boxes: np.ndarray | None = None, *,
                            hands: int | Sequence[int] = 0, persons: int | Sequence[int] = 0,
                            replace: bool = True) -> int:
        """Store N detections at once: keypoints (N, 21, 2) full-image pixels, confidence (N, 21), boxes (N, 4)
        crop boxes x0 y0 x1 y1. One transaction. An existing (model, image, person, hand) row is overwritten
        when replace, else kept. Returns N."""
        image_ids = np.asarray(image_ids, dtype=np.int64).ravel()
        n = len(image_ids)
        kp = np.asarray(keypoints, dtype=np.float32)
        cf = np.asarray(confidence, dtype=np.float32)
        check_shape("keypoints", kp, (n, P, 2))
        check_shape("confidence", cf, (n, P))
        bx = None if boxes is None else np.asarray(boxes, dtype=np.float32)
        if bx is not None:
            check_shape("boxes", bx, (n, 4))
        if n == 0:
            return 0
        hands_a, persons_a = hand_slots(hands, n), per_row(persons, n)
        kb, cb = encode_many(kp, "<f4"), encode_many(cf, "<f4")
        bb = encode_many(bx, "<f4") if bx is not None else [None] * n
        now = utcnow()
        rows = [{"model_id": model_id, "image_id": int(image_ids[i]), "person": int(persons_a[i]),
                 "hand": int(hands_a[i]), "keypoints": kb[i], "confidence": cb[i], "box": bb[i], "created_at": now}
                for i in range(n)]
        with self.session(write=True) as s:
            upsert(s, Detection, rows, ["model_id", "image_id", "person", "hand"],
                    ["keypoints", "confidence", "box", "created_at"] if replace else [])
        return n

    def detected_image_ids(self, model_id: int, capture_id: int | None = None, *, hand: int | str | None = None,
                           person: int | None = None) -> set[int]:
        """Images that already have a detection by this model (to resume an interrupted detection pass)."""
        q = select(Detection.image_id).where(Detection.model_id == model_id)
        if capture_id is not None:
            q = q.join(Image, Image.id == Detection.image_id).where(Image.capture_id == capture_id)
        if hand is not None:
            q = q.where(Detection.hand == hand_slot(hand))
        if person is not None:
            q = q.where(Detection.person == person)
        with self.session() as s:
            return set(s.scalars(q.distinct()))

    def get_detections(self, capture_id: int, model_id: int, *, hand: int | str = 0, person: int = 0,
                       frame_ids: Sequence[int] | None = None) -> DetectionArrays:
        """Detections of one hand (a slot or its name) on the capture's (F, V) grid (F in frame-number order, or
        `frame_ids` order)."""
        hand = hand_slot(hand)
        fids, numbers, ids = self._id_grid(capture_id)
        if frame_ids is not None:
            row_of = {int(f): i for i, f in enumerate(fids)}
            try:
                sel = np.array([row_of[int(f)] for f in frame_ids], dtype=np.int64)
            except KeyError as exc:
                raise StoreError(f"frame id {exc.args[0]} is not in capture {capture_id}") from None
            ids, fids, numbers = ids[sel], fids[sel], numbers[sel]
        F, V = ids.shape
        kp = np.full((F, V, P, 2), np.nan, dtype=np.float32)
        cf = np.zeros((F, V, P), dtype=np.float32)
        bx = np.full((F, V, 4), np.nan, dtype=np.float32)
        found = np.zeros((F, V), dtype=bool)
        q = (select(Detection.image_id, raw(Detection.keypoints), raw(Detection.confidence), raw(Detection.box))
             .join(Image, Image.id == Detection.image_id)
             .where(Image.capture_id == capture_id, Detection.model_id == model_id, Detection.hand == hand,
                    Detection.person == person))
        with self.session() as s:
            rows = s.execute(q).all()
        if rows:
            flat = ids.ravel()
            order = np.argsort(flat, kind="stable")
            img = np.array([r[0] for r in rows], dtype=np.int64)
            pos = np.searchsorted(flat[order], img)
            pos = np.clip(pos, 0, len(flat) - 1)
            hit = flat[order][pos] == img
            rows = [r for r, h in zip(rows, hit, strict=True) if h]
            where = order[pos[hit]]
            fi, vi = np.unravel_index(where, (F, V))
            if rows:
                kp[fi, vi] = decode_many([r[1] for r in rows], "<f4", (P, 2))
                cf[fi, vi] = decode_many([r[2] for r in rows], "<f4", (P,))
                with_box = [i for i, r in enumerate(rows) if r[3] is not None]
                if with_box:
                    bx[fi[with_box], vi[with_box]] = decode_many([rows[i][3] for i in with_box], "<f4", (4,))
                found[fi, vi] = True
        return DetectionArrays(fids, numbers, ids, kp, cf, bx, found)
