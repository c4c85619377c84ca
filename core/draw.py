"""Drawing hands on images: one colour per finger, the same everywhere (previews, detections, the UI)."""

from __future__ import annotations

import cv2
import numpy as np

from core.skeleton import BONES, bone_colors, keypoint_colors


def draw_hand(image: np.ndarray, points2d: np.ndarray, visible: np.ndarray | None = None, *,
              radius: int = 3, thickness: int = 2, hollow_hidden: bool = True) -> np.ndarray:
    """Draw one hand (21, 2) on an RGB uint8 image in place and return it.

    Keypoints that are NaN are skipped; `visible` False draws a hollow circle (occluded but known).
    """
    pts = np.asarray(points2d, dtype=np.float64)
    ok = np.all(np.isfinite(pts), axis=-1)
    vis = np.ones(len(pts), bool) if visible is None else np.asarray(visible, bool)
    shift = 4  # sub-pixel drawing
    ipts = np.zeros(pts.shape, np.int64)
    ipts[ok] = np.round(pts[ok] * (1 << shift)).astype(np.int64)
    bcols, kcols = bone_colors(), keypoint_colors()
    for (a, b), col in zip(BONES, bcols, strict=True):
        if ok[a] and ok[b]:
            cv2.line(image, tuple(ipts[a]), tuple(ipts[b]), tuple(int(c) for c in col), thickness,
                     cv2.LINE_AA, shift)
    for i in np.flatnonzero(ok):
        fill = -1 if (vis[i] or not hollow_hidden) else 1
        cv2.circle(image, tuple(ipts[i]), radius << shift, tuple(int(c) for c in kcols[i]), fill, cv2.LINE_AA,
                   shift)
    return image


def contact_sheet(images: list[np.ndarray], columns: int | None = None, labels: list[str] | None = None,
                  tile_width: int | None = None) -> np.ndarray:
    """Tile RGB images (same or different sizes) into one sheet, optionally captioned."""
    if not images:
        raise ValueError("contact_sheet needs at least one image")
    n = len(images)
    columns = columns or int(np.ceil(np.sqrt(n)))
    tw = tile_width or max(im.shape[1] for im in images)
    tiles = []
    for i, im in enumerate(images):
        scale = tw / im.shape[1]
        tile = cv2.resize(im, (tw, max(1, round(im.shape[0] * scale))), interpolation=cv2.INTER_AREA)
        if labels:
            cv2.putText(tile, labels[i], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    th = max(t.shape[0] for t in tiles)
    rows = int(np.ceil(n / columns))
    sheet = np.zeros((rows * th, columns * tw, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * th: r * th + tile.shape[0], c * tw: (c + 1) * tw] = tile
    return sheet
