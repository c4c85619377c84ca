"""Writers: a synthetic multiview capture in the CMU Panoptic layout (plus gt/ and meta.json), the T0
"singles" set of labelled crops, and a preview sheet. See docs/conventions.md and docs/synth.md.

Every random choice comes from numpy Generators seeded by (seed, purpose[, frame, view]), and files are
written with fixed formatting, so the same seed and parameters give byte-identical outputs.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from core.camera import Camera, Rig, look_at
from core.formats.calibration import read_panoptic, write_panoptic
from core.progress import Progress, tracked
from core.synth import looks as lk
from core.synth import scene as sc
from core.synth.hand import HandShape, forward_kinematics, sample_pose, view_angles
from core.synth.motion import COCO19, FPS, make_sequence
from core.synth.primitives import Scene
from core.synth.render import Renderer
from core.synth.rigs import CENTER, DEFAULT_DISTANCE, UP, make_rig

GENERATOR = "mvboot.synth"
VERSION = 1
JPEG_QUALITY = 92
HAND_SIDES = ("right", "left")
_OUTPUTS = ("hdImgs", "hdHand3d", "hdPose3d_stage1_coco19", "gt", "images", "labels.json", "meta.json")

def _dumps(obj) -> str:
    return json.dumps(obj, indent=1, sort_keys=True) + "\n"


def _r(x, nd: int = 4) -> list:
    return [round(float(v), nd) for v in np.asarray(x).ravel()]


# -- output folder handling -------------------------------------------------------------------------------
def is_rendered(out: str | Path) -> bool:
    """Whether `out` holds a finished capture: its meta.json and the ground truth, written last."""
    out = Path(out)
    return (out / "meta.json").exists() and (out / "gt" / "hands2d.npz").exists()


def prepare_output(out: str | Path, meta: dict, force: bool) -> Path:
    """Create or check `out`. Refuses (FileExistsError) a folder holding other files or a different capture
    unless `force`, which deletes the previous outputs; PermissionError when it cannot be written."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    text = _dumps(meta)
    if out.exists() and any(out.iterdir()):
        meta_path = out / "meta.json"
        same = meta_path.is_file() and meta_path.read_text() == text
        if not same and not force:
            if meta_path.is_file():
                try:
                    old = json.loads(meta_path.read_text())
                except (OSError, ValueError):
                    old = {}
                diff = _meta_diff(old, meta)
                raise FileExistsError(f"{out}: already holds a different synthetic output ({diff}); "
                                      "use --force to overwrite it")
            raise FileExistsError(f"{out}: folder is not empty and holds no meta.json of ours; "
                                  "use --force to write into it")
        if not same:
            for name in _OUTPUTS:
                p = out / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
            for p in out.glob("calibration_*.json"):
                p.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".mvboot_write_test"
        probe.write_text("")
        probe.unlink()
    except PermissionError:
        raise PermissionError(f"{out}: output folder is not writable") from None
    except OSError as exc:
        raise PermissionError(f"{out}: cannot write the output folder ({exc.strerror})") from None
    (out / "meta.json").write_text(text)
    return out


# Parameters that meta.json leaves out at their default (so outputs made before they existed stay the same).
_PARAM_DEFAULTS = {"look": lk.DEFAULT}


def _meta_diff(old: dict, new: dict) -> str:
    if old.get("generator") != new.get("generator") or old.get("kind") != new.get("kind"):
        return f"meta.json is a {old.get('generator')} {old.get('kind')}, not a {new['generator']} {new['kind']}"
    op, np_ = old.get("params", {}), new.get("params", {})
    keys = sorted(set(op) | set(np_) | {"seed", "version"})
    for k in keys:
        a = old.get(k, op.get(k)) if k in ("seed", "version") else op.get(k, _PARAM_DEFAULTS.get(k))
        b = new.get(k, np_.get(k)) if k in ("seed", "version") else np_.get(k, _PARAM_DEFAULTS.get(k))
        if a != b:
            return f"meta.json has {k}={a!r}, this run {k}={b!r}"
    return "meta.json differs"


