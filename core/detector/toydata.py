"""Tiny stand-in data: stick hands drawn with OpenCV, written in the synthetic singles layout.

For tests and benchmarks that must not depend on the renderer (core/synth). The hands are flat 2D skeletons of
random pose, size, rotation and position on textured backgrounds; view angles are random labels (with a
foreshortening of the hand that follows the elevation, so that "hard" views look different).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from core.draw import draw_hand
from core.skeleton import FINGERS, mirror_x

# A right hand, palm towards the camera, fingers up, in units of the wrist → middle-tip length.
_BASE = np.array([[-0.20, -0.08], [-0.14, -0.40], [0.0, -0.43], [0.13, -0.40], [0.24, -0.33]])  # CMC/MCP bases
_DIRS = np.array([[-0.75, -0.66], [-0.10, -1.0], [0.0, -1.0], [0.10, -1.0], [0.22, -1.0]])
_LENS = np.array([[0.17, 0.15, 0.12], [0.22, 0.14, 0.11], [0.25, 0.17, 0.15], [0.23, 0.16, 0.12],
                  [0.18, 0.12, 0.10]])


def stick_hand(rng: np.random.Generator) -> np.ndarray:
    """(21, 2) keypoints of a random right hand in hand units (wrist at the origin, y down)."""
    kp = np.zeros((21, 2))
    for f, chain in enumerate(FINGERS):
        d = _DIRS[f] / np.linalg.norm(_DIRS[f])
        curl = rng.uniform(0.0, 1.1)
        p = _BASE[f].copy()
        kp[chain[0]] = p
        ang = np.arctan2(d[1], d[0])
        for s in range(3):
            ang += curl * 0.5 * (1 if f else -1) * rng.uniform(0.6, 1.0)
            p = p + _LENS[f, s] * np.array([np.cos(ang), np.sin(ang)])
            kp[chain[s + 1]] = p
    return kp


def render_stick_hand(rng: np.random.Generator, size: int = 96) -> tuple[np.ndarray, np.ndarray, dict]:
    """An RGB image `(size, size, 3)`, its right-hand keypoints `(21, 2)` and labels (view angles, hand size)."""
    el = float(rng.uniform(-90, 90))
    az = float(rng.uniform(-180, 180))
    kp = stick_hand(rng)
    kp[:, 0] *= max(0.25, abs(np.sin(np.radians(el))))  # foreshorten side views
    hand_px = rng.uniform(0.35, 0.5) * size
    a = rng.uniform(-np.pi, np.pi) * 0.3
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    centre = np.array([size / 2, size / 2]) + rng.uniform(-0.08, 0.08, 2) * size
    pts = (kp - kp.mean(0)) @ R.T * hand_px + centre
    bg = rng.integers(0, 256, (4, 4, 3)).astype(np.uint8)
    img = cv2.resize(bg, (size, size), interpolation=cv2.INTER_LINEAR)
    img = np.clip(img.astype(np.int16) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    draw_hand(img, pts, radius=max(2, size // 40), thickness=max(2, size // 40))
    return img, pts, {"azimuth_deg": az, "elevation_deg": el, "hand_size_px": float(hand_px)}


def make_stick_singles(out: str | Path, count: int, seed: int = 0, size: int = 96, left_fraction: float = 0.25
                       ) -> Path:
    """Write `count` stick-hand singles (images/*.jpg + labels.json) to `out` and return it."""
    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    items = []
    for i in range(count):
        img, pts, lab = render_stick_hand(rng, size)
        hand = "right"
        if rng.uniform() < left_fraction:
            img, pts, hand = np.ascontiguousarray(img[:, ::-1]), mirror_x(pts, size), "left"
        name = f"images/{i:06d}.jpg"
        cv2.imwrite(str(out / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        items.append({"image": name, "width": size, "height": size, "hand": hand, "keypoints": pts.tolist(),
                      "visible": [True] * 21, **lab})
    (out / "labels.json").write_text(json.dumps({"version": 1, "items": items}))
    return out
