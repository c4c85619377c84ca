"""The rule checks on triangulated hands (F, 21, 3), each flagging fingers (F, 5): collapsed, through_palm,
bent_backwards, thumb_through_finger and bone_too_long (core.fingers.checks describes them; the frames-aware
unsteady lives in core.fingers.temporal), with their thresholds."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from core.fingers.geometry import (
    BONE_RANGE,
    CHAINS,
    KNUCKLES,
    LONGEST_PHALANX,
    chain_samples,
    finger_bends,
    palm_frames,
    palm_lengths,
    point_to_polyline,
    sideways_at_base,
    thumb_bends,
)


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
    # A finger whose joints lie this many times the capture's typical distance from their median over the
    # neighbouring frames (±unsteady_reach), and at least unsteady_floor palm lengths, jumped there: a real hand
    # changes shape smoothly at a camera's frame rate (core.fingers.temporal). Needs the frames' numbers.
    unsteady_ratio: float = 3.0
    unsteady_floor: float = 0.3
    unsteady_reach: int = 2
    # The learned verifier (core.fingers.verifier) as one more check, where the views' evidence is given; off by
    # default (on the held-out captures it does not beat the rules within 5 % of right fingers flagged).
    verifier: bool = False
    # Its parameters (a JSON written by bench/train_finger_verifier.py); None: the one shipped in the package.
    verifier_path: str | None = None



def collapsed_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fingers lying on another finger's chain. Returns flagged (F, 5), the finger each lies on (F, 5; -1 none)
    and the share of its length within `collapse_distance` of that chain (F, 5)."""
    P = np.asarray(points3d, np.float64)
    F = P.shape[0]
    scale = palm_lengths(P)  # (F,)
    chains = P[:, CHAINS]  # (F, 5, 4, 3)
    samples = chain_samples(chains)  # (F, 5, 7, 3)
    # d[f, a, b, k]: sample k of finger a to the chain of finger b, in palm lengths
    d = point_to_polyline(samples[:, :, None], chains[:, None]) / scale[:, None, None, None]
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
    joints = CHAINS[:, 1:]  # joints past each finger's base (5, 3)
    hit = inside[:, joints]  # (F, 5, 3)
    depth = np.where(hit, height[:, joints], np.inf).min(-1)
    return hit.any(-1), np.where(np.isfinite(depth), depth, np.nan)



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



def thumb_through_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams()
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The thumb passing through another finger: a point of the thumb past its CMC closer than
    `through_finger_distance` to another finger's bones. Tip-to-tip contact (a pinch) does not count: the thumb's
    tip and last bone are compared with the finger's bones up to its DIP only. Returns flagged (F, 5) (thumb
    only), the finger it passes through (F,; -1 none) and the distance (F,) in palm lengths."""
    P = np.asarray(points3d, np.float64)
    F = P.shape[0]
    chains = P[:, CHAINS]  # (F, 5, 4, 3)
    thumb = chain_samples(chains[:, 0])[:, 2:]  # (F, 5, 3): MCP, …, tip
    scale = palm_lengths(P)[:, None, None]
    to_proximal = point_to_polyline(thumb[:, None], chains[:, 1:, :3]) / scale  # (F, 4, 5) to MCP..DIP
    to_whole = point_to_polyline(thumb[:, None, :3], chains[:, 1:]) / scale  # (F, 4, 3) thumb MCP..IP, all bones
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
    chains = P[:, CHAINS]  # (F, 5, 4, 3)
    length = np.linalg.norm(np.diff(chains, axis=2), axis=-1)  # (F, 5, 3) world units
    by_palm = length / palm_lengths(P)[:, None, None] / LONGEST_PHALANX
    typical = BONE_RANGE[:, 1:].mean(-1)  # (5, 3) mean phalanx lengths, × hand length
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # hands without any phalanx: NaN
        hand = np.nanmedian((length / typical).reshape(len(P), 15), axis=1)  # (F,) hand length from its bones
    by_bones = length / (hand[:, None, None] * BONE_RANGE[:, 1:, 1])
    ratio = np.minimum(by_palm, by_bones)  # NaN where either is unknown
    known = np.isfinite(ratio)
    worst = np.argmax(np.where(known, ratio, -np.inf), axis=-1)
    top = np.take_along_axis(ratio, worst[..., None], -1)[..., 0]
    flagged = known.any(-1) & (np.nan_to_num(top, nan=0.0) > params.max_phalanx_ratio)
    return flagged, np.where(known.any(-1), top, np.nan), worst

