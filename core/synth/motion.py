"""Smooth hand and arm motion at 30 fps, and the coco19 body that goes with it.

A person (not rendered) stands facing the capture volume; each hand's wrist moves smoothly around the
volume's centre, the elbow follows from two-link inverse kinematics, and the hand turns through forearm
pronation/supination, wrist flexion and deviation. Over a few seconds the hand shows the rigs every side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from core.synth.hand import ANGLE_HI, ANGLE_LO, POSE_NAMES, HandShape, forward_kinematics, sample_pose
from core.synth.rigs import CENTER, UP

FPS = 30.0
# Panoptic coco19 joint order.
COCO19 = ("neck", "nose", "body_center", "l_shoulder", "l_elbow", "l_wrist", "l_hip", "l_knee", "l_ankle",
          "r_shoulder", "r_elbow", "r_wrist", "r_hip", "r_knee", "r_ankle", "l_eye", "l_ear", "r_eye", "r_ear")
_J = {n: i for i, n in enumerate(COCO19)}


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rot(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about unit axes (..., 3) by angles (...) radians."""
    axis = np.asarray(axis, np.float64)
    ang = np.asarray(ang, np.float64)
    kx, ky, kz = axis[..., 0], axis[..., 1], axis[..., 2]
    z = np.zeros_like(kx)
    K = np.stack([z, -kz, ky, kz, z, -kx, -ky, kx, z], -1).reshape(axis.shape[:-1] + (3, 3))
    s, c = np.sin(ang)[..., None, None], np.cos(ang)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def smooth_curve(rng: np.random.Generator, frames: int, keys: np.ndarray, period: float) -> np.ndarray:
    """Interpolate keyframe values (n, ...) placed every ~`period` frames (jittered) with a cubic spline."""
    n = len(keys)
    times = np.cumsum(np.r_[0.0, rng.uniform(0.7, 1.3, n - 1) * period])
    times = times * (frames - 1 + period) / max(times[-1], 1e-9) - period / 2
    cs = CubicSpline(times, keys.reshape(n, -1), bc_type="clamped")
    return cs(np.arange(frames, dtype=np.float64)).reshape((frames,) + keys.shape[1:])


@dataclass
class HandTrack:
    side: str                 # "right" | "left"
    shape: HandShape
    angles: np.ndarray        # (F, 5, 4) degrees
    R: np.ndarray             # (F, 3, 3) hand frame axes (columns x, y, z) in the world
    wrist: np.ndarray         # (F, 3)
    elbow: np.ndarray         # (F, 3)
    joints: np.ndarray        # (F, 21, 3) world keypoints (cm)
    occluders: list           # per keyframe segment: (start_frame, end_frame, occluder dict or None)


@dataclass
class Sequence:
    frames: int
    hands: list               # [HandTrack] right first
    body: np.ndarray          # (F, 19, 4) coco19 x, y, z, confidence


def hand_world(shape: HandShape, angles: np.ndarray, R: np.ndarray, W: np.ndarray, left: bool) -> np.ndarray:
    j = forward_kinematics(shape, angles).joints
    if left:
        j = j * np.array([1.0, -1.0, 1.0])
    return W + j @ R.T


