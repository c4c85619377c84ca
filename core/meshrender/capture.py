"""A multiview capture from the mesh renderer, in the CMU Panoptic layout that `mvboot import panoptic` reads, with
the ground truth of core/synth's captures (gt/hands2d.npz, gt/hands3d.npz, meta.json; docs/conventions.md): its own
rig (cameras on a sphere band, their own focal lengths and lens distortion), one right hand with its arm (the body
file holds the shoulder, elbow and wrist), 30 fps. Same seed and parameters, same bytes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from core.camera import Camera, Rig, intrinsics, look_at
from core.formats.calibration import write_panoptic
from core.meshrender.hand import make_motion
from core.meshrender.mesh import hand_mesh
from core.meshrender.raster import Lighting, Sensor, background, rasterise, shade
from core.progress import Progress, tracked

GENERATOR = "mvboot.meshrender"
VERSION = 1
CENTRE = np.array([0.0, -105.0, 0.0])  # cm; y points down, as in Panoptic
UP = np.array([0.0, -1.0, 0.0])
COCO19 = {"r_shoulder": 9, "r_elbow": 10, "r_wrist": 11}

def mesh_rig(views: int, width: int, height: int, seed: int, distance: float = 60.0) -> Rig:
    """`views` cameras spread over elevations -20°..70° around the capture centre, each with its own field of view
    (48-62° across) and a little radial distortion."""
    rng = np.random.default_rng([seed, 71])
    cams = []
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for i in range(int(views)):
        el = np.radians(-20 + 90 * (i + 0.5) / views) + rng.normal(0, 0.05)
        az = i * golden + rng.normal(0, 0.1)
        d = np.array([np.cos(el) * np.cos(az), -np.sin(el), np.cos(el) * np.sin(az)])  # -y is up
        eye = CENTRE + d * distance * rng.uniform(0.9, 1.1)
        R, t = look_at(eye, CENTRE + rng.normal(0, 2.0, 3), up=UP)
        fov = np.radians(rng.uniform(48, 62))
        f = width / 2 / np.tan(fov / 2)
        dist = np.array([rng.uniform(-0.12, 0.0), rng.uniform(0, 0.05), 0.0, 0.0, 0.0])
        cams.append(Camera(intrinsics(float(f), int(width), int(height)), R, t, dist, int(width), int(height),
                           f"00_{i:02d}"))
    return Rig(cams)


def _prepare(out: Path, meta: dict, force: bool) -> None:
    if out.exists() and any(out.iterdir()):
        same = (out / "meta.json").is_file() and json.loads((out / "meta.json").read_text()) == meta
        if not (same or force):
            raise FileExistsError(f"{out}: folder is not empty; use force (--force) to overwrite it")
        for name in ("hdImgs", "hdHand3d", "hdPose3d_stage1_coco19", "gt"):
            shutil.rmtree(out / name, ignore_errors=True)
        for p in out.glob("calibration_*.json"):
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    (out / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")


def write_mesh_capture(out: str | Path, views: int = 12, frames: int = 30, seed: int = 0, width: int = 320,
                       height: int = 240, force: bool = False,
                       progress: Progress | None = None) -> Path:
    """Render and write a capture (see the module docstring); returns its folder."""
    if int(frames) < 1 or int(views) < 2:
        raise ValueError(f"frames {frames}, views {views}: need at least 1 frame and 2 views")
    out = Path(out)
    params = {"views": int(views), "frames": int(frames), "width": int(width), "height": int(height)}
    _prepare(out, {"generator": GENERATOR, "version": VERSION, "kind": "capture", "seed": int(seed),
                   "params": params, "unit": "cm"}, force)
    rig = mesh_rig(views, width, height, seed)
    seq = f"mesh_{views}v_{seed}"
    write_panoptic(out / f"calibration_{seq}.json", rig, source=seq)
    motion = make_motion(np.random.default_rng([seed, 72]), frames, CENTRE)
    light = Lighting.sample(np.random.default_rng([seed, 73]))
    skin = _skin(np.random.default_rng([seed, 74]))
    looks = []
    for v, cam in enumerate(rig):
        r = np.random.default_rng([seed, 75, v])
        looks.append((background(r, cam.width, cam.height), Sensor.sample(r)))
    names = rig.names
    for n in names:
        (out / "hdImgs" / n).mkdir(parents=True, exist_ok=True)
    for d in ("hdHand3d", "hdPose3d_stage1_coco19", "gt"):
        (out / d).mkdir(exist_ok=True)
    F, V = int(frames), len(rig)
    pts2 = np.full((F, V, 2, 21, 2), np.nan, np.float32)
    vis = np.zeros((F, V, 2, 21), bool)
    inim = np.zeros((F, V, 2, 21), bool)
    az = np.full((F, V, 2), np.nan, np.float32)
    el = np.full((F, V, 2), np.nan, np.float32)
    size = np.full((F, V, 2), np.nan, np.float32)
    pts3 = np.full((F, 2, 21, 3), np.nan)
    tol = _joint_tolerance(motion.hand)
    for f in tracked(range(F), F, "render", progress):
        J = motion.joints[f]
        mesh = hand_mesh(motion.hand, J, motion.R[f], motion.elbow[f], skin, mottle_seed=seed)
        p2 = rig.project(J)  # (V, 21, 2)
        Xc = rig.to_camera(J)  # (V, 21, 3)
        pts3[f, 0] = J
        pts2[f, :, 0] = p2
        inim[f, :, 0] = rig.in_image(p2)
        a, e = _view_angles(motion.R[f], J, rig)
        az[f, :, 0], el[f, :, 0] = a, e
        size[f, :, 0] = rig.K[:, 0, 0] * 2.04 * motion.hand.palm / np.maximum(Xc[..., 2].mean(axis=1), 1e-6)
        frame_rng = np.random.default_rng([seed, 76, f])
        for v, cam in enumerate(rig):
            bg, sensor = looks[v]
            img, depth = rasterise(mesh, cam, shade(mesh, cam.center, light), bg)
            (out / "hdImgs" / names[v] / f"{names[v]}_{f:08d}.jpg").write_bytes(sensor.finish(img, frame_rng))
            vis[f, v, 0] = inim[f, v, 0] & _visible(depth, p2[v], Xc[v, :, 2], tol)
        _write_frame_json(out, f, J, vis[f, :, 0], motion)
    np.savez_compressed(out / "gt" / "hands2d.npz", points2d=pts2, visible=vis, in_image=inim, azimuth_deg=az,
                        elevation_deg=el, hand_size_px=size, frames=np.arange(F, dtype=np.int64),
                        camera_names=np.array(names))
    np.savez_compressed(out / "gt" / "hands3d.npz", points3d=pts3, frames=np.arange(F, dtype=np.int64))
    return out


def _skin(rng: np.random.Generator) -> np.ndarray:
    """A skin albedo (linear RGB) from a melanin-like darkness and a haemoglobin-like redness."""
    dark = rng.uniform(0.0, 1.0)
    red = rng.uniform(0.0, 1.0)
    base = np.array([0.62, 0.43, 0.33]) * (1.0 - 0.75 * dark)
    return np.clip(base * np.array([1.0 + 0.15 * red, 1.0 - 0.05 * red, 1.0 - 0.1 * red]), 0.02, 0.95)


def _joint_tolerance(hand) -> np.ndarray:
    """How far in front of a joint (cm) its own surface may lie: the local radius plus half a centimetre."""
    tol = np.full(21, 0.5)
    tol[0] = 0.3 * hand.palm
    for f in range(5):
        for k in range(4):
            tol[1 + 4 * f + k] += hand.radius(f, min(k, 3)) * 1.2
    tol[[1, 2, 5, 9, 13, 17]] = np.maximum(tol[[1, 2, 5, 9, 13, 17]], 0.2 * hand.palm)
    return tol


def _visible(depth: np.ndarray, uv: np.ndarray, z: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """(21,) bool: the drawn surface at each joint's pixel lies no nearer than the joint minus its tolerance."""
    h, w = depth.shape
    x = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    ok = np.isfinite(uv).all(axis=1)
    d = depth[y, x]
    return ok & (d >= z - tol)


