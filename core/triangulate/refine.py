"""Refinement of triangulated points: Gauss–Newton on the summed squared reprojection error, distortion included."""

from __future__ import annotations

import numpy as np

from core.camera import Rig


def _reproject_full(rig: Rig, X: np.ndarray, jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Distorted pixels (N, V, G, 2) and, optionally, their Jacobians (N, V, G, 2, 3) for world points X (N, G, 3).

    Written out element-wise: stacks of tiny matrix products are slow in numpy.
    """
    R = rig.R[None, :, None]  # (1, V, 1, 3, 3)
    N, G, _ = X.shape
    V = len(rig)
    # One GEMM for all views: (N·G, 3) @ (3, V·3).
    Xc = (X.reshape(-1, 3) @ rig.R.transpose(2, 0, 1).reshape(3, V * 3)).reshape(N, G, V, 3).transpose(0, 2, 1, 3)
    Xc = Xc + rig.t[None, :, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = 1.0 / np.where(Xc[..., 2] > 1e-12, Xc[..., 2], np.nan)
    x, y = Xc[..., 0] * inv_z, Xc[..., 1] * inv_z
    K = rig.K[None, :, None]
    fx, skew, cx, fy, cy = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2], K[..., 1, 1], K[..., 1, 2]
    if rig.has_distortion:
        d = rig.dist[None, :, None, :]
        k1, k2, p1, p2, k3 = (d[..., i] for i in range(5))
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    else:
        xd, yd = x, y
    uv = np.stack([fx * xd + skew * yd + cx, fy * yd + cy], axis=-1)
    if not jacobian:
        return uv, None
    if rig.has_distortion:
        dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        j00 = radial + 2 * x * x * dr + 2 * p1 * y + 6 * p2 * x
        j01 = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        j10 = 2 * x * y * dr + 2 * p1 * x + 2 * p2 * y
        j11 = radial + 2 * y * y * dr + 6 * p1 * y + 2 * p2 * x
    else:
        j00 = j11 = np.ones_like(x)
        j01 = j10 = np.zeros_like(x)
    m00, m01 = fx * j00 + skew * j10, fx * j01 + skew * j11
    m10, m11 = fy * j10, fy * j11
    # d(x, y)/dX = [(R0 - x R2) / z, (R1 - y R2) / z]
    a = (R[..., 0, :] - x[..., None] * R[..., 2, :]) * inv_z[..., None]
    b = (R[..., 1, :] - y[..., None] * R[..., 2, :]) * inv_z[..., None]
    J = np.stack([m00[..., None] * a + m01[..., None] * b, m10[..., None] * a + m11[..., None] * b], axis=-2)
    return uv, J


def refine_points(rig: Rig, X: np.ndarray, obs: np.ndarray, mask: np.ndarray,
                  steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Newton on the summed squared reprojection error (distortion included) over masked views, per point.

    X (N, G, 3) starts from the linear solution, which is already close, so two steps converge to well below the
    detection noise. obs (N, V, G, 2) distorted pixels, mask (N, V, G). Points whose cost rose keep their start.
    Returns the refined points and their reprojections (N, V, G, 2).
    """
    X_start = X
    uv, J = _reproject_full(rig, X)
    m = mask & np.all(np.isfinite(uv), axis=-1)
    cost_start = np.sum(np.where(m[..., None], uv - obs, 0.0) ** 2, axis=(1, 3))
    uv_start = uv
    for it in range(steps):
        m = mask & np.all(np.isfinite(uv), axis=-1)
        r = np.where(m[..., None], uv - obs, 0.0)
        N, V, G = m.shape
        Jm = np.where(m[..., None, None], J, 0.0).transpose(0, 2, 1, 3, 4).reshape(N, G, V * 2, 3)
        JmT = Jm.swapaxes(-1, -2)
        JtJ = JmT @ Jm
        Jtr = (JmT @ r.transpose(0, 2, 1, 3).reshape(N, G, V * 2, 1))[..., 0]
        JtJ += 1e-9 * (np.trace(JtJ, axis1=-2, axis2=-1)[..., None, None] + 1e-12) * np.eye(3)
        X = X - np.nan_to_num(np.linalg.solve(JtJ, Jtr[..., None])[..., 0])
        uv, J = _reproject_full(rig, X, jacobian=it < steps - 1)
    m = mask & np.all(np.isfinite(uv), axis=-1)
    cost = np.sum(np.where(m[..., None], uv - obs, 0.0) ** 2, axis=(1, 3))
    worse = ~(cost <= cost_start) | np.any(m != (mask & np.all(np.isfinite(uv_start), axis=-1)), axis=1)
    if np.any(worse):  # rare: a degenerate inlier set; keep the linear solution
        X = np.where(worse[..., None], X_start, X)
        uv = np.where(worse[:, None, :, None], uv_start, uv)
    return X, uv
