"""Where the Annotate image sits in the scene: its size and marker constants, click rays to pixels and back, and the
camera distance that frames it."""

from __future__ import annotations

import numpy as np
import viser.transforms as tf

ROOT = "/annotate"
IMAGE_HEIGHT = 100.0  # scene units of the displayed image's height (every image: one on-screen size per aspect)
FILL = 0.92  # share of the free canvas (left of the docked panel) the image may fill
MARKER_SIZE = 0.014 * IMAGE_HEIGHT  # joint marker side, scene units
OUT_OF_VIEW = (0.0, 0.0, 1e5)  # where markers of unset joints wait: far behind the image, past the far plane


def ray_to_pixel(ray_origin, ray_direction, wxyz, position, render_wh, image_wh) -> tuple[float, float] | None:
    """Pixel (x, y) (pixel-centre convention) where a click ray meets a top-level scene image; None if parallel."""
    R = tf.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    o = R.T @ (np.asarray(ray_origin, dtype=np.float64) - np.asarray(position, dtype=np.float64))
    d = R.T @ np.asarray(ray_direction, dtype=np.float64)
    if abs(d[2]) < 1e-12:
        return None
    s = -o[2] / d[2]
    x, y = (o + s * d)[:2]
    rw, rh = render_wh
    W, H = image_wh
    return float((x / rw + 0.5) * W - 0.5), float((y / rh + 0.5) * H - 0.5)


def pixel_to_world(px, py, render_wh, image_wh, z: float = 0.0) -> np.ndarray:
    """Inverse of ray_to_pixel for the identity-placed image at the origin: (..., 3) scene points of pixels (px, py)
    (scalars or arrays), `z` in front of (< 0) or behind the image plane. Tests aim clicks with it."""
    rw, rh = render_wh
    W, H = image_wh
    px, py = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
    return np.stack([((px + 0.5) / W - 0.5) * rw, ((py + 0.5) / H - 0.5) * rh, np.full(px.shape, float(z))], -1)


def fit_distance(render_wh, fov: float, aspect: float, fill: float = FILL) -> float:
    """Camera distance at which an image of `render_wh` scene units fills `fill` of the view (vertical `fov`, width /
    height `aspect`) along its binding side."""
    rw, rh = render_wh
    return max(rh, rw / max(aspect, 1e-3)) / (2.0 * fill * np.tan(fov / 2.0))
