"""A view's tile: the square crop box around the projected hand, the image → tile pixel map, the skeleton and the
raw detections drawn at the tile's size, and the residual classes and order the grid shows views in."""

from __future__ import annotations

import cv2
import numpy as np

from core.skeleton import FINGER_COLORS, FINGERS, keypoint_colors

# A view's residual against the round's inlier threshold σ: within σ, within 2σ, beyond; no residual.
RESIDUAL_CSS = {"ok": "#28c846", "warn": "#f0a020", "bad": "#ff4d4d", "none": "#555"}

_KCOLS = [tuple(int(c) for c in col) for col in keypoint_colors()]


def crop_boxes(proj: np.ndarray, sizes: np.ndarray, scale: float = 1.5, min_side: float = 32.0) -> np.ndarray:
    """Square crop boxes (V, 3) cx, cy, side around each view's projected hand (V, 21, 2); NaN where none."""
    ok = np.all(np.isfinite(proj), axis=-1)
    out = np.full((len(proj), 3), np.nan)
    for v in range(len(proj)):
        p = proj[v][ok[v]]
        if len(p) == 0:
            continue
        lo, hi = p.min(0), p.max(0)
        side = max(float((hi - lo).max()) * scale, min_side)
        c = (lo + hi) / 2
        # a hand projecting far outside the image (behind the camera's edge) is not worth a tile
        w, h = sizes[v]
        if c[0] + side / 2 < 0 or c[1] + side / 2 < 0 or c[0] - side / 2 > w or c[1] - side / 2 > h:
            continue
        out[v] = (c[0], c[1], side)
    return out


def tile_affine(box: np.ndarray, size: int) -> np.ndarray:
    """(2, 3) image → tile pixel map (pixel-centre convention) of a square box cx, cy, side."""
    cx, cy, side = (float(x) for x in box)
    s = size / side
    x0, y0 = cx - side / 2, cy - side / 2
    return np.array([[s, 0.0, (0.5 - x0) * s - 0.5], [0.0, s, (0.5 - y0) * s - 0.5]])


def to_tile(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    return points @ M[:, :2].T + M[:, 2]


def from_tile(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The inverse of to_tile for an axis-aligned map (tile_affine's): tile pixels → image pixels."""
    return (np.asarray(points, np.float64) - M[:, 2]) / np.diag(M[:, :2])


def residual_class(residual: np.ndarray, sigma: float) -> list[str]:
    """Per view (V,) residuals (px) → 'ok' (≤ σ), 'warn' (≤ 2σ), 'bad' (> 2σ) or 'none' (no residual)."""
    r = np.asarray(residual, np.float64)
    with np.errstate(invalid="ignore"):
        cls = np.where(r <= sigma, "ok", np.where(r <= 2 * sigma, "warn", "bad"))
    return [str(c) for c in np.where(np.isfinite(r), cls, "none")]


def draw_skeleton(image: np.ndarray, points: np.ndarray, thickness: int = 1, radius: int = 2,
                  outline: bool = False) -> np.ndarray:
    """A lighter core.draw.draw_hand for small tiles: one anti-aliased polyline per finger, filled joints
    (≈4× faster, same colours); `outline` rings each joint in black (markers readable on any background).
    NaN joints are skipped (and break their finger's line)."""
    pts = np.asarray(points, dtype=np.float64)
    ok = np.all(np.isfinite(pts), axis=-1) & (np.abs(np.nan_to_num(pts)).max(axis=-1) < 1e5)
    ip = np.zeros(pts.shape, np.int32)
    ip[ok] = np.round(pts[ok] * 16).astype(np.int32)
    for f, chain in enumerate(FINGERS):
        idx = [0, *chain]
        run: list[int] = []
        for k in idx + [-1]:
            if k >= 0 and ok[k]:
                run.append(k)
                continue
            if len(run) > 1:
                cv2.polylines(image, [ip[run]], False, FINGER_COLORS[f], thickness, cv2.LINE_AA, 4)
            run = []
    for k in np.flatnonzero(ok):
        c = (int(ip[k, 0]), int(ip[k, 1]))
        if outline:
            cv2.circle(image, c, (radius + 1) << 4, (0, 0, 0), -1, cv2.LINE_AA, 4)
        cv2.circle(image, c, radius << 4, _KCOLS[k], -1, cv2.LINE_AA if outline else cv2.LINE_8, 4)
    return image


def draw_detections(image: np.ndarray, points: np.ndarray, size: int = 5) -> np.ndarray:
    """Raw detections (21, 2) in image pixels as crosses in the keypoint colours, outlined in black."""
    for k in np.flatnonzero(np.all(np.isfinite(points), axis=1)):
        x, y = (int(round(c)) for c in points[k])
        cv2.drawMarker(image, (x, y), (0, 0, 0), cv2.MARKER_TILTED_CROSS, size + 1, max(2, size // 2))
        cv2.drawMarker(image, (x, y), _KCOLS[k], cv2.MARKER_TILTED_CROSS, size, max(1, size // 4))
    return image


def worst_first(residual: np.ndarray, shown: list[bool]) -> list[int]:
    """View order of the grid: views with a tile by residual, largest first (where the hand is most likely wrong),
    then views with a tile and no residual, then views without a tile; ties in view order."""
    r = np.asarray(residual, np.float64)
    key = [(0 if s and np.isfinite(x) else 1 if s else 2, -x if np.isfinite(x) else 0.0, v)
           for v, (x, s) in enumerate(zip(r, shown, strict=True))]
    return [k[2] for k in sorted(key)]
