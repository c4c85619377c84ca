"""Synthetic ChArUco calibration footage: a board (OpenCV's board image as a texture) moving through a rig with
known cameras and lens distortion, written as per-camera videos or image folders plus the true calibration.

Each view is rendered by inverse mapping: every (super-sampled) pixel is undistorted with core.camera's model,
its ray is intersected with the board plane (a homography of the normalised coordinates) and the texture is
sampled there, so the images follow the project's camera model exactly. The back of the board is plain grey.

Output folder:
    calibration_<name>.json   true cameras (Panoptic layout, world units of the rig: cm)
    board.json                the board (squares, sizes, dictionary) and its true pose per frame
    videos/<camera>.mp4       or images/<camera>/000000.png ...
    meta.json                 generator, seed and parameters
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from pathlib import Path

import cv2
import numpy as np

from core.calib.charuco import BoardSpec
from core.camera import Camera, Rig
from core.formats.atomic import write_json
from core.formats.calibration import write_panoptic
from core.progress import Progress, tracked
from core.synth.capture import GENERATOR, prepare_output
from core.synth.rigs import CENTER, make_rig

VERSION = 1
SUPERSAMPLE = 2            # samples per pixel side
TEXELS_PER_SQUARE = 96
INK, PAPER, BACK = 28.0, 225.0, 120.0  # grey levels of the printed board and of its back
VIDEO_FORMATS = {"mp4": "mp4v", "mkv": "FFV1", "avi": "MJPG"}


def perturb_intrinsics(rig: Rig, seed: int, principal: float = 6.0, focal: float = 0.03) -> Rig:
    """The rig with each principal point moved up to `principal` px and each focal length scaled by up to
    ±`focal` (seeded): real cameras are not centred or identical, and a calibration must find that."""
    rng = np.random.default_rng([int(seed), 17])
    cams = []
    for cam in rig:
        K = cam.K.copy()
        K[:2, :2] *= 1.0 + rng.uniform(-focal, focal)
        K[0, 2] += rng.uniform(-principal, principal)
        K[1, 2] += rng.uniform(-principal, principal)
        cams.append(Camera(K, cam.R, cam.t, cam.dist, cam.width, cam.height, cam.name))
    return Rig(cams)


def board_texture(spec: BoardSpec, texels_per_square: int = TEXELS_PER_SQUARE) -> tuple[np.ndarray, float, float]:
    """(texture (H, W) float32 grey, texels per world unit, white margin in world units) of the printed board."""
    cols, rows = spec.squares
    img = spec.cv_board().generateImage((cols * texels_per_square, rows * texels_per_square), marginSize=0,
                                        borderBits=1)
    margin = texels_per_square // 2
    img = cv2.copyMakeBorder(img, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)
    tex = INK + (PAPER - INK) * (img.astype(np.float32) / 255.0)
    scale = texels_per_square / spec.square_size
    return tex, scale, margin / scale


# -- board motion -------------------------------------------------------------------------------------------
def _rig_target(rig: Rig) -> np.ndarray:
    """The world point nearest to every optical axis (least squares): where the rig looks."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for cam in rig:
        d = cam.R[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cam.center
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _camera_tour(dirs: np.ndarray, rng: np.random.Generator) -> list[int]:
    """Cameras in a nearest-neighbour tour over their directions, from a random start."""
    left = list(range(len(dirs)))
    tour = [left.pop(int(rng.integers(len(left))))]
    while left:
        cos = dirs[left] @ dirs[tour[-1]]
        tour.append(left.pop(int(np.argmax(cos))))
    return tour


def _rotate_towards(n: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """`n` tilted by `angle` radians towards a random perpendicular direction."""
    p = np.cross(n, rng.normal(size=3))
    p /= np.linalg.norm(p)
    return np.cos(angle) * n + np.sin(angle) * p


def board_motion(rig: Rig, spec: BoardSpec, frames: int, seed: int, tilt_deg: float = 35.0,
                 wander: float = 0.18) -> tuple[np.ndarray, np.ndarray]:
    """Board poses (R (F, 3, 3), t (F, 3)), board → world, for a board held in the rig's view volume.

    The board faces the cameras in turn (a nearest-neighbour tour, so consecutive key poses face neighbouring
    cameras and are seen by both on the way), tilted by up to `tilt_deg` from each, rolled freely, and moved
    within `wander` × the mean camera distance of the rig's target so its corners reach the image borders.
    """
    rng = np.random.default_rng([int(seed), 23])
    target = _rig_target(rig)
    dirs = rig.centers - target
    reach = float(np.mean(np.linalg.norm(dirs, axis=1)))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tour = _camera_tour(dirs, rng)
    n_keys = max(2, int(np.ceil(frames / 6)) + 1)  # a key pose every ~6 frames
    key_cam = [tour[k % len(tour)] for k in range(n_keys)]
    normals = np.stack([_rotate_towards(dirs[c], np.radians(rng.uniform(0, tilt_deg)), rng) for c in key_cam])
    rolls = np.cumsum(rng.uniform(-1.2, 1.2, n_keys))
    offsets = rng.normal(size=(n_keys, 3))
    offsets *= (wander * reach * rng.uniform(0, 1, n_keys) ** (1 / 3) / np.linalg.norm(offsets, axis=1))[:, None]
    s = np.linspace(0, n_keys - 1, frames)
    k0 = np.minimum(np.floor(s).astype(int), n_keys - 2)
    a = (s - k0)[:, None]
    n = (1 - a) * normals[k0] + a * normals[k0 + 1]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    roll = (1 - a[:, 0]) * rolls[k0] + a[:, 0] * rolls[k0 + 1]
    centre = target + (1 - a) * offsets[k0] + a * offsets[k0 + 1]
    z = -n  # board z points into the board, away from the cameras it faces
    ref = np.where(np.abs(z[:, 1:2]) < 0.9, np.array([[0.0, 1.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]))
    x0 = np.cross(ref, z)
    x0 /= np.linalg.norm(x0, axis=1, keepdims=True)
    y0 = np.cross(z, x0)
    c, si = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x, y = c * x0 + si * y0, -si * x0 + c * y0
    R = np.stack([x, y, z], axis=-1)  # columns: board axes in the world
    w, h = spec.extent
    t = centre - R @ np.array([w / 2, h / 2, 0.0])
    return R, t


# -- rendering ----------------------------------------------------------------------------------------------
def undistorted_grid(cam: Camera, supersample: int, step: int = 4) -> np.ndarray:
    """(H·s, W·s, 2) float32 ideal normalised coordinates of a camera's s × s samples per pixel: exact on a grid
    every `step` pixels, cubic-interpolated in between (the distortion is smooth; the error is < 1e-4 px)."""
    from scipy.ndimage import map_coordinates

    W, H, s = cam.width, cam.height, int(supersample)
    pad = 6 * step  # beyond the image, so the spline's boundary conditions do not reach it
    gu = np.arange(-pad, W + pad + step, step, dtype=np.float64)
    gv = np.arange(-pad, H + pad + step, step, dtype=np.float64)
    coarse = Rig([cam]).normalized_undistorted(np.stack(np.meshgrid(gu, gv), -1).reshape(1, -1, 2))[0]
    coarse = coarse.reshape(len(gv), len(gu), 2)
    off = (np.arange(s) + 0.5) / s - 0.5
    u = ((np.arange(W)[:, None] + off[None]).ravel() + pad) / step  # in coarse grid index units
    v = ((np.arange(H)[:, None] + off[None]).ravel() + pad) / step
    uu, vv = np.meshgrid(u, v)
    out = np.empty((len(v), len(u), 2), np.float32)
    for c in range(2):
        out[..., c] = map_coordinates(coarse[..., c], [vv, uu], order=3, mode="nearest")
    return out


class ViewRenderer:
    """Renders the board in one camera; holds the camera's super-sampled undistorted ray grid."""

    def __init__(self, cam: Camera, spec: BoardSpec, seed: int, supersample: int = SUPERSAMPLE):
        self.cam, self.spec, self.ss = cam, spec, int(supersample)
        self.texture, self.texel_scale, self.margin = board_texture(spec)
        self.rays = undistorted_grid(cam, self.ss)
        rng = np.random.default_rng([int(seed), 29, zlib.crc32(cam.name.encode())])
        self.background = _background(cam.width, cam.height, rng)

    def _bbox(self, R_cb: np.ndarray, t_cb: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel box (x0, y0, x1, y1) holding the board with its margin; None when it is not in view."""
        w, h = self.spec.extent
        m = self.margin
        e = np.linspace(0, 1, 16)
        xs = np.concatenate([-m + e * (w + 2 * m), np.full(16, w + m), w + m - e * (w + 2 * m), np.full(16, -m)])
        ys = np.concatenate([np.full(16, -m), -m + e * (h + 2 * m), np.full(16, h + m), h + m - e * (h + 2 * m)])
        Xc = np.stack([xs, ys, np.zeros_like(xs)], -1) @ R_cb.T + t_cb
        if np.any(Xc[:, 2] <= 1e-6):
            return 0, 0, self.cam.width, self.cam.height
        uv = Rig([Camera(self.cam.K, dist=self.cam.dist, width=self.cam.width, height=self.cam.height)]).project(Xc)[0]
        x0, y0 = np.floor(np.nanmin(uv, axis=0)).astype(int) - 2
        x1, y1 = np.ceil(np.nanmax(uv, axis=0)).astype(int) + 3
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, self.cam.width), min(y1, self.cam.height)
        return None if x1 <= x0 or y1 <= y0 else (x0, y0, x1, y1)

    def render(self, R_cb: np.ndarray, t_cb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """uint8 grey image of the board at pose (R_cb, t_cb), board → camera."""
        img = self.background.copy()
        box = self._bbox(R_cb, t_cb)
        if box is not None:
            x0, y0, x1, y1 = box
            s = self.ss
            rays = self.rays[y0 * s:y1 * s, x0 * s:x1 * s]
            board, alpha = self._sample(rays, R_cb, t_cb)
            shade = 0.75 + 0.25 * abs(float(R_cb[2, 2]))  # dimmer at grazing angles
            hh, ww = (y1 - y0), (x1 - x0)
            cover = alpha.reshape(hh, s, ww, s).mean(axis=(1, 3))
            ink = (alpha * board).reshape(hh, s, ww, s).mean(axis=(1, 3)) * shade
            img[y0:y1, x0:x1] = ink + (1 - cover) * img[y0:y1, x0:x1]
        img = cv2.GaussianBlur(img, (0, 0), 0.6)  # the lens' point spread
        img += rng.normal(0.0, 2.0, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _sample(self, rays: np.ndarray, R_cb: np.ndarray, t_cb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(grey, coverage) at each ray: the texture where the ray meets the board's front, BACK on its back."""
        Hinv = np.linalg.inv(np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb])).astype(np.float32)
        x, y = rays[..., 0], rays[..., 1]
        bx = Hinv[0, 0] * x + Hinv[0, 1] * y + Hinv[0, 2]
        by = Hinv[1, 0] * x + Hinv[1, 1] * y + Hinv[1, 2]
        bw = Hinv[2, 0] * x + Hinv[2, 1] * y + Hinv[2, 2]
        # The ray meets the plane in front of the camera where the plane's depth along it is positive.
        n, d0 = R_cb[:, 2], float(R_cb[:, 2] @ t_cb)
        depth_ok = (d0 / (n[0] * x + n[1] * y + n[2])) > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            bx, by = bx / bw, by / bw
        m = self.margin
        inside = depth_ok & (bx > -m) & (by > -m) & (bx < self.spec.extent[0] + m) & (by < self.spec.extent[1] + m)
        if d0 < 0:  # camera behind the board: the plain back is seen
            return np.full(rays.shape[:2], BACK, np.float32), inside.astype(np.float32)
        sc = self.texel_scale
        mx = np.where(inside, (bx + m) * sc - 0.5, -10).astype(np.float32)
        my = np.where(inside, (by + m) * sc - 0.5, -10).astype(np.float32)
        grey = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=PAPER)
        return grey, inside.astype(np.float32)


def _background(w: int, h: int, rng: np.random.Generator) -> np.ndarray:
    """A smooth random grey backdrop with a little texture (float32)."""
    coarse = rng.uniform(60, 170, (6, 8)).astype(np.float32)
    img = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0, 12, (h, w)).astype(np.float32), (0, 0), 2.0)
    return np.clip(img + fine, 0, 255)


