"""The body as an occluder: Panoptic coco19 joint indices, capsules around the torso, head, shoulders and upper
arms, and which camera rays to a hand's joints pass through them (Algorithm 1's filters and labels use it)."""

from __future__ import annotations

import numpy as np

from core.camera import Rig
from core.params import BootstrapParams
from core.segments import segment_closest

# Panoptic coco19 joint indices.
COCO19 = {"neck": 0, "nose": 1, "body_center": 2, "l_shoulder": 3, "l_elbow": 4, "l_wrist": 5, "l_hip": 6,
          "l_knee": 7, "l_ankle": 8, "r_shoulder": 9, "r_elbow": 10, "r_wrist": 11, "r_hip": 12, "r_knee": 13,
          "r_ankle": 14, "l_eye": 15, "l_ear": 16, "r_eye": 17, "r_ear": 18}


def body_capsules(body: np.ndarray, unit_m: float, params: BootstrapParams
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsules (F, C, 3) ends a and b, radii (F, C) for torso, head, shoulders and upper arms of coco19 bodies
    (F, 19, 4). The forearms are left out: the hand's own forearm always touches it. Missing joints give NaN."""
    b = np.asarray(body, dtype=np.float64)
    J = COCO19
    pairs = [("neck", "body_center", params.body_radius_m), ("neck", "nose", params.body_radius_m * 0.8),
             ("l_shoulder", "r_shoulder", params.limb_radius_m), ("l_shoulder", "l_elbow", params.limb_radius_m),
             ("r_shoulder", "r_elbow", params.limb_radius_m), ("l_hip", "r_hip", params.body_radius_m)]
    ia = [J[p[0]] for p in pairs]
    ib = [J[p[1]] for p in pairs]
    ok = (b[..., ia, 3] > 0) & (b[..., ib, 3] > 0)
    A = np.where(ok[..., None], b[..., ia, :3], np.nan)
    B = np.where(ok[..., None], b[..., ib, :3], np.nan)
    r = np.broadcast_to(np.array([p[2] for p in pairs]) / unit_m, ok.shape)
    return A, B, r


def occlusion_by_body(rig: Rig, points3d: np.ndarray, body: np.ndarray | None, unit_m: float,
                      params: BootstrapParams) -> np.ndarray:
    """(F, V, P) bool: the segment from camera v to keypoint p passes through a body capsule (not just at its end).

    body (F, 19, 4) coco19 with NaN rows where a frame has no body; None gives all False."""
    X = np.asarray(points3d, dtype=np.float64)
    F, P = X.shape[:2]
    V = len(rig)
    if body is None or not params.body_occlusion:
        return np.zeros((F, V, P), bool)
    A, B, r = body_capsules(body, unit_m, params)  # (F, C, 3), (F, C)
    C0 = rig.centers[None, :, None, None, :]  # (1, V, 1, 1, 3)
    Xp = X[:, None, :, None, :]  # (F, 1, P, 1, 3)
    dist, s, _ = segment_closest(C0, Xp, A[:, None, None], B[:, None, None])  # (F, V, P, C)
    ray_len = np.linalg.norm(Xp - C0, axis=-1)
    # Blocked when the capsule surface lies between the camera and the point, clear of the point itself.
    blocked = (dist < r[:, None, None]) & ((1.0 - s) * ray_len > r[:, None, None])
    return np.any(blocked, axis=-1) & np.all(np.isfinite(X), axis=-1)[:, None, :]
