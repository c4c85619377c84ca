"""A kinematic hand model: anthropometric proportions, joint limits, forward kinematics, a pose sampler.

Local hand frame (the one in docs/conventions.md): origin at the wrist, x towards the middle-finger MCP,
z the palm normal pointing out of the palm, y = z × x. A right hand has its thumb on the -y side; a left
hand is the right hand mirrored through the xz plane (y -> -y), so its thumb is on +y and its frame is
still right-handed. All lengths are in centimetres.

Pose angles are an array (5, 4) in degrees, one row per finger (thumb, index, middle, ring, little):
- fingers: [abduction at MCP, flexion at MCP, PIP, DIP]; positive flexion curls towards the palm (+z),
  positive abduction spreads away from the middle finger.
- thumb: [CMC abduction (away from the palm plane), CMC flexion (across the palm), MCP flexion, IP flexion].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.anatomy import FINGER_RADII

# Hand length (wrist crease to middle fingertip), adult range.
HAND_LENGTH_RANGE_CM = (16.0, 21.0)

# MCP positions in units of hand length (right hand); the middle MCP defines the x axis.
_MCP = np.array([
    [0.435, -0.125, 0.006],   # index
    [0.450, 0.000, 0.000],    # middle
    [0.420, 0.108, -0.004],   # ring
    [0.372, 0.200, 0.004],    # little
])
# Thumb CMC position and rest direction of the thumb metacarpal (right hand).
_CMC = np.array([0.095, -0.105, 0.035])
_THUMB_REST_DIR = np.array([0.62, -0.70, 0.36])
# Direction the thumb curls towards when it flexes (towards the palm and the little finger).
_THUMB_CURL_DIR = np.array([0.05, 0.55, 0.83])
# Fan angle (degrees, about +z) of each finger at rest, index..little.
_FAN_DEG = np.array([-7.0, 0.0, 7.0, 14.0])
# Phalanx lengths in units of hand length: (proximal, middle, distal-to-tip) index..little; thumb (metacarpal,
# proximal, distal-to-tip), after Buchholz et al. (1992). The wrist keypoint is the wrist joint centre, so
# wrist -> MCP includes the carpals. Normalised so the straight middle finger ends at 0.985 hand lengths.
_PHALANX = np.array([
    [0.230, 0.165, 0.140],    # thumb: CMC->MCP, MCP->IP, IP->tip
    [0.260, 0.155, 0.135],
    [0.285, 0.180, 0.145],
    [0.265, 0.170, 0.140],
    [0.205, 0.125, 0.120],
])
# Joint limits (degrees), rows thumb..little, columns as in the module docstring.
ANGLE_LO = np.array([
    [-15.0, -20.0, -10.0, -20.0],
    [-18.0, -25.0, 0.0, -5.0],
    [-12.0, -25.0, 0.0, -5.0],
    [-14.0, -25.0, 0.0, -5.0],
    [-20.0, -25.0, 0.0, -5.0],
])
ANGLE_HI = np.array([
    [55.0, 60.0, 60.0, 85.0],
    [18.0, 90.0, 110.0, 85.0],
    [12.0, 90.0, 110.0, 85.0],
    [14.0, 90.0, 110.0, 85.0],
    [25.0, 90.0, 110.0, 85.0],
])



def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation matrix about a unit axis by `deg` degrees (Rodrigues)."""
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


@dataclass
class HandShape:
    """Per-hand proportions. `length` in cm; the arrays are absolute (cm), right-hand local frame."""

    length: float
    mcp: np.ndarray          # (4, 3) MCP positions of index..little
    cmc: np.ndarray          # (3,) thumb CMC position
    phalanx: np.ndarray      # (5, 3) segment lengths after the base joint
    radii: np.ndarray        # (5, 4) surface radii at the four keypoints of each finger
    palm_thickness: float    # half thickness of the palm slab (cm)

    @classmethod
    def sample(cls, rng: np.random.Generator, length: float | None = None) -> HandShape:
        L = float(rng.uniform(*HAND_LENGTH_RANGE_CM)) if length is None else float(length)
        mcp = _MCP * L * (1.0 + rng.normal(0.0, 0.015, (4, 1)))
        mcp[1] = _MCP[1] * L  # keeps the x axis through the middle MCP
        cmc = _CMC * L * (1.0 + rng.normal(0.0, 0.03, 3))
        phal = _PHALANX * (1.0 + np.clip(rng.normal(0.0, 0.03, (5, 3)), -0.07, 0.07))
        # Normalise so the straight middle finger reaches 0.985 L (the tip keypoint just inside the skin).
        phal *= (0.985 - _MCP[1, 0]) / phal[2].sum()
        width = rng.uniform(0.92, 1.1)  # slender to broad hands
        radii = FINGER_RADII * L * width * (1.0 + rng.normal(0.0, 0.02, (5, 1)))
        return cls(length=L, mcp=mcp, cmc=cmc, phalanx=phal * L, radii=radii,
                   palm_thickness=0.062 * L * width)

    def straight_length(self) -> float:
        """Wrist -> middle fingertip of the straightened hand (cm)."""
        return float(np.linalg.norm(self.mcp[1]) + self.phalanx[2].sum())


