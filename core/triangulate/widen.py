"""The widened final refit: where σ cuts true inliers (measured by the spread of the inliers' residuals over the
batch), joints are refitted on the views within a wider gate; their inliers stay the views within σ."""

from __future__ import annotations

import numpy as np

from core.triangulate.gates import finger_gate, joint_residuals
from core.triangulate.rows import GroupRows, LayoutFit, SolveSettings
from core.triangulate.solve import fit_and_regate

_SPREAD_GATE = 3.0  # widened refit gate in residual spreads (Rayleigh scale): ~1 % of true inliers lie beyond
_MAX_WIDENING = 2.0  # the widened gate never exceeds this many σ
_MIN_SPREAD_SAMPLES = 50  # fewer inlier residuals than this: too few to measure the spread, no widening


def _residual_spread(r: np.ndarray, gate: float) -> float:
    """Rayleigh scale of residuals r seen only below `gate` (the inliers of a σ gate): the scale whose distribution
    truncated at the gate has the observed median. inf when the median is too close to the gate for any (the gate
    cuts the bulk of them); NaN with fewer than `_MIN_SPREAD_SAMPLES` residuals."""
    r = r[np.isfinite(r) & (r < gate)]
    if r.size < _MIN_SPREAD_SAMPLES:
        return float("nan")
    m = float(np.median(r))
    if m >= gate / np.sqrt(2.0) * (1 - 1e-9):
        return float("inf")
    lo, hi = 1e-6 * gate, 1e3 * gate  # truncated median / gate falls from 1/√2 (scale ∞) to 0 (scale 0)
    for _ in range(80):
        s = np.sqrt(lo * hi)
        median_at_s = s * np.sqrt(-2.0 * np.log(0.5 * (1.0 + np.exp(-gate * gate / (2.0 * s * s)))))
        lo, hi = (s, hi) if median_at_s < m else (lo, s)
    return float(np.sqrt(lo * hi))


def widened_gate(fits: list[LayoutFit], sigma: float) -> float:
    """The final refit's gate: σ, or more where σ cuts true inliers — `_SPREAD_GATE` residual spreads of the σ
    inliers over the whole batch (every layout's `fits`), at most `_MAX_WIDENING` σ."""
    r = np.concatenate([joint_residuals(f.reproj, f.rows.obs, f.inliers)[f.inliers] for f in fits])
    spread = _residual_spread(r, sigma)
    if not np.isfinite(spread) and not np.isinf(spread):
        return sigma
    return float(min(max(sigma, _SPREAD_GATE * spread), _MAX_WIDENING * sigma))


def widened_refit(rows: GroupRows, settings: SolveSettings, X: np.ndarray, inl: np.ndarray, uv: np.ndarray,
                  gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Refit the triangulated joints X (N, G, 3) of `rows` on the views within the widened `gate`; the inliers stay
    the views within σ of the refitted point. A joint left with fewer than `min_inliers` of those keeps its σ fit
    (its σ inliers `inl` (N, V, G) and reprojections `uv` (N, V, G, 2)).
    Returns points (N, G, 3), σ inliers (N, V, G), reprojections (N, V, G, 2) and the refit's views (N, V, G)."""
    obs, sigma, min_inliers = rows.obs, settings.sigma, settings.min_inliers
    valid = np.all(np.isfinite(X), axis=-1)  # (N, G)
    cand = rows.cand & valid[:, None, :]
    views = finger_gate(joint_residuals(uv, obs, cand), gate) | inl
    Xw, views, uvw = fit_and_regate(GroupRows(rows.u, obs, rows.dirs, cand, rows.view_conf), settings, X, views,
                                    gate, linear_start=False)
    inl_w = finger_gate(joint_residuals(uvw, obs, cand), sigma)
    keep = (inl_w.sum(axis=1) >= min_inliers) & np.all(np.isfinite(Xw), axis=-1)  # (N, G)
    k3, k4 = keep[..., None], keep[:, None, :]
    return (np.where(k3, Xw, X), np.where(k4, inl_w, inl), np.where(k4[..., None], uvw, uv),
            np.where(k4, views | inl_w, inl))
