"""Closest points between 3D segments, broadcast over any leading shape (capsule tests: occlusion, contact)."""

from __future__ import annotations

import numpy as np


def segment_closest(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments [p0, p1] and [q0, q1] (..., 3), broadcast: (distance, s on p, t on q), s and t in [0, 1].

    Degenerate segments (a point) and parallel ones are handled: s = 0 where the system is singular."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.sum(d1 * d1, -1)
    e = np.sum(d2 * d2, -1)
    f = np.sum(d2 * r, -1)
    c = np.sum(d1 * r, -1)
    b = np.sum(d1 * d2, -1)
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12 * a * e, np.clip((b * f - c * e) / den, 0, 1), 0.0)
        t = np.where(e > 0, (b * s + f) / e, 0.0)
        t_c = np.clip(t, 0, 1)
        s = np.where(t != t_c, np.clip((b * t_c - c) / np.where(a > 0, a, 1.0), 0, 1), s)
    closest = (p0 + s[..., None] * d1) - (q0 + t_c[..., None] * d2)
    return np.sqrt(np.sum(closest * closest, -1)), s, t_c
