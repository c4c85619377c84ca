"""Panoptic-style 3D hand files: `hdHand3d/handRecon3D_hd{frame:08d}.json`, one per frame.

    {"version": 0.7?, "people": [{"id": 0,
        "right_hand": {"landmarks": [x0, y0, z0, ... × 21] (63 floats), "averageScore": [21],
                       "averageReproError": [21], "visibility": [[camera indices] × 21]},
        "left_hand": {...}}]}

(the Panoptic toolbox's hand format,
https://github.com/CMU-Perceptual-Computing-Lab/panoptic-toolbox; read back by `db.panoptic.read_hand_file`.)
Missing joints are written as 0
coordinates with averageScore 0, empty visibility and an extra `validity` list of 0/1 (Panoptic's
`m_bValid`), so `mean(averageScore) < 0.001` loaders drop wholly missing hands. A hand missing in every joint of
a frame is left out of the person.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.formats.atomic import write_json

HAND_KEYS = ("right_hand", "left_hand")
FILE_PATTERN = "handRecon3D_hd{frame:08d}.json"


def hand_record(points: np.ndarray, score: np.ndarray | None = None, reproj_error: np.ndarray | None = None,
                inliers: np.ndarray | None = None) -> dict | None:
    """One hand's dict from points (21, 3) NaN-missing, score (21,), reproj_error (21,), inliers (V, 21) bool."""
    X = np.asarray(points, dtype=np.float64)
    ok = np.all(np.isfinite(X), axis=-1)
    if not ok.any():
        return None
    P = len(X)
    s = np.where(ok, 1.0 if score is None else np.nan_to_num(np.asarray(score, np.float64)), 0.0)
    e = np.where(ok, 0.0 if reproj_error is None else np.nan_to_num(np.asarray(reproj_error, np.float64)), 0.0)
    vis = [[] for _ in range(P)]
    if inliers is not None:
        inl = np.asarray(inliers, bool)
        vis = [[int(v) for v in np.flatnonzero(inl[:, j])] if ok[j] else [] for j in range(P)]
    return {"landmarks": [round(float(x), 4) for x in np.where(ok[:, None], X, 0.0).ravel()],
            "averageScore": [round(float(x), 4) for x in s], "averageReproError": [round(float(x), 4) for x in e],
            "visibility": vis, "validity": [int(x) for x in ok]}


def write_hand_frames(directory: str | Path, frame_numbers: np.ndarray, points: np.ndarray,
                      score: np.ndarray | None = None, reproj_error: np.ndarray | None = None,
                      inliers: np.ndarray | None = None, person: int = 0) -> list[Path]:
    """Write `directory/handRecon3D_hd{frame:08d}.json` for every frame.

    points (F, H, 21, 3) with H ≤ 2 (0 right, 1 left); score, reproj_error (F, H, 21); inliers (F, H, V, 21)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    X = np.asarray(points, dtype=np.float64)
    if X.ndim != 4 or X.shape[1] > 2 or X.shape[3] != 3:
        raise ValueError(f"points must be (F, H<=2, 21, 3), got {X.shape}")
    out = []
    for f, n in enumerate(np.asarray(frame_numbers)):
        person_rec: dict = {"id": int(person)}
        for h in range(X.shape[1]):
            rec = hand_record(X[f, h], None if score is None else score[f, h],
                              None if reproj_error is None else reproj_error[f, h],
                              None if inliers is None else inliers[f, h])
            if rec is not None:
                person_rec[HAND_KEYS[h]] = rec
        p = d / FILE_PATTERN.format(frame=int(n))
        people = [person_rec] if len(person_rec) > 1 else []
        write_json(p, {"version": 1.0, "people": people}, separators=(",", ":"))
        out.append(p)
    return out
