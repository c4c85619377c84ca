"""Multiview bootstrapping (Algorithm 1 of Simon et al. 2017) as pure steps: arrays in, arrays out.

    a. hand boxes from the body (paper rule) or from the previous frame's 3D hand, and detection in every view;
    b. robust triangulation per finger (core.triangulate);
    c. filters, each with its outcome and reason: average inliers, average reprojection error, velocity against
       the median velocity, bone lengths against the paper's limits, occlusion by the body;
    d. Eq. 7 scores, the best frame per window of W frames, sorted, the N best as the review queue;
    e. labels: the accepted 3D points reprojected into every view where they were triangulated and not occluded.

The loop over the store (app/loop/) and the UI call these; nothing here touches files or the store.
Shapes: F frames, V views, P = 21 keypoints; world units are the capture's (`unit_m` metres per unit).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from core.camera import Rig
from core.crop import hand_center_from_arm, metric_boxes
from core.finger_checks import FingerFlags, check_fingers
from core.progress import Progress
from core.reprojection import mean_error, pixel_distance, reprojection_error
from core.segments import segment_closest
from core.skeleton import BONES, FINGERS, NUM_KEYPOINTS, bones_over_limit
from core.triangulate import Triangulation, triangulate

# Panoptic coco19 joint indices.
COCO19 = {"neck": 0, "nose": 1, "body_center": 2, "l_shoulder": 3, "l_elbow": 4, "l_wrist": 5, "l_hip": 6,
          "l_knee": 7, "l_ankle": 8, "r_shoulder": 9, "r_elbow": 10, "r_wrist": 11, "r_hip": 12, "r_knee": 13,
          "r_ankle": 14, "l_eye": 15, "l_ear": 16, "r_eye": 17, "r_ear": 18}


@dataclass(frozen=True)
class Bound:
    """The allowed values of one numeric setting: its type, a closed or open range, and a unit for messages."""

    kind: type  # int or float
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    unit: str = ""

    def describe(self) -> str:
        def num(x: float) -> str:
            return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"

        what = "an integer" if self.kind is int else "a finite number"
        if self.lo is not None and self.hi is not None:
            rng = f" in {'(' if self.lo_open else '['}{num(self.lo)}, {num(self.hi)}{')' if self.hi_open else ']'}"
        elif self.lo is not None:
            rng = f" {'>' if self.lo_open else '>='} {num(self.lo)}"
        elif self.hi is not None:
            rng = f" {'<' if self.hi_open else '<='} {num(self.hi)}"
        else:
            rng = ""
        return what + rng + (f" {self.unit}" if self.unit else "")

    def problem(self, value: Any) -> str | None:
        """None when `value` is allowed, else what is wrong with it ("must be ...")."""
        if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
            return f"must be {self.describe()}"
        v = float(value)
        if not math.isfinite(v) or (self.kind is int and v != int(v)):
            return f"must be {self.describe()}"
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return f"must be {self.describe()}"
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return f"must be {self.describe()}"
        return None

    def parse(self, text: str) -> int | float:
        """`text` as a value of this bound (a command-line value); ValueError("TEXT: must be ...") otherwise."""
        try:
            value: int | float = float(text) if self.kind is float else int(text)
        except ValueError:
            value = math.nan
        why = self.problem(value)
        if why:
            raise ValueError(f"{text!r}: {why}")
        return value


# Allowed ranges of BootstrapParams' numeric fields: wide enough for any rig and capture, narrow enough that a typo
# (a sign, a missing decimal point, 1e12) is refused before a round stores it.
PARAM_BOUNDS: dict[str, Bound] = {
    "conf_threshold": Bound(float, 0.0, 1.0),
    "sigma": Bound(float, 0.0, 1000.0, lo_open=True, unit="px"),
    "min_inliers": Bound(int, 2, 10_000),
    "min_avg_inliers": Bound(float, 0.0, 10_000.0),
    "max_avg_reproj_px": Bound(float, 0.0, 1000.0, lo_open=True, unit="px"),
    "min_keypoints": Bound(int, 0, NUM_KEYPOINTS),
    "velocity_factor": Bound(float, 0.0, 1000.0, lo_open=True),
    "velocity_floor_m": Bound(float, 0.0, 10.0, unit="m"),
    "body_radius_m": Bound(float, 0.0, 2.0, unit="m"),
    "limb_radius_m": Bound(float, 0.0, 2.0, unit="m"),
    "max_occluded_fraction": Bound(float, 0.0, 1.0),
    "max_behind_wrist": Bound(float, 0.0, 100.0),
    "min_label_inliers": Bound(int, 0, 10_000),
    "hand_size_m": Bound(float, 0.0, 1.0, lo_open=True, unit="m"),
    "crop_scale": Bound(float, 0.0, 20.0, lo_open=True),
    "window": Bound(int, 1, 1_000_000, unit="frames"),
    "n_best": Bound(int, 1, 1_000_000, unit="frames"),
    "fps": Bound(float, 0.0, 10_000.0, lo_open=True),
}
GROUPS = ("fingers", "points")


def param_flag(name: str) -> str:
    """The command-line spelling of a round parameter: n_best -> --n-best."""
    return "--" + name.replace("_", "-")


@dataclass
class BootstrapParams:
    """Every knob of one round; stored with the round so it can be audited and rerun.

    Checked on construction: a value out of range (PARAM_BOUNDS) raises ValueError naming the flag, the value and
    the allowed range, so nothing out of range is ever stored with a round."""

    conf_threshold: float = 0.2  # λ
    sigma: float = 4.0  # px, RANSAC inlier threshold
    min_inliers: int = 3
    groups: str = "fingers"
    min_avg_inliers: float = 5.0  # frames with fewer average inliers per keypoint are dropped (paper §6.1)
    max_avg_reproj_px: float = 5.0  # ... or a larger average reprojection error
    min_keypoints: int = 11  # triangulated keypoints a frame needs to be worth reviewing
    velocity_factor: float = 4.0  # a point moving more than factor × the median point speed + floor is suspect
    velocity_floor_m: float = 0.02  # per frame
    body_occlusion: bool = True  # test camera rays against body capsules when body joints exist
    body_radius_m: float = 0.12  # torso and head capsule radius
    limb_radius_m: float = 0.05  # upper-arm capsule radius
    max_occluded_fraction: float = 0.2  # of inlier observations that the body hides
    # A joint this far behind the wrist, along wrist → middle MCP, in units of that length, is anatomically
    # impossible: no finger bends back past the wrist. Catches joints misplaced along the forearm in many views at
    # once (consistent, so RANSAC and the bone-length limits accept them).
    max_behind_wrist: float = 0.25
    # Labels (step e) only for joints triangulated from at least this many inlier views: a joint that few views
    # support is more often a consistent mistake (weight 0 elsewhere; the frame's other joints still count).
    min_label_inliers: int = 3
    hand_size_m: float = 0.20  # metric B for boxes from 3D (≈ an outstretched hand)
    crop_scale: float = 2.2  # box side / B
    window: int = 15  # W
    n_best: int | None = None  # N; default 100 per 3 minutes of video
    fps: float = 30.0

    def __post_init__(self) -> None:
        for name, bound in PARAM_BOUNDS.items():
            value = getattr(self, name)
            if value is None and name == "n_best":
                continue
            why = bound.problem(value)
            if why:
                raise ValueError(f"{param_flag(name)} {value!r}: {why}")
            setattr(self, name, bound.kind(value))  # 5.0 -> 5 for integer fields, numpy scalars -> Python
        if self.groups not in GROUPS:
            raise ValueError(f"--groups {self.groups!r}: must be one of {', '.join(GROUPS)}")
        if not isinstance(self.body_occlusion, bool | np.bool_):
            raise ValueError(f"--body-occlusion {self.body_occlusion!r}: must be true or false")
        self.body_occlusion = bool(self.body_occlusion)

    def check_views(self, n_views: int, capture: str = "the capture") -> None:
        """ValueError when a count of inlier views exceeds the views `capture` has (no frame could ever pass)."""
        for name in ("min_inliers", "min_label_inliers"):
            value = getattr(self, name)
            if value > n_views:
                raise ValueError(f"{param_flag(name)} {value}: {capture} has {n_views} views; "
                                 f"use at most {n_views}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> BootstrapParams:
        """From stored params; unknown keys are ignored, and None (how JSON keeps a non-finite number) means the
        default, so a round stored with a bad value can be rerun."""
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in (d or {}).items() if k in known and (v is not None or k == "n_best")})

    def n_best_for(self, n_frames: int) -> int:
        if self.n_best is not None:
            return int(self.n_best)
        return max(1, math.ceil(100 * n_frames / (180.0 * self.fps)))


# -- a. boxes and detection -------------------------------------------------------------------------------------------
def hand_centers_from_body(body: np.ndarray, hand: str = "right") -> np.ndarray:
    """3D hand centres (..., 3) from coco19 bodies (..., 19, 4): 0.15 × forearm beyond the wrist (paper §4).

    NaN where the wrist or elbow is missing (confidence <= 0 or non-finite).
    """
    b = np.asarray(body, dtype=np.float64)
    side = "r" if hand == "right" else "l"
    wrist, elbow = b[..., COCO19[f"{side}_wrist"], :], b[..., COCO19[f"{side}_elbow"], :]
    ok = (wrist[..., 3] > 0) & (elbow[..., 3] > 0) & np.all(np.isfinite(wrist[..., :3] + elbow[..., :3]), axis=-1)
    c = hand_center_from_arm(wrist[..., :3], elbow[..., :3])
    return np.where(ok[..., None], c, np.nan)


def hand_centers_from_points(points3d: np.ndarray) -> np.ndarray:
    """Centres (..., 3) of 3D hands (..., 21, 3): the mean of the triangulated joints (NaN where none)."""
    pts = np.asarray(points3d, dtype=np.float64)
    ok = np.all(np.isfinite(pts), axis=-1)
    n = ok.sum(axis=-1)
    with np.errstate(invalid="ignore"):
        c = np.where(ok[..., None], pts, 0.0).sum(axis=-2) / n[..., None]
    return np.where((n > 0)[..., None], c, np.nan)


def boxes_from_centers(rig: Rig, centers3d: np.ndarray, params: BootstrapParams, unit_m: float) -> np.ndarray:
    """Crop boxes (..., V, 3) = (cx, cy, side): hand centres projected, side = crop_scale × metric hand size."""
    return metric_boxes(rig, centers3d, params.hand_size_m / unit_m, scale=params.crop_scale)


def usable_boxes(boxes: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(..., V) bool: boxes that are finite, positive and overlap their view's image (sizes (V, 2))."""
    b = np.asarray(boxes, dtype=np.float64)
    w, h = sizes[:, 0].astype(np.float64), sizes[:, 1].astype(np.float64)
    half = b[..., 2] / 2
    with np.errstate(invalid="ignore"):
        return (np.all(np.isfinite(b), axis=-1) & (b[..., 2] > 1)
                & (b[..., 0] + half > -0.5) & (b[..., 0] - half < w - 0.5)
                & (b[..., 1] + half > -0.5) & (b[..., 1] - half < h - 0.5))