# -- writing ------------------------------------------------------------------------------------------------
def board_meta(params: dict, seed: int) -> dict:
    return {"generator": GENERATOR, "version": VERSION, "kind": "board", "seed": int(seed), "params": params}


def write_board_capture(out: str | Path, rig: str = "dome10", frames: int = 200, seed: int = 0, width: int = 640,
                        height: int = 480, views: int | None = None, focal: float | None = None,
                        distance: float = 110.0, distortion: str = "mild", spec: BoardSpec | None = None,
                        fmt: str = "mp4", force: bool = False, progress: Progress | None = None) -> Path:
    """Render board footage through a preset rig (core.synth.rigs) and write it with the true calibration.
    `fmt`: 'mp4' (mp4v), 'mkv' (lossless FFV1), 'avi' (MJPG) videos, or 'png' / 'jpg' image folders."""
    spec = spec or BoardSpec((7, 5), 4.0, 3.0)
    if int(frames) < 2:
        raise ValueError(f"frames {frames}: need at least 2")
    if fmt not in (*VIDEO_FORMATS, "png", "jpg"):
        raise ValueError(f"format {fmt!r}: choose one of {', '.join((*VIDEO_FORMATS, 'png', 'jpg'))}")
    params = {"rig": rig, "frames": int(frames), "width": int(width), "height": int(height),
              "views": None if views is None else int(views), "focal": None if focal is None else float(focal),
              "distance": float(distance), "distortion": str(distortion), "board": spec.to_dict(), "format": fmt}
    base = make_rig(rig, views, int(width), int(height), focal, float(distance), distortion, seed, CENTER)
    the_rig = perturb_intrinsics(base, seed)
    R_wb, t_wb = board_motion(the_rig, spec, int(frames), seed)
    out = prepare_output(out, board_meta(params, seed), force)
    for stale in ("videos", "images"):  # footage of an earlier run with other parameters
        if (out / stale).is_dir():
            shutil.rmtree(out / stale)
    name = f"synth_board_{rig}_{int(seed)}"
    write_panoptic(out / f"calibration_{name}.json", the_rig, source=name)
    write_json(out / "board.json", {"board": spec.to_dict(), "unit": "cm",
                                    "R": np.round(R_wb, 9).tolist(), "t": np.round(t_wb, 6).tolist()}, indent=1)
    for cam in the_rig:
        _write_camera(out, cam, spec, R_wb, t_wb, seed, fmt, progress)
    return out


