"""Which joints of a triangulated hand each camera sees: rays against the hand's own surface, built from its joints.

The hand's surface is approximated from its 3D joints alone (N, 21, 3) and its size: a tapered capsule per finger
bone (a finger's width from anthropometry), the palm as a slab (a fan of triangular prisms between the wrist and
the MCPs, with the palm's thickness), and the forearm as a capsule towards the elbow when a body gives one. A joint
is hidden in a view when the ray from the camera centre to the joint enters any of these before it reaches the
joint's own surface: the ray stops `joint_tolerance` short of the joint (its own surface radius plus a margin),
so the joint's own bone only hides it when seen along the bone from its far end, as a depth test would decide.
The renderer (core.synth.capture.joint_visibility) uses the same definition on its exact surfaces: a joint is
visible when it lies inside the image and its own surface is the first thing the camera sees along its ray.

Lengths are fractions of the hand length L (wrist to middle fingertip), so any world unit works. Shapes: N hands,
V views, P = 21 joints, K capsules, T prisms.
"""

from __future__ import annotations

import numpy as np

from core.anatomy import FINGER_RADII  # surface radii × L at (base, j2, j3, tip) of each finger
from core.body import COCO19
from core.camera import Rig
from core.segments import segment_closest
from core.skeleton import FINGERS, NUM_KEYPOINTS, hand_name

PALM_HALF_THICKNESS = 0.062  # × L
WRIST_HALF_WIDTH = 0.12  # × L: the palm's width where it meets the forearm, each side of the wrist joint
FOREARM_RADII = (0.10, 0.125)  # × L at the wrist and the elbow
FOREARM_START = 0.06  # × L: the forearm's surface begins this far behind the wrist joint
MARGIN = 0.018  # × L: slack beyond a joint's own surface radius (about 3.5 mm on a 19 cm hand)
# wrist -> MCP distance of the index, middle, ring and little fingers, × L (the same model's means)
_MCP_REACH = np.array([0.453, 0.450, 0.434, 0.425])
_MCPS = (5, 9, 13, 17)


def hand_length(points3d: np.ndarray) -> np.ndarray:
    """(N,) hand length (wrist to middle fingertip) of 3D hands (N, 21, 3), from the wrist → MCP distances (the
    palm does not bend); NaN without a triangulated wrist and MCP."""
    X = np.asarray(points3d, np.float64)
    reach = np.linalg.norm(X[:, list(_MCPS)] - X[:, :1], axis=-1) / _MCP_REACH  # (N, 4)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(reach)
        n = ok.sum(axis=1)
        est = np.where(ok, reach, 0.0).sum(axis=1) / np.maximum(n, 1)
    return np.where(n > 0, est, np.nan)


def joint_tolerance(length: np.ndarray) -> np.ndarray:
    """(N, 21): how far in front of each joint its own surface may lie (world units) for hands of `length` (N,):
    the surface radius × 1.25 plus a margin; the palm's thickness at the MCPs and the thumb's CMC."""
    tol = np.zeros(NUM_KEYPOINTS)
    tol[0] = 0.16
    for f, chain in enumerate(FINGERS):
        tol[list(chain)] = FINGER_RADII[f] * 1.25 + MARGIN
    tol[list(_MCPS)] = np.maximum(tol[list(_MCPS)], PALM_HALF_THICKNESS * 1.3 + MARGIN)
    tol[1] = max(tol[1], PALM_HALF_THICKNESS * 1.6 + MARGIN)
    return np.asarray(length, np.float64)[:, None] * tol[None]


def finger_capsules(points3d: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                          np.ndarray]:
    """Tapered capsules of the 15 phalanges: ends a, b (N, 15, 3) and radii ra, rb (N, 15); NaN ends where a joint
    is missing (such capsules never hide anything)."""
    X = np.asarray(points3d, np.float64)
    ia, ib, fa, fb = [], [], [], []
    for f, chain in enumerate(FINGERS):
        for k in range(3):
            ia.append(chain[k])
            ib.append(chain[k + 1])
            fa.append(FINGER_RADII[f, k])
            fb.append(FINGER_RADII[f, k + 1])
    L = np.asarray(length, np.float64)[:, None]
    return X[:, ia], X[:, ib], L * np.array(fa), L * np.array(fb)


