"""The 21-keypoint hand in OpenPose order.

0 wrist; 1-4 thumb (CMC, MCP, IP, tip); 5-8 index (MCP, PIP, DIP, tip); 9-12 middle;
13-16 ring; 17-20 little. Indices are the same for left and right hands.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NUM_KEYPOINTS = 21
HANDS = ("right", "left")  # hand slot order: slot 0 is the right hand, slot 1 the left


def hand_slot(hand: int | str) -> int:
    """The slot a hand is kept at (0 right, 1 left), given as its name or as that slot; ValueError otherwise."""
    if isinstance(hand, str):
        if hand not in HANDS:
            raise ValueError(f"hand {hand!r}: expected one of {', '.join(HANDS)}")
        return HANDS.index(hand)
    if isinstance(hand, bool) or int(hand) not in range(len(HANDS)):
        raise ValueError(f"hand {hand!r}: expected one of {', '.join(HANDS)} or its slot 0..{len(HANDS) - 1}")
    return int(hand)


def hand_name(slot: int) -> str:
    """'right' or 'left' for a hand slot (or a name, returned as it is); ValueError otherwise."""
    return HANDS[hand_slot(slot)]

FINGER_NAMES: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")

# Per finger, its 4 keypoints from the base to the tip.
FINGERS: tuple[tuple[int, int, int, int], ...] = tuple(
    (1 + 4 * f, 2 + 4 * f, 3 + 4 * f, 4 + 4 * f) for f in range(5)
)

_THUMB_JOINTS = ("cmc", "mcp", "ip", "tip")
_FINGER_JOINTS = ("mcp", "pip", "dip", "tip")

KEYPOINT_NAMES: tuple[str, ...] = ("wrist",) + tuple(
    f"{finger}_{joint}"
    for finger in FINGER_NAMES
    for joint in (_THUMB_JOINTS if finger == "thumb" else _FINGER_JOINTS)
)

# Bones as (parent, child): each finger chain hangs off the wrist.
BONES: tuple[tuple[int, int], ...] = tuple(
    pair for chain in FINGERS for pair in zip((0,) + chain[:-1], chain, strict=True)
)
PARENTS: tuple[int, ...] = (-1,) + tuple(parent for parent, _ in BONES)

# Joint types for per-joint PCK (paper Fig. 7d), ordered from the wrist outwards.
JOINT_TYPES: tuple[str, ...] = ("wrist", "cmc_mcp", "pip_ip", "dip", "tip")
JOINT_TYPE_OF: tuple[str, ...] = ("wrist",) + tuple(
    jt
    for finger in range(5)
    for jt in (("cmc_mcp", "cmc_mcp", "pip_ip", "tip") if finger == 0 else ("cmc_mcp", "pip_ip", "dip", "tip"))
)

# Paper footnote 1 (after Greiner): upper limits on bone lengths, in metres.
# The first bone of each chain (wrist -> CMC/MCP) is the metacarpal; for the thumb the metacarpal is CMC -> MCP
# and wrist -> CMC is the carpal span, which we bound like a metacarpal.
METACARPAL_MAX_M = 0.15
PROXIMAL_MAX_M = 0.09
OTHER_MAX_M = 0.05


def _bone_limit(finger: int, segment: int) -> float:
    if finger == 0:  # thumb: wrist-CMC, CMC-MCP (metacarpal), MCP-IP (proximal), IP-tip (distal)
        return (METACARPAL_MAX_M, METACARPAL_MAX_M, PROXIMAL_MAX_M, OTHER_MAX_M)[segment]
    return (METACARPAL_MAX_M, PROXIMAL_MAX_M, OTHER_MAX_M, OTHER_MAX_M)[segment]


BONE_MAX_LENGTH_M: np.ndarray = np.array(
    [_bone_limit(f, s) for f in range(5) for s in range(4)], dtype=np.float64
)  # (20,), in BONES order

# Colour per finger (RGB), wrist grey: used by every drawing routine so 2D and 3D views agree.
FINGER_COLORS: tuple[tuple[int, int, int], ...] = (
    (230, 60, 60),
    (240, 170, 30),
    (60, 190, 60),
    (40, 140, 230),
    (170, 70, 220),
)
WRIST_COLOR = (200, 200, 200)


def keypoint_colors() -> np.ndarray:
    """(21, 3) uint8 colour per keypoint."""
    cols = [WRIST_COLOR] + [FINGER_COLORS[f] for f in range(5) for _ in range(4)]
    return np.array(cols, dtype=np.uint8)


def bone_colors() -> np.ndarray:
    """(20, 3) uint8 colour per bone, in BONES order."""
    return np.array([FINGER_COLORS[f] for f in range(5) for _ in range(4)], dtype=np.uint8)


def finger_of(keypoint: int) -> int:
    """Finger index 0..4 for keypoints 1..20, -1 for the wrist."""
    return -1 if keypoint == 0 else (keypoint - 1) // 4


def bone_lengths(points3d: np.ndarray) -> np.ndarray:
    """Bone lengths (..., 20) of hands (..., 21, 3), NaN where a joint is missing."""
    pts = np.asarray(points3d, dtype=np.float64)
    parents = np.array([p for p, _ in BONES])
    children = np.array([c for _, c in BONES])
    return np.linalg.norm(pts[..., children, :] - pts[..., parents, :], axis=-1)


def bones_over_limit(points3d: np.ndarray, unit_m: float = 1.0) -> np.ndarray:
    """(..., 20) bool: bones longer than the paper's limits; `unit_m` is metres per input unit."""
    return bone_lengths(points3d) * unit_m > BONE_MAX_LENGTH_M


def mirror_x(points2d: np.ndarray, width: float) -> np.ndarray:
    """Mirror 2D keypoints (..., 2) about the vertical centre line of an image `width` pixels wide.

    Uses the pixel-centre convention: x' = width - 1 - x, so mirroring twice is exact.
    Left-hand keypoints mirrored this way are in right-hand order already (same indices).
    """
    out = np.array(points2d, dtype=np.float64, copy=True)
    out[..., 0] = (width - 1.0) - out[..., 0]
    return out


def mirror_3d(points3d: np.ndarray, axis: int = 0) -> np.ndarray:
    """Mirror 3D hands (..., 3) across the plane normal to `axis` through the origin (left <-> right)."""
    out = np.array(points3d, dtype=np.float64, copy=True)
    out[..., axis] = -out[..., axis]
    return out


@dataclass(frozen=True)
class Skeleton:
    """A named keypoint set with bones, in the style of sleap-io's Skeleton."""

    names: tuple[str, ...] = KEYPOINT_NAMES
    bones: tuple[tuple[int, int], ...] = BONES
    fingers: tuple[tuple[int, ...], ...] = field(default=FINGERS)

    @property
    def num_keypoints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"unknown keypoint {name!r}; known: {', '.join(self.names)}") from None


HAND = Skeleton()