def _write_camera(out: Path, cam: Camera, spec: BoardSpec, R_wb: np.ndarray, t_wb: np.ndarray, seed: int,
                  fmt: str, progress: Progress | None) -> None:
    renderer = ViewRenderer(cam, spec, seed)
    rng = np.random.default_rng([int(seed), 31, zlib.crc32(cam.name.encode())])
    R_cb = np.einsum("ij,fjk->fik", cam.R, R_wb)
    t_cb = t_wb @ cam.R.T + cam.t
    frames = tracked(range(len(R_wb)), len(R_wb), f"render {cam.name}", progress)
    if fmt in VIDEO_FORMATS:
        folder = out / "videos"
        folder.mkdir(exist_ok=True)
        final = folder / f"{cam.name}.{fmt}"
        tmp = folder / f".{cam.name}.tmp.{fmt}"
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*VIDEO_FORMATS[fmt]), 30.0,
                                 (cam.width, cam.height), isColor=False)
        if not writer.isOpened():
            raise ValueError(f"{final}: OpenCV cannot write {fmt} videos here; try --format png")
        try:
            for f in frames:
                writer.write(renderer.render(R_cb[f], t_cb[f], rng))
        finally:
            writer.release()
        tmp.replace(final)
        return
    folder = out / "images" / cam.name
    folder.mkdir(parents=True, exist_ok=True)
    for f in frames:
        tmp = folder / f".{f:06d}.tmp.{fmt}"
        cv2.imwrite(str(tmp), renderer.render(R_cb[f], t_cb[f], rng))
        os.replace(tmp, folder / f"{f:06d}.{fmt}")


def read_board_truth(folder: str | Path) -> tuple[BoardSpec, np.ndarray, np.ndarray]:
    """(board, R (F, 3, 3), t (F, 3)) board → world of a folder written by `write_board_capture`."""
    d = json.loads((Path(folder) / "board.json").read_text())
    return BoardSpec.from_dict(d["board"]), np.asarray(d["R"]), np.asarray(d["t"])

