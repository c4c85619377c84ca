"""Captures, their cameras (the rig, view order V), frames (F) and images (the (F, V) grid)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select

from core.camera import Camera as CoreCamera
from core.camera import Rig
from db.engine import StoreError, upsert
from db.models import IMAGE_STATUSES, Camera, Capture, Frame, Image, utcnow
from db.store.base import StoreCore
from db.store.records import CaptureInfo, ImageGrid, ImageRow, record_of
from db.store.values import jsonable


class CapturesArea(StoreCore):
    """Captures, cameras, frames and images."""

    def add_capture(self, name: str, root: str | os.PathLike, kind: str = "panoptic", *, unit: str = "cm",
                    unit_m: float = 0.01, calibration_file: str | None = None,
                    meta: dict[str, Any] | None = None) -> CaptureInfo:
        """Get or create the capture keyed by its absolute `root`; updates name/kind/unit/meta."""
        root = str(Path(root).resolve())
        with self.session(write=True) as s:
            cap = s.scalar(select(Capture).where(Capture.root == root))
            if cap is None:
                cap = Capture(name=name, root=root, kind=kind, unit=unit, unit_m=unit_m,
                              calibration_file=calibration_file, meta=jsonable(meta or {}))
                s.add(cap)
            else:
                cap.name, cap.kind, cap.unit, cap.unit_m = name, kind, unit, unit_m
                cap.calibration_file = calibration_file
                if meta is not None:
                    cap.meta = jsonable(meta)
            s.flush()
            return record_of(CaptureInfo, cap)

    def get_capture(self, key: int | str) -> CaptureInfo | None:
        """By id, by absolute root path, or by name (the first one with that name)."""
        with self.session() as s:
            if isinstance(key, int):
                return record_of(CaptureInfo, s.get(Capture, key))
            root = str(Path(key).resolve()) if os.sep in key or Path(key).exists() else None
            cap = s.scalar(select(Capture).where(Capture.root == root)) if root else None
            return record_of(CaptureInfo, cap or s.scalar(select(Capture).where(Capture.name == key)
                                                          .order_by(Capture.id)))

    def captures(self) -> list[CaptureInfo]:
        with self.session() as s:
            return [record_of(CaptureInfo, c) for c in s.scalars(select(Capture).order_by(Capture.id))]

    def set_cameras(self, capture_id: int, rig: Rig, types: Sequence[str] | None = None) -> list[int]:
        """Store the rig of a capture (first time), or check it is unchanged (later): ids in view order."""
        with self.session(write=True) as s:
            existing = list(s.scalars(select(Camera).where(Camera.capture_id == capture_id).order_by(Camera.index)))
            if existing:
                problems = []
                if [c.name for c in existing] != rig.names:
                    problems.append(f"camera names {[c.name for c in existing][:4]}... vs {rig.names[:4]}...")
                else:
                    for row, cam in zip(existing, rig, strict=True):
                        same = (row.width == cam.width and row.height == cam.height and np.allclose(row.K, cam.K)
                                and np.allclose(row.R, cam.R) and np.allclose(row.t, cam.t)
                                and np.allclose(row.dist, cam.dist))
                        if not same:
                            problems.append(f"camera {cam.name} differs")
                if problems:
                    raise StoreError(f"capture {capture_id}: the calibration changed since it was imported "
                                     f"({'; '.join(problems[:3])}); import it as a new capture instead")
                return [c.id for c in existing]
            rows = []
            for i, cam in enumerate(rig):
                rows.append(Camera(capture_id=capture_id, index=i, name=cam.name or f"{i:02d}",
                                   type=types[i] if types else "hd", width=cam.width, height=cam.height,
                                   K=cam.K, R=cam.R, t=cam.t, dist=cam.dist))
            s.add_all(rows)
            s.flush()
            return [r.id for r in rows]

    def rig(self, capture_id: int) -> Rig:
        """The capture's cameras as a core.camera.Rig, in view order (the V axis of every array)."""
        with self.session() as s:
            rows = list(s.scalars(select(Camera).where(Camera.capture_id == capture_id).order_by(Camera.index)))
        if not rows:
            raise StoreError(f"capture {capture_id} has no cameras")
        return Rig(CoreCamera(K=r.K, R=r.R, t=r.t, dist=r.dist, width=r.width, height=r.height, name=r.name)
                   for r in rows)

    def camera_ids(self, capture_id: int) -> list[int]:
        with self.session() as s:
            return list(s.scalars(select(Camera.id).where(Camera.capture_id == capture_id).order_by(Camera.index)))

    def add_frames(self, capture_id: int, numbers: Iterable[int]) -> dict[int, int]:
        """Get or create frames by number: {number: frame id}."""
        numbers = sorted({int(n) for n in numbers})
        with self.session(write=True) as s:
            have = dict(s.execute(select(Frame.number, Frame.id).where(Frame.capture_id == capture_id)).all())
            new = [{"capture_id": capture_id, "number": n} for n in numbers if n not in have]
            if new:
                s.execute(Frame.__table__.insert(), new)
                have = dict(s.execute(select(Frame.number, Frame.id).where(Frame.capture_id == capture_id)).all())
        return {n: have[n] for n in numbers}

    def frames(self, capture_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(frame ids (F,), frame numbers (F,)) in frame-number order (the F axis of every array)."""
        with self.session() as s:
            rows = s.execute(select(Frame.id, Frame.number).where(Frame.capture_id == capture_id)
                             .order_by(Frame.number)).all()
        arr = np.array([tuple(r) for r in rows], dtype=np.int64).reshape(-1, 2)
        return arr[:, 0].copy(), arr[:, 1].copy()

    def add_images(self, capture_id: int, paths: Sequence[str], *, frame_ids: Sequence[int | None] | None = None,
                   camera_ids: Sequence[int | None] | None = None, widths: Sequence[int | None] | None = None,
                   heights: Sequence[int | None] | None = None, statuses: Sequence[str] | None = None,
                   messages: Sequence[str | None] | None = None,
                   extras: Sequence[dict[str, Any]] | None = None) -> list[int]:
        """Upsert images by (capture, path relative to the capture root); returns their ids in input order.

        `extras` (one dict per image, e.g. a single's hand and view angles) replaces the stored `extra` when given."""
        n = len(paths)
        frame_ids = list(frame_ids) if frame_ids is not None else [None] * n
        camera_ids = list(camera_ids) if camera_ids is not None else [None] * n
        widths = list(widths) if widths is not None else [None] * n
        heights = list(heights) if heights is not None else [None] * n
        statuses = list(statuses) if statuses is not None else ["unchecked"] * n
        messages = list(messages) if messages is not None else [None] * n
        for st in set(statuses):
            if st not in IMAGE_STATUSES:
                raise StoreError(f"unknown image status {st!r} (one of {IMAGE_STATUSES})")
        if extras is not None and len(extras) != n:
            raise StoreError(f"add_images: {len(extras)} extras for {n} images")
        now = utcnow()
        rows = [{"capture_id": capture_id, "frame_id": frame_ids[i], "camera_id": camera_ids[i], "path": str(paths[i]),
                 "width": widths[i], "height": heights[i], "status": statuses[i], "message": messages[i],
                 "checked_at": now if statuses[i] != "unchecked" else None} for i in range(n)]
        update_cols = ["frame_id", "camera_id", "width", "height", "status", "message", "checked_at"]
        if extras is not None:
            for row, extra in zip(rows, extras, strict=True):
                row["extra"] = jsonable(dict(extra))
            update_cols.append("extra")
        with self.session(write=True) as s:
            upsert(s, Image, rows, ["capture_id", "path"], update_cols)
            ids = dict(s.execute(select(Image.path, Image.id).where(Image.capture_id == capture_id)).all())
        return [ids[str(p)] for p in paths]

    def count_frames_and_images(self, capture_id: int) -> tuple[int, int]:
        """(frames, images) stored for the capture (an import reports what it added)."""
        with self.session() as s:
            frames = s.scalar(select(func.count()).select_from(Frame).where(Frame.capture_id == capture_id))
            images = s.scalar(select(func.count()).select_from(Image).where(Image.capture_id == capture_id))
        return int(frames or 0), int(images or 0)

    def mark_image(self, image_id: int, status: str, message: str | None = None) -> None:
        """Record that an image is missing/corrupt (e.g. cv2.imread failed during detection), or ok again."""
        if status not in IMAGE_STATUSES:
            raise StoreError(f"unknown image status {status!r} (one of {IMAGE_STATUSES})")
        with self.session(write=True) as s:
            img = s.get(Image, image_id)
            if img is None:
                raise StoreError(f"no image with id {image_id}")
            img.status, img.message, img.checked_at = status, message, utcnow()

    def image_grid(self, capture_id: int) -> ImageGrid:
        """Every frame × camera of the capture: image ids, absolute paths, status."""
        frame_ids, numbers = self.frames(capture_id)
        with self.session() as s:
            cap = s.get(Capture, capture_id)
            if cap is None:
                raise StoreError(f"no capture with id {capture_id}")
            cams = s.execute(select(Camera.id, Camera.index, Camera.name).where(Camera.capture_id == capture_id)
                             .order_by(Camera.index)).all()
            rows = s.execute(select(Image.id, Image.frame_id, Image.camera_id, Image.path, Image.status)
                             .where(Image.capture_id == capture_id, Image.frame_id.is_not(None),
                                    Image.camera_id.is_not(None))).all()
        F, V = len(frame_ids), len(cams)
        f_of = {int(f): i for i, f in enumerate(frame_ids)}
        v_of = {c.id: c.index for c in cams}
        ids = np.full((F, V), -1, dtype=np.int64)
        ok = np.zeros((F, V), dtype=bool)
        paths: list[list[str | None]] = [[None] * V for _ in range(F)]
        status: list[list[str | None]] = [[None] * V for _ in range(F)]
        root = cap.root.rstrip("/\\") + os.sep
        for r in rows:
            f, v = f_of[r.frame_id], v_of[r.camera_id]
            ids[f, v] = r.id
            ok[f, v] = r.status == "ok"
            paths[f][v] = root + r.path
            status[f][v] = r.status
        return ImageGrid(frame_ids, numbers, [c.name for c in cams], ids, ok, paths, status)

    def _id_grid(self, capture_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(frame ids (F,), frame numbers (F,), image ids (F, V) with -1 where none), vectorised."""
        frame_ids, numbers = self.frames(capture_id)
        with self.session() as s:
            V = s.scalar(select(func.count()).select_from(Camera).where(Camera.capture_id == capture_id)) or 0
            rows = s.execute(select(Image.id, Image.frame_id, Camera.index).join(Camera, Camera.id == Image.camera_id)
                             .where(Image.capture_id == capture_id, Image.frame_id.is_not(None))).all()
        ids = np.full((len(frame_ids), V), -1, dtype=np.int64)
        if rows:
            a = np.array([tuple(r) for r in rows], dtype=np.int64)
            order = np.argsort(frame_ids)
            ids[order[np.searchsorted(frame_ids, a[:, 1], sorter=order)], a[:, 2]] = a[:, 0]
        return frame_ids, numbers, ids

    def images(self, capture_id: int | None = None, *, status: str | None = None,
               frame_ids: Sequence[int] | None = None, image_ids: Sequence[int] | None = None) -> list[ImageRow]:
        """Image rows with absolute paths, ordered by frame number then view."""
        q = (select(Image, Frame.number, Camera.index, Camera.name, Capture.root)
             .join(Capture, Capture.id == Image.capture_id)
             .outerjoin(Frame, Frame.id == Image.frame_id).outerjoin(Camera, Camera.id == Image.camera_id))
        if capture_id is not None:
            q = q.where(Image.capture_id == capture_id)
        if status is not None:
            q = q.where(Image.status == status)
        if frame_ids is not None:
            q = q.where(Image.frame_id.in_([int(f) for f in frame_ids]))
        if image_ids is not None:
            q = q.where(Image.id.in_([int(i) for i in image_ids]))
        q = q.order_by(Image.capture_id, Frame.number, Camera.index, Image.path)
        with self.session() as s:
            out = []
            for img, number, cidx, cname, root in s.execute(q):
                out.append(ImageRow(img.id, img.capture_id, img.frame_id, number, cidx, cname,
                                    str(Path(root) / img.path), img.width, img.height, img.status, img.message,
                                    dict(img.extra or {})))
        return out
