"""Step c of Algorithm 1: the per-frame filters, each with its outcome, value and reason — average inliers,
average reprojection error, velocity against the median velocity, bone lengths against the paper's limits, joints
behind the wrist, occlusion by the body (core.body) — and the per-finger checks (core.fingers.checks).
Shapes: F frames, V views, P = 21 keypoints; world units are the capture's (`unit_m` metres per unit).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.fingers.checks import FingerFlags, check_fingers
from core.params import BootstrapParams
from core.reprojection import mean_error
from core.skeleton import BONES, bones_over_limit
from core.triangulate import Triangulation


@dataclass
class FrameFilters:
    """Per frame: passed (F,) and, per filter, ok (F,), value (F,) and a reason string where it failed."""

    passed: np.ndarray
    ok: dict[str, np.ndarray]
    value: dict[str, np.ndarray]
    reason: dict[str, list[str]] = field(default_factory=dict)
    # Per finger (core.fingers.checks): flagged fingers are pre-marked rejected, they do not fail the frame.
    fingers: FingerFlags | None = None

    def as_records(self) -> list[dict[str, dict[str, Any]]]:
        """One {filter: {"ok", "value", "reason"}} dict per frame (what the store keeps); with per-finger checks
        also "fingers": {"ok", "value" (fingers flagged), "reason", "flagged" {finger name: reason}}."""
        F = len(self.passed)
        out = []
        for f in range(F):
            rec = {}
            for name in self.ok:
                v = float(self.value[name][f])
                rec[name] = {"ok": bool(self.ok[name][f]), "value": None if not math.isfinite(v) else v,
                             "reason": self.reason[name][f]}
            if self.fingers is not None:
                rec["fingers"] = self.fingers.record(f)
            out.append(rec)
        return out


def point_speeds(points3d: np.ndarray, frame_numbers: np.ndarray, unit_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Backward and forward speeds (F, P) in metres per frame; NaN where a neighbour is missing."""
    X = np.asarray(points3d, dtype=np.float64) * unit_m
    fn = np.asarray(frame_numbers, dtype=np.float64)
    F = len(X)
    back = np.full(X.shape[:2], np.nan)
    if F > 1:
        gap = np.maximum(np.diff(fn), 1.0)[:, None]
        back[1:] = np.linalg.norm(X[1:] - X[:-1], axis=-1) / gap
    fwd = np.full_like(back, np.nan)
    fwd[:-1] = back[1:]
    return back, fwd


def _velocity_outliers(speed: np.ndarray, params: BootstrapParams) -> tuple[np.ndarray, np.ndarray]:
    """(F,) any-point outlier flag and the worst deviation (m/frame) against each frame's median point speed."""
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: frames without triangulated points
        med = np.nanmedian(speed, axis=1, keepdims=True)
        dev = np.abs(speed - med)
        worst = np.nanmax(np.where(np.isfinite(dev), dev, -np.inf), axis=1)
        limit = params.velocity_factor * med[:, 0] + params.velocity_floor_m
        flag = np.nanmax(np.where(np.isfinite(dev), dev - limit[:, None], -np.inf), axis=1) > 0
    worst = np.where(np.isfinite(worst), worst, np.nan)
    return flag, worst