# -- rig validation -------------------------------------------------------------------------------------
def check_rig(rig: Rig, center: np.ndarray, clearance: float) -> None:
    """Raise ValueError for a rig that cannot film a hand moving within `clearance` cm of `center`."""
    rig.validate()
    for i, cam in enumerate(rig):
        d = float(np.linalg.norm(cam.center - center))
        if d < clearance:
            raise ValueError(f"camera {cam.name or i} is {d:.1f} cm from the capture centre, inside the hand's "
                             f"working volume (needs > {clearance:.0f} cm); use a larger --distance")
        z = float((cam.R @ center + cam.t)[2])
        if z <= 0:
            raise ValueError(f"camera {cam.name or i} faces away from the capture centre")
        if cam.width <= 0 or cam.height <= 0:
            raise ValueError(f"camera {cam.name or i}: image size {cam.width}x{cam.height}")


# -- capture ----------------------------------------------------------------------------------------------
def capture_meta(params: dict, seed: int) -> dict:
    return {"generator": GENERATOR, "version": VERSION, "kind": "capture", "seed": int(seed), "params": params}


def _with_look(params: dict, look) -> dict:
    """`params` plus the look choice (validated: ValueError names the known looks); none for the plain default."""
    value = lk.look_param(lk.parse_looks(look))
    return params if value is None else {**params, "look": value}


def write_capture(out: str | Path, rig: str = "dome31", frames: int = 300, seed: int = 0, width: int = 480,
                  height: int = 360, focal: float | None = None, views: int | None = None,
                  distortion: str = "mild", occluders: float = 0.0, hands: int = 1,
                  distance: float = DEFAULT_DISTANCE, motion_radius: float = 6.0, force: bool = False,
                  progress: Progress | None = None, workers: int = 1, look: str | list[str] | None = None) -> Path:
    """Render and write a capture; returns the output folder. See the module docstring. `workers` > 1 renders
    frames in that many forked processes (same bytes as one process). `look`: a look name or several
    (core.synth.looks.parse_looks), one drawn per frame; None is "default"."""
    if int(frames) < 1:
        raise ValueError(f"frames {frames}: need at least one frame")
    if int(seed) < 0:
        raise ValueError(f"seed {seed}: must be a non-negative integer")
    if not 0.0 <= float(occluders) <= 1.0:
        raise ValueError(f"occluder rate {occluders}: must be within 0..1")
    if int(hands) not in (1, 2):
        raise ValueError(f"hands {hands}: must be 1 or 2")
    params = {"rig": rig, "frames": int(frames), "width": int(width), "height": int(height),
              "focal": None if focal is None else float(focal), "views": None if views is None else int(views),
              "distortion": str(distortion), "occluders": float(occluders), "hands": int(hands),
              "distance": float(distance), "motion_radius": float(motion_radius)}
    params = _with_look(params, look)
    the_rig = make_rig(rig, views, int(width), int(height), focal, float(distance), distortion, seed)
    clearance = float(motion_radius) + 21.0 + 10.0  # wrist motion + the longest hand + the held objects
    check_rig(the_rig, CENTER, clearance)
    out = prepare_output(out, capture_meta(params, seed), force)
    seq_name = f"synth_{rig}_{int(seed)}"
    write_panoptic(out / f"calibration_{seq_name}.json", the_rig, source=seq_name)
    render_capture(out, the_rig, params, int(seed), progress, workers)
    return out


