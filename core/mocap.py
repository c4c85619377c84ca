"""3D hand motion capture post-processing: temporal smoothing and bone-length consistency (pure numpy).

Input tracks are `(F, P, 3)` (or `(F, H, P, 3)` for several hands: the last two axes are joints × xyz and every
leading axis after F is treated independently), NaN where a joint was not triangulated.

- `smooth_tracks`: a robust, NaN-aware, gap-aware local quadratic regression with Gaussian weights (a weighted
  Savitzky–Golay filter over the valid frames only). A local quadratic has no lag on constant-velocity or
  constant-acceleration motion (unlike a plain Gaussian blur, which flattens peaks). Two or three
  biweight reweighting passes (as in LOWESS) make single-frame RANSAC failures (jumps of many cm) not pull
  their neighbours. Runs of valid frames separated by more than `max_gap` missing frames are smoothed
  separately (nothing is bridged across a long gap); missing frames stay NaN unless `fill_gaps`.
- `enforce_bone_lengths`: per-bone median length over the sequence, then per frame the closest pose (least
  squares over joint displacements) with exactly those bone lengths: Gauss–Newton projection onto the
  constraint manifold, all frames at once (`(F, 20, 20)` solves).

Everything is vectorised over frames; loops run over kernel offsets or iterations only.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from core.skeleton import BONES, NUM_KEYPOINTS

_B = np.array(BONES, dtype=np.int64)  # (20, 2) parent, child


@dataclass
class SmoothResult:
    points: np.ndarray  # (F, ..., 3) smoothed, NaN where the input was missing (and not filled)
    outlier: np.ndarray  # (F, ...) bool: input joints given ~zero robust weight (replaced by the fit)
    segment: np.ndarray  # (F, ...) int: run id per joint (-1 where missing)


def _segments(valid: np.ndarray, numbers: np.ndarray, max_gap: int) -> np.ndarray:
    """(F, N) run ids: a new run starts where a joint reappears after more than `max_gap` missing frames."""
    F = valid.shape[0]
    idx = np.where(valid, np.arange(F)[:, None], -1)
    last = np.maximum.accumulate(idx, axis=0)  # last valid index at or before f
    prev = np.vstack([np.full((1, valid.shape[1]), -1), last[:-1]])  # last valid strictly before f
    gap = np.where(prev >= 0, numbers[:, None] - numbers[np.maximum(prev, 0)], np.inf)
    step = float(np.median(np.diff(numbers))) if F > 1 else 1.0
    new = valid & (gap > (max_gap + 1) * max(step, 1e-9))
    seg = np.cumsum(new, axis=0)
    seg = np.where(valid, seg, -1)
    # missing frames inside a short gap belong to the run around them (for fill_gaps)
    nxt = np.where(valid, np.arange(F)[:, None], F)
    nxt = np.flipud(np.minimum.accumulate(np.flipud(nxt), axis=0))
    seg_prev = np.take_along_axis(np.where(valid, seg, -1), np.maximum(last, 0), axis=0)
    seg_next = np.take_along_axis(np.where(valid, seg, -1), np.minimum(nxt, F - 1), axis=0)
    inside = ~valid & (last >= 0) & (nxt < F) & (seg_prev == seg_next)
    return np.where(inside, seg_prev, seg)


def smooth_tracks(points: np.ndarray, sigma: float = 2.0, *, frame_numbers: np.ndarray | None = None,
                  max_gap: int = 5, degree: int = 2, robust_iterations: int = 2, fill_gaps: bool = False,
                  outlier_scale: float = 6.0) -> SmoothResult:
    """Smooth joint tracks `(F, ..., 3)` over frames with a robust local polynomial (see the module docstring).

    sigma: Gaussian kernel width in frame numbers (window ±3σ), so subsampled captures (frame step k) are smoothed
    over the same time span (σ < k leaves them nearly as they are); 0 returns the input.
    degree 0, 1 or 2 (2: no lag on accelerating motion). frame_numbers (F,) gives real frame spacing (default
    0..F-1); max_gap: missing frames a run may span. outlier_scale: biweight cut-off in median absolute
    residuals (per joint over the sequence)."""
    X = np.asarray(points, dtype=np.float64)
    if X.shape[-1] != 3 or X.ndim < 2:
        raise ValueError(f"points must be (F, ..., 3), got {X.shape}")
    shape = X.shape
    F = shape[0]
    Xf = X.reshape(F, -1, 3)
    N = Xf.shape[1]
    valid = np.all(np.isfinite(Xf), axis=-1)
    numbers = np.arange(F, dtype=np.float64) if frame_numbers is None else np.asarray(frame_numbers, np.float64)
    if numbers.shape != (F,):
        raise ValueError(f"frame_numbers must be ({F},), got {numbers.shape}")
    seg = _segments(valid, numbers, max_gap) if F else np.zeros((0, N), np.int64)
    if sigma <= 0 or F < 2:
        return SmoothResult(X.copy(), np.zeros(shape[:-1], bool), seg.reshape(shape[:-1]))
    if degree not in (0, 1, 2):
        raise ValueError("degree must be 0, 1 or 2")
    step = max(float(np.median(np.diff(numbers))), 1e-9)
    h = max(1, int(np.ceil(3 * sigma / step)))  # window in samples; sigma is in frame numbers
    X0 = np.where(valid[..., None], Xf, 0.0)
    rw = valid.astype(np.float64)  # robust weights
    fit = X0.copy()
    for it in range(robust_iterations + 1):
        D = degree + 1
        S = np.zeros((F, N, D, D))  # Σ w t^(i+j)
        T = np.zeros((F, N, D, 3))  # Σ w t^i x
        for k in range(-h, h + 1):
            lo, hi = max(0, -k), min(F, F - k)  # target f in [lo, hi), source f + k
            if lo >= hi:
                continue
            src = slice(lo + k, hi + k)
            t = numbers[src] - numbers[lo:hi]  # (n,) in frame numbers
            g = np.exp(-0.5 * (t / sigma) ** 2)
            w = g[:, None] * rw[src] * (seg[src] == seg[lo:hi])  # (n, N)
            tp = np.stack([t ** i for i in range(2 * D - 1)], axis=-1)  # (n, 2D-1)
            for i in range(D):
                for j in range(D):
                    S[lo:hi, :, i, j] += w * tp[:, None, i + j]
                T[lo:hi, :, i] += (w * tp[:, None, i])[..., None] * X0[src]
        # a local fit needs support on both sides for degree 2; fall back to lower degrees when ill-conditioned
        est = np.full((F, N, 3), np.nan)
        for d in range(D, 0, -1):
            Sd, Td = S[..., :d, :d], T[..., :d, :]
            det_ok = np.abs(np.linalg.det(Sd)) > 1e-9 * np.maximum(S[..., 0, 0], 1e-300) ** d
            need = np.isnan(est[..., 0]) & det_ok & (S[..., 0, 0] > 1e-12)
            if need.any():
                coef = np.linalg.solve(Sd[need], Td[need])  # (n, d, 3)
                est[need] = coef[:, 0, :]
        fit = np.where(np.isnan(est) & valid[..., None], Xf, est)  # no support at all: keep the input
        if it == robust_iterations:
            break
        r = np.linalg.norm(np.where(valid[..., None], Xf - fit, 0.0), axis=-1)  # (F, N)
        r = np.where(valid & np.isfinite(r), r, np.nan)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # joints never seen: all-NaN columns
            mad = np.nanmedian(r, axis=0)  # (N,) per joint over the sequence
        scale = outlier_scale * np.maximum(np.nan_to_num(mad, nan=0.0), 1e-9)
        u = np.nan_to_num(r / scale, nan=2.0)
        rw = np.where(valid & (u < 1), (1 - u ** 2) ** 2, 0.0)
    outlier = valid & (rw < 1e-3)
    keep = valid | (fill_gaps & (seg >= 0))
    out = np.where(keep[..., None], fit, np.nan)
    return SmoothResult(out.reshape(shape), outlier.reshape(shape[:-1]), seg.reshape(shape[:-1]))


def median_bone_lengths(points: np.ndarray) -> np.ndarray:
    """Per-bone median length `(..., 20)` over frames (axis 0) of `(F, ..., 21, 3)`; NaN for a bone never seen."""
    X = np.asarray(points, dtype=np.float64)
    L = np.linalg.norm(X[..., _B[:, 1], :] - X[..., _B[:, 0], :], axis=-1)  # (F, ..., 20)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(L, axis=0)


def enforce_bone_lengths(points: np.ndarray, lengths: np.ndarray | None = None, *, iterations: int = 12,
                         tol: float = 1e-9) -> np.ndarray:
    """The closest pose to each frame's joints `(F, ..., 21, 3)` whose bones have `lengths` `(..., 20)`.

    Minimises Σ_j |X_j − Y_j|² subject to |X_child − X_parent| = L_b for every bone whose two joints are present
    (Gauss–Newton on the constrained least squares: X ← Y − Jᵀ(JJᵀ)⁻¹[c(X) + J(Y − X)], J the constraint
    Jacobian at X). Default lengths: the per-bone medians over the sequence. Missing joints stay NaN."""
    Y = np.asarray(points, dtype=np.float64)
    if Y.shape[-2:] != (NUM_KEYPOINTS, 3):
        raise ValueError(f"points must be (F, ..., 21, 3), got {Y.shape}")
    shape = Y.shape
    L = median_bone_lengths(Y) if lengths is None else np.asarray(lengths, dtype=np.float64)
    L = np.broadcast_to(L, shape[1:-2] + (len(_B),))
    Yf = Y.reshape(-1, NUM_KEYPOINTS, 3)
    Lf = np.broadcast_to(L[None], shape[:-2] + (len(_B),)).reshape(-1, len(_B))
    valid = np.all(np.isfinite(Yf), axis=-1)  # (M, 21)
    active = valid[:, _B[:, 0]] & valid[:, _B[:, 1]] & np.isfinite(Lf) & (Lf > 0)  # (M, 20)
    Y0 = np.where(valid[..., None], Yf, 0.0)
    X = Y0.copy()
    nb = len(_B)
    eye = np.eye(nb)
    sign = np.zeros((nb, NUM_KEYPOINTS))  # J's pattern: +1 at the child, −1 at the parent of each bone
    sign[np.arange(nb), _B[:, 1]] = 1.0
    sign[np.arange(nb), _B[:, 0]] = -1.0
    share = sign @ sign.T  # (20, 20): 2 on the diagonal, ±1 for bones sharing a joint
    Lz = np.nan_to_num(Lf)

    def step(X: np.ndarray, closest: bool) -> np.ndarray:
        d = X[:, _B[:, 1]] - X[:, _B[:, 0]]  # (M, 20, 3)
        n = np.linalg.norm(d, axis=-1)
        u = d / np.maximum(n, 1e-12)[..., None]
        c = np.where(active, n - Lz, 0.0)  # (M, 20)
        JJ = share[None] * np.einsum("mad,mbd->mab", u, u)  # (JJᵀ)_ab = Σ_j sign[a,j] sign[b,j] (u_a · u_b)
        JJ = np.where(active[:, :, None] & active[:, None, :], JJ, 0.0) + eye * (~active)[:, :, None]
        base = Y0 if closest else X
        if closest:  # Gauss–Newton for the closest point: rhs = c(X) + J(Y − X)
            delta = Y0 - X
            rhs = c + np.einsum("mbd,mbd->mb", u, delta[:, _B[:, 1]] - delta[:, _B[:, 0]])
        else:  # Newton projection onto the constraints (minimal-norm correction of X)
            rhs = c
        lam = np.linalg.solve(JJ, np.where(active, rhs, 0.0)[..., None])[..., 0]  # (M, 20)
        return base - np.einsum("bj,mb,mbd->mjd", sign, lam, u)  # Y (or X) − Jᵀλ

    for _ in range(iterations):
        X_new = step(X, True)
        moved = np.max(np.abs(X_new - X)) if X.size else 0.0
        X = X_new
        if moved < tol:
            break
    for _ in range(4):  # the closest-point iteration converges linearly; finish exactly on the constraints
        X = step(X, False)
    X = np.where(valid[..., None], X, np.nan)
    return X.reshape(shape)


def jitter(points: np.ndarray) -> float:
    """Mean norm of the second difference over frames (acceleration per frame², world units); NaN-aware."""
    X = np.asarray(points, dtype=np.float64)
    a = X[2:] - 2 * X[1:-1] + X[:-2]
    n = np.linalg.norm(a, axis=-1)
    return float(np.nanmean(n)) if np.isfinite(n).any() else float("nan")


def postprocess(points: np.ndarray, *, sigma: float = 0.0, bones: bool = False,
                frame_numbers: np.ndarray | None = None, max_gap: int = 5, fill_gaps: bool = False
                ) -> tuple[np.ndarray, dict]:
    """Smoothing (sigma > 0) then bone-length consistency (bones) of tracks `(F, ..., 21, 3)`.

    Returns the processed points and a small report (outliers removed, bone lengths, jitter before/after)."""
    X = np.asarray(points, dtype=np.float64)
    report: dict = {"jitter_before": jitter(X)}
    if sigma > 0:
        res = smooth_tracks(X, sigma, frame_numbers=frame_numbers, max_gap=max_gap, fill_gaps=fill_gaps)
        X = res.points
        report["outliers"] = int(res.outlier.sum())
    if bones:
        L = median_bone_lengths(X)
        X = enforce_bone_lengths(X, L)
        report["bone_lengths"] = np.round(L, 4).tolist()
    report["jitter_after"] = jitter(X)
    return X, report
