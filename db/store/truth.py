"""A capture's own 3D data and ground truth: 3D hands (Panoptic hdHand3d, synthetic gt), coco19 bodies, and
synthetic 2D truth on the (F, V) grid."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import select

from db.arrays import decode_many, encode_many, raw
from db.engine import StoreError, upsert
from db.models import Body3D, Frame, Hand2DGT, Hand3D, Image, P
from db.store.captures import CapturesArea
from db.store.values import check_shape, hand_slots, jsonable, per_row


def _optional_rows(name: str, values: Sequence[Any] | None, n: int, shape: tuple[int, ...]) -> list[Any]:
    """Per-row arrays of `shape` (float32) or None, from None (all None) or a sequence of N arrays-or-None."""
    if values is None:
        return [None] * n
    if len(values) != n:
        raise StoreError(f"{name} needs {n} entries, got {len(values)}")
    out = []
    for v in values:
        if v is None:
            out.append(None)
            continue
        a = np.asarray(v, dtype=np.float32)
        check_shape(name, a, shape)
        out.append(a)
    return out


def _finite_or_none(name: str, values: Sequence[float | None] | np.ndarray | None, n: int) -> list[float | None]:
    if values is None:
        return [None] * n
    a = np.asarray([np.nan if v is None else v for v in values], dtype=np.float64)
    if a.shape != (n,):
        raise StoreError(f"{name} needs {n} values, got shape {a.shape}")
    return [float(v) if np.isfinite(v) else None for v in a]


class TruthArea(CapturesArea):
    """3D hands, bodies and synthetic 2D ground truth of captures."""

    def add_hands3d(self, frame_ids: Sequence[int] | np.ndarray, points: np.ndarray, *,
                    sources: str | Sequence[str], hands: int | Sequence[int] = 0, persons: int | Sequence[int] = 0,
                    scores: Sequence[np.ndarray | None] | None = None,
                    reproj_errors: Sequence[np.ndarray | None] | None = None,
                    extras: Sequence[dict[str, Any]] | None = None) -> int:
        """Upsert N 3D hands by (frame, person, hand, source): points (N, 21, 3) world units, scores and
        reproj_errors per row (21,) or None, extras per row (e.g. Panoptic visibility). Returns N."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64).ravel()
        n = len(frame_ids)
        pts = np.asarray(points, dtype=np.float64)
        check_shape("points", pts, (n, P, 3))
        src = [sources] * n if isinstance(sources, str) else [str(x) for x in sources]
        if len(src) != n:
            raise StoreError(f"sources needs {n} values, got {len(src)}")
        sc = _optional_rows("scores", scores, n, (P,))
        err = _optional_rows("reproj_errors", reproj_errors, n, (P,))
        ex = list(extras) if extras is not None else [{}] * n
        if len(ex) != n:
            raise StoreError(f"extras needs {n} entries, got {len(ex)}")
        if n == 0:
            return 0
        hands_a, persons_a = hand_slots(hands, n), per_row(persons, n)
        pb = encode_many(pts, "<f8")
        rows = [{"frame_id": int(frame_ids[i]), "person": int(persons_a[i]), "hand": int(hands_a[i]),
                 "source": src[i], "points": pb[i], "score": sc[i], "reproj_error": err[i],
                 "extra": jsonable(ex[i])} for i in range(n)]
        with self.session(write=True) as s:
            upsert(s, Hand3D, rows, ["frame_id", "person", "hand", "source"],
                   ["points", "score", "reproj_error", "extra"])
        return n

    def add_bodies(self, frame_ids: Sequence[int] | np.ndarray, body_ids: Sequence[int] | np.ndarray,
                   joints: np.ndarray) -> int:
        """Upsert N bodies by (frame, body id): joints (N, 19, 4) coco19 x y z confidence. Returns N."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64).ravel()
        n = len(frame_ids)
        body_ids = per_row(body_ids, n)
        j = np.asarray(joints, dtype=np.float32)
        check_shape("joints", j, (n, 19, 4))
        if n == 0:
            return 0
        jb = encode_many(j, "<f4")
        rows = [{"frame_id": int(frame_ids[i]), "body_id": int(body_ids[i]), "joints": jb[i]} for i in range(n)]
        with self.session(write=True) as s:
            upsert(s, Body3D, rows, ["frame_id", "body_id"], ["joints"])
        return n

    def add_gt_hands2d(self, image_ids: Sequence[int] | np.ndarray, hands: Sequence[int] | np.ndarray,
                       points: np.ndarray, visible: np.ndarray, in_image: np.ndarray, *,
                       azimuth_deg: Sequence[float | None] | np.ndarray | None = None,
                       elevation_deg: Sequence[float | None] | np.ndarray | None = None,
                       hand_size_px: Sequence[float | None] | np.ndarray | None = None) -> int:
        """Upsert N synthetic 2D truths by (image, hand): points (N, 21, 2) px, visible and in_image (N, 21),
        azimuth_deg, elevation_deg, hand_size_px (N,) with NaN or None where unknown. Returns N."""
        image_ids = np.asarray(image_ids, dtype=np.int64).ravel()
        n = len(image_ids)
        hands_a = hand_slots(hands, n)
        pts = np.asarray(points, dtype=np.float32)
        vis = np.asarray(visible, dtype=bool)
        inim = np.asarray(in_image, dtype=bool)
        check_shape("points", pts, (n, P, 2))
        check_shape("visible", vis, (n, P))
        check_shape("in_image", inim, (n, P))
        az = _finite_or_none("azimuth_deg", azimuth_deg, n)
        el = _finite_or_none("elevation_deg", elevation_deg, n)
        hs = _finite_or_none("hand_size_px", hand_size_px, n)
        if n == 0:
            return 0
        pb, vb, ib = encode_many(pts, "<f4"), encode_many(vis, "|b1"), encode_many(inim, "|b1")
        rows = [{"image_id": int(image_ids[i]), "hand": int(hands_a[i]), "points": pb[i], "visible": vb[i],
                 "in_image": ib[i], "azimuth_deg": az[i], "elevation_deg": el[i], "hand_size_px": hs[i]}
                for i in range(n)]
        with self.session(write=True) as s:
            upsert(s, Hand2DGT, rows, ["image_id", "hand"],
                   ["points", "visible", "in_image", "azimuth_deg", "elevation_deg", "hand_size_px"])
        return n

    def get_hands3d(self, capture_id: int, person: int = 0, source: str | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(frame ids (F,), points (F, 2, 21, 3) NaN where absent, score (F, 2, 21) NaN where absent) for the
        capture's frames (hand axis 0 right, 1 left), from the capture's own 3D hand files."""
        frame_ids, _ = self.frames(capture_id)
        f_of = {int(f): i for i, f in enumerate(frame_ids)}
        pts = np.full((len(frame_ids), 2, P, 3), np.nan)
        score = np.full((len(frame_ids), 2, P), np.nan, dtype=np.float32)
        q = (select(Hand3D.frame_id, Hand3D.hand, raw(Hand3D.points), raw(Hand3D.score))
             .join(Frame, Frame.id == Hand3D.frame_id)
             .where(Frame.capture_id == capture_id, Hand3D.person == person))
        if source is not None:
            q = q.where(Hand3D.source == source)
        with self.session() as s:
            rows = s.execute(q).all()
        if rows:
            fi = np.array([f_of[r[0]] for r in rows])
            hi = np.array([r[1] for r in rows])
            pts[fi, hi] = decode_many([r[2] for r in rows], "<f8", (P, 3))
            have = [i for i, r in enumerate(rows) if r[3] is not None]
            if have:
                score[fi[have], hi[have]] = decode_many([rows[i][3] for i in have], "<f4", (P,))
        return frame_ids, pts, score

    def get_bodies(self, capture_id: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{frame id: (body ids (B,), joints (B, 19, 4) x y z confidence)} for frames with body files."""
        with self.session() as s:
            rows = s.execute(select(Body3D.frame_id, Body3D.body_id, raw(Body3D.joints))
                             .join(Frame, Frame.id == Body3D.frame_id).where(Frame.capture_id == capture_id)
                             .order_by(Body3D.frame_id, Body3D.body_id)).all()
        out: dict[int, tuple[list, list]] = {}
        for fid, bid, blob in rows:
            out.setdefault(fid, ([], []))
            out[fid][0].append(bid)
            out[fid][1].append(blob)
        return {f: (np.array(b, dtype=np.int64), decode_many(j, "<f4", (19, 4))) for f, (b, j) in out.items()}

    def get_gt_hands2d(self, capture_id: int) -> dict[str, np.ndarray]:
        """Synthetic 2D ground truth on the (F, V) grid: points (F, V, 2, 21, 2) NaN where absent, visible and
        in_image (F, V, 2, 21) bool, azimuth_deg, elevation_deg and hand_size_px (F, V, 2), has (F, V, 2) bool,
        frame_ids (F,)."""
        grid = self.image_grid(capture_id)
        F, V = grid.image_ids.shape
        pos = {int(i): (f, v) for (f, v), i in np.ndenumerate(grid.image_ids) if i >= 0}
        out = {"frame_ids": grid.frame_ids, "points": np.full((F, V, 2, P, 2), np.nan, dtype=np.float32),
               "visible": np.zeros((F, V, 2, P), bool), "in_image": np.zeros((F, V, 2, P), bool),
               "azimuth_deg": np.full((F, V, 2), np.nan), "elevation_deg": np.full((F, V, 2), np.nan),
               "hand_size_px": np.full((F, V, 2), np.nan),
               "has": np.zeros((F, V, 2), bool)}
        with self.session() as s:
            rows = s.execute(select(Hand2DGT.image_id, Hand2DGT.hand, raw(Hand2DGT.points), raw(Hand2DGT.visible),
                                    raw(Hand2DGT.in_image), Hand2DGT.azimuth_deg, Hand2DGT.elevation_deg,
                                    Hand2DGT.hand_size_px)
                             .join(Image, Image.id == Hand2DGT.image_id).where(Image.capture_id == capture_id)).all()
        if rows:
            fv = np.array([pos[r[0]] for r in rows])
            h = np.array([r[1] for r in rows])
            idx = (fv[:, 0], fv[:, 1], h)
            out["points"][idx] = decode_many([r[2] for r in rows], "<f4", (P, 2))
            out["visible"][idx] = decode_many([r[3] for r in rows], "|b1", (P,))
            out["in_image"][idx] = decode_many([r[4] for r in rows], "|b1", (P,))
            out["azimuth_deg"][idx] = np.array([np.nan if r[5] is None else r[5] for r in rows])
            out["elevation_deg"][idx] = np.array([np.nan if r[6] is None else r[6] for r in rows])
            out["hand_size_px"][idx] = np.array([np.nan if r[7] is None else r[7] for r in rows])
            out["has"][idx] = True
        return out
