"""Animated 3D hand skeletons as binary glTF (GLB).

trimesh (4.x) writes static scenes only, so we build the static scene with trimesh (one node and mesh per joint
sphere and per bone cylinder) and add a glTF `animations` entry through trimesh's `buffer_postprocessor` hook:
per node, a translation, rotation and scale channel sampled at every frame (time = frame number / fps).
- Joints: translation = the joint position; scale 0 in frames where it is missing (LINEAR between frames, so a
  joint fades over one frame interval on the edges of a gap).
- Bones: a unit cylinder along +z from 0 to 1, translated to the parent joint, rotated onto the bone and scaled in
  z to its length (0 where either end is missing).
Positions are written in metres (glTF's unit): world units × `unit_m`. The file loads in trimesh (geometry only;
trimesh ignores animations), Blender, three.js and viser's `add_glb`. `read_glb_animation` decodes the channels
back for tests.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np

from core.formats.atomic import write_bytes
from core.skeleton import BONES, KEYPOINT_NAMES, NUM_KEYPOINTS, bone_colors, keypoint_colors

_FLOAT = 5126


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) xyzw rotating +z onto unit directions d (..., 3)."""
    z = np.array([0.0, 0.0, 1.0])
    c = d @ z
    axis = np.cross(np.broadcast_to(z, d.shape), d)
    q = np.concatenate([axis, (1.0 + c)[..., None]], axis=-1)
    flip = c < -1 + 1e-9  # opposite: rotate π about x
    q[flip] = [1.0, 0.0, 0.0, 0.0]
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.maximum(n, 1e-12)


