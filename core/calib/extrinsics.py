"""Initial extrinsics: board poses per view (solvePnP), relative poses of camera pairs that see the board at the
same time, and camera poses chained from a root over the maximum spanning tree of the pair graph (edge weight =
frames both cameras saw the board in).

Poses map the first frame's coordinates to the second's: X_cam = R · X_board + t.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from core.calib.intrinsics import MIN_CORNERS
from core.camera import rodrigues_to_matrix
from core.reprojection import pixel_distance

MAX_POSE_RMS = 2.0       # px: a board pose that fits worse than this is not trusted to chain cameras
MIN_SHARED = 2           # frames two cameras must share to be joined


def board_poses(corners: np.ndarray, obj: np.ndarray, K: np.ndarray, dist: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Board → camera poses per frame and view: (R (F, V, 3, 3), t (F, V, 3), valid (F, V), rms (F, V) px)."""
    F, V = corners.shape[:2]
    seen = np.isfinite(corners[..., 0])
    R = np.tile(np.eye(3), (F, V, 1, 1))
    t = np.zeros((F, V, 3))
    rms = np.full((F, V), np.inf)
    for f, v in zip(*np.nonzero(seen.sum(-1) >= MIN_CORNERS), strict=True):
        o = obj[seen[f, v]].astype(np.float64)
        p = corners[f, v, seen[f, v]].astype(np.float64)
        ok, rvec, tvec = cv2.solvePnP(o, p, K[v], dist[v], flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            continue
        rvec, tvec = cv2.solvePnPRefineLM(o, p, K[v], dist[v], rvec, tvec)
        proj, _ = cv2.projectPoints(o, rvec, tvec, K[v], dist[v])
        rms[f, v] = float(np.sqrt(np.mean(pixel_distance(proj.reshape(-1, 2), p) ** 2)))
        R[f, v], t[f, v] = rodrigues_to_matrix(rvec.ravel()), tvec.ravel()
    valid = rms < MAX_POSE_RMS
    return R, t, valid, rms


def rotation_mean(R: np.ndarray) -> np.ndarray:
    """Chordal mean of rotations (n, 3, 3)."""
    U, _, Vt = np.linalg.svd(R.sum(0))
    M = U @ Vt
    if np.linalg.det(M) < 0:
        M = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return M


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angles (...,) in radians of rotations (..., 3, 3)."""
    return np.arccos(np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))


def robust_relative_pose(R: np.ndarray, t: np.ndarray, inlier_deg: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """One pose from many estimates (n, 3, 3), (n, 3): the medoid's neighbours (within `inlier_deg` and a robust
    translation bound), averaged."""
    n = len(R)
    sample = np.linspace(0, n - 1, min(n, 60)).astype(int)
    ang = rotation_angle(np.einsum("aij,bkj->abik", R[sample], R[sample]))
    med = sample[int(np.argmin(ang.sum(1)))]
    d_ang = np.degrees(rotation_angle(np.einsum("ij,nkj->nik", R[med], R)))
    d_t = np.linalg.norm(t - np.median(t, axis=0), axis=1)
    keep = (d_ang < inlier_deg) & (d_t <= max(3.0 * float(np.median(d_t)), 1e-9))
    if keep.sum() < 1:
        keep = np.arange(n) == med
    return rotation_mean(R[keep]), t[keep].mean(0)


@dataclass
class PairGraph:
    weights: np.ndarray       # (V, V) frames both cameras posed the board in
    R: np.ndarray             # (V, V, 3, 3) camera j -> camera i
    t: np.ndarray             # (V, V, 3)


def pair_graph(Rb: np.ndarray, tb: np.ndarray, valid: np.ndarray) -> PairGraph:
    """Relative poses of every camera pair from board poses (F, V, ...) seen by both in the same frame."""
    V = valid.shape[1]
    W = np.zeros((V, V), np.int64)
    R = np.tile(np.eye(3), (V, V, 1, 1))
    t = np.zeros((V, V, 3))
    for i in range(V):
        for j in range(i + 1, V):
            both = valid[:, i] & valid[:, j]
            if both.sum() < MIN_SHARED:
                continue
            Rij = np.einsum("fab,fcb->fac", Rb[both, i], Rb[both, j])  # R_ib R_jbᵀ
            tij = tb[both, i] - np.einsum("fab,fb->fa", Rij, tb[both, j])
            Rm, tm = robust_relative_pose(Rij, tij)
            W[i, j] = W[j, i] = int(both.sum())
            R[i, j], t[i, j] = Rm, tm
            R[j, i], t[j, i] = Rm.T, -Rm.T @ tm
    return PairGraph(W, R, t)


def components(weights: np.ndarray) -> list[list[int]]:
    """Connected components of the pair graph, largest first (ties: lowest camera first)."""
    V = len(weights)
    label = -np.ones(V, int)
    comps = []
    for s in range(V):
        if label[s] >= 0:
            continue
        stack, comp = [s], []
        label[s] = len(comps)
        while stack:
            i = stack.pop()
            comp.append(i)
            for j in np.flatnonzero(weights[i] > 0):
                if label[j] < 0:
                    label[j] = len(comps)
                    stack.append(j)
        comps.append(sorted(comp))
    return sorted(comps, key=lambda c: (-len(c), c[0]))


def spanning_tree(weights: np.ndarray, root: int) -> dict[int, int]:
    """Parent of every camera reachable from `root` in the maximum spanning tree (Prim); the root maps to -1."""
    parent = {root: -1}
    best = np.where(weights[root] > 0, weights[root], -1).astype(float)
    via = np.full(len(weights), root)
    best[root] = -1
    while True:
        best[list(parent)] = -1
        j = int(np.argmax(best))
        if best[j] <= 0:
            return parent
        parent[j] = int(via[j])
        better = weights[j] > best
        via[better], best[better] = j, weights[j][better]


def chain_cameras(graph: PairGraph, parent: dict[int, int], root: int) -> tuple[np.ndarray, np.ndarray]:
    """World → camera poses (R (V, 3, 3), t (V, 3)) with the root camera as the world; unreached cameras keep I, 0."""
    V = len(graph.weights)
    R, t = np.tile(np.eye(3), (V, 1, 1)), np.zeros((V, 3))
    done = {root}
    order = [root]
    while len(order) < len(parent):
        for j, p in parent.items():
            if j not in done and p in done:
                # X_j = R_jp X_p + t_jp with (R_jp, t_jp) from the pair graph
                R[j] = graph.R[j, p] @ R[p]
                t[j] = graph.R[j, p] @ t[p] + graph.t[j, p]
                done.add(j)
                order.append(j)
    return R, t


def boards_in_world(Rc: np.ndarray, tc: np.ndarray, Rb: np.ndarray, tb: np.ndarray, valid: np.ndarray,
                    rms: np.ndarray, cameras: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board → world poses per frame (R (F, 3, 3), t (F, 3), posed (F,)) from the best-fitting view among
    `cameras`."""
    F = len(Rb)
    cams = np.asarray(cameras)
    score = np.where(valid[:, cams], rms[:, cams], np.inf)
    best = cams[np.argmin(score, axis=1)]
    posed = np.isfinite(score.min(axis=1))
    f = np.arange(F)
    Rw = np.einsum("fba,fbc->fac", Rc[best], Rb[f, best])  # R_vᵀ R_vb
    tw = np.einsum("fba,fb->fa", Rc[best], tb[f, best] - tc[best])
    return Rw, tw, posed

