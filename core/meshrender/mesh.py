"""The hand and forearm of one frame as one triangle mesh (trimesh): a tapered capsule per bone, the palm as the
convex hull of its knuckles and wrist thickened by its own width, the forearm a tapered cylinder. Each vertex
carries its skin tone (albedo) with a low-frequency mottling, so the surface is never a flat colour."""

from __future__ import annotations

import numpy as np
import trimesh

from core.meshrender.hand import MeshHand

PALM_POINTS = [0, 1, 2, 5, 9, 13, 17]  # joints whose hull is the palm


def _capsule(a: np.ndarray, b: np.ndarray, ra: float, rb: float, count: int = 8) -> trimesh.Trimesh:
    """A capsule from a to b, radius ra at a and rb at b (the tip end scaled down)."""
    d = b - a
    h = float(np.linalg.norm(d))
    r = max(ra, rb)
    cap = trimesh.creation.capsule(height=max(h, 1e-3), radius=r, count=[count, count])
    v = cap.vertices.copy()
    # the capsule lies along z from -h/2 - r to h/2 + r: taper its radius from ra to rb along z
    t = np.clip((v[:, 2] + h / 2) / max(h, 1e-3), 0, 1)
    scale = (ra + (rb - ra) * t) / r
    v[:, :2] *= scale[:, None]
    v[:, 2] += h / 2
    z = d / max(h, 1e-9)
    x = np.cross(z, [0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    cap.vertices = a + v @ np.stack([x, y, z])
    return cap


def hand_mesh(hand: MeshHand, joints: np.ndarray, R: np.ndarray, elbow: np.ndarray, skin: np.ndarray,
              mottle_seed: int) -> trimesh.Trimesh:
    """The mesh of hand joints `(21, 3)` (world cm) with the hand frame `R (3, 3)`, its forearm to `elbow (3,)`;
    vertex colours from `skin (3,)` linear RGB in 0..1, mottled by a fixed field of seed `mottle_seed`."""
    parts = []
    for f in range(5):
        idx = [1 + 4 * f + k for k in range(4)]
        chain = ([0] if f == 0 else []) + idx
        for k in range(len(chain) - 1):
            kk = max(0, k - (1 if f == 0 else 0))
            parts.append(_capsule(joints[chain[k]], joints[chain[k + 1]], hand.radius(f, kk),
                                  hand.radius(f, kk + 1)))
    n = R[:, 2]  # out of the palm
    thick = 0.11 * hand.palm
    pts = np.concatenate([joints[PALM_POINTS] + n * thick, joints[PALM_POINTS] - n * thick * 0.7])
    across = R[:, 0] * 0.22 * hand.palm * hand.width
    pts = np.concatenate([pts, joints[[0]] + across + n * thick, joints[[0]] - across - n * thick * 0.5])
    parts.append(trimesh.convex.convex_hull(pts))
    parts.append(_capsule(elbow, joints[0], 0.36 * hand.palm, 0.27 * hand.palm, count=10))
    mesh = trimesh.util.concatenate(parts)
    rng = np.random.default_rng(mottle_seed)
    k = rng.normal(size=(3, 3)) / (0.9 * hand.palm)
    phase = rng.uniform(0, 2 * np.pi, 3)
    field = np.sin(mesh.vertices @ k.T + phase).mean(axis=1)  # (Nv,) in -1..1, smooth over a few cm
    tone = np.clip(skin[None] * (1.0 + 0.12 * field[:, None]), 0, 1)
    mesh.visual.vertex_colors = np.concatenate([np.round(tone * 255), np.full((len(tone), 1), 255)],
                                               axis=1).astype(np.uint8)
    return mesh