def forearm_capsule(points3d: np.ndarray, elbows: np.ndarray | None, length: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The forearm from just behind the wrist to the elbow (N, 3) as one capsule: a, b (N, 1, 3), ra, rb (N, 1).
    NaN (nothing) without an elbow, or where the elbow is implausibly near or far (not this hand's arm)."""
    X = np.asarray(points3d, np.float64)
    N = len(X)
    L = np.asarray(length, np.float64)
    if elbows is None:
        nan = np.full((N, 1, 3), np.nan)
        return nan, nan, np.zeros((N, 1)), np.zeros((N, 1))
    W = X[:, 0]
    E = np.asarray(elbows, np.float64).reshape(N, 3)
    d = np.linalg.norm(E - W, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = (d > 0.8 * L) & (d < 2.5 * L)
        u = (W - E) / d[:, None]
    a = np.where(ok[:, None], W - u * FOREARM_START * L[:, None], np.nan)
    b = np.where(ok[:, None], E, np.nan)
    return a[:, None], b[:, None], (FOREARM_RADII[0] * L)[:, None], (FOREARM_RADII[1] * L)[:, None]


def elbows_from_body(body: np.ndarray | None, hands: np.ndarray) -> np.ndarray | None:
    """(N, 3) elbow of each hand's arm (hands (N,): 0 right, 1 left) from coco19 bodies (N, 19, 4); NaN where the
    body or its elbow is missing; None without bodies."""
    if body is None:
        return None
    b = np.asarray(body, np.float64)
    idx = np.array([COCO19[f"{hand_name(h)[0]}_elbow"] for h in np.asarray(hands).ravel()], dtype=np.int64)
    e = b[np.arange(len(b)), idx] if len(b) else np.zeros((0, 4))
    with np.errstate(invalid="ignore"):
        return np.where((e[:, 3] > 0)[:, None], e[:, :3], np.nan)


def palm_prisms(points3d: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The palm as a fan of triangles (N, 7, 3, 3) around its centre, through the wrist's two sides, the thumb's
    CMC and the four MCPs, and its half thickness (N,); NaN triangles where a joint is missing."""
    X = np.asarray(points3d, np.float64)
    L = np.asarray(length, np.float64)
    W = X[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        side = X[:, 5] - X[:, 17]  # across the palm, little → index side
        side = side / np.linalg.norm(side, axis=-1, keepdims=True)
    radial = W + side * (WRIST_HALF_WIDTH * L)[:, None]
    ulnar = W - side * (WRIST_HALF_WIDTH * L)[:, None]
    ring = np.stack([radial, X[:, 1], X[:, 5], X[:, 9], X[:, 13], X[:, 17], ulnar], axis=1)  # (N, 7, 3)
    centre = np.mean(ring, axis=1, keepdims=True)
    tris = np.stack([np.broadcast_to(centre, ring.shape), ring, np.roll(ring, -1, axis=1)], axis=2)
    return tris, PALM_HALF_THICKNESS * L


def _truncated_rays(centers: np.ndarray, points3d: np.ndarray, tolerance: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Ray starts (1, V, 1, 3) and ends (N, V, P, 3): camera centre to `tolerance` (N, P) short of each joint."""
    C = np.asarray(centers, np.float64)[None, :, None, :]
    X = np.asarray(points3d, np.float64)[:, None, :, :]
    d = X - C
    n = np.sqrt(np.sum(d * d, -1, keepdims=True))
    with np.errstate(invalid="ignore", divide="ignore"):
        keep = np.clip(1.0 - tolerance[:, None, :, None] / n, 0.0, 1.0)
    return C, C + d * keep


def hidden_by_capsules(starts: np.ndarray, ends: np.ndarray, a: np.ndarray, b: np.ndarray, ra: np.ndarray,
                       rb: np.ndarray) -> np.ndarray:
    """(N, V, P) bool: rays (starts (1, V, 1, 3) → ends (N, V, P, 3)) that pass through any tapered capsule
    a, b (N, K, 3), ra, rb (N, K). NaN capsules hide nothing."""
    dist, _, t = segment_closest(starts[..., None, :], ends[..., None, :], a[:, None, None], b[:, None, None])
    r = ra[:, None, None] + (rb - ra)[:, None, None] * t
    with np.errstate(invalid="ignore"):
        return np.any(dist < r, axis=-1)


def hidden_by_prisms(starts: np.ndarray, ends: np.ndarray, tris: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N, V, P) bool: rays that cross any triangle (N, T, 3, 3) thickened by ± `half` (N,) along its normal — a
    convex prism, clipped Cyrus–Beck style against its five faces. Degenerate or NaN triangles hide nothing."""
    A, B, C = tris[:, :, 0], tris[:, :, 1], tris[:, :, 2]  # (N, T, 3)
    nrm = np.cross(B - A, C - A)
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)
    # Half-spaces m·p <= h: the two faces, then each edge's outward side (in the triangle's plane).
    ms, hs = [nrm, -nrm], [np.sum(nrm * A, -1) + half[:, None], -np.sum(nrm * A, -1) + half[:, None]]
    for p, q, o in ((A, B, C), (B, C, A), (C, A, B)):
        m = np.cross(q - p, nrm)
        m = np.where((np.sum(m * (o - p), -1) > 0)[..., None], -m, m)
        ms.append(m)
        hs.append(np.sum(m * p, -1))
    M = np.stack(ms, axis=2)[:, None, None]  # (N, 1, 1, T, 5, 3)
    H = np.stack(hs, axis=2)[:, None, None]  # (N, 1, 1, T, 5)
    p0 = starts[..., None, None, :]
    D = (ends - starts)[..., None, None, :]  # (N, V, P, 1, 1, 3)
    num = H - np.sum(M * p0, -1)
    den = np.sum(M * D, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = num / den
        enter = np.max(np.where(den < 0, ratio, 0.0), axis=-1)
        leave = np.min(np.where(den > 0, ratio, 1.0), axis=-1)
        parallel_out = np.any((den == 0) & (num < 0), axis=-1)
        hit = (enter < leave) & ~parallel_out & np.all(np.isfinite(ratio) | (den == 0), axis=-1)
    return np.any(hit, axis=-1)


def self_occlusion(rig: Rig, points3d: np.ndarray, elbows: np.ndarray | None = None, chunk: int = 32
                   ) -> np.ndarray:
    """(N, V, P) bool: joints of 3D hands (N, 21, 3) that their own hand (fingers, palm, and the forearm when
    `elbows` (N, 3) are known, NaN rows where not) hides from camera v. False where a joint is missing."""
    X = np.asarray(points3d, np.float64)
    N, V = len(X), len(rig)
    out = np.zeros((N, V, NUM_KEYPOINTS), bool)
    E = None if elbows is None else np.asarray(elbows, np.float64).reshape(N, 3)
    for i in range(0, N, chunk):  # bounded memory: N × V × P × K pairs
        sl = slice(i, i + chunk)
        Xi = X[sl]
        L = hand_length(Xi)
        starts, ends = _truncated_rays(rig.centers, Xi, joint_tolerance(L))
        fa, fb, fra, frb = finger_capsules(Xi, L)
        aa, ab, ara, arb = forearm_capsule(Xi, None if E is None else E[sl], L)
        a, b = np.concatenate([fa, aa], 1), np.concatenate([fb, ab], 1)
        ra, rb = np.concatenate([fra, ara], 1), np.concatenate([frb, arb], 1)
        tris, half = palm_prisms(Xi, L)
        hidden = hidden_by_capsules(starts, ends, a, b, ra, rb) | hidden_by_prisms(starts, ends, tris, half)
        out[sl] = hidden & np.all(np.isfinite(Xi), axis=-1)[:, None, :] & np.isfinite(L)[:, None, None]
    return out


def joint_visibility(rig: Rig, points3d: np.ndarray, elbows: np.ndarray | None = None,
                     occluded_by_body: np.ndarray | None = None) -> np.ndarray:
    """(N, V, P) bool: joints of 3D hands (N, 21, 3) that camera v sees — triangulated, projecting inside the
    image, hidden neither by the hand itself (`self_occlusion`) nor by the body (`occluded_by_body` (N, V, P),
    core.body.occlusion_by_body, where a body exists)."""
    X = np.asarray(points3d, np.float64)
    vis = rig.in_image(rig.project(X)) & np.all(np.isfinite(X), axis=-1)[:, None, :]
    vis &= ~self_occlusion(rig, X, elbows)
    if occluded_by_body is not None:
        vis &= ~np.asarray(occluded_by_body, bool)
    return vis


def agreement(predicted: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """Agreement of predicted visibility with the truth over `mask` (same shapes, bool): overall, on truly
    visible joints (share called visible), on truly hidden ones (share called hidden), the share truly visible
    (what calling every joint visible scores) and the count."""
    p, t = np.asarray(predicted, bool), np.asarray(truth, bool)
    m = np.ones(p.shape, bool) if mask is None else np.asarray(mask, bool)
    n = int(m.sum())
    nv, nh = int((m & t).sum()), int((m & ~t).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        return {"n": n, "agreement": float((m & (p == t)).sum() / n) if n else float("nan"),
                "on_visible": float((m & t & p).sum() / nv) if nv else float("nan"),
                "on_hidden": float((m & ~t & ~p).sum() / nh) if nh else float("nan"),
                "all_visible_baseline": float(nv / n) if n else float("nan")}
