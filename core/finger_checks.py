"""Per-finger checks on triangulated hands: wrong fingers that the frame filters let through, each with a reason.

Each finger is triangulated on its own (core.triangulate, groups="fingers"), so a detector that draws a finger in the
wrong place in most views gives a consistent 3D chain that passes RANSAC, the reprojection filter and the bone
limits. What such a chain looks like in 3D, and what these checks catch:

- collapsed: two fingers' chains lie on each other — closer than half a finger's width along most of their length
  (two fingers drawn on one real finger, the little finger or the thumb along the extended index). The finger of the
  pair that moved there — its base farther from the shared chain, or bent sideways at its knuckle to reach it — is
  flagged; when neither clearly did (both bases on the chain too), both are.
- through_palm: a finger joint past its base lies inside the palm itself — over the palm (between the wrist and the
  knuckles) and within the palm's thickness of its plane. A curled finger rests on the palm's surface; only a chain
  drawn through the hand gets there.
- bent_backwards: a finger bent the way no finger bends — two neighbouring joints bent hard in opposite
  directions (a PIP drawn above a straight finger, a thumb drawn as a zig-zag), or a joint bent past its limit,
  folded back onto its own bone (a tip drawn back along the finger).
- thumb_through_finger: the thumb closer to another finger's bones than half the width of the two (a thumb drawn
  extended through the curled fingers while the real one is tucked away); thumb tip on fingertip (a pinch) does not
  count.
- bone_too_long: a phalanx half again as long as the longest such bone of a hand this size in the anthropometric
  tables, the size taken from the palm and from the hand's own phalanges (a tucked thumb whose tip is drawn out on
  the index finger).

- verifier (off by default): the learned per-finger verifier of core.finger_verifier, which weighs the hand's
  shape, the views' agreement on the finger and the checks above; it needs the triangulation (`tri`).

Every threshold is relative to the hand's own palm length (the median wrist → knuckle distance), so other rigs,
world units and hand sizes need no tuning. Shapes: F frames, P = 21 keypoints in core.skeleton order.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from core.finger_verifier import FEATURE_NAMES, FingerVerifier, explain, load_verifier, shipped_verifier
from core.skeleton import FINGER_NAMES, FINGERS
from core.synth.hand import BONE_FRACTION_RANGE  # anthropometric bone lengths, × hand length

if TYPE_CHECKING:
    from core.triangulate import Triangulation

RULE_CHECKS = ("collapsed", "through_palm", "bent_backwards", "thumb_through_finger", "bone_too_long")
FINGER_CHECKS = RULE_CHECKS + ("verifier",)
KNUCKLES = (5, 9, 13, 17)  # index..little MCPs: with the wrist, the palm
_CHAINS = np.array(FINGERS)  # (5, 4) keypoints of each finger, base to tip
_BONE_RANGE = BONE_FRACTION_RANGE.reshape(5, 4, 2)  # (finger, wrist → base and the three phalanges, lo/hi)
# The longest phalanges (5, 3) in palm lengths: hand-length fractions over the median wrist → MCP fraction.
LONGEST_PHALANX = _BONE_RANGE[:, 1:, 1] / np.median(_BONE_RANGE[1:, 0].mean(-1))
PHALANX_NAMES = (("CMC → MCP", "MCP → IP", "IP → tip"),) + (("MCP → PIP", "PIP → DIP", "DIP → tip"),) * 4


@dataclass(frozen=True)
class FingerCheckParams:
    """Thresholds of the per-finger checks, in palm lengths (wrist → knuckle, ≈ 8 cm on an adult hand)."""

    # Two chains count as one where they are closer than this: half a finger's width (a finger is ≈ 0.2 palm
    # lengths wide, so neighbouring fingers that touch lie a whole width apart, centre to centre).
    collapse_distance: float = 0.1
    # ... along at least this share of each of the two fingers' length ("most of their length").
    collapse_share: float = 0.5
    # The finger that moved by this much more (base distance to the other chain plus its sideways bend at the
    # knuckle) is the one flagged; else both are.
    collapse_base_margin: float = 0.15
    # A joint within this distance of the palm's plane, over the palm, is inside the palm (its half thickness
    # is ≈ 0.14 palm lengths; a fingertip resting on the palm lies a finger's radius further out).
    palm_half_thickness: float = 0.1
    # "Over the palm": from this far in front of the wrist to this far behind the knuckle line (fractions of the
    # wrist → knuckle distance), so joints beside the knuckles (a curled finger's PIP) are not taken for it.
    palm_from: float = 0.15
    palm_to: float = 0.8
    # Neighbouring joints of a finger bent in opposite directions by more than this (degrees) each: impossible,
    # since PIP and DIP flex one way only and an MCP hyperextends by at most ≈ 25°.
    opposite_bend_deg: float = 30.0
    # The thumb closer than this to another finger's bones passes through it: a thumb and a finger that touch
    # lie ≈ 0.2 palm lengths apart, centre to centre.
    through_finger_distance: float = 0.12
    # One joint bent more than this (MCP, PIP, DIP; degrees) folds the finger back onto itself (limits ≈ 90, 110,
    # 85, plus room for triangulation noise on short bones).
    max_bend_deg: tuple[float, float, float] = (130.0, 150.0, 125.0)
    # The thumb's MCP and IP (limits ≈ 60 and 85 degrees, plus room for noise).
    max_thumb_bend_deg: tuple[float, float] = (85.0, 100.0)
    # A phalanx longer than this × the longest such bone of a hand this size (anthropometric tables) is not a
    # bone: 99 % of MediaPipe's triangulated right fingers stay within 1.12 ×, noise on a 2 cm fingertip included.
    max_phalanx_ratio: float = 1.5
    # The learned verifier (core.finger_verifier) as one more check, where the views' evidence is given; off by
    # default (on the held-out captures it does not beat the rules within 5 % of right fingers flagged).
    verifier: bool = False
    # Its parameters (a JSON written by bench/train_finger_verifier.py); None: the one shipped in the package.
    verifier_path: str | None = None


@dataclass
class FingerFlags:
    """Outcome of the per-finger checks for F frames: flagged (F, 5) and, per check, its flags (F, 5) and the
    reason per frame and finger ({finger name: reason}, only for flagged fingers)."""

    flagged: np.ndarray
    by_check: dict[str, np.ndarray]
    reasons: list[dict[str, str]]
    wrong_chance: np.ndarray | None = None  # (F, 5) the verifier's p(wrong), where it ran

    def record(self, f: int) -> dict[str, Any]:
        """Frame f as a filter record: {"ok", "value" (fingers flagged), "reason", "flagged" {name: reason}}."""
        flagged = dict(self.reasons[f])
        return {"ok": not flagged, "value": len(flagged),
                "reason": "; ".join(f"{name}: {why}" for name, why in flagged.items()), "flagged": flagged}


def palm_lengths(points3d: np.ndarray) -> np.ndarray:
    """(F,) the hand's scale: the median wrist → knuckle (index..little MCP) distance; NaN without a wrist."""
    P = np.asarray(points3d, np.float64)
    d = np.linalg.norm(P[:, list(KNUCKLES)] - P[:, :1], axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames without any knuckle: NaN
        return np.nanmedian(d, axis=1)


def _point_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of points (..., n, 3) to polylines (..., m, 3) broadcast over the leading axes: (..., n).
    Segments with a missing end are skipped (inf where no segment is left)."""
    a = line[..., None, :-1, :]  # (..., 1, m-1, 3)
    ab = line[..., None, 1:, :] - a
    p = points[..., :, None, :]  # (..., n, 1, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.clip(np.sum((p - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)  # (..., n, m-1)
    return np.min(np.where(np.isfinite(d), d, np.inf), axis=-1)


def _chain_samples(chains: np.ndarray) -> np.ndarray:
    """Points along each chain (..., 4, 3): its joints and the middle of each bone, (..., 7, 3) base to tip."""
    mids = (chains[..., :-1, :] + chains[..., 1:, :]) / 2
    out = np.empty(chains.shape[:-2] + (7, 3))
    out[..., 0::2, :] = chains
    out[..., 1::2, :] = mids
    return out


def collapsed_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingers lying on another finger's chain. Returns flagged (F, 5), the finger each lies on (F, 5; -1 none)
    and the share of its length within `collapse_distance` of that chain (F, 5)."""
    P = np.asarray(points3d, np.float64)
    F = P.shape[0]
    scale = palm_lengths(P)  # (F,)
    chains = P[:, _CHAINS]  # (F, 5, 4, 3)
    samples = _chain_samples(chains)  # (F, 5, 7, 3)
    # d[f, a, b, k]: sample k of finger a to the chain of finger b, in palm lengths
    d = _point_to_polyline(samples[:, :, None], chains[:, None]) / scale[:, None, None, None]
    known = np.isfinite(samples).all(-1)[:, :, None, :] & np.isfinite(d)  # (F, 5, 5, 7)
    near = known & (d < params.collapse_distance)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = near.sum(-1) / known.sum(-1)  # (F, a, b), NaN where nothing is known
    share = np.nan_to_num(share, nan=0.0)
    eye = np.eye(5, dtype=bool)
    pair = (np.minimum(share, share.transpose(0, 2, 1)) >= params.collapse_share) & ~eye  # (F, 5, 5) symmetric
    # The finger that moved onto the other's chain has its base far from that chain, or bends sideways at its base
    # to get there: compare the two fingers' sums of both.
    base = np.where(np.isfinite(d[..., 0]), d[..., 0], np.inf)  # (F, a, b): base of a to the chain of b
    moved = base + np.nan_to_num(sideways_at_base(P), nan=0.0)[:, :, None] / scale[:, None, None]
    margin = params.collapse_base_margin
    a_moved = pair & ~(moved + margin < moved.transpose(0, 2, 1))  # a is not clearly the one that stayed
    flagged = a_moved.any(axis=2)
    onto = np.where(flagged, np.argmax(np.where(a_moved, share, -1.0), axis=2), -1)
    on_share = np.where(flagged, np.take_along_axis(share, np.maximum(onto, 0)[..., None], 2)[..., 0], 0.0)
    return flagged & np.isfinite(scale)[:, None], onto.reshape(F, 5), on_share


def sideways_at_base(points3d: np.ndarray) -> np.ndarray:
    """(F, 5) how far each finger's second joint lies beside the line of its metacarpal (wrist → MCP), across the
    palm, in world units: a finger bent sideways at its knuckle. 0 for the thumb, whose metacarpal starts at the
    CMC and moves freely; NaN where unknown."""
    P = np.asarray(points3d, np.float64)
    fwd, normal, _ = palm_frames(P)
    side = np.cross(normal, fwd)  # (F, 3) across the palm
    mcp, j2 = P[:, _CHAINS[1:, 0]], P[:, _CHAINS[1:, 1]]  # (F, 4, 3)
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


def through_palm_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Fingers with a joint past the base inside the palm. Returns flagged (F, 5) and, per finger, the smallest
    distance (palm lengths) of such a joint from the palm plane (F, 5; NaN where none lies over the palm)."""
    P = np.asarray(points3d, np.float64)
    scale = palm_lengths(P)
    fwd, normal, reach = palm_frames(P)
    rel = P - P[:, :1]
    along = np.einsum("fpc,fc->fp", rel, fwd) / reach[:, None]  # 0 at the wrist, 1 at the knuckle line
    height = np.abs(np.einsum("fpc,fc->fp", rel, normal)) / scale[:, None]
    # Across the palm: between the outermost knuckles (index and little) with a small margin, on the palm side.
    side = np.cross(normal, fwd)  # (F, 3) in the palm plane, across the fingers
    across = np.einsum("fpc,fc->fp", rel, side)
    k_across = across[:, list(KNUCKLES)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = np.nanmin(k_across, 1), np.nanmax(k_across, 1)
    width = hi - lo
    over = ((along > params.palm_from) & (along < params.palm_to)
            & (across > (lo - 0.1 * width)[:, None]) & (across < (hi + 0.1 * width)[:, None]))
    inside = over & (height < params.palm_half_thickness)  # (F, 21)
    joints = _CHAINS[:, 1:]  # joints past each finger's base (5, 3)
    hit = inside[:, joints]  # (F, 5, 3)
    depth = np.where(hit, height[:, joints], np.inf).min(-1)
    return hit.any(-1), np.where(np.isfinite(depth), depth, np.nan)


def finger_bends(points3d: np.ndarray) -> np.ndarray:
    """(F, 4, 3) signed bend (degrees) of the index..little fingers at the MCP, PIP and DIP joints: the angle from
    one bone to the next about the axis across the palm (the flexion axis). The sign of the palm's normal is not
    known without the handedness, so only the signs relative to each other mean something."""
    P = np.asarray(points3d, np.float64)
    fwd, normal, _ = palm_frames(P)
    side = np.cross(normal, fwd)[:, None, None]  # (F, 1, 1, 3)
    chains = np.concatenate([np.repeat(P[:, None, :1], 4, axis=1), P[:, _CHAINS[1:]]], axis=2)  # (F, 4, 5, 3)
    bones = np.diff(chains, axis=2)  # (F, 4, 4, 3): metacarpal, proximal, middle, distal
    bones = bones - np.sum(bones * side, -1, keepdims=True) * side  # into the flexion plane
    a, b = bones[:, :, :-1], bones[:, :, 1:]
    return np.degrees(np.arctan2(np.sum(np.cross(a, b) * side, -1), np.sum(a * b, -1)))


def bent_backwards_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Fingers bent in a way no finger bends: two neighbouring joints bent hard in opposite directions (a PIP or
    DIP only flexes towards the palm, an MCP hyperextends a little; the thumb's MCP and IP flex the same way), or
    one joint bent past its limit, folded back onto its own bone. Returns flagged (F, 5) and the joint (F, 5;
    0 MCP, 1 PIP, 2 DIP for the fingers, 1 MCP, 2 IP for the thumb; -1 none)."""
    bend = finger_bends(points3d)  # (F, 4, 3)
    mag = np.abs(bend)
    opposite = ((np.sign(bend[..., 1:]) != np.sign(bend[..., :-1]))
                & (np.minimum(mag[..., 1:], mag[..., :-1]) > params.opposite_bend_deg))  # (F, 4, 2)
    folded = mag > np.array(params.max_bend_deg)  # (F, 4, 3)
    bad = folded.copy()
    bad[..., 1:] |= opposite
    # The thumb's MCP and IP flex in one plane, one way: (F, 3) bad at (-, MCP, IP), the CMC never.
    t_bend, t_same = thumb_bends(points3d)
    t_bad = np.zeros((len(bend), 3), bool)
    t_bad[:, 1:] = t_bend > np.array(params.max_thumb_bend_deg)
    t_bad[:, 2] |= (t_same < 0) & (np.min(t_bend, -1) > params.opposite_bend_deg)
    flagged = np.concatenate([t_bad.any(-1)[:, None], bad.any(-1)], axis=1)
    first = np.concatenate([np.argmax(t_bad, -1)[:, None], np.argmax(bad, -1)], axis=1)
    return flagged, np.where(flagged, first, -1)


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


def thumb_through_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The thumb passing through another finger: a point of the thumb past its CMC closer than
    `through_finger_distance` to another finger's bones. Tip-to-tip contact (a pinch) does not count: the thumb's
    tip and last bone are compared with the finger's bones up to its DIP only. Returns flagged (F, 5) (thumb
    only), the finger it passes through (F,; -1 none) and the distance (F,) in palm lengths."""
    P = np.asarray(points3d, np.float64)
    F = P.shape[0]
    chains = P[:, _CHAINS]  # (F, 5, 4, 3)
    thumb = _chain_samples(chains[:, 0])[:, 2:]  # (F, 5, 3): MCP, …, tip
    scale = palm_lengths(P)[:, None, None]
    to_proximal = _point_to_polyline(thumb[:, None], chains[:, 1:, :3]) / scale  # (F, 4, 5) to MCP..DIP
    to_whole = _point_to_polyline(thumb[:, None, :3], chains[:, 1:]) / scale  # (F, 4, 3) thumb MCP..IP, all bones
    d = np.minimum(to_proximal[..., :3], to_whole).min(-1)
    d = np.minimum(d, to_proximal[..., 3:].min(-1))  # (F, 4)
    d = np.where(np.isfinite(d), d, np.inf)
    nearest = np.argmin(d, axis=1)
    dist = d[np.arange(F), nearest]
    hit = dist < params.through_finger_distance
    flagged = np.zeros((F, 5), bool)
    flagged[:, 0] = hit
    return flagged, np.where(hit, nearest + 1, -1), dist


def long_phalanges(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingers with a phalanx longer than `max_phalanx_ratio` × the longest such bone of a hand this size. The
    hand's size is taken twice, from its palm (LONGEST_PHALANX) and from the median of its own phalanges against
    their anthropometric means; a bone counts as too long only against both, so a misplaced wrist (a short palm)
    or one long finger does not make every bone look too long. Returns flagged (F, 5), the longest bone relative
    to its limit (F, 5; the smaller of the two; NaN where no bone is known) and which bone it is (F, 5; 0..2)."""
    P = np.asarray(points3d, np.float64)
    chains = P[:, _CHAINS]  # (F, 5, 4, 3)
    length = np.linalg.norm(np.diff(chains, axis=2), axis=-1)  # (F, 5, 3) world units
    by_palm = length / palm_lengths(P)[:, None, None] / LONGEST_PHALANX
    typical = _BONE_RANGE[:, 1:].mean(-1)  # (5, 3) mean phalanx lengths, × hand length
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # hands without any phalanx: NaN
        hand = np.nanmedian((length / typical).reshape(len(P), 15), axis=1)  # (F,) hand length from its bones
    by_bones = length / (hand[:, None, None] * _BONE_RANGE[:, 1:, 1])
    ratio = np.minimum(by_palm, by_bones)  # NaN where either is unknown
    known = np.isfinite(ratio)
    worst = np.argmax(np.where(known, ratio, -np.inf), axis=-1)
    top = np.take_along_axis(ratio, worst[..., None], -1)[..., 0]
    flagged = known.any(-1) & (np.nan_to_num(top, nan=0.0) > params.max_phalanx_ratio)
    return flagged, np.where(known.any(-1), top, np.nan), worst