def render_capture(out: Path, rig: Rig, params: dict, seed: int, progress: Progress | None = None,
                   workers: int = 1) -> None:
    F, V = params["frames"], len(rig)
    rng = np.random.default_rng([seed, 1])
    seq = make_sequence(rng, F, params["hands"], CENTER, params["motion_radius"], params["occluders"],
                        sample_occluder=sc.sample_occluder)
    looks = lk.get_looks(params.get("look"))
    frame_look = lk.pick(np.random.default_rng([seed, 6]), len(looks), F)
    # Every look's state is drawn from the same streams, so a frame of a mixed capture is that frame of the
    # capture rendered in its look alone. Only the looks some frame uses are built (backgrounds cost memory).
    states = {int(j): _look_state(looks[int(j)], rig, seq, seed) for j in np.unique(frame_look)}
    pools = {}
    for w, h in sorted({(int(w), int(h)) for w, h in rig.sizes}):
        pools[(w, h)] = sc.noise_pool(np.random.default_rng([seed, 4, w, h]), w, h, rows=max(64, h // 2))
    renderer = Renderer(rig)
    names = rig.names
    for name in names:
        (out / "hdImgs" / name).mkdir(parents=True, exist_ok=True)
    (out / "hdHand3d").mkdir(exist_ok=True)
    (out / "hdPose3d_stage1_coco19").mkdir(exist_ok=True)
    (out / "gt").mkdir(exist_ok=True)
    state = _FrameRenderer(out, rig, seq, seed, states, frame_look, pools, renderer)

    pts3 = np.full((F, 2, 21, 3), np.nan)
    pts2 = np.full((F, V, 2, 21, 2), np.nan, np.float32)
    vis = np.zeros((F, V, 2, 21), bool)
    inim = np.zeros((F, V, 2, 21), bool)
    az = np.full((F, V, 2), np.nan, np.float32)
    el = np.full((F, V, 2), np.nan, np.float32)
    hsize = np.full((F, V, 2), np.nan, np.float32)
    workers = max(1, min(int(workers), F))
    if workers > 1:
        import multiprocessing as mproc

        global _WORKER_STATE
        _WORKER_STATE = state  # inherited by the forked workers
        pool = mproc.get_context("fork").Pool(workers)
        results = pool.imap(_render_frame_in_worker, range(F))
    else:
        pool = None
        results = map(state, range(F))
    try:
        for f, res in tracked(zip(range(F), results, strict=True), F, "render", progress):
            for slot, r in res.items():
                pts3[f, slot], pts2[f, :, slot], inim[f, :, slot], vis[f, :, slot] = r[:4]
                az[f, :, slot], el[f, :, slot], hsize[f, :, slot] = r[4:]
    finally:
        if pool is not None:
            pool.close()
            pool.join()
            _WORKER_STATE = None
    np.savez_compressed(out / "gt" / "hands2d.npz", points2d=pts2, visible=vis, in_image=inim,
                        azimuth_deg=az, elevation_deg=el, hand_size_px=hsize,
                        frames=np.arange(F, dtype=np.int64), camera_names=np.array(names))
    np.savez_compressed(out / "gt" / "hands3d.npz", points3d=pts3, frames=np.arange(F, dtype=np.int64))
    if "look" in params:
        doc = {"looks": [lo.name for lo in looks], "frames": [looks[int(j)].name for j in frame_look]}
        (out / "gt" / "looks.json").write_text(_dumps(doc))


class _LookState:
    """One look's draws for a capture: light, skin and sleeve per hand, background and sensor per camera."""

    def __init__(self, light, skins, sleeves, cams):
        self.light, self.skins, self.sleeves, self.cams = light, skins, sleeves, cams


def _look_state(look: lk.Look, rig: Rig, seq, seed: int) -> _LookState:
    r = np.random.default_rng([seed, 2])
    light = look.sample_lighting(r, UP)
    skin = look.sample_skin(r)
    skins = [skin, skin]  # both hands of one person
    sleeves = [look.sample_sleeve(r, 0.7, (7.0, 20.0)) for _ in seq.hands]
    cams = []
    for v, cam in enumerate(rig):
        r = np.random.default_rng([seed, 3, v])
        bg = look.make_background(r, cam.width, cam.height)
        cams.append(sc.CameraLook(bg, look.sample_sensor(r)))
    return _LookState(light, skins, sleeves, cams)


_WORKER_STATE = None


def _render_frame_in_worker(f: int):
    return _WORKER_STATE(f)


class _FrameRenderer:
    """Renders and writes one frame (images and the frame's JSON files); returns its ground truth per hand slot.
    Each frame's randomness is seeded by (seed, frame), so frames can be rendered in any order or process."""

    def __init__(self, out, rig, seq, seed, states, frame_look, pools, renderer):
        self.out, self.rig, self.seq, self.seed = out, rig, seq, seed
        self.states, self.frame_look, self.pools, self.renderer = states, frame_look, pools, renderer

    def __call__(self, f: int) -> dict:
        rig, seq, out = self.rig, self.seq, self.out
        look = self.states[int(self.frame_look[f])]
        names = rig.names
        V = len(rig)
        scene = Scene()
        slots = []
        for k, tr in enumerate(seq.hands):
            slots.append(HAND_SIDES.index(tr.side))
            kin = forward_kinematics(tr.shape, tr.angles[f])
            sc.add_hand(scene, tr.shape, kin.joints, tr.R[f], tr.wrist[f], tr.side == "left", look.skins[k],
                        elbow=tr.elbow[f], sleeve=look.sleeves[k], palmar=kin.palmar)
            for f0, f1, occ in tr.occluders:
                if occ is not None and f0 <= f < f1:
                    sc.add_occluder(scene, occ, tr.R[f], tr.wrist[f])
        frame_rng = np.random.default_rng([self.seed, 5, f])
        # Ground truth that does not need the renders: projections, in-image flags, view angles, hand size.
        res = {}
        cam_pts = []
        for k, tr in enumerate(seq.hands):
            J = tr.joints[f]
            p2 = rig.project(J)                                           # (V, 21, 2)
            a, e = view_angles(tr.R[f], tr.wrist[f], rig.centers)
            Xc = rig.to_camera(J)                                         # (V, 21, 3)
            cam_pts.append(Xc)
            size = rig.K[:, 0, 0] * tr.shape.straight_length() / np.maximum(Xc[..., 2].mean(1), 1e-6)
            res[slots[k]] = [J, p2, rig.in_image(p2), np.zeros((V, 21), bool), a, e, size]
        for v in range(V):
            vr, lookup = self.renderer.render(scene, look.light, v)
            pool = self.pools[tuple(int(x) for x in rig.sizes[v])]
            img = look.cams[v].finish(vr.box, vr.color, vr.alpha, pool, frame_rng)
            path = out / "hdImgs" / names[v] / f"{names[v]}_{f:08d}.jpg"
            path.write_bytes(sc.encode_jpeg(img, JPEG_QUALITY))
            for k, tr in enumerate(seq.hands):
                r = res[slots[k]]
                r[3][v] = joint_visibility(lookup, cam_pts[k][v], tr.shape, r[2][v])
        vis = np.zeros((V, 2, 21), bool)
        for slot, r in res.items():
            vis[:, slot] = r[3]
        _write_frame_json(out, f, seq, slots, vis)
        return res


def joint_visibility(lookup, points_cam: np.ndarray, shape: HandShape, in_image: np.ndarray) -> np.ndarray:
    """(21,) bool: keypoints (camera frame, (21, 3)) inside the image whose own surface is the first thing
    the camera sees along their ray (no other finger, hand part or occluder in front, decided from depth)."""
    surf = lookup.surface_depth(points_cam)
    return np.asarray(in_image, bool) & (surf >= points_cam[:, 2] - _joint_tolerance(shape))


def _joint_tolerance(shape: HandShape) -> np.ndarray:
    """How far (cm) in front of a keypoint its own surface may lie: the local surface radius plus margin."""
    tol = np.zeros(21)
    tol[0] = 0.16 * shape.length
    for fi in range(5):
        for k in range(4):
            tol[1 + 4 * fi + k] = shape.radii[fi, k] * 1.25 + 0.35
    tol[[5, 9, 13, 17]] = np.maximum(tol[[5, 9, 13, 17]], shape.palm_thickness * 1.3 + 0.3)
    tol[1] = max(tol[1], shape.palm_thickness * 1.6 + 0.3)
    return tol


def _write_frame_json(out: Path, f: int, seq, slots: list[int], vis: np.ndarray) -> None:
    person = {"id": 0}
    for k, tr in enumerate(seq.hands):
        slot = slots[k]
        visibility = [[int(v) for v in np.flatnonzero(vis[:, slot, j])] for j in range(21)]
        person[f"{tr.side}_hand"] = {"landmarks": _r(tr.joints[f]), "averageScore": [1.0] * 21,
                                     "averageReproError": [0.0] * 21, "visibility": visibility}
    (out / "hdHand3d" / f"handRecon3D_hd{f:08d}.json").write_text(_dumps({"people": [person]}))
    body = {"version": 0.7, "univTime": round(f * 1000.0 / FPS, 3), "fpsType": "hd_29_97",
            "bodies": [{"id": 0, "joints19": _r(seq.body[f])}]}
    (out / "hdPose3d_stage1_coco19" / f"body3DScene_{f:08d}.json").write_text(_dumps(body))


# -- singles ----------------------------------------------------------------------------------------------
def singles_meta(params: dict, seed: int) -> dict:
    return {"generator": GENERATOR, "version": VERSION, "kind": "singles", "seed": int(seed), "params": params}


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None]
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def render_single(rng: np.random.Generator, size: int = 256, occluders: float = 0.2,
                  look: lk.Look = lk.LOOKS[lk.DEFAULT]) -> tuple[np.ndarray, dict]:
    """One labelled crop: a random hand, pose, camera, scene in `look`. Returns (RGB uint8 (size, size, 3),
    label dict). Hand shape, side, pose and orientation are drawn before the look, so they never depend on it;
    occluder and camera only do when the look changes whether a sleeve is drawn (its draws come first)."""
    shape = HandShape.sample(rng)
    left = bool(rng.random() < 0.5)
    angles = sample_pose(rng, shape=shape)
    kin = forward_kinematics(shape, angles)
    R = _random_rotation(rng)
    W = np.zeros(3)
    mirror = np.array([1.0, -1.0, 1.0]) if left else np.ones(3)
    J = W + (kin.joints * mirror) @ R.T
    fl, dv = np.radians(rng.uniform(-60, 60)), np.radians(rng.uniform(-25, 25))
    u_local = np.array([np.cos(fl) * np.cos(dv), np.sin(dv), -np.sin(fl) * np.cos(dv)])
    elbow = W - R @ u_local * 26.0 * shape.length / 18.5
    skin = look.sample_skin(rng)
    scene = Scene()
    sleeve = look.sample_sleeve(rng, 0.6, (6.0, 20.0))
    sc.add_hand(scene, shape, kin.joints, R, W, left, skin, elbow=elbow, sleeve=sleeve, palmar=kin.palmar)
    if rng.random() < occluders:
        sc.add_occluder(scene, sc.sample_occluder(rng, shape.length), R, W)
    centre = J.mean(0)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    dist = rng.uniform(35.0, 90.0)
    up = rng.normal(size=3)
    up -= d * np.dot(up, d)
    up /= np.linalg.norm(up)
    Rc, tc = look_at(centre + d * dist, centre, up)
    Xc = J @ Rc.T + tc
    q = Xc[:, :2] / Xc[:, 2:3]
    B1 = float((q.max(0) - q.min(0)).max())
    fpx = size / 2.2 / max(B1, 1e-6) * rng.uniform(0.85, 1.15)
    mid = (q.max(0) + q.min(0)) / 2
    c = (size - 1) / 2 - fpx * mid + rng.uniform(-0.06, 0.06, 2) * size
    K = np.array([[fpx, 0, c[0]], [0, fpx, c[1]], [0, 0, 1.0]])
    cam = Camera(K, Rc, tc, width=size, height=size, name="single")
    rig = Rig([cam])
    light = look.sample_lighting(rng, up)
    vr, lookup = Renderer(rig).render(scene, light, 0)
    cam_look = sc.CameraLook(look.make_background(rng, size, size), look.sample_sensor(rng))
    img = cam_look.finish(vr.box, vr.color, vr.alpha, sc.noise_pool(rng, size, size, rows=1), rng)
    p2 = rig.project(J)[0]
    ii = rig.in_image(p2[None])[0]
    visible = joint_visibility(lookup, Xc, shape, ii)
    a, e = view_angles(R, W, cam.center[None])
    label = {"width": size, "height": size, "hand": "left" if left else "right",
             "keypoints": [[round(float(x), 3), round(float(y), 3)] for x, y in p2],
             "visible": [bool(b) for b in visible], "azimuth_deg": round(float(a[0]), 3),
             "elevation_deg": round(float(e[0]), 3),
             "hand_size_px": round(float(fpx * shape.straight_length() / np.mean(Xc[:, 2])), 3)}
    return img, label


def write_singles(out: str | Path, count: int = 2000, seed: int = 0, size: int = 256, occluders: float = 0.2,
                  force: bool = False, progress: Progress | None = None, look: str | list[str] | None = None) -> Path:
    """Write `count` labelled crops to out/images/{i:06d}.jpg and out/labels.json (docs/conventions.md). `look`:
    a look name or several, one drawn per crop (recorded as the item's "look" unless plain default)."""
    if int(count) < 1:
        raise ValueError(f"count {count}: need at least one image")
    if int(seed) < 0:
        raise ValueError(f"seed {seed}: must be a non-negative integer")
    if int(size) < 32 or int(size) > 2048:
        raise ValueError(f"size {size}: crops must be 32..2048 pixels")
    if not 0.0 <= float(occluders) <= 1.0:
        raise ValueError(f"occluder rate {occluders}: must be within 0..1")
    params = _with_look({"count": int(count), "size": int(size), "occluders": float(occluders)}, look)
    looks = lk.get_looks(params.get("look"))
    out = prepare_output(out, singles_meta(params, seed), force)
    (out / "images").mkdir(exist_ok=True)
    items = []
    for i in tracked(range(int(count)), int(count), "render", progress):
        # The look comes from its own stream: item i is item i of the set rendered in that look alone.
        the_look = looks[int(lk.pick(np.random.default_rng([int(seed), 12, i]), len(looks)))]
        img, label = render_single(np.random.default_rng([int(seed), 11, i]), int(size), float(occluders), the_look)
        rel = f"images/{i:06d}.jpg"
        (out / rel).write_bytes(sc.encode_jpeg(img, JPEG_QUALITY))
        items.append({"image": rel, **label, **({"look": the_look.name} if "look" in params else {})})
    (out / "labels.json").write_text(json.dumps({"version": 1, "items": items}, indent=None) + "\n")
    return out


# -- preview ----------------------------------------------------------------------------------------------
def find_calibration(capture: Path) -> Path:
    cands = sorted(Path(capture).glob("calibration_*.json"))
    if not cands:
        raise FileNotFoundError(f"{capture}: no calibration_*.json (not a capture folder)")
    return cands[0]


def preview_sheet(capture: str | Path, frame: int = 0, tile_width: int = 240, columns: int | None = None,
                  views: list[int] | None = None) -> np.ndarray:
    """All views of one frame with the ground-truth skeleton drawn (hollow circles = hidden joints)."""
    from core.draw import contact_sheet, draw_hand

    capture = Path(capture)
    rig = read_panoptic(find_calibration(capture))
    gt_path = capture / "gt" / "hands2d.npz"
    if not gt_path.is_file():
        raise FileNotFoundError(f"{gt_path}: missing (not a synthetic capture?)")
    gt = np.load(gt_path)
    frames = list(gt["frames"])
    if frame not in frames:
        raise ValueError(f"frame {frame}: not in {capture} (frames {frames[0]}..{frames[-1]})")
    fi = frames.index(frame)
    tiles, labels = [], []
    for v, name in enumerate(rig.names):
        if views is not None and v not in views:
            continue
        path = capture / "hdImgs" / name / f"{name}_{frame:08d}.jpg"
        img = cv2.imread(str(path))
        if img is None:
            raise FileNotFoundError(f"{path}: missing image")
        img = np.ascontiguousarray(img[..., ::-1])
        for h in range(2):
            p = gt["points2d"][fi, v, h]
            if np.all(np.isnan(p)):
                continue
            draw_hand(img, p, gt["visible"][fi, v, h], radius=2, thickness=1)
        tiles.append(img)
        labels.append(name)
    return contact_sheet(tiles, columns=columns, labels=labels, tile_width=tile_width)


def write_preview(capture: str | Path, frame: int, out: str | Path, **kw) -> Path:
    sheet = preview_sheet(capture, frame, **kw)
    out = Path(out)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
    if not os.access(out.parent, os.W_OK):
        raise PermissionError(f"{out.parent}: not writable")
    if not cv2.imwrite(str(out), sheet[..., ::-1]):
        raise PermissionError(f"{out}: could not write the sheet")
    return out


__all__ = ["write_capture", "write_singles", "write_preview", "preview_sheet", "render_single", "prepare_output",
           "check_rig", "COCO19"]
