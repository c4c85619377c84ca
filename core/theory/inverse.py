"""Inverse questions on Section 5 (Simon et al., CVPR 2017): the fewest views, or the weakest detector, that
reaches a target frame-level TP and FDR."""

from __future__ import annotations

import math

import numpy as np

from core.theory.binomial import as_int_array, as_prob_array
from core.theory.results import check_views_inliers, predict


def _check_targets(tp, fdr) -> None:
    if tp is None and fdr is None:
        raise ValueError("give a target TP and/or a target FDR")
    if tp is not None and not (0.0 <= tp <= 1.0):
        raise ValueError(f"target tp must be in [0, 1], got {tp!r}")
    if fdr is not None and not (0.0 <= fdr <= 1.0):
        raise ValueError(f"target fdr must be in [0, 1], got {fdr!r}")


def _meets(pred_log_tp, pred_log_fdr, tp, fdr) -> np.ndarray:
    ok = np.ones(np.shape(pred_log_tp), dtype=bool)
    if tp is not None:
        ok &= pred_log_tp >= (math.log(tp) if tp > 0 else -np.inf)
    if fdr is not None:
        ok &= pred_log_fdr <= (math.log(fdr) if fdr > 0 else -np.inf)
    return ok


def min_views(pck: float, inliers: int = 3, sigma: float = 4.0, width: float = 368.0, keypoints: int = 21, *,
              tp: float | None = None, fdr: float | None = None, max_views: int = 500) -> int | None:
    """Smallest V (n ≤ V ≤ max_views) whose frame-level TP ≥ tp and FDR ≤ fdr; None if no V up to max_views does.

    FDR is not monotone in V (more views mean more spurious pairs as well as more correct detections), so every V
    is evaluated and the first that meets the targets is returned: every smaller V fails them.
    """
    _check_targets(tp, fdr)
    as_prob_array(pck, "pck")
    n = int(as_int_array(inliers, "inliers", 2))
    max_views = int(as_int_array(max_views, "max_views", 2))
    if max_views < n:
        return None
    V = np.arange(max(n, 2), max_views + 1)
    pred = predict(V, n, pck, sigma, width, keypoints)
    ok = _meets(pred.log_tp_frame, pred.log_fdr, tp, fdr)
    return int(V[np.argmax(ok)]) if np.any(ok) else None


def min_pck(views: int, inliers: int = 3, sigma: float = 4.0, width: float = 368.0, keypoints: int = 21, *,
            tp: float | None = None, fdr: float | None = None, tol: float = 1e-9) -> float:
    """Smallest detector PCK whose frame-level TP ≥ tp and FDR ≤ fdr, to within `tol` (returned value meets them).

    Both TP and (1 − FDR) increase with PCK (TP_p = Pr(B(V, PCK) ≥ n) rises, FP_p / TP_p falls), and PCK = 1 gives
    TP = 1, FDR = 0, so the feasible set is an interval [PCK*, 1]; bisection finds PCK*.
    """
    _check_targets(tp, fdr)
    V, n = check_views_inliers(views, inliers)
    V, n = int(V), int(n)

    def ok(p: float) -> bool:
        pred = predict(V, n, p, sigma, width, keypoints)
        return bool(_meets(pred.log_tp_frame, pred.log_fdr, tp, fdr))

    if not ok(1.0):  # only if tp = 1 is asked for with rounding, or fdr = 0 with FT > 0 at PCK < 1
        raise ValueError("no PCK in [0, 1] reaches the targets")
    if ok(0.0):
        return 0.0
    lo, hi = 0.0, 1.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi

