"""3D hand tracks as a compact NPZ and a long-format CSV.

NPZ (`np.savez_compressed`): `points (F, H, 21, 3)` float32 final tracks (NaN missing), `raw (F, H, 21, 3)` the
triangulation before post-processing, `reproj_error (F, H, 21)`, `n_inliers (F, H, 21)`, `frames (F,)`,
`hands (H,)` str, `unit_m` scalar, plus whatever extra arrays the caller passes (mocap stores the rig:
`camera_names`, `K`, `R`, `t`, `dist`, `sizes`, and `image_paths (F, V)` for playback).

CSV: one row per frame × hand × joint with a value, header
`frame,hand,joint,name,x,y,z,raw_x,raw_y,raw_z,n_inliers,reproj_error` (empty cells for NaN).
"""

from __future__ import annotations

import csv
import zipfile
import zlib
from pathlib import Path

import numpy as np

from core.formats.atomic import atomic_path
from core.skeleton import KEYPOINT_NAMES

CSV_HEADER = ["frame", "hand", "joint", "name", "x", "y", "z", "raw_x", "raw_y", "raw_z", "n_inliers",
              "reproj_error"]


def save_tracks_npz(path: str | Path, *, points: np.ndarray, frames: np.ndarray, hands: list[str],
                    raw: np.ndarray | None = None, reproj_error: np.ndarray | None = None,
                    n_inliers: np.ndarray | None = None, unit_m: float = 0.01, **extra) -> Path:
    X = np.asarray(points, np.float32)
    F, H = X.shape[:2]
    arrays = {"points": X, "frames": np.asarray(frames, np.int64), "hands": np.asarray(hands, dtype=str),
              "unit_m": np.float64(unit_m),
              "raw": np.asarray(X if raw is None else raw, np.float32),
              "reproj_error": np.asarray(np.full((F, H, 21), np.nan) if reproj_error is None else reproj_error,
                                         np.float32),
              "n_inliers": np.asarray(np.zeros((F, H, 21)) if n_inliers is None else n_inliers, np.int16)}
    arrays.update({k: np.asarray(v) for k, v in extra.items()})
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # a file object: savez would append '.npz' to a name
        np.savez_compressed(fh, **arrays)
    return path


def load_tracks_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of a tracks file; ValueError naming the file when it is empty, truncated or not a tracks file."""
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a single .npy array, not an .npz archive")
        with z:
            arrays = {k: z[k] for k in z.files}
    except (EOFError, OSError, ValueError, zipfile.BadZipFile, zlib.error) as exc:
        # np.load raises EOFError on an empty file, BadZipFile / zlib.error / ValueError on a truncated or foreign one
        raise ValueError(f"{path}: not a readable tracks file, empty or truncated ({type(exc).__name__}: "
                         f"{str(exc)[:80]}); rerun `mvboot mocap`") from None
    if {"points", "frames", "hands"} - set(arrays):
        raise ValueError(f"{path}: not a tracks file (missing {sorted({'points', 'frames', 'hands'} - set(arrays))})")
    return arrays


def _cell(x) -> str:
    return "" if not np.isfinite(x) else f"{float(x):.4f}"


def save_tracks_csv(path: str | Path, *, points: np.ndarray, frames: np.ndarray, hands: list[str],
                    raw: np.ndarray | None = None, reproj_error: np.ndarray | None = None,
                    n_inliers: np.ndarray | None = None) -> Path:
    X = np.asarray(points, np.float64)
    R = X if raw is None else np.asarray(raw, np.float64)
    F, H = X.shape[:2]
    E = np.full((F, H, 21), np.nan) if reproj_error is None else np.asarray(reproj_error, np.float64)
    N = np.zeros((F, H, 21), int) if n_inliers is None else np.asarray(n_inliers)
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_HEADER)
        for f in range(F):
            for h in range(H):
                for j in range(21):
                    if not (np.isfinite(X[f, h, j]).all() or np.isfinite(R[f, h, j]).all()):
                        continue
                    w.writerow([int(frames[f]), hands[h], j, KEYPOINT_NAMES[j], *map(_cell, X[f, h, j]),
                                *map(_cell, R[f, h, j]), int(N[f, h, j]), _cell(E[f, h, j])])
    return path


def load_tracks_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(points (F, H, 21, 3) NaN missing, frames (F,), hands) from a tracks CSV."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if rows and set(CSV_HEADER) - set(rows[0]):
        raise ValueError(f"{path}: header must be {','.join(CSV_HEADER)}")
    frames = sorted({int(r["frame"]) for r in rows})
    hands = list(dict.fromkeys(r["hand"] for r in rows))
    fi = {n: i for i, n in enumerate(frames)}
    X = np.full((len(frames), len(hands), 21, 3), np.nan)
    for r in rows:
        if r["x"] != "":
            X[fi[int(r["frame"])], hands.index(r["hand"]), int(r["joint"])] = [float(r[k]) for k in "xyz"]
    return X, np.array(frames), hands