def detect_views(detect: Callable[[list[np.ndarray], np.ndarray, str], tuple[np.ndarray, np.ndarray]],
                 read_image: Callable[[int, int], np.ndarray | None], boxes: np.ndarray, hand: str = "right", *,
                 batch_size: int = 64, progress: Progress | None = None, stage: str = "detect"
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run a detector on every usable (frame, view) box.

    detect(images, boxes (n, 3), hand) -> (keypoints (n, 21, 2) image px, conf (n, 21)); read_image(f, v) returns
    an RGB uint8 image or None when it is missing or unreadable. boxes (F, V, 3) with NaN where there is none.
    Returns keypoints (F, V, 21, 2) NaN and conf (F, V, 21) 0 where nothing was detected, and done (F, V) bool.
    """
    b = np.asarray(boxes, dtype=np.float64)
    F, V = b.shape[:2]
    kp = np.full((F, V, NUM_KEYPOINTS, 2), np.nan)
    cf = np.zeros((F, V, NUM_KEYPOINTS))
    done = np.zeros((F, V), bool)
    todo = np.argwhere(np.all(np.isfinite(b), axis=-1))
    total = len(todo)
    for start in range(0, total, batch_size):
        chunk = todo[start:start + batch_size]
        images, keep = [], []
        for f, v in chunk:
            im = read_image(int(f), int(v))
            if im is not None:
                images.append(im)
                keep.append((f, v))
        if keep:
            idx = np.array(keep)
            k, c = detect(images, b[idx[:, 0], idx[:, 1]], hand)
            kp[idx[:, 0], idx[:, 1]] = k
            cf[idx[:, 0], idx[:, 1]] = c
            done[idx[:, 0], idx[:, 1]] = True
        if progress:
            progress(stage, min(start + batch_size, total), total)
    return kp, cf, done


# -- c. filters -------------------------------------------------------------------------------------------------------
@dataclass
class FrameFilters:
    """Per frame: passed (F,) and, per filter, ok (F,), value (F,) and a reason string where it failed."""

    passed: np.ndarray
    ok: dict[str, np.ndarray]
    value: dict[str, np.ndarray]
    reason: dict[str, list[str]] = field(default_factory=dict)
    # Per finger (core.finger_checks): flagged fingers are pre-marked rejected, they do not fail the frame.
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
    per-finger checks (core.finger_checks), which flag fingers without failing the frame."""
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
    return FrameFilters(passed=passed, ok=ok, value=value, reason=reason, fingers=check_fingers(tri.points3d))


# -- d. scoring and selection -----------------------------------------------------------------------------------------
def frame_scores(tri: Triangulation, conf: np.ndarray) -> np.ndarray:
    """Eq. 7 per frame (F,): the sum over keypoints of the inlier views' detection confidences."""
    return tri.score(conf)


def select_candidates(scores: np.ndarray, passed: np.ndarray, frame_numbers: np.ndarray, window: int,
                      n_best: int) -> np.ndarray:
    """Indices of the review queue: per window of `window` frame numbers the passing frame with the best score,
    then the `n_best` best of those, best first."""
    scores = np.asarray(scores, dtype=np.float64)
    fn = np.asarray(frame_numbers, dtype=np.int64)
    ok = np.asarray(passed, bool) & np.isfinite(scores)
    idx = np.flatnonzero(ok)
    if idx.size == 0 or n_best <= 0:
        return np.zeros(0, dtype=np.int64)
    win = (fn[idx] - fn.min()) // max(1, int(window))
    order = np.lexsort((-scores[idx], win))  # by window, best score first
    first = np.ones(order.size, bool)
    first[1:] = win[order][1:] != win[order][:-1]
    best = idx[order[first]]
    best = best[np.argsort(-scores[best], kind="stable")]
    return best[:n_best]


# -- e. labels --------------------------------------------------------------------------------------------------------
def finger_mask(rejected_fingers: np.ndarray) -> np.ndarray:
    """Keypoint mask (..., 21) False for the keypoints of rejected fingers (..., 5)."""
    rej = np.asarray(rejected_fingers, bool)
    keep = np.ones(rej.shape[:-1] + (NUM_KEYPOINTS,), bool)
    for f, chain in enumerate(FINGERS):
        keep[..., list(chain)] &= ~rej[..., f:f + 1]
    return keep


def supported_joints(inliers: np.ndarray, min_views: int) -> np.ndarray:
    """(N, 21) bool: joints whose triangulation has at least `min_views` inlier views (inliers (N, V, 21))."""
    return np.asarray(inliers, bool).sum(axis=-2) >= int(min_views)


def reprojected_labels(rig: Rig, points3d: np.ndarray, occluded: np.ndarray | None = None,
                       keep: np.ndarray | None = None, hidden: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training labels from accepted 3D hands (N, 21, 3): keypoints (N, V, 21, 2) in every view, weights (N, V, 21)
    1 where the joint was triangulated, kept (`keep` (N, 21)), inside the image and not occluded by the body
    (`occluded` (N, V, 21)), and visibility (N, V, 21): weighted and not hidden by the hand itself (`hidden`
    (N, V, 21), core.visibility.self_occlusion). A self-occluded joint keeps its weight (the paper labels the
    views where a joint is hidden: that is what bootstrapping is for) and is stored as not visible."""
    X = np.asarray(points3d, dtype=np.float64)
    N = len(X)
    V = len(rig)
    kp = rig.project(X)  # (N, V, 21, 2)
    valid = np.all(np.isfinite(X), axis=-1)[:, None, :]
    occ = np.zeros((N, V, NUM_KEYPOINTS), bool) if occluded is None else np.asarray(occluded, bool)
    k = np.ones((N, NUM_KEYPOINTS), bool) if keep is None else np.asarray(keep, bool)
    w = valid & k[:, None, :] & rig.in_image(kp) & ~occ
    vis = w if hidden is None else w & ~np.asarray(hidden, bool)
    kp = np.where(valid[..., None], kp, np.nan)
    return kp, w.astype(np.float32), vis


# -- the round, on arrays ---------------------------------------------------------------------------------------------
@dataclass
class RoundResult:
    """Everything steps b–d produce for one capture and one hand."""

    tri: Triangulation
    scores: np.ndarray  # (F,)
    filters: FrameFilters
    occluded: np.ndarray  # (F, V, P)
    queue: np.ndarray  # indices into F, best first


def triangulate_and_rank(points2d: np.ndarray, conf: np.ndarray, rig: Rig, frame_numbers: np.ndarray,
                         params: BootstrapParams, unit_m: float, body: np.ndarray | None = None) -> RoundResult:
    """Steps b–d on detections (F, V, 21, 2), (F, V, 21) of one hand (either: the body capsules leave out both
    forearms)."""
    tri = triangulate(points2d, conf, rig, conf_threshold=params.conf_threshold, sigma=params.sigma,
                      min_inliers=params.min_inliers, groups=params.groups)
    occluded = occlusion_by_body(rig, tri.points3d, body, unit_m, params)
    filters = filter_frames(tri, frame_numbers, params, unit_m, occluded)
    scores = frame_scores(tri, conf)
    queue = select_candidates(scores, filters.passed, frame_numbers, params.window,
                              params.n_best_for(len(frame_numbers)))
    return RoundResult(tri=tri, scores=scores, filters=filters, occluded=occluded, queue=queue)


# -- shadow mode ------------------------------------------------------------------------------------------------------
def label_errors(keypoints: np.ndarray, weights: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Pixel error of each labelled keypoint with weight > 0 against ground truth (flattened, NaN-free)."""
    e = pixel_distance(keypoints, gt)
    m = (np.asarray(weights) > 0) & np.isfinite(e)
    return e[m]


def simulated_finger_rejections(rig: Rig, points3d: np.ndarray, gt2d: np.ndarray, visible: np.ndarray,
                                max_px: float) -> tuple[np.ndarray, np.ndarray]:
    """A simulated reviewer for shadow mode: which fingers (N, 5) of 3D hands (N, 21, 3) look wrong, and the
    wrist (N,) — judged against the true 2D joints (N, V, 21, 2) where `visible` (N, V, 21), as a person judges the
    drawn skeleton: a finger is wrong when, in the median view that shows it, its worst joint is > `max_px` off.
    Untriangulated joints count as wrong; a finger or wrist no view shows is left alone (False)."""
    X = np.asarray(points3d, np.float64)
    err = reprojection_error(rig, X, gt2d)  # (N, V, 21)
    err = np.where(np.isfinite(X).all(-1)[:, None, :], err, np.inf)  # untriangulated: wrong wherever it shows
    vis = np.asarray(visible, bool) & np.isfinite(np.asarray(gt2d, np.float64)).all(-1)
    err = np.where(vis, err, np.nan)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices: nothing visible, nothing judged
        # per finger and view the worst joint (N, V); then wrong when the median view's is over max_px (N,)
        worst = np.stack([err[..., 0]] + [np.nanmax(err[..., list(ch)], axis=-1) for ch in FINGERS], axis=-1)
        wrong = np.nan_to_num(np.nanmedian(worst, axis=1), nan=0.0) > max_px  # (N, 1 + 5)
    return wrong[:, 1:], wrong[:, 0]


def false_triangulations(rig: Rig, tri: Triangulation, gt2d: np.ndarray, sigma: float) -> tuple[int, int]:
    """(false, triangulated) keypoint counts: a triangulated keypoint is false when its reprojection lies farther
    than σ from the true 2D joint, on average over its inlier views (the detections it rests on were wrong).
    gt2d (F, V, 21, 2) with NaN where unknown; keypoints without any known truth in their inlier views don't count."""
    valid = tri.valid
    if not valid.any():
        return 0, 0
    mean_err = mean_error(reprojection_error(rig, tri.points3d, gt2d), tri.inliers)  # (F, P), NaN: no truth
    judged = valid & np.isfinite(mean_err)
    return int((judged & (mean_err > sigma)).sum()), int(judged.sum())
