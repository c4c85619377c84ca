"""Palm and finger geometry of triangulated hands (F, 21, 3) for the per-finger checks (core.fingers.checks): the
hand's scale (palm length), the palm's frame, distances to finger chains and the bends at each joint."""

from __future__ import annotations

import warnings

import numpy as np

from core.anatomy import BONE_FRACTION_RANGE  # anthropometric bone lengths, × hand length
from core.skeleton import FINGERS

KNUCKLES = (5, 9, 13, 17)  # index..little MCPs: with the wrist, the palm
CHAINS = np.array(FINGERS)  # (5, 4) keypoints of each finger, base to tip
BONE_RANGE = BONE_FRACTION_RANGE.reshape(5, 4, 2)  # (finger, wrist → base and the three phalanges, lo/hi)
# The longest phalanges (5, 3) in palm lengths: hand-length fractions over the median wrist → MCP fraction.
LONGEST_PHALANX = BONE_RANGE[:, 1:, 1] / np.median(BONE_RANGE[1:, 0].mean(-1))


def palm_lengths(points3d: np.ndarray) -> np.ndarray:
    """(F,) the hand's scale: the median wrist → knuckle (index..little MCP) distance; NaN without a wrist."""
    P = np.asarray(points3d, np.float64)
    d = np.linalg.norm(P[:, list(KNUCKLES)] - P[:, :1], axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames without any knuckle: NaN
        return np.nanmedian(d, axis=1)


def point_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of points (..., n, 3) to polylines (..., m, 3) broadcast over the leading axes: (..., n).
    Segments with a missing end are skipped (inf where no segment is left)."""
    a = line[..., None, :-1, :]  # (..., 1, m-1, 3)
    ab = line[..., None, 1:, :] - a
    p = points[..., :, None, :]  # (..., n, 1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.clip(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)  # (..., n, m-1)
    return np.min(np.where(np.isfinite(d), d, np.inf), axis=-1)


def chain_samples(chains: np.ndarray) -> np.ndarray:
    """Points along each chain (..., 4, 3): its joints and the middle of each bone, (..., 7, 3) base to tip."""
    mids = (chains[..., :-1, :] + chains[..., 1:, :]) / 2
    out = np.empty(chains.shape[:-2] + (7, 3))
    out[..., 0::2, :] = chains
    out[..., 1::2, :] = mids
    return out



def sideways_at_base(points3d: np.ndarray) -> np.ndarray:
    """(F, 5) how far each finger's second joint lies beside the line of its metacarpal (wrist → MCP), across the
    palm, in world units: a finger bent sideways at its knuckle. 0 for the thumb, whose metacarpal starts at the
    CMC and moves freely; NaN where unknown."""
    P = np.asarray(points3d, np.float64)
    fwd, normal, _ = palm_frames(P)
    side = np.cross(normal, fwd)  # (F, 3) across the palm
    mcp, j2 = P[:, CHAINS[1:, 0]], P[:, CHAINS[1:, 1]]  # (F, 4, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = mcp - P[:, :1]
        m /= np.linalg.norm(m, axis=-1, keepdims=True)
        step = j2 - mcp
        off = step - np.sum(step * m, -1, keepdims=True) * m
        across = np.abs(np.einsum("fkc,fc->fk", off, side))
    return np.concatenate([np.zeros((len(P), 1)), across], axis=1)


def palm_frames(points3d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The palm of each hand (F, 21, 3): origin at the wrist, the mean wrist → knuckle direction `forward` (F, 3),
    the unit normal (F, 3) of the least-squares plane through the wrist and the knuckles (sign arbitrary), and the
    mean wrist → knuckle distance along `forward` (F,). NaN where fewer than three knuckles are known."""
    P = np.asarray(points3d, np.float64)
    pts = P[:, (0,) + KNUCKLES]  # (F, 5, 3)
    ok = np.isfinite(pts).all(-1)
    n_ok = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        centre = np.where(ok[..., None], pts, 0.0).sum(1) / n_ok[:, None]
        q = np.where(ok[..., None], pts - centre[:, None], 0.0)
        _, _, vt = np.linalg.svd(q)
        normal = vt[:, 2]
        k = P[:, list(KNUCKLES)] - P[:, :1]
        kv = np.isfinite(k).all(-1)
        fwd = np.where(kv[..., None], k, 0.0).sum(1)
        fwd -= np.sum(fwd * normal, -1, keepdims=True) * normal
        fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
        reach = np.where(kv, np.einsum("fkc,fc->fk", np.where(kv[..., None], k, 0.0), fwd), 0.0).sum(1) / kv.sum(1)
    bad = (n_ok < 4) | ~ok[:, 0]
    normal[bad] = np.nan
    fwd[bad] = np.nan
    return fwd, normal, np.where(bad, np.nan, reach)



def finger_bends(points3d: np.ndarray) -> np.ndarray:
    """(F, 4, 3) signed bend (degrees) of the index..little fingers at the MCP, PIP and DIP joints: the angle from
    one bone to the next about the axis across the palm (the flexion axis). The sign of the palm's normal is not
    known without the handedness, so only the signs relative to each other mean something."""
    P = np.asarray(points3d, np.float64)
    fwd, normal, _ = palm_frames(P)
    side = np.cross(normal, fwd)[:, None, None]  # (F, 1, 1, 3)
    chains = np.concatenate([np.repeat(P[:, None, :1], 4, axis=1), P[:, CHAINS[1:]]], axis=2)  # (F, 4, 5, 3)
    bones = np.diff(chains, axis=2)  # (F, 4, 4, 3): metacarpal, proximal, middle, distal
    bones = bones - np.sum(bones * side, -1, keepdims=True) * side  # into the flexion plane
    a, b = bones[:, :, :-1], bones[:, :, 1:]
    return np.degrees(np.arctan2(np.sum(np.cross(a, b) * side, -1), np.sum(a * b, -1)))



def thumb_bends(points3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The thumb's bends (F, 2), degrees, at its MCP and IP joints (unsigned), and the cosine (F,) between the two
    bends' axes: negative when they bend opposite ways (a zig-zag no thumb makes)."""
    P = np.asarray(points3d, np.float64)
    b1, b2, b3 = (P[:, 2] - P[:, 1]), (P[:, 3] - P[:, 2]), (P[:, 4] - P[:, 3])
    with np.errstate(invalid="ignore", divide="ignore"):
        def angle(a, b):
            c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
            return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))

        a1, a2 = np.cross(b1, b2), np.cross(b2, b3)
        same = np.sum(a1 * a2, -1) / (np.linalg.norm(a1, axis=-1) * np.linalg.norm(a2, axis=-1))
    return np.stack([angle(b1, b2), angle(b2, b3)], -1), same