def make_sequence(rng: np.random.Generator, frames: int, hands: int = 1, center: np.ndarray = CENTER,
                  motion_radius: float = 6.0, occluder_rate: float = 0.0, length: float | None = None,
                  sample_occluder=None) -> Sequence:
    """A random, smooth F-frame sequence of one (right) or two hands with the body that holds them."""
    if frames < 1:
        raise ValueError(f"frames {frames}: need at least one")
    if hands not in (1, 2):
        raise ValueError(f"hands {hands}: must be 1 or 2")
    F = int(frames)
    up = UP
    down = -up
    phi = rng.uniform(0, 2 * np.pi)
    fwd = np.array([np.sin(phi), 0.0, np.cos(phi)])
    right = np.cross(fwd, up)
    shape_r = HandShape.sample(rng, length)
    s = shape_r.length / 18.5
    La, Lf = 30.0 * s, 26.0 * s
    neck = center - fwd * 34.0 * s + up * 27.0 * s
    sides = ["right"] if hands == 1 else ["right", "left"]
    period = FPS * 1.2
    nkey = int(np.ceil(F / period)) + 3
    tracks = []
    shoulders = {}
    for side in sides:
        left = side == "left"
        sgn = -1.0 if left else 1.0
        shape = shape_r if not left else HandShape.sample(rng, shape_r.length * (1 + rng.normal(0, 0.01)))
        S = neck + right * sgn * 17.0 * s + down * 4.0 * s
        shoulders[side] = S
        c = center + (right * sgn * 12.0 * s if hands == 2 else 0.0)
        # Keyframes: poses, wrist offsets, elbow swivel, pronation (alternating extremes), flexion, deviation.
        names = [POSE_NAMES[int(k)] for k in rng.integers(len(POSE_NAMES), size=nkey)]
        pose_keys = np.stack([sample_pose(rng, nm, shape=shape) for nm in names])
        off_keys = rng.uniform(-1, 1, (nkey, 3)) * motion_radius
        swivel = np.radians(rng.uniform(-10, 70, nkey))
        lohi = np.where(np.arange(nkey) % 2 == (rng.integers(2)), 1.0, 0.0)
        pron = np.radians(np.where(lohi > 0, rng.uniform(110, 200, nkey), rng.uniform(-40, 70, nkey)))
        flex = np.radians(rng.uniform(-55, 65, nkey))
        dev = np.radians(rng.uniform(-20, 30, nkey))
        angles = np.clip(smooth_curve(rng, F, pose_keys, period), ANGLE_LO, ANGLE_HI)
        off = smooth_curve(rng, F, off_keys, period)
        sw, pr = smooth_curve(rng, F, swivel, period), smooth_curve(rng, F, pron, period * 1.4)
        fl, dv = smooth_curve(rng, F, flex, period), smooth_curve(rng, F, dev, period)
        target = c + off
        # The wrist sits behind the hand centre, towards the shoulder.
        W = target - _unit(target - S) * 0.38 * shape.length
        d = W - S
        dist = np.linalg.norm(d, axis=1)
        reach = La + Lf - 0.5
        far = dist > reach
        W[far] = S + d[far] / dist[far, None] * reach
        d = W - S
        dist = np.linalg.norm(d, axis=1)
        dn = d / dist[:, None]
        a = (La ** 2 - Lf ** 2 + dist ** 2) / (2 * dist)
        rad = np.sqrt(np.maximum(La ** 2 - a ** 2, 0.0))
        ref = down[None] * np.cos(sw)[:, None] + right[None] * sgn * np.sin(sw)[:, None]
        ref = ref - dn * np.sum(ref * dn, 1, keepdims=True)
        ref = _unit(ref)
        E = S + dn * a[:, None] + ref * rad[:, None]
        u = _unit(W - E)
        # Forearm frame at pronation 0: palm facing down.
        n0 = down[None] - u * np.sum(down[None] * u, 1, keepdims=True)
        bad = np.linalg.norm(n0, axis=1) < 1e-3
        n0[bad] = fwd
        n0 = _unit(n0)
        y0 = np.cross(n0, u)
        Rf = np.stack([u, y0, n0], -1)                          # columns x, y, z
        Rp = _rot(np.broadcast_to(np.array([1.0, 0, 0]), (F, 3)), pr if not left else -pr)
        Ry = _rot(np.broadcast_to(np.array([0, 1.0, 0]), (F, 3)), -fl)
        Rz = _rot(np.broadcast_to(np.array([0, 0, 1.0]), (F, 3)), dv * sgn)
        R = Rf @ Rp @ Ry @ Rz
        joints = np.stack([hand_world(shape, angles[i], R[i], W[i], left) for i in range(F)])
        occ = []
        if occluder_rate > 0 and sample_occluder is not None:
            seg = int(period * 2)
            for f0 in range(0, F, seg):
                o = sample_occluder(rng, shape.length) if rng.random() < occluder_rate else None
                occ.append((f0, min(F, f0 + seg), o))
        tracks.append(HandTrack(side, shape, angles, R, W, E, joints, occ))
    body = _body(F, neck, fwd, right, up, s, shoulders, tracks)
    return Sequence(F, tracks, body)


def _body(F, neck, fwd, right, up, s, shoulders, tracks) -> np.ndarray:
    down = -up
    B = np.zeros((F, 19, 4))
    B[..., 3] = 1.0
    La, Lf = 30.0 * s, 26.0 * s
    for side, sgn in (("right", 1.0), ("left", -1.0)):
        S = neck + right * sgn * 17.0 * s + down * 4.0 * s
        tr = next((t for t in tracks if t.side == side), None)
        if tr is None:  # the arm without a tracked hand hangs by the side
            E = np.broadcast_to(S + down * La + right * sgn * 3.0 * s, (F, 3))
            W = np.broadcast_to(E + down * Lf * 0.95 + fwd * 6.0 * s, (F, 3))
        else:
            E, W = tr.elbow, tr.wrist
        p = "r_" if side == "right" else "l_"
        B[:, _J[p + "shoulder"], :3] = S
        B[:, _J[p + "elbow"], :3] = E
        B[:, _J[p + "wrist"], :3] = W
        hip = neck + down * 52.0 * s + right * sgn * 10.0 * s
        B[:, _J[p + "hip"], :3] = hip
        B[:, _J[p + "knee"], :3] = hip + down * 45.0 * s + fwd * 2.0 * s
        B[:, _J[p + "ankle"], :3] = hip + down * 88.0 * s
        B[:, _J[p + "eye"], :3] = neck + up * 24.0 * s + fwd * 8.0 * s + right * sgn * 3.2 * s
        B[:, _J[p + "ear"], :3] = neck + up * 22.0 * s + right * sgn * 7.5 * s
    B[:, _J["neck"], :3] = neck
    B[:, _J["nose"], :3] = neck + up * 21.0 * s + fwd * 10.0 * s
    B[:, _J["body_center"], :3] = neck + down * 52.0 * s
    return B
