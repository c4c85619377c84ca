"""The knobs of one bootstrapping round (Algorithm 1's λ, σ, W, N and the filters' limits) and their ranges.

`BootstrapParams` is stored with each round so it can be audited and rerun; `PARAM_BOUNDS` gives every numeric
field one allowed range, used by the command-line flags and by `BootstrapParams` itself.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from core.fingers.rules import FingerCheckParams
from core.skeleton import NUM_KEYPOINTS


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

# The per-finger checks' thresholds (core.fingers.rules.FingerCheckParams), stored with the round as its
# `finger_checks`; on the command line --finger-<name> (in palm lengths, degrees or frames as each says).
FINGER_BOUNDS: dict[str, Bound] = {
    "collapse_distance": Bound(float, 0.0, 2.0, lo_open=True, unit="palm lengths"),
    "collapse_share": Bound(float, 0.0, 1.0, lo_open=True),
    "collapse_base_margin": Bound(float, 0.0, 2.0, unit="palm lengths"),
    "palm_half_thickness": Bound(float, 0.0, 1.0, lo_open=True, unit="palm lengths"),
    "palm_from": Bound(float, -1.0, 1.0),
    "palm_to": Bound(float, 0.0, 2.0),
    "opposite_bend_deg": Bound(float, 0.0, 180.0, unit="degrees"),
    "through_finger_distance": Bound(float, 0.0, 2.0, lo_open=True, unit="palm lengths"),
    "max_phalanx_ratio": Bound(float, 1.0, 10.0, lo_open=True),
    "unsteady_ratio": Bound(float, 0.0, 1000.0, lo_open=True),
    "unsteady_floor": Bound(float, 0.0, 10.0, unit="palm lengths"),
    "unsteady_reach": Bound(int, 1, 100, unit="frames"),
}


def finger_flag(name: str) -> str:
    """The command-line spelling of a finger-check threshold: collapse_distance -> --finger-collapse-distance."""
    return "--finger-" + name.replace("_", "-")


def finger_checks_of(value: FingerCheckParams | dict[str, Any] | None) -> FingerCheckParams:
    """The finger checks' thresholds from a stored dict (unknown keys ignored, None: the default; lists back to the
    tuples they were), each checked against FINGER_BOUNDS (ValueError naming the flag)."""
    if isinstance(value, FingerCheckParams):
        value = asdict(value)
    known = FingerCheckParams.__dataclass_fields__
    d = {k: (tuple(v) if isinstance(v, list) else v) for k, v in (value or {}).items() if k in known and v is not None}
    for name, bound in FINGER_BOUNDS.items():
        if name in d:
            why = bound.problem(d[name])
            if why:
                raise ValueError(f"{finger_flag(name)} {d[name]!r}: {why}")
            d[name] = bound.kind(d[name])
    if "verifier" in d and not isinstance(d["verifier"], bool | np.bool_):
        raise ValueError(f"--finger-verifier {d['verifier']!r}: must be true or false")
    return FingerCheckParams(**d)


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
    # The per-finger checks' thresholds (and whether the learned verifier runs), stored with the round.
    finger_checks: FingerCheckParams = field(default_factory=FingerCheckParams)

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
        self.finger_checks = finger_checks_of(self.finger_checks)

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
