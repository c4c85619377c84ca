"""Per-camera pinhole canvases that cover the distorted image, screen boxes of bounding spheres, and the
canvas depth lookup used by the visibility test."""

from __future__ import annotations

import numpy as np

from core.camera import Camera, Rig

NEAR = 1.0  # cm: primitives nearer than this to a camera are not drawn

class Canvas:
    """Ideal pinhole canvas for one camera: intrinsics, size and the remap from image pixels."""

    def __init__(self, cam: Camera):
        self.cam = cam
        w, h = cam.width, cam.height
        if not np.any(cam.dist):
            self.K = cam.K.copy()
            self.w, self.h = w, h
            self.map = None
            self.off = np.zeros(2)
            return
        rig = Rig([cam])
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
        pix = np.stack([xs, ys], -1).reshape(1, -1, 2)
        ideal = rig.undistort_pixels(pix)[0]
        # Beyond the lens model's monotonic range the inversion fails: such pixels see no ray (background).
        back = rig.distort_pixels(ideal[None])[0]
        bad = ~np.all(np.isfinite(ideal), -1) | (np.linalg.norm(back - pix[0], axis=-1) > 0.05)
        ideal[bad] = np.nan
        ideal = ideal.reshape(h, w, 2)
        lo = np.floor(np.nanmin(ideal.reshape(-1, 2), axis=0)) - 2
        hi = np.ceil(np.nanmax(ideal.reshape(-1, 2), axis=0)) + 2
        # Keep the canvas at most 2x the image (strong distortion at the corners is cropped).
        lo = np.maximum(lo, [-w / 2, -h / 2])
        hi = np.minimum(hi, [1.5 * w, 1.5 * h])
        self.off = lo
        self.w, self.h = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
        self.K = cam.K.copy()
        self.K[0, 2] -= lo[0]
        self.K[1, 2] -= lo[1]
        self.map = np.nan_to_num(ideal - lo, nan=-1e6).astype(np.float32)  # (h, w, 2) canvas coords per pixel


def bbox_of_spheres(c: np.ndarray, r: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Conservative pixel boxes (N, 4) x0, y0, x1, y1 (exclusive) of spheres (N, 3), (N,) in camera coords.

    Spheres that reach behind the near plane get the full canvas; spheres fully behind get an empty box."""
    cz = c[:, 2]
    front = cz - r > NEAR
    zs = np.stack([np.maximum(cz - r, NEAR), cz + r], -1)                      # (N, 2)
    xs = np.stack([c[:, 0] - r, c[:, 0] + r], -1)
    ys = np.stack([c[:, 1] - r, c[:, 1] + r], -1)
    qx = xs[:, :, None] / zs[:, None, :]
    qy = ys[:, :, None] / zs[:, None, :]
    u0 = K[0, 0] * qx.min(axis=(1, 2)) + K[0, 2]
    u1 = K[0, 0] * qx.max(axis=(1, 2)) + K[0, 2]
    v0 = K[1, 1] * qy.min(axis=(1, 2)) + K[1, 2]
    v1 = K[1, 1] * qy.max(axis=(1, 2)) + K[1, 2]
    box = np.stack([np.floor(u0), np.floor(v0), np.ceil(u1) + 1, np.ceil(v1) + 1], -1)
    box[:, [0, 2]] = np.clip(box[:, [0, 2]], 0, w)
    box[:, [1, 3]] = np.clip(box[:, [1, 3]], 0, h)
    box[~front & (cz + r > NEAR)] = (0, 0, w, h)
    box[cz + r <= NEAR] = (0, 0, 0, 0)
    return box.astype(np.int64)


class DepthLookup:
    """Nearest-surface depth at canvas pixels, for the visibility test."""

    def __init__(self, data, cv: Canvas):
        self.data = data
        self.cv = cv

    def surface_depth(self, points_cam: np.ndarray) -> np.ndarray:
        """Depth (P,) of the first surface along the ray to each camera-frame point (P, 3); inf where none."""
        out = np.full(len(points_cam), np.inf)
        if self.data is None:
            return out
        x0, y0, depth = self.data
        z = points_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cv.K[0, 0] * points_cam[:, 0] / z + self.cv.K[0, 2]
            v = self.cv.K[1, 1] * points_cam[:, 1] / z + self.cv.K[1, 2]
        ok = (z > 0) & np.isfinite(u) & np.isfinite(v)
        iu = np.zeros(len(z), np.int64)
        iv = np.zeros(len(z), np.int64)
        iu[ok] = np.round(u[ok]).astype(np.int64) - x0
        iv[ok] = np.round(v[ok]).astype(np.int64) - y0
        h, w = depth.shape
        ok &= (iu >= 0) & (iu < w) & (iv >= 0) & (iv < h)
        out[ok] = depth[iv[ok], iu[ok]]
        return out