def _ffill(X: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Forward- then backward-fill missing frames (axis 0) so hidden nodes do not jump to the origin."""
    F = len(X)
    idx = np.where(ok, np.arange(F).reshape((F,) + (1,) * (ok.ndim - 1)), -1)
    idx = np.maximum.accumulate(idx, axis=0)
    first = np.argmax(ok, axis=0)
    idx = np.where(idx < 0, first, idx)
    out = np.take_along_axis(X, idx[..., None].repeat(X.shape[-1], axis=-1), axis=0)
    return np.where(np.isfinite(out), out, 0.0)


def write_skeleton_glb(path: str | Path, points: np.ndarray, frame_numbers: np.ndarray | None = None, *,
                       fps: float = 30.0, unit_m: float = 0.01, hand_names: list[str] | None = None,
                       joint_radius_m: float = 0.006, bone_radius_m: float = 0.003) -> Path:
    """Write tracks `(F, H, 21, 3)` (or `(F, 21, 3)`) in world units as an animated skeleton GLB; returns the path."""
    import trimesh

    X = np.asarray(points, dtype=np.float64)
    if X.ndim == 3:
        X = X[:, None]
    if X.ndim != 4 or X.shape[2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"points must be (F, H, 21, 3), got {np.asarray(points).shape}")
    F, H = X.shape[:2]
    if F == 0:
        raise ValueError("no frames to write")
    names = hand_names or (["right", "left"][:H] if H <= 2 else [f"hand{h}" for h in range(H)])
    numbers = np.arange(F) if frame_numbers is None else np.asarray(frame_numbers)
    times = ((numbers - numbers[0]) / float(fps)).astype(np.float32)
    if F > 1 and np.any(np.diff(times) <= 0):
        raise ValueError("frame numbers must increase")
    Xm = X * unit_m
    ok = np.all(np.isfinite(Xm), axis=-1)  # (F, H, 21)
    Xf = _ffill(Xm, ok)
    b = np.array(BONES)
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=joint_radius_m)
    cyl = trimesh.creation.cylinder(radius=bone_radius_m, height=1.0, sections=8)
    cyl.apply_translation([0, 0, 0.5])
    kcol, bcol = keypoint_colors(), bone_colors()
    scene = trimesh.Scene()
    tracks: dict[str, dict[str, np.ndarray]] = {}
    for h, hn in enumerate(names):
        for j in range(NUM_KEYPOINTS):
            node = f"{hn}_{KEYPOINT_NAMES[j]}"
            m = sphere.copy()
            m.visual.face_colors = np.append(kcol[j], 255)
            scene.add_geometry(m, node_name=node, geom_name=node)
            s = np.where(ok[:, h, j], 1.0, 0.0)[:, None].repeat(3, axis=1)
            tracks[node] = {"translation": Xf[:, h, j], "scale": s}
        d = Xf[:, h, b[:, 1]] - Xf[:, h, b[:, 0]]  # (F, 20, 3)
        L = np.linalg.norm(d, axis=-1)
        u = d / np.maximum(L, 1e-12)[..., None]
        u[L < 1e-12] = [0.0, 0.0, 1.0]
        q = _quat_z_to(u)
        both = ok[:, h, b[:, 0]] & ok[:, h, b[:, 1]]
        for i, (p, c) in enumerate(BONES):
            node = f"{hn}_bone_{KEYPOINT_NAMES[p]}_{KEYPOINT_NAMES[c]}"
            m = cyl.copy()
            m.visual.face_colors = np.append(bcol[i], 255)
            scene.add_geometry(m, node_name=node, geom_name=node)
            sc = np.stack([both[:, i] * 1.0, both[:, i] * 1.0, np.where(both[:, i], L[:, i], 0.0)], axis=-1)
            tracks[node] = {"translation": Xf[:, h, p], "rotation": q[:, i], "scale": sc}
    scene.metadata["mvboot"] = {"frames": [int(n) for n in numbers], "fps": float(fps), "unit_m": float(unit_m),
                                "hands": names}

    def add_animation(buffer_items, tree) -> None:
        acc = tree["accessors"]

        def accessor(key: str, arr: np.ndarray, kind: str) -> int:
            data = np.ascontiguousarray(arr, dtype="<f4")
            buffer_items[("mvboot", key)] = data.tobytes()  # float32: always 4-byte aligned
            a = {"bufferView": buffer_items.index(("mvboot", key)), "byteOffset": 0, "componentType": _FLOAT,
                 "count": int(len(data)), "type": kind}
            if kind == "SCALAR":
                a["min"], a["max"] = [float(data.min())], [float(data.max())]
            acc[("mvboot", key)] = a
            return acc.index(("mvboot", key))

        t_acc = accessor("time", times, "SCALAR")
        node_of = {n["name"]: i for i, n in enumerate(tree["nodes"])}
        samplers, channels = [], []
        for node, chans in tracks.items():
            ni = node_of[node]
            tree["nodes"][ni].pop("matrix", None)  # animated nodes must use TRS
            for path_, arr in chans.items():
                kind = "VEC4" if path_ == "rotation" else "VEC3"
                o = accessor(f"{node}/{path_}", arr, kind)
                tree["nodes"][ni][path_] = [float(x) for x in arr[0]]
                samplers.append({"input": t_acc, "output": o, "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": ni, "path": path_}})
        tree["animations"] = [{"name": "hands", "samplers": samplers, "channels": channels}]

    data = trimesh.exchange.gltf.export_glb(scene, buffer_postprocessor=add_animation)
    return write_bytes(path, data)


def _glb_chunks(path: str | Path) -> tuple[dict, bytes]:
    raw = Path(path).read_bytes()
    magic, version, length = struct.unpack("<4sII", raw[:12])
    if magic != b"glTF" or version != 2:
        raise ValueError(f"{path}: not a glTF 2 binary file")
    n = struct.unpack("<I", raw[12:16])[0]
    tree = json.loads(raw[20:20 + n])
    off = 20 + n
    bn = struct.unpack("<I", raw[off:off + 4])[0]
    return tree, raw[off + 8: off + 8 + bn]


def read_glb_animation(path: str | Path) -> tuple[np.ndarray, dict[str, dict[str, np.ndarray]]]:
    """(times (F,), {node name: {'translation'|'rotation'|'scale': (F, 3|4)}}) of a GLB's first animation."""
    tree, blob = _glb_chunks(path)
    if not tree.get("animations"):
        raise ValueError(f"{path}: no animations")

    def read(ai: int) -> np.ndarray:
        a = tree["accessors"][ai]
        v = tree["bufferViews"][a["bufferView"]]
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[a["type"]]
        start = v.get("byteOffset", 0) + a.get("byteOffset", 0)
        arr = np.frombuffer(blob, "<f4", count=a["count"] * width, offset=start)
        return arr.reshape(a["count"], width) if width > 1 else arr

    anim = tree["animations"][0]
    out: dict[str, dict[str, np.ndarray]] = {}
    times = None
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        times = read(s["input"]) if times is None else times
        name = tree["nodes"][ch["target"]["node"]]["name"]
        out.setdefault(name, {})[ch["target"]["path"]] = read(s["output"])
    return np.asarray(times), out