# -- the verifier's features ------------------------------------------------------------------------------------------
_NEAR = 0.1  # palm lengths: "on" another finger's chain (half a finger's width, as the collapsed check)
_FAR = 1.0  # cap of distance features, palm lengths: beyond this another finger is simply elsewhere


def _nanmedian(a: np.ndarray, axis) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: NaN
        return np.nanmedian(a, axis=axis)


def shape_features(points3d: np.ndarray) -> dict[str, np.ndarray]:
    """3D shape features (F, 5) each, in palm lengths or ratios; NaN where a finger or the palm is unknown."""
    P = np.asarray(points3d, np.float64)
    F = len(P)
    scale = palm_lengths(P)  # (F,)
    chains = P[:, _CHAINS]  # (F, 5, 4, 3)
    length = np.linalg.norm(np.diff(chains, axis=2), axis=-1)  # (F, 5, 3)
    typical = _BONE_RANGE[:, 1:].mean(-1)  # (5, 3) × hand length
    hand = _nanmedian((length / typical).reshape(F, 15), axis=1)  # (F,) hand length from its own bones
    own = length / (hand[:, None, None] * typical)  # 1 = in proportion to the rest of the hand
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        shortest = np.nanmin(own, -1)
        spread = np.log(np.nanmax(own, -1) / np.maximum(shortest, 1e-6))
    _, longest, _ = long_phalanges(P)

    samples = _chain_samples(chains)  # (F, 5, 7, 3)
    d = _point_to_polyline(samples[:, :, None], chains[:, None]) / scale[:, None, None, None]  # (F, a, b, 7)
    d = np.where(np.eye(5, dtype=bool)[None, :, :, None], np.inf, d)
    known = np.isfinite(samples).all(-1)[:, :, None, :] & np.isfinite(d)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = (known & (d < _NEAR)).sum(-1) / known.sum(-1)  # (F, a, b)
    on_neighbour = np.nanmax(np.nan_to_num(share, nan=0.0), axis=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nothing known of a finger: NaN
        neighbour = np.nanmin(_nanmedian(np.where(known, d, np.nan), axis=3), axis=2)

    # the lowest joint past the base over the palm, however high (NaN where none lies over the palm)
    _, depth = through_palm_fingers(P, FingerCheckParams(palm_half_thickness=np.inf))
    signed = finger_bends(P)  # (F, 4, 3)
    bends = np.abs(signed)
    t_bend, t_same = thumb_bends(P)
    sharpest = np.concatenate([np.nanmax(t_bend, -1, initial=0.0)[:, None],
                               np.nanmax(np.nan_to_num(bends), -1)], 1) / 180.0
    opp = (np.sign(signed[..., 1:]) != np.sign(signed[..., :-1])) * np.minimum(bends[..., 1:], bends[..., :-1])
    t_opp = np.where(t_same < 0, np.min(t_bend, -1), 0.0)
    opposite = np.concatenate([np.nan_to_num(t_opp)[:, None], np.nan_to_num(opp).max(-1)], 1) / 180.0
    sideways = sideways_at_base(P) / scale[:, None]

    fwd, normal, _ = palm_frames(P)
    tips = chains[:, :, 3] - P[:, None, 0]  # (F, 5, 3)
    reach = np.linalg.norm(tips, axis=-1) / scale[:, None]
    height = np.abs(np.einsum("fkc,fc->fk", tips, normal)) / scale[:, None]
    _, _, t_dist = thumb_through_fingers(P)
    thumb = np.full((F, 5), _FAR)
    thumb[:, 0] = t_dist
    return {"longest_bone": longest, "shortest_bone": shortest, "bone_spread": spread,
            "on_neighbour": on_neighbour, "neighbour_distance": neighbour,
            "palm_height": np.where(np.isfinite(depth), depth, _FAR),
            "sharpest_bend": sharpest, "opposite_bends": opposite, "sideways": sideways, "tip_reach": reach,
            "tip_height": height, "thumb_distance": thumb}


def view_features(points3d: np.ndarray, inliers: np.ndarray, residuals: np.ndarray) -> dict[str, np.ndarray]:
    """Cross-view features (F, 5) each: how the views that detected a finger agree on its triangulated joints.
    `inliers` (F, V, 21) bool, `residuals` (F, V, 21) px (NaN where a view has no detection)."""
    P = np.asarray(points3d, np.float64)
    inl = np.asarray(inliers, bool)
    res = np.asarray(residuals, np.float64)
    seen = np.isfinite(res)  # (F, V, 21) views with a detection of the joint
    n_seen = seen.sum(1)  # (F, 21)
    n_inl = inl.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        joint_share = np.where(n_seen > 0, n_inl / n_seen, np.nan)  # (F, 21)
    hand_inl = _nanmedian(np.where(n_inl > 0, n_inl, np.nan), axis=1)  # (F,)
    hand_res = _nanmedian(np.where(inl, res, np.nan).reshape(len(P), -1), axis=1)  # (F,) px
    hand_res = np.maximum(hand_res, 0.1)  # noise-free synthetic hands: keep ratios finite
    ch = _CHAINS  # (5, 4)
    share = joint_share[:, ch]  # (F, 5, 4)
    f_res = res[:, :, ch]  # (F, V, 5, 4)
    f_inl = inl[:, :, ch]
    view_res = _nanmedian(f_res, axis=3)  # (F, V, 5) each view's median residual over the finger's joints
    seen_f = np.isfinite(view_res)
    with np.errstate(invalid="ignore", divide="ignore"):
        disagree = ((view_res > 3 * hand_res[:, None, None]) & seen_f).sum(1) / seen_f.sum(1)
        inl_vs_hand = n_inl[:, ch].mean(-1) / hand_inl[:, None]
    res_inl = _nanmedian(np.where(f_inl, f_res, np.nan).transpose(0, 2, 1, 3).reshape(len(P), 5, -1), axis=2)
    res_all = _nanmedian(view_res, axis=1)  # (F, 5)
    tri = np.isfinite(P).all(-1)[:, ch]  # (F, 5, 4)
    return {"inlier_share": _nanmean(share), "weakest_joint_share": _nanmin(share),
            "inliers_vs_hand": inl_vs_hand, "residual_vs_hand": np.log(res_inl / hand_res[:, None]),
            "residual_all_views": np.log(res_all / hand_res[:, None]), "disagreeing_views": disagree,
            "untriangulated": 1.0 - tri.mean(-1), "wrist_share": np.repeat(joint_share[:, :1], 5, axis=1)}


def _nanmean(a: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, -1)


def _nanmin(a: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmin(a, -1)


def finger_features(points3d: np.ndarray, inliers: np.ndarray, residuals: np.ndarray,
                    rule_flags: dict[str, np.ndarray]) -> np.ndarray:
    """(F, 5, K) features in FEATURE_NAMES order, NaN where unknown. `rule_flags`: the rule checks' flags (F, 5)
    by check name (FingerFlags.by_check)."""
    P = np.asarray(points3d, np.float64)
    feats = {**shape_features(P), **view_features(P, inliers, residuals)}
    for name, flags in rule_flags.items():
        feats[f"rule_{name}"] = np.asarray(flags, np.float64)
    for i, finger in enumerate(FINGER_NAMES):
        feats[f"is_{finger}"] = np.broadcast_to((np.arange(5) == i).astype(np.float64), (len(P), 5))
    return np.stack([np.asarray(feats[k], np.float64) for k in FEATURE_NAMES], axis=-1)


def _add_reason(reasons: list[dict[str, str]], f: int, name: str, text: str) -> None:
    """Adds `text` to finger `name`'s reason in frame f (joined with "; " when another check flagged it too)."""
    reasons[f][name] = f"{reasons[f][name]}; {text}" if name in reasons[f] else text


def check_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams(),
                  tri: Triangulation | None = None) -> FingerFlags:
    """Every per-finger check on triangulated hands (F, 21, 3), vectorised over frames, with readable reasons.
    `tri`, the triangulation the points come from, gives the verifier the views' evidence (it runs only with it)."""
    P = np.asarray(points3d, np.float64)
    F = P.shape[0]
    col, onto, share = collapsed_fingers(P, params)
    palm, depth = through_palm_fingers(P, params)
    bent, joint = bent_backwards_fingers(P, params)
    thumb, through, t_dist = thumb_through_fingers(P, params)
    long, ratio, bone = long_phalanges(P, params)
    by_check = {"collapsed": col, "through_palm": palm, "bent_backwards": bent, "thumb_through_finger": thumb,
                "bone_too_long": long}
    reasons: list[dict[str, str]] = [{} for _ in range(F)]
    for f, i in zip(*np.nonzero(col), strict=True):
        reasons[f][FINGER_NAMES[i]] = (f"lies on the {FINGER_NAMES[onto[f, i]]} finger (within "
                                       f"{params.collapse_distance:g} palm lengths along {share[f, i] * 100:.0f} % "
                                       "of both)")
    for f, i in zip(*np.nonzero(palm), strict=True):
        _add_reason(reasons, f, FINGER_NAMES[i],
                    f"passes through the palm ({depth[f, i]:.2f} palm lengths from its plane, over the palm)")
    for f, i in zip(*np.nonzero(bent), strict=True):
        joints = ("CMC", "MCP", "IP") if i == 0 else ("MCP", "PIP", "DIP")
        _add_reason(reasons, f, FINGER_NAMES[i], f"bends the wrong way at its {joints[joint[f, i]]}")
    for f in np.flatnonzero(thumb[:, 0]):
        _add_reason(reasons, f, "thumb", f"passes through the {FINGER_NAMES[through[f]]} finger ({t_dist[f]:.2f} "
                    "palm lengths from its bones)")
    for f, i in zip(*np.nonzero(long), strict=True):
        _add_reason(reasons, f, FINGER_NAMES[i], f"its {PHALANX_NAMES[i][bone[f, i]]} bone is {ratio[f, i]:.1f} × "
                    "the longest such bone of a hand this size")
    chance = None
    by_check["verifier"] = np.zeros((F, 5), bool)
    if params.verifier and tri is not None:
        v = shipped_verifier() if params.verifier_path is None else load_verifier(params.verifier_path)
        chance = verify(v, P, tri, by_check, reasons)
        by_check["verifier"] = chance > v.threshold
    flagged = np.logical_or.reduce([by_check[k] for k in FINGER_CHECKS])
    return FingerFlags(flagged=flagged, by_check=by_check, reasons=reasons, wrong_chance=chance)


def verify(v: FingerVerifier, points3d: np.ndarray, tri: Triangulation, by_check: dict[str, np.ndarray],
           reasons: list[dict[str, str]]) -> np.ndarray:
    """The verifier's p(wrong) (F, 5) from the hands, their views and the rule checks' flags; adds the reason of
    each finger it flags."""
    X = finger_features(points3d, tri.inliers, tri.residuals, {k: by_check[k] for k in RULE_CHECKS})
    chance = v.probability(X)
    for f, i in zip(*np.nonzero(chance > v.threshold), strict=True):
        _add_reason(reasons, f, FINGER_NAMES[i], explain(v, X[f, i], float(chance[f, i])))
    return chance
