"""The learned verifier's features (core.fingers.verifier): per finger (F, 5), the hand's 3D shape, the views'
agreement on the finger, its change from the neighbouring frames and the rule checks' flags, in FEATURE_NAMES
order."""

from __future__ import annotations

import warnings

import numpy as np

from core.fingers.geometry import (
    BONE_RANGE,
    CHAINS,
    chain_samples,
    finger_bends,
    palm_frames,
    palm_lengths,
    point_to_polyline,
    sideways_at_base,
    thumb_bends,
)
from core.fingers.rules import FingerCheckParams, long_phalanges, through_palm_fingers, thumb_through_fingers
from core.fingers.temporal import temporal_change
from core.fingers.verifier import FEATURE_NAMES
from core.skeleton import FINGER_NAMES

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
    chains = P[:, CHAINS]  # (F, 5, 4, 3)
    length = np.linalg.norm(np.diff(chains, axis=2), axis=-1)  # (F, 5, 3)
    typical = BONE_RANGE[:, 1:].mean(-1)  # (5, 3) × hand length
    hand = _nanmedian((length / typical).reshape(F, 15), axis=1)  # (F,) hand length from its own bones
    own = length / (hand[:, None, None] * typical)  # 1 = in proportion to the rest of the hand
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        shortest = np.nanmin(own, -1)
        spread = np.log(np.nanmax(own, -1) / np.maximum(shortest, 1e-6))
    _, longest, _ = long_phalanges(P)

    samples = chain_samples(chains)  # (F, 5, 7, 3)
    d = point_to_polyline(samples[:, :, None], chains[:, None]) / scale[:, None, None, None]  # (F, a, b, 7)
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
    ch = CHAINS  # (5, 4)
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


def temporal_features(points3d: np.ndarray, frame_numbers: np.ndarray | None,
                      params: FingerCheckParams = FingerCheckParams()) -> dict[str, np.ndarray]:  # noqa: B008
    """The finger's change from the neighbouring frames (core.fingers.temporal): in palm lengths and against the
    hand's typical change (F, 5); NaN without frame numbers or neighbours."""
    if frame_numbers is None:
        nan = np.full((len(points3d), 5), np.nan)
        return {"jump": nan, "jump_vs_typical": nan}
    dev, rel, _ = temporal_change(points3d, frame_numbers, params.unsteady_reach)
    return {"jump": dev, "jump_vs_typical": rel}


def finger_features(points3d: np.ndarray, inliers: np.ndarray, residuals: np.ndarray,
                    rule_flags: dict[str, np.ndarray], frame_numbers: np.ndarray | None = None) -> np.ndarray:
    """(F, 5, K) features in FEATURE_NAMES order, NaN where unknown. `rule_flags`: the rule checks' flags (F, 5)
    by check name (FingerFlags.by_check); `frame_numbers` (F,) give the temporal ones."""
    P = np.asarray(points3d, np.float64)
    feats = {**shape_features(P), **view_features(P, inliers, residuals), **temporal_features(P, frame_numbers)}
    for name, flags in rule_flags.items():
        feats[f"rule_{name}"] = np.asarray(flags, np.float64)
    for i, finger in enumerate(FINGER_NAMES):
        feats[f"is_{finger}"] = np.broadcast_to((np.arange(5) == i).astype(np.float64), (len(P), 5))
    return np.stack([np.asarray(feats[k], np.float64) for k in FEATURE_NAMES], axis=-1)

