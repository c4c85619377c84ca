"""Closest points between 3D lines, rays and segments, broadcast over any leading shape (two-ray triangulation,
capsule tests: occlusion, contact)."""

from __future__ import annotations

import numpy as np


def _gram(d1: np.ndarray, d2: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, ...]:
    """The dot products (d1·d1, d1·d2, d2·d2, d1·r, d2·r) that both closest-point problems are solved from."""
    return (np.sum(d1 * d1, -1), np.sum(d1 * d2, -1), np.sum(d2 * d2, -1), np.sum(d1 * r, -1), np.sum(d2 * r, -1))


def _line_params(a, b, e, c, f, parallel_eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s, t, ok) of the closest points of two lines from their Gram terms; s = t = 0 where not ok."""
    den = a * e - b * b
    ok = den > parallel_eps * a * e
    den = np.where(ok, den, 1.0)
    s = np.where(ok, (b * f - c * e) / den, 0.0)
    t = np.where(ok, (a * f - b * c) / den, 0.0)
    return s, t, ok


def line_closest(p0: np.ndarray, d1: np.ndarray, q0: np.ndarray, d2: np.ndarray, parallel_eps: float = 1e-12
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lines p0 + s·d1 and q0 + t·d2 (..., 3), broadcast: (s, t, ok) of their closest points, unclamped (rays keep
    s, t > 0; segments use `segment_closest`). ok is False, and s = t = 0, where the lines are parallel within
    `parallel_eps` (relative to |d1|²|d2|²) or a direction is zero."""
    return _line_params(*_gram(d1, d2, p0 - q0), parallel_eps)


def segment_closest(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments [p0, p1] and [q0, q1] (..., 3), broadcast: (distance, s on p, t on q), s and t in [0, 1].

    Degenerate segments (a point) and parallel ones are handled: s = 0 where the system is singular."""
    d1, d2 = p1 - p0, q1 - q0
    a, b, e, c, f = _gram(d1, d2, p0 - q0)
    with np.errstate(divide="ignore", invalid="ignore"):
        s, _, _ = _line_params(a, b, e, c, f, 1e-12)
        s = np.clip(s, 0, 1)
        t = np.where(e > 0, (b * s + f) / e, 0.0)
        t_c = np.clip(t, 0, 1)
        s = np.where(t != t_c, np.clip((b * t_c - c) / np.where(a > 0, a, 1.0), 0, 1), s)
    closest = (p0 + s[..., None] * d1) - (q0 + t_c[..., None] * d2)
    return np.sqrt(np.sum(closest * closest, -1)), s, t_c
