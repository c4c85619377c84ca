"""The per-joint label states and the small schematic reference hand the Annotate panel shows."""

from __future__ import annotations

from html import escape

import numpy as np

from core.skeleton import BONES, KEYPOINT_NAMES, NUM_KEYPOINTS, bone_colors, keypoint_colors

UNSET, PLACED, ABSENT = 0, 1, 2  # per-joint state

# -- the reference hand ---------------------------------------------------------------------------------------------
# A right hand seen from the palm, fingers up (thumb on the viewer's right), in a 120 × 140 box; a left hand mirrors it.
_HAND_XY = np.array([
    (60, 128),
    (78, 113), (92, 98), (102, 84), (110, 70),  # thumb: CMC, MCP, IP, tip
    (76, 72), (80, 53), (82, 39), (84, 27),  # index: MCP, PIP, DIP, tip
    (62, 68), (62, 47), (62, 32), (62, 19),  # middle
    (48, 71), (45, 52), (43, 38), (41, 27),  # ring
    (36, 78), (31, 64), (28, 53), (25, 43),  # little
], dtype=np.float64)


def reference_hand_svg(hand: str, state: np.ndarray, next_joint: int | None, visible: np.ndarray | None = None) -> str:
    """A small schematic hand (HTML): placed joints filled in their finger's colour, joints still to place hollow,
    joints marked not visible crossed, the joint the next click sets ringed and named; 'right' / 'left' written and
    the drawing mirrored for a left hand."""
    xy = _HAND_XY.copy()
    if hand == "left":
        xy[:, 0] = 120 - xy[:, 0]
    cols = keypoint_colors()
    bcols = bone_colors()
    vis = np.ones(NUM_KEYPOINTS, bool) if visible is None else np.asarray(visible, bool)
    parts = []
    for (a, b), c in zip(BONES, bcols, strict=True):
        done = state[a] == PLACED and state[b] == PLACED
        parts.append(f"<line x1='{xy[a, 0]:.0f}' y1='{xy[a, 1]:.0f}' x2='{xy[b, 0]:.0f}' y2='{xy[b, 1]:.0f}' "
                     f"stroke='rgb{tuple(int(v) for v in c)}' stroke-width='{2.5 if done else 1.2}' "
                     f"stroke-opacity='{1.0 if done else 0.45}'/>")
    for k in range(NUM_KEYPOINTS):
        x, y = xy[k]
        c = f"rgb{tuple(int(v) for v in cols[k])}"
        st = {UNSET: "unset", PLACED: "placed" if vis[k] else "occluded", ABSENT: "absent"}[int(state[k])]
        if k == next_joint:
            parts.append(f"<circle cx='{x:.0f}' cy='{y:.0f}' r='7' fill='none' stroke='#ffffff' stroke-width='2.5'/>")
        fill = c if state[k] == PLACED else "#222"
        parts.append(f"<circle data-joint='{escape(KEYPOINT_NAMES[k])}' data-state='{st}' cx='{x:.0f}' "
                     f"cy='{y:.0f}' r='{4 if k == next_joint else 3}' fill='{fill}' stroke='{c}' stroke-width='1.2'/>")
        if state[k] == ABSENT:
            parts.append(f"<path d='M{x - 4:.0f} {y - 4:.0f}L{x + 4:.0f} {y + 4:.0f}M{x - 4:.0f} {y + 4:.0f}"
                         f"L{x + 4:.0f} {y - 4:.0f}' stroke='#aaa' stroke-width='1.2'/>")
    name = "all set: Save" if next_joint is None else KEYPOINT_NAMES[next_joint].replace("_", " ")
    side = "left" if hand == "left" else "right"
    nxt = "" if next_joint is None else escape(KEYPOINT_NAMES[next_joint])
    return (f"<div id='mvb-hand-ref' data-hand='{side}' data-next='{nxt}' style='display:flex;align-items:center;"
            f"gap:10px'><svg viewBox='0 0 120 140' width='96' height='112' role='img' "
            f"aria-label='{side} hand, next joint {escape(name)}'>{''.join(parts)}</svg>"
            f"<div style='line-height:1.4'><div style='font-size:1.25em;font-weight:700'>{side.upper()} hand</div>"
            f"<div style='opacity:.7'>palm side</div><div>next: <b id='mvb-hand-next'>{escape(name)}</b></div>"
            f"</div></div>")
