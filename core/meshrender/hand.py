"""The mesh renderer's hand: its own skeleton proportions (a broader palm, a shorter thumb and fingers tapering more
than core/synth's) and its own motion (every joint angle a sum of slow sinusoids; the wrist turning through every
orientation), in centimetres. Joint order as core.skeleton: wrist, then thumb, index, middle, ring, little, four
joints each from the base."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Per finger (thumb, index, middle, ring, little): base position on the palm (x across, y along, in palm lengths),
# bone lengths (fractions of the palm length) and the largest flexion of its three hinges (degrees).
_BASE = np.array([[0.30, 0.20], [0.32, 1.00], [0.08, 1.04], [-0.14, 0.98], [-0.34, 0.88]])
_BONES = np.array([[0.45, 0.36, 0.30], [0.44, 0.27, 0.21], [0.50, 0.31, 0.23], [0.46, 0.30, 0.22],
                   [0.36, 0.23, 0.19]])
_FLEX_MAX = np.array([[50.0, 60.0, 70.0], [85.0, 100.0, 75.0], [85.0, 100.0, 75.0], [85.0, 100.0, 75.0],
                      [85.0, 100.0, 75.0]])
_RADIUS = np.array([0.115, 0.095, 0.10, 0.095, 0.08])  # finger radius at its base, in palm lengths


@dataclass(frozen=True)
class MeshHand:
    """A hand of `palm` cm (wrist to middle knuckle) and `width` (knuckle span over palm length)."""

    palm: float
    width: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> MeshHand:
        return cls(palm=float(rng.uniform(8.8, 10.6)), width=float(rng.uniform(0.85, 1.1)))

    def radius(self, finger: int, k: int) -> float:
        """Radius (cm) of finger `finger` at its joint `k` (0 = base), tapering to the tip."""
        return float(_RADIUS[finger] * self.palm * (1.0 - 0.12 * k))


def _rot(axis: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about unit `axis` (3,) by angles (...)."""
    a = np.radians(np.asarray(deg, np.float64))[..., None, None]
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)


def joints_local(hand: MeshHand, flex: np.ndarray, spread: np.ndarray) -> np.ndarray:
    """Joints `(F, 21, 3)` in the hand's frame (x across the palm towards the thumb, y from the wrist to the
    fingers, z out of the palm) for flexions `(F, 5, 3)` (0..1 of each hinge's range) and spreads `(F, 5)` (deg)."""
    F = len(flex)
    J = np.zeros((F, 21, 3))
    L = hand.palm
    for f in range(5):
        base = np.array([_BASE[f, 0] * hand.width * L, _BASE[f, 1] * L, 0.0])
        # the thumb leaves the palm sideways and forward; the others along y, spread about z
        if f == 0:
            d0 = np.array([0.75, 0.55, 0.36])
            d0 /= np.linalg.norm(d0)
            hinge = np.cross(d0, np.array([0.0, 0.0, 1.0]))
            hinge /= np.linalg.norm(hinge)
        else:
            d0 = np.array([0.0, 1.0, 0.0])
            hinge = np.array([1.0, 0.0, 0.0])
        Rs = _rot(np.array([0.0, 0.0, 1.0]), spread[:, f])  # (F, 3, 3)
        d = np.einsum("fij,j->fi", Rs, d0)
        h = np.einsum("fij,j->fi", Rs, hinge)
        p = np.broadcast_to(base, (F, 3)).copy()
        J[:, 1 + 4 * f] = p
        for k in range(3):
            ang = flex[:, f, k] * _FLEX_MAX[f, k]  # curl towards the palm side (+z)
            Rk = np.stack([_rot(h[i], ang[i]) for i in range(F)])
            d = np.einsum("fij,fj->fi", Rk, d)
            h = np.einsum("fij,fj->fi", Rk, h)
            p = p + d * _BONES[f, k] * L
            J[:, 2 + 4 * f + k] = p
    return J


def _smooth(rng: np.random.Generator, F: int, n: int, lo: float, hi: float, period: tuple[float, float]
            ) -> np.ndarray:
    """n smooth signals `(F, n)` within [lo, hi]: three sinusoids each with periods in `period` frames."""
    t = np.arange(F)[:, None]
    out = np.zeros((F, n))
    for _ in range(3):
        per = rng.uniform(*period, n)
        out += np.sin(2 * np.pi * t / per + rng.uniform(0, 2 * np.pi, n)) / 3.0
    return lo + (hi - lo) * (out + 1.0) / 2.0


@dataclass(frozen=True)
class MeshMotion:
    """F frames of one right hand: joints `(F, 21, 3)` world cm, the hand frame's rotation `(F, 3, 3)` (columns: x,
    y, z of `joints_local`), its wrist `(F, 3)` and the elbow and shoulder `(F, 3)` of the arm that holds it."""

    hand: MeshHand
    joints: np.ndarray
    R: np.ndarray
    wrist: np.ndarray
    elbow: np.ndarray
    shoulder: np.ndarray


def make_motion(rng: np.random.Generator, frames: int, centre: np.ndarray, fps: float = 30.0) -> MeshMotion:
    """A smooth random motion: fingers curling and spreading independently, the hand turning through every
    orientation (so every camera sees it from the side sometimes), the wrist drifting a few cm about `centre`."""
    F = int(frames)
    hand = MeshHand.sample(rng)
    # curls biased towards the open hand (a fist now and then), each finger on its own
    flex = _smooth(rng, F, 15, 0.0, 1.0, (1.5 * fps, 5.0 * fps)).reshape(F, 5, 3) ** 1.6 * 0.9 - 0.05
    flex[:, :, 2] = 0.6 * flex[:, :, 1] + 0.4 * flex[:, :, 2]  # the last hinge follows the middle one
    spread = _smooth(rng, F, 5, -8.0, 14.0, (2.0 * fps, 6.0 * fps)) * np.array([2.0, 1.0, 0.3, -0.8, -1.6])
    ang = _smooth(rng, F, 3, -np.pi, np.pi, (3.0 * fps, 9.0 * fps))
    # an orientation from three smooth angles (yaw, pitch, roll), each sweeping a full turn over a few seconds
    Rz = np.stack([_rot(np.array([0.0, 0.0, 1.0]), np.degrees(a)) for a in ang[:, 0]])
    Ry = np.stack([_rot(np.array([0.0, 1.0, 0.0]), np.degrees(a)) for a in ang[:, 1]])
    Rx = np.stack([_rot(np.array([1.0, 0.0, 0.0]), np.degrees(a)) for a in ang[:, 2]])
    R = Rz @ Ry @ Rx
    wrist = centre + _smooth(rng, F, 3, -4.0, 4.0, (2.0 * fps, 7.0 * fps))
    Jl = joints_local(hand, flex, spread)
    J = wrist[:, None] + np.einsum("fij,fpj->fpi", R, Jl)
    forearm = -R[:, :, 1]  # the forearm continues the palm's axis behind the wrist, bent up to 25° about x
    bend = _smooth(rng, F, 1, -25.0, 25.0, (3.0 * fps, 8.0 * fps))[:, 0]
    forearm = np.stack([_rot(R[i, :, 0], bend[i]) @ forearm[i] for i in range(F)])
    elbow = wrist + forearm * 2.6 * hand.palm
    shoulder = elbow + np.array([0.0, -1.0, 0.0]) * 2.9 * hand.palm  # y points down: the shoulder above
    return MeshMotion(hand, J, R, wrist, elbow, shoulder)