@dataclass
class HandKinematics:
    """Forward kinematics result in the local frame (right-hand convention; mirror for left)."""

    joints: np.ndarray       # (21, 3)
    palmar: np.ndarray       # (21, 3) per keypoint, the direction its segment curls towards (palm side)


_E1 = _unit(_THUMB_REST_DIR)
_E3 = _unit(_THUMB_CURL_DIR - np.dot(_THUMB_CURL_DIR, _E1) * _E1)
_ZP = _unit(np.array([0.0, 0.0, 1.0]) - _E1[2] * _E1)
_ABD_AXIS = _unit(np.cross(_E1, _ZP))


def _thumb_chain(shape: HandShape, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Thumb keypoints 1..4 (4, 3) and their palmar directions for thumb angles a (4,) degrees.

    The CMC joint is fixed to the palm; its two angles orient the metacarpal: abduction out of the palm plane
    (towards +z), then flexion across the palm (towards +y); MCP and IP flex in the thumb's curl plane."""
    Ra = _rot(_ABD_AXIS, a[0])
    da = Ra @ _E1
    yp = _unit(np.array([0.0, 1.0, 0.0]) - da[1] * da)
    R = _rot(_unit(np.cross(da, yp)), a[1]) @ Ra
    d1 = R @ _E1
    curl = R @ _E3
    curl = _unit(curl - np.dot(curl, d1) * d1)
    J = np.zeros((4, 3))
    N = np.zeros((4, 3))
    J[0] = shape.cmc
    N[0] = curl
    pos, theta = shape.cmc.copy(), 0.0
    for k, bend in enumerate((0.0, a[2], a[3])):
        theta += np.radians(bend)
        d = np.cos(theta) * d1 + np.sin(theta) * curl
        pos = pos + shape.phalanx[0, k] * d
        J[1 + k] = pos
        N[1 + k] = -np.sin(theta) * d1 + np.cos(theta) * curl
    return J, N


def forward_kinematics(shape: HandShape, angles: np.ndarray) -> HandKinematics:
    """Keypoints (21, 3) of a right hand in its local frame for pose `angles` (5, 4) degrees."""
    a = np.clip(np.asarray(angles, dtype=np.float64), ANGLE_LO, ANGLE_HI)
    J = np.zeros((21, 3))
    N = np.zeros((21, 3))
    N[0] = (0.0, 0.0, 1.0)
    z = np.array([0.0, 0.0, 1.0])
    J[1:5], N[1:5] = _thumb_chain(shape, a[0])
    for f in range(1, 5):
        mcp = shape.mcp[f - 1]
        base = 1 + 4 * f
        J[base] = mcp
        fan = np.radians(_FAN_DEG[f - 1] + a[f, 0] * (-1.0 if f == 1 else 1.0))
        d0 = np.array([np.cos(fan), np.sin(fan), 0.0])
        pos, theta = mcp.copy(), 0.0
        N[base] = z
        for k in range(3):
            theta += np.radians(a[f, 1 + k])
            d = np.cos(theta) * d0 + np.sin(theta) * z
            pos = pos + shape.phalanx[f, k] * d
            J[base + 1 + k] = pos
            N[base + 1 + k] = -np.sin(theta) * d0 + np.cos(theta) * z
    return HandKinematics(joints=J, palmar=N)


# -- poses ----------------------------------------------------------------------------------------------
def _pose(thumb, index, middle, ring, little) -> np.ndarray:
    return np.array([thumb, index, middle, ring, little], dtype=np.float64)


POSE_TEMPLATES: dict[str, np.ndarray] = {
    "open": _pose([10, 0, 10, 10], [2, 8, 10, 5], [0, 8, 10, 5], [2, 10, 12, 6], [4, 12, 14, 8]),
    "flat": _pose([0, -5, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]),
    "spread": _pose([30, -15, 0, 0], [15, -5, 3, 2], [0, -5, 3, 2], [12, -5, 3, 2], [22, -5, 3, 2]),
    "fist": _pose([25, 45, 35, 40], [0, 85, 100, 60], [0, 88, 100, 60], [0, 88, 100, 60], [0, 85, 100, 60]),
    "point": _pose([25, 45, 35, 40], [2, 5, 5, 3], [0, 88, 100, 60], [0, 88, 100, 60], [0, 85, 100, 60]),
    "pinch": _pose([40, 35, 20, 25], [0, 45, 50, 25], [0, 20, 25, 12], [2, 15, 20, 10], [6, 12, 15, 8]),
    "grasp": _pose([45, 25, 20, 25], [0, 40, 55, 35], [0, 42, 55, 35], [0, 45, 55, 35], [4, 48, 55, 35]),
    "victory": _pose([25, 45, 35, 40], [12, 5, 5, 3], [-8, 5, 5, 3], [0, 88, 100, 60], [0, 85, 100, 60]),
    "ok": _pose([40, 40, 20, 30], [0, 50, 55, 35], [0, 5, 5, 3], [4, 8, 8, 4], [10, 10, 10, 5]),
    "thumbs_up": _pose([5, -10, 0, 0], [0, 85, 100, 60], [0, 88, 100, 60], [0, 88, 100, 60], [0, 85, 100, 60]),
    "rock": _pose([25, 45, 35, 40], [8, 5, 5, 3], [0, 88, 100, 60], [0, 88, 100, 60], [12, 5, 5, 3]),
    "three": _pose([25, 45, 35, 40], [10, 5, 5, 3], [0, 5, 5, 3], [-8, 8, 8, 4], [0, 85, 100, 60]),
    "call": _pose([10, -10, 0, 0], [0, 85, 100, 60], [0, 88, 100, 60], [0, 88, 100, 60], [15, 5, 5, 3]),
    "claw": _pose([30, 20, 30, 40], [8, 20, 70, 60], [0, 20, 70, 60], [6, 20, 70, 60], [12, 20, 70, 60]),
}
POSE_NAMES: tuple[str, ...] = tuple(POSE_TEMPLATES)


# Poses whose thumb tip touches a fingertip: (template, finger index 1..4).
CONTACT_POSES = {"pinch": 1, "ok": 1}


def sample_pose(rng: np.random.Generator, name: str | None = None, jitter_deg: float = 8.0,
                shape: HandShape | None = None) -> np.ndarray:
    """A plausible pose (5, 4): a template (random when `name` is None) plus noise, within the joint limits.

    With `shape`, contact poses (pinch, ok) get their thumb solved so that its tip touches the fingertip."""
    if name is None:
        name = POSE_NAMES[int(rng.integers(len(POSE_NAMES)))]
    base = POSE_TEMPLATES[name]
    noise = rng.normal(0.0, jitter_deg, base.shape)
    noise[1:, 0] *= 0.5  # abduction varies less
    # DIP follows PIP (tendon coupling): correlate their noise.
    noise[1:, 3] = 0.5 * noise[1:, 3] + 0.4 * noise[1:, 2]
    pose = np.clip(base + noise, ANGLE_LO, ANGLE_HI)
    if shape is not None and name in CONTACT_POSES:
        pose = touch_thumb(shape, pose, CONTACT_POSES[name])
    return pose


def touch_thumb(shape: HandShape, angles: np.ndarray, finger: int, steps: int = 10) -> np.ndarray:
    """Thumb angles (within limits) that bring the thumb tip to `finger`'s tip (pads touching); the other
    fingers keep their angles. Damped Gauss-Newton on the four thumb angles with a numerical Jacobian."""
    tip_f = forward_kinematics(shape, angles).joints[4 * finger + 4]
    gap = 0.8 * (shape.radii[0, 3] + shape.radii[finger, 3])
    th = np.clip(np.asarray(angles[0], np.float64), ANGLE_LO[0], ANGLE_HI[0])
    lo, hi = ANGLE_LO[0], ANGLE_HI[0]
    for _ in range(steps):
        tip = _thumb_chain(shape, th)[0][3]
        d = tip_f - tip
        dist = float(np.linalg.norm(d))
        if abs(dist - gap) < 0.05:
            break
        goal = tip_f - d / max(dist, 1e-9) * gap            # the point one pad-gap short of the fingertip
        r = goal - tip
        Jm = np.zeros((3, 4))
        for k in range(4):
            e = np.zeros(4)
            e[k] = 0.5
            Jm[:, k] = (_thumb_chain(shape, th + e)[0][3] - tip) / 0.5
        JtJ = Jm.T @ Jm
        step = np.linalg.solve(JtJ + 0.1 * np.trace(JtJ) / 4 * np.eye(4), Jm.T @ r)
        th = np.clip(th + np.clip(step, -20, 20), lo, hi)
    out = np.array(angles, np.float64, copy=True)
    out[0] = th
    return out


def view_angles(R_hand: np.ndarray, origin: np.ndarray, cam_centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth_deg, elevation_deg) of each camera (V,) seen from a hand at `origin` with axes R_hand (3, 3)."""
    d = cam_centers - origin[None]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    local = d @ R_hand  # components along the hand's x, y, z
    el = np.degrees(np.arcsin(np.clip(local[:, 2], -1.0, 1.0)))
    az = np.degrees(np.arctan2(local[:, 1], local[:, 0]))
    return az, el
