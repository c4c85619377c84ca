"""Ray / primitive intersections for the CPU ray caster: round cones, ellipsoids and boxes, in the camera
frame with rays from the origin and unit directions."""

from __future__ import annotations

import numpy as np


def box_pixels(rel: np.ndarray, rw: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(primitive index, flat region pixel) for every pixel of every primitive's box (N, 4) x0 y0 x1 y1, and
    the pixel count per primitive (the pairs come sorted by primitive, so gathers can be np.repeat)."""
    w = np.maximum(rel[:, 2] - rel[:, 0], 0)
    h = np.maximum(rel[:, 3] - rel[:, 1], 0)
    n = w * h
    total = int(n.sum())
    prim = np.repeat(np.arange(len(rel)), n)
    if total == 0:
        return prim, prim, n
    start = np.cumsum(n) - n
    local = np.arange(total) - np.repeat(start, n)
    wr = np.repeat(w, n)
    ly, lx = np.divmod(local, wr)
    pix = (rel[prim, 1] + ly) * rw + rel[prim, 0] + lx
    return prim, pix, n


def cones_t(PA, PB, RA, RB, counts, dx, dy, dz):
    """Ray hits with round cones (two spheres joined by their tangent cone), after I. Quilez, for pairs of
    (cone index, ray). Returns t (inf = miss) and what the normal needs."""
    ba = PB - PA
    oa = -PA
    rr = RA - RB
    m0 = np.sum(ba * ba, 1)
    m1 = np.sum(ba * oa, 1)
    m5 = np.sum(oa * oa, 1)
    m7 = np.sum(PB * PB, 1)
    d2 = m0 - rr * rr
    k0s = d2 * m5 - m1 * m1 + m1 * rr * RA * 2.0 - m0 * RA * RA
    f32 = np.float32
    # One gather of all per-cone constants: rows (P, 13) -> columns.
    table = np.stack([ba[:, 0], ba[:, 1], ba[:, 2], PA[:, 0], PA[:, 1], PA[:, 2], d2, m1, rr, RA, RB, k0s,
                      m5 - RA * RA, m7 - RB * RB], 0).astype(f32)
    bax, bay, baz, pax, pay, paz, d2p, m1p, rrp, rap, rbp, k0p, c1, c2 = np.repeat(table, counts, axis=1)
    m2 = bax * dx + bay * dy + baz * dz
    m3 = -(pax * dx + pay * dy + paz * dz)
    k2 = d2p - m2 * m2
    k1 = d2p * m3 - m1p * m2 + m2 * rrp * rap
    h = k1 * k1 - k0p * k2
    with np.errstate(invalid="ignore", divide="ignore"):
        tb = (-np.sqrt(h) - k1) / k2
        y = m1p - rap * rrp + tb * m2
        body = (h >= 0) & (y > 0) & (y < d2p) & (tb > 0)
        m6 = m3 - m2
        h1 = m3 * m3 - c1
        h2 = m6 * m6 - c2
        t1 = -m3 - np.sqrt(h1)
        t2 = -m6 - np.sqrt(h2)
    inf = f32(np.inf)
    t1 = np.where((h1 > 0) & (t1 > 0), t1, inf)
    t2 = np.where((h2 > 0) & (t2 > 0), t2, inf)
    use2 = t2 < t1
    t = np.where(body, tb, np.where(use2, t2, t1))
    return t, {"body": body, "use2": use2, "y": y}


def cones_normal(PA, PB, RA, RB, prim, t, dx, dy, dz, aux):
    pa, pb = PA[prim].astype(np.float32), PB[prim].astype(np.float32)
    ba = pb - pa
    d2 = (np.sum((PB - PA) ** 2, 1) - (RA - RB) ** 2).astype(np.float32)[prim]
    px, py, pz = t * dx, t * dy, t * dz
    body, use2, y = aux["body"], aux["use2"], aux["y"]
    cx = np.where(use2, pb[:, 0], pa[:, 0])
    cy = np.where(use2, pb[:, 1], pa[:, 1])
    cz = np.where(use2, pb[:, 2], pa[:, 2])
    yy = np.where(body, y, 0.0)
    nx = np.where(body, d2 * (px - pa[:, 0]) - ba[:, 0] * yy, px - cx)
    ny = np.where(body, d2 * (py - pa[:, 1]) - ba[:, 1] * yy, py - cy)
    nz = np.where(body, d2 * (pz - pa[:, 2]) - ba[:, 2] * yy, pz - cz)
    return nx, ny, nz


def ellipsoids_t(EC, Minv, counts, dx, dy, dz):
    o = -np.einsum("nij,nj->ni", Minv, EC)
    table = np.concatenate([Minv.reshape(-1, 9), o, (np.sum(o * o, 1) - 1.0)[:, None]], 1).T.astype(np.float32)
    m00, m01, m02, m10, m11, m12, m20, m21, m22, o0, o1, o2, cc = np.repeat(table, counts, axis=1)
    ddx = m00 * dx + m01 * dy + m02 * dz
    ddy = m10 * dx + m11 * dy + m12 * dz
    ddz = m20 * dx + m21 * dy + m22 * dz
    a = ddx * ddx + ddy * ddy + ddz * ddz
    b = o0 * ddx + o1 * ddy + o2 * ddz
    h = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(h)) / a
    t = np.where((h >= 0) & (t > 0), t, np.float32(np.inf))
    return t, Minv


def ellipsoids_normal(EC, Minv, prim, t, dx, dy, dz):
    M = Minv[prim].astype(np.float32)
    q = np.stack([t * dx, t * dy, t * dz], -1) - EC[prim].astype(np.float32)
    loc = np.einsum("pij,pj->pi", M, q)
    n = np.einsum("pji,pj->pi", M, loc)                       # Minv^T (Minv (p - c))
    return n[:, 0], n[:, 1], n[:, 2]


def box_hits(c, Rc, half, dx, dy, dz):
    o = -(Rc.T @ c)
    ds = [Rc[0, k] * dx + Rc[1, k] * dy + Rc[2, k] * dz for k in range(3)]
    tn = np.full(dx.shape, -np.inf)
    tf = np.full(dx.shape, np.inf)
    axis = np.zeros(dx.shape, np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            inv = 1.0 / ds[k]
            ta, tb = (-half[k] - o[k]) * inv, (half[k] - o[k]) * inv
            lo, hi = np.minimum(ta, tb), np.maximum(ta, tb)
            axis = np.where(lo > tn, k, axis)
            tn = np.maximum(tn, lo)
            tf = np.minimum(tf, hi)
    t = np.where((tn < tf) & (tn > 0), tn, np.inf).astype(np.float32)
    n = np.zeros(dx.shape + (3,))
    for k in range(3):
        s = -np.sign(ds[k]) * (axis == k)
        n += s[..., None] * Rc[:, k]
    n = n.astype(np.float32)
    return t, (n[:, 0], n[:, 1], n[:, 2])
