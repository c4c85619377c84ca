"""core.segments: closest points of lines (two-ray triangulation) and segments (capsule tests)."""

import numpy as np

from core.segments import line_closest, segment_closest
from core.triangulate.ransac import midpoints


def test_skew_lines_known_geometry():
    # the x axis, and a line along y through (2, 0, 1): closest at x = 2 on the first, y = 0 on the second
    s, t, ok = line_closest(np.zeros(3), np.array([2.0, 0, 0]), np.array([2.0, -3.0, 1.0]), np.array([0, 1.5, 0]))
    assert ok and np.isclose(s, 1.0) and np.isclose(t, 2.0)


def test_parallel_and_degenerate_lines_are_not_ok():
    p0, q0 = np.zeros((3, 3)), np.array([[0, 1.0, 0]] * 3)
    d1 = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 0]])
    d2 = np.array([[2.0, 0, 0], [1.0, 1e-9, 0], [0, 1.0, 0]])  # parallel, nearly parallel, a zero direction
    s, t, ok = line_closest(p0, d1, q0, d2, parallel_eps=1e-9)
    assert not ok.any() and (s == 0).all() and (t == 0).all()


def test_broadcast_over_leading_shapes_matches_brute_force():
    rng = np.random.default_rng(0)
    p0, d1 = rng.normal(size=(5, 1, 3)), rng.normal(size=(5, 1, 3))
    q0, d2 = rng.normal(size=(1, 4, 3)), rng.normal(size=(1, 4, 3))
    s, t, ok = line_closest(p0, d1, q0, d2)
    assert s.shape == (5, 4) and ok.all()
    gap = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    # the gap between the closest points is perpendicular to both lines
    np.testing.assert_allclose(np.sum(gap * d1, -1), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.sum(gap * d2, -1), 0.0, atol=1e-9)
    # and no sampled pair of points on the segments [p0, p0 + d1], [q0, q0 + d2] is closer than segment_closest's
    dist, ss, tt = segment_closest(p0, p0 + d1, q0, q0 + d2)
    u = np.linspace(0, 1, 201)
    a = p0[..., None, None, :] + u[:, None, None] * d1[..., None, None, :]
    b = q0[..., None, None, :] + u[None, :, None] * d2[..., None, None, :]
    brute = np.linalg.norm(a - b, axis=-1).min(axis=(-1, -2))
    assert np.all(dist <= brute + 1e-12) and np.all(brute - dist < 0.02)
    assert ((ss >= 0) & (ss <= 1) & (tt >= 0) & (tt <= 1)).all()


def test_ray_midpoints_as_before():
    rng = np.random.default_rng(1)
    o1, o2 = rng.normal(size=(50, 3)) * 3, rng.normal(size=(50, 3)) * 3
    target = rng.normal(size=(50, 3)) * 0.1
    d1 = target - o1 + rng.normal(size=(50, 3)) * 0.01
    d2 = target - o2 + rng.normal(size=(50, 3)) * 0.01
    d2[:5] = -d2[:5]  # pointing away: the closest point is behind camera 2
    d2[5:8] = d1[5:8]  # parallel rays
    # the formula triangulation used before it shared core.segments
    w0 = o1 - o2
    a, b, c = np.sum(d1 * d1, -1), np.sum(d1 * d2, -1), np.sum(d2 * d2, -1)
    d, e = np.sum(d1 * w0, -1), np.sum(d2 * w0, -1)
    den = a * c - b * b
    ok = den > 1e-9 * a * c
    den = np.where(ok, den, 1.0)
    s, t = (b * e - c * d) / den, (a * e - b * d) / den
    old = np.where((ok & (s > 0) & (t > 0))[..., None], 0.5 * ((o1 + s[..., None] * d1) + (o2 + t[..., None] * d2)),
                   np.nan)
    new = midpoints(o1, d1, o2, d2)
    np.testing.assert_allclose(new, old, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert np.isnan(new[:8]).all() and np.isfinite(new[8:]).all()
    np.testing.assert_allclose(new[8:], target[8:], atol=0.2)
