"""When does multiview bootstrapping work? The analytic results of Simon et al. (CVPR 2017), Section 5.

Notation (the paper's): V views, n minimum inliers, σ the inlier threshold in pixels, w the side of the w×w image
(the detector's hand crop, 368 px in the paper), P keypoints per frame, PCK the detector's probability of correct
keypoint at threshold σ.

Preliminaries
    q2        ≈ 2σw / w² = 2σ / w            two uniform points in two views triangulate within σ
    s         = πσ² / w²                     a third view's uniform point supports that triangulation
    p_{n−2}   = Pr(X ≥ n−2),  X ~ B(V−2, s)  at least n−2 of the remaining V−2 views support it
    q_n       = q2 · p_{n−2}                 a given view pair yields a spurious triangulation with ≥ n inliers
Result 1  FT_n = Pr(Y ≥ 1),  Y ~ B(C(V, 2), q_n)
Result 2  TP_p = Pr(Z ≥ n),  Z ~ B(V, PCK);   FP_p = (1 − TP_p) · FT_n
Result 3  TP = TP_p^P;   FP = Σ_{k=1..P} C(P,k) TP_p^{P−k} FP_p^k = (TP_p + FP_p)^P − TP_p^P;   FDR = FP / (TP + FP)

Every tail is an exact binomial sum (no normal approximation) evaluated in log space, so results stay accurate for
V up to several hundred and probabilities far below 1e-300. Functions broadcast over arrays of parameters.
`log_*` functions return natural logarithms; the plain ones return `exp` of them.

Exact binomial tails live in core.theory.binomial, the inverse questions (`min_views`, `min_pck`) in
core.theory.inverse. The Monte Carlo check (core.theory.montecarlo.monte_carlo_false_triangulation) throws uniform
random detections into every view of a real rig (`dome_rig`) and counts how often the project's triangulator
accepts a point with ≥ n inliers: the empirical counterpart of Result 1. docs/theory.md reports how close the two
are.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.theory.binomial import as_int_array, as_prob_array, log1mexp, log_binom_cdf_below, log_binom_sf


def check_geometry(sigma, width) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(sigma, dtype=np.float64)
    w = np.asarray(width, dtype=np.float64)
    if not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"sigma must be a positive number of pixels, got {sigma!r}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"width must be a positive number of pixels, got {width!r}")
    if np.any(2 * s > w):
        raise ValueError(f"sigma must be at most width / 2 (q2 = 2σ/w is a probability), got sigma={sigma!r}, "
                         f"width={width!r}")
    return s, w


def check_views_inliers(views, inliers) -> tuple[np.ndarray, np.ndarray]:
    V = as_int_array(views, "views", 2)
    n = as_int_array(inliers, "inliers", 2)
    if np.any(n > V):
        raise ValueError(f"inliers must not exceed views (n ≤ V), got inliers={inliers!r}, views={views!r}")
    return V, n



# -- preliminaries and Result 1 ---------------------------------------------------------------------------------------
def pair_probability(sigma, width) -> np.ndarray:
    """q2 ≈ 2σw / w²: two uniform points in a pair of (rectified) w×w views triangulate within σ."""
    s, w = check_geometry(sigma, width)
    return 2.0 * s * w / (w * w)


def support_probability(sigma, width) -> np.ndarray:
    """πσ² / w²: a uniform point in a further view lies within σ of a spurious triangulation's projection."""
    s, w = check_geometry(sigma, width)
    return np.pi * s * s / (w * w)


def log_support_tail(views, inliers, sigma, width) -> np.ndarray:
    """log p_{n−2} = log Pr(X ≥ n − 2), X ~ B(V − 2, πσ²/w²)."""
    V, n = check_views_inliers(views, inliers)
    return log_binom_sf(n - 2, V - 2, support_probability(sigma, width))


def log_q_n(views, inliers, sigma, width) -> np.ndarray:
    """log q_n = log(q2 · p_{n−2}): one given view pair yields a spurious triangulation with ≥ n inliers."""
    return np.log(pair_probability(sigma, width)) + log_support_tail(views, inliers, sigma, width)


