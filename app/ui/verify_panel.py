"""What the Verify panel says of a frame's fingers, and where its 3D hand is framed: the finger legend and checkbox
labels, the pre-marked fingers' reasons (escaped), the fingers not triangulated, and the camera offset that keeps
the hand beside the floating control panel."""

from __future__ import annotations

import html

import numpy as np

from core.skeleton import FINGER_COLORS, FINGER_NAMES, FINGERS

CONTROL_PANEL_PX = 320  # viser's floating control panel (top right of the canvas), in CSS pixels


def beside_panel_shift(eye: np.ndarray, target: np.ndarray, up: np.ndarray, camera) -> np.ndarray:
    """The world offset that moves the view (eye and target together) so `target` shows in the middle of the canvas
    left of the floating control panel instead of half behind it: half the panel's width, in the camera's right
    direction at the target's distance."""
    f = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    dist = float(np.linalg.norm(f)) or 1.0
    right = np.cross(f / dist, up)
    right /= np.linalg.norm(right) or 1.0
    h = float(camera.image_height or 0) or 800.0
    fov = float(camera.fov or 1.3)
    return right * (CONTROL_PANEL_PX / 2) * (2 * dist * np.tan(fov / 2) / h)


def finger_legend_html() -> str:
    """One coloured swatch per finger with its key: the colours the views and the 3D hand draw it in."""
    items = "".join(f"<span style='margin-right:8px;white-space:nowrap'><span style='display:inline-block;width:10px;"
                    f"height:10px;background:rgb{tuple(c)};margin-right:3px'></span>{i + 1} {name}</span>"
                    for i, (name, c) in enumerate(zip(FINGER_NAMES, FINGER_COLORS, strict=True)))
    return f"<div id='mvb-finger-legend' style='font-size:11px'>{items}</div>"


def finger_label(i: int, premarked: bool = False) -> str:
    """The checkbox label of finger i: its key and name, and a mark when the per-finger checks ticked it."""
    return f"{i + 1} {FINGER_NAMES[i]}" + (" ⚑ pre-marked" if premarked else "")


def premarked_html(flagged: dict[str, str]) -> str:
    """What the per-finger checks flagged on this frame, with their reasons (escaped), and what to do about it."""
    if not flagged:
        return "<div id='mvb-premarked' data-fingers=''></div>"
    rows = "".join(f"<li><b>{html.escape(name)}</b>: {html.escape(reason) or 'no reason given'}</li>"
                   for name, reason in flagged.items())
    return (f"<div id='mvb-premarked' data-fingers='{html.escape(','.join(flagged), quote=True)}' "
            "style='font-size:11px;border-left:3px solid #f0a020;padding-left:6px;margin:2px 0'>"
            f"⚑ <b>Pre-marked by the checks</b> (ticked above):<ul style='margin:2px 0;padding-left:16px'>{rows}"
            "</ul>Accept (Y) stores them as rejected fingers; clear a box (1–5) to keep that finger.</div>")


def untriangulated_fingers(points: np.ndarray) -> list[str]:
    """Fingers of a 3D hand `(21, 3)` with joints that were not triangulated, as 'name (k of 4)'."""
    bad = ~np.isfinite(np.asarray(points, np.float64)).all(axis=-1)
    return [f"{name} ({int(bad[list(chain)].sum())} of {len(chain)} joints)"
            for name, chain in zip(FINGER_NAMES, FINGERS, strict=True) if bad[list(chain)].any()]