def joints_behind_wrist(points3d: np.ndarray) -> np.ndarray:
    """(F,) how far the farthest joint lies behind the wrist along wrist → middle-finger MCP, in units of that
    length (≤ 0: none behind; NaN without a triangulated wrist and middle MCP). `points3d (F, 21, 3)`."""
    P = np.asarray(points3d, np.float64)
    axis = P[:, 9] - P[:, 0]
    length = np.linalg.norm(axis, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = -np.einsum("fpk,fk->fp", P[:, 1:] - P[:, :1], axis) / (length[:, None] ** 2)
        worst = np.nanmax(np.where(np.isfinite(depth), depth, -np.inf), axis=1)
    return np.where(np.isfinite(worst) & (length > 0), worst, np.nan)


def filter_frames(tri: Triangulation, frame_numbers: np.ndarray, params: BootstrapParams, unit_m: float,
                  occluded: np.ndarray | None = None) -> FrameFilters:
    """The paper's heuristics (§3.2, §6.1) per frame, each with its value and a readable reason, and the
    per-finger checks (core.fingers.checks), which flag fingers without failing the frame."""
    F = tri.points3d.shape[0]
    valid = tri.valid
    n_valid = valid.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        avg_inl = np.where(n_valid > 0, np.where(valid, tri.n_inliers, 0).sum(1) / np.maximum(n_valid, 1), 0.0)
    avg_err = mean_error(tri.reproj_error, valid, axis=1)  # over the triangulated keypoints; NaN where none
    back, fwd = point_speeds(tri.points3d, frame_numbers, unit_m)
    flag_b, worst_b = _velocity_outliers(back, params)
    flag_f, worst_f = _velocity_outliers(fwd, params)
    has_b, has_f = np.isfinite(worst_b), np.isfinite(worst_f)
    # A single bad frame disturbs the speeds on both of its sides; its neighbours only on one.
    vel_bad = np.where(has_b & has_f, flag_b & flag_f, np.where(has_b, flag_b, flag_f))
    vel_val = np.fmin(worst_b, worst_f)
    over = bones_over_limit(tri.points3d, unit_m)  # (F, 20)
    longest = np.nanmax(np.where(over, np.linalg.norm(
        tri.points3d[:, [c for _, c in BONES]] - tri.points3d[:, [p for p, _ in BONES]], axis=-1) * unit_m, 0.0),
        axis=1)
    behind = joints_behind_wrist(tri.points3d)  # (F,) worst depth behind the wrist, in palm lengths
    if occluded is None:
        occ_frac = np.zeros(F)
    else:
        n_obs = tri.inliers.sum(axis=(1, 2))
        occ_frac = np.where(n_obs > 0, (tri.inliers & occluded).sum(axis=(1, 2)) / np.maximum(n_obs, 1), 0.0)

    ok = {
        "keypoints": n_valid >= params.min_keypoints,
        "inliers": avg_inl >= params.min_avg_inliers,
        "reproj": ~(avg_err > params.max_avg_reproj_px),
        "velocity": ~vel_bad,
        "bones": ~over.any(axis=1),
        "occlusion": occ_frac <= params.max_occluded_fraction,
        "anatomy": ~(behind > params.max_behind_wrist),
    }
    value = {"keypoints": n_valid.astype(float), "inliers": avg_inl, "reproj": avg_err, "velocity": vel_val,
             "bones": longest, "occlusion": occ_frac, "anatomy": behind}
    reason = {
        "keypoints": [f"only {n} of 21 keypoints triangulated (< {params.min_keypoints})" for n in n_valid],
        "inliers": [f"average inliers {a:.1f} < {params.min_avg_inliers:g}" for a in avg_inl],
        "reproj": [f"average reprojection error {e:.2f} px > {params.max_avg_reproj_px:g} px" for e in avg_err],
        "velocity": [f"a point moves {v * 100:.1f} cm/frame off the median speed" for v in vel_val],
        "bones": [f"bone of {v * 100:.1f} cm exceeds the anthropometric limit" for v in longest],
        "occlusion": [f"{v * 100:.0f} % of inlier detections are hidden by the body" for v in occ_frac],
        "anatomy": [f"a joint lies {v:.2f} palm lengths behind the wrist" for v in behind],
    }
    for name in ok:
        reason[name] = ["" if good else text for good, text in zip(ok[name], reason[name], strict=True)]
    passed = np.logical_and.reduce([ok[k] for k in ok])
    fingers = check_fingers(tri.points3d, params.finger_checks, tri=tri, frame_numbers=frame_numbers)
    return FrameFilters(passed=passed, ok=ok, value=value, reason=reason, fingers=fingers)
