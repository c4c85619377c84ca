"""Calibrations against known cameras: errors after a rigid alignment, and the noise floor (the same bundle
adjustment started from the true cameras on the same detected corners)."""

from __future__ import annotations

import numpy as np

from core.calib.bundle import Observations, RigState, bundle_adjust
from core.calib.charuco import BoardDetections, BoardSpec
from core.calib.extrinsics import board_poses, boards_in_world, rotation_angle
from core.camera import Camera, Rig


def rigid_alignment(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) minimising Σ |A·src + b − dst|² over rotations A (Kabsch), for points (n, 3)."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((dst - cd).T @ (src - cs))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    A = U @ D @ Vt
    return A, cd - A @ cs


def rig_errors(est: Rig, truth: Rig) -> dict[str, np.ndarray]:
    """Per camera (matched by name): centre error (world units), rotation error (deg), focal error (%), principal
    point error (px), after moving `est` onto `truth` by the rigid transform that best fits the centres."""
    by_name = {c.name: c for c in truth}
    tru = Rig([by_name[c.name] for c in est])
    A, b = rigid_alignment(est.centers, tru.centers)  # est world -> truth world
    centres = est.centers @ A.T + b
    R_aligned = np.einsum("vij,kj->vik", est.R, A)  # world' = A world + b  =>  R' = R Aᵀ
    rot = np.degrees(rotation_angle(np.einsum("vij,vkj->vik", R_aligned, tru.R)))
    f_est = (est.K[:, 0, 0] + est.K[:, 1, 1]) / 2
    f_tru = (tru.K[:, 0, 0] + tru.K[:, 1, 1]) / 2
    return {"centre": np.linalg.norm(centres - tru.centers, axis=1), "rotation_deg": rot,
            "focal_pct": 100 * np.abs(f_est - f_tru) / f_tru,
            "principal_px": np.linalg.norm(est.K[:, :2, 2] - tru.K[:, :2, 2], axis=1)}


def in_first_camera(rig: Rig) -> Rig:
    """The same cameras with the world moved to the first camera's frame."""
    R0, t0 = rig[0].R, rig[0].t
    cams = []
    for c in rig:
        R = c.R @ R0.T
        cams.append(Camera(c.K, R, c.t - R @ t0, c.dist, c.width, c.height, c.name))
    return Rig(cams)


def truth_start(truth: Rig, det: BoardDetections, spec: BoardSpec) -> RigState:
    """The true cameras (world: the first camera) and board poses solved from them, as a bundle start."""
    by_name = {c.name: c for c in truth}
    rig = in_first_camera(Rig([by_name[n] for n in det.names]))
    obj = spec.object_points()
    Rb, tb, valid, rms = board_poses(det.corners, obj, rig.K, rig.dist)
    Rw, tw, _ = boards_in_world(rig.R, rig.t, Rb, tb, valid, rms, range(len(rig)))
    return RigState(rig.K.copy(), rig.dist.copy(), rig.R.copy(), rig.t.copy(), Rw, tw)


def noise_floor(truth: Rig, det: BoardDetections, spec: BoardSpec, refine_intrinsics: bool = True,
                fix_k3: bool = True) -> tuple[Rig, float]:
    """(rig, seconds): the bundle adjustment started from the true cameras, on the same corners."""
    start = truth_start(truth, det, spec)
    Rb, tb, valid, _ = board_poses(det.corners, spec.object_points(), start.K, start.dist)
    posed = valid.any(axis=1)
    obs = Observations.from_corners(det.corners, posed)
    res = bundle_adjust(start, obs, spec.object_points(), refine_intrinsics, fix_k3)
    s = res.state
    rig = Rig([Camera(s.K[v], s.R[v], s.t[v], s.dist[v], int(det.sizes[v][0]), int(det.sizes[v][1]), n)
               for v, n in enumerate(det.names)])
    return rig, res.seconds