def _view_angles(R: np.ndarray, J: np.ndarray, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and elevation (deg, (V,) each) of each camera in the hand's frame: elevation is the angle above the
    palm's plane (±90° palm or back facing the camera)."""
    c = J[[0, 5, 9, 13, 17]].mean(axis=0)
    d = rig.centers - c
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    e = np.degrees(np.arcsin(np.clip(d @ R[:, 2], -1, 1)))
    a = np.degrees(np.arctan2(d @ R[:, 0], d @ R[:, 1]))
    return a, e


def _write_frame_json(out: Path, f: int, J: np.ndarray, vis: np.ndarray, motion) -> None:
    visibility = [[int(v) for v in np.flatnonzero(vis[:, j])] for j in range(21)]
    person = {"id": 0, "right_hand": {"landmarks": [round(float(x), 4) for x in J.ravel()],
                                      "averageScore": [1.0] * 21, "averageReproError": [0.0] * 21,
                                      "visibility": visibility}}
    (out / "hdHand3d" / f"handRecon3D_hd{f:08d}.json").write_text(json.dumps({"people": [person]}, indent=1) + "\n")
    joints19 = np.zeros((19, 4))
    joints19[:, 3] = -1.0  # not seen: only the right arm is modelled
    for name, pt in (("r_shoulder", motion.shoulder[f]), ("r_elbow", motion.elbow[f]), ("r_wrist", motion.wrist[f])):
        joints19[COCO19[name]] = [*pt, 1.0]
    body = {"version": 0.7, "univTime": round(f * 1000.0 / 30.0, 3), "fpsType": "hd_29_97",
            "bodies": [{"id": 0, "joints19": [round(float(x), 4) for x in joints19.ravel()]}]}
    (out / "hdPose3d_stage1_coco19" / f"body3DScene_{f:08d}.json").write_text(json.dumps(body, indent=1) + "\n")
