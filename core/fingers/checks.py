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

- unsteady: a finger that jumps away from its own shape in the neighbouring frames (core.fingers.temporal): its
  joints, in the palm's frame, lie far from their median over the frames around it — farther than the capture's
  typical finger by `unsteady_ratio` × and by at least `unsteady_floor` palm lengths. A wrong finger comes and goes
  with the pose and the views; a real one moves smoothly. It needs the frames' numbers (`frame_numbers`).

- verifier (off by default): the learned per-finger verifier of core.fingers.verifier, which weighs the hand's
  shape, the views' agreement on the finger and the checks above; it needs the triangulation (`tri`).

Every threshold is relative to the hand's own palm length (the median wrist → knuckle distance), so other rigs,
world units and hand sizes need no tuning. Shapes: F frames, P = 21 keypoints in core.skeleton order. The palm and
finger geometry lives in core.fingers.geometry, the rule checks and their thresholds in core.fingers.rules, the
verifier's features in core.fingers.features.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from core.fingers.features import finger_features
from core.fingers.rules import (
    FingerCheckParams,
    bent_backwards_fingers,
    collapsed_fingers,
    long_phalanges,
    through_palm_fingers,
    thumb_through_fingers,
)
from core.fingers.temporal import unsteady_fingers
from core.fingers.verifier import FingerVerifier, explain, load_verifier, shipped_verifier
from core.skeleton import FINGER_NAMES

if TYPE_CHECKING:
    from core.triangulate import Triangulation

RULE_CHECKS = ("collapsed", "through_palm", "bent_backwards", "thumb_through_finger", "bone_too_long", "unsteady")
FINGER_CHECKS = RULE_CHECKS + ("verifier",)
PHALANX_NAMES = (("CMC → MCP", "MCP → IP", "IP → tip"),) + (("MCP → PIP", "PIP → DIP", "DIP → tip"),) * 4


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


def _add_reason(reasons: list[dict[str, str]], f: int, name: str, text: str) -> None:
    """Adds `text` to finger `name`'s reason in frame f (joined with "; " when another check flagged it too)."""
    reasons[f][name] = f"{reasons[f][name]}; {text}" if name in reasons[f] else text


def check_fingers(points3d: np.ndarray, params: FingerCheckParams = FingerCheckParams(),  # noqa: B008 (frozen)
                  tri: Triangulation | None = None, frame_numbers: np.ndarray | None = None) -> FingerFlags:
    """Every per-finger check on triangulated hands (F, 21, 3) of one hand, vectorised over frames, with readable
    reasons. `tri`, the triangulation the points come from, gives the verifier the views' evidence (it runs only
    with it); `frame_numbers` (F,), the frames' numbers, give `unsteady` its neighbours (it runs only with them)."""
    P = np.asarray(points3d, np.float64)
    F = P.shape[0]
    col, onto, share = collapsed_fingers(P, params)
    palm, depth = through_palm_fingers(P, params)
    bent, joint = bent_backwards_fingers(P, params)
    thumb, through, t_dist = thumb_through_fingers(P, params)
    long, ratio, bone = long_phalanges(P, params)
    if frame_numbers is None:
        unsteady, jump, rel = np.zeros((F, 5), bool), None, None
    else:
        unsteady, jump, rel = unsteady_fingers(P, frame_numbers, params.unsteady_ratio, params.unsteady_floor,
                                               params.unsteady_reach)
    by_check = {"collapsed": col, "through_palm": palm, "bent_backwards": bent, "thumb_through_finger": thumb,
                "bone_too_long": long, "unsteady": unsteady}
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
    for f, i in zip(*np.nonzero(unsteady), strict=True):
        _add_reason(reasons, f, FINGER_NAMES[i], f"jumps {jump[f, i]:.2f} palm lengths away from its shape in the "
                    f"frames around it ({rel[f, i]:.1f} × this hand's typical change)")
    chance = None
    by_check["verifier"] = np.zeros((F, 5), bool)
    if params.verifier and tri is not None:
        v = shipped_verifier() if params.verifier_path is None else load_verifier(params.verifier_path)
        chance = verify(v, P, tri, by_check, reasons, frame_numbers)
        by_check["verifier"] = chance > v.threshold
    flagged = np.logical_or.reduce([by_check[k] for k in FINGER_CHECKS])
    return FingerFlags(flagged=flagged, by_check=by_check, reasons=reasons, wrong_chance=chance)


def verify(v: FingerVerifier, points3d: np.ndarray, tri: Triangulation, by_check: dict[str, np.ndarray],
           reasons: list[dict[str, str]], frame_numbers: np.ndarray | None = None) -> np.ndarray:
    """The verifier's p(wrong) (F, 5) from the hands, their views, their neighbouring frames and the rule checks'
    flags; adds the reason of each finger it flags."""
    X = finger_features(points3d, tri.inliers, tri.residuals, {k: by_check[k] for k in RULE_CHECKS},
                        frame_numbers)
    chance = v.probability(X)
    for f, i in zip(*np.nonzero(chance > v.threshold), strict=True):
        _add_reason(reasons, f, FINGER_NAMES[i], explain(v, X[f, i], float(chance[f, i])))
    return chance