def log_false_triangulation(views, inliers, sigma, width) -> np.ndarray:
    """Result 1: log FT_n = log Pr(Y ≥ 1), Y ~ B(C(V, 2), q_n)."""
    V, _ = check_views_inliers(views, inliers)
    q = np.exp(log_q_n(views, inliers, sigma, width))
    return log_binom_sf(1, V * (V - 1) // 2, q)


def false_triangulation(views, inliers, sigma, width) -> np.ndarray:
    """Result 1: FT_n, the probability of a spurious triangulation with ≥ n inliers among uniform random points."""
    return np.exp(log_false_triangulation(views, inliers, sigma, width))


# -- Results 2 and 3 --------------------------------------------------------------------------------------------------
def log_point_rates(views, inliers, pck, sigma, width) -> tuple[np.ndarray, np.ndarray]:
    """Result 2: (log TP_p, log FP_p) with TP_p = Pr(Z ≥ n), Z ~ B(V, PCK), FP_p = (1 − TP_p) · FT_n."""
    V, n = check_views_inliers(views, inliers)
    p = as_prob_array(pck, "pck")
    log_tp = log_binom_sf(n, V, p)
    log_fp = log_binom_cdf_below(n, V, p) + log_false_triangulation(V, n, sigma, width)
    return log_tp, log_fp


def log_frame_rates(log_tp_point, log_fp_point, keypoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Result 3 from the per-point rates: (log TP, log FP, log FDR) for frames of P keypoints.

    FP = Σ_{k=1..P} C(P,k) TP_p^{P−k} FP_p^k = (TP_p + FP_p)^P − TP_p^P, evaluated as
    (TP_p + FP_p)^P · (1 − (TP_p / (TP_p + FP_p))^P) so FP_p ≪ TP_p loses nothing to cancellation.
    """
    P = as_int_array(keypoints, "keypoints", 1)
    a = np.asarray(log_tp_point, dtype=np.float64)
    b = np.asarray(log_fp_point, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_acc = np.logaddexp(a, b)  # log(TP_p + FP_p)
        d = np.where(np.isneginf(b), 0.0, np.where(np.isneginf(a), -np.inf, -np.logaddexp(0.0, b - a)))
        log_tp = P * a
        log_fp = np.where(np.isneginf(b), -np.inf, P * log_acc + log1mexp(P * d))
        log_fdr = np.where(np.isneginf(log_fp), -np.inf, log_fp - np.logaddexp(log_tp, log_fp))
    return log_tp, log_fp, log_fdr


@dataclass
class Prediction:
    """All of Section 5's quantities for one (or an array of) setting(s); plain probabilities and their logs."""

    ft: np.ndarray
    tp_point: np.ndarray
    fp_point: np.ndarray
    tp_frame: np.ndarray
    fp_frame: np.ndarray
    fdr: np.ndarray
    log_ft: np.ndarray
    log_tp_point: np.ndarray
    log_fp_point: np.ndarray
    log_tp_frame: np.ndarray
    log_fp_frame: np.ndarray
    log_fdr: np.ndarray

    KEYS = ("ft", "tp_point", "fp_point", "tp_frame", "fp_frame", "fdr")

    def as_dict(self) -> dict[str, float]:
        """The six probabilities as floats (scalar settings only)."""
        return {k: float(getattr(self, k)) for k in self.KEYS}


def predict(views, inliers, pck, sigma=4.0, width=368.0, keypoints=21) -> Prediction:
    """Results 1–3 for V views, n inliers, detector PCK, threshold σ, image side w and P keypoints (broadcast)."""
    log_ft = log_false_triangulation(views, inliers, sigma, width)
    log_tp_p, log_fp_p = log_point_rates(views, inliers, pck, sigma, width)
    log_tp, log_fp, log_fdr = log_frame_rates(log_tp_p, log_fp_p, keypoints)
    log_ft, log_tp_p, log_fp_p, log_tp, log_fp, log_fdr = np.broadcast_arrays(
        log_ft, log_tp_p, log_fp_p, log_tp, log_fp, log_fdr)  # one common shape for every field
    e = np.exp
    return Prediction(ft=e(log_ft), tp_point=e(log_tp_p), fp_point=e(log_fp_p), tp_frame=e(log_tp),
                      fp_frame=e(log_fp), fdr=e(log_fdr), log_ft=log_ft, log_tp_point=log_tp_p,
                      log_fp_point=log_fp_p, log_tp_frame=log_tp, log_fp_frame=log_fp, log_fdr=log_fdr)

