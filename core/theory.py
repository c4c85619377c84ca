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

The Monte Carlo check (`monte_carlo_false_triangulation`) throws uniform random detections into every view of a
real rig (`dome_rig`) and counts how often the project's triangulator accepts a point with ≥ n inliers: the
empirical counterpart of Result 1. docs/theory.md reports how close the two are.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln, logsumexp, xlog1py, xlogy

from core.camera import Camera, Rig, intrinsics, look_at
from core.reprojection import reprojection_error

_MAX_GRID = 4_000_000  # bound on elements × terms in one exact binomial summation


# -- validation -------------------------------------------------------------------------------------------------------
def _as_int_array(x, name: str, minimum: int) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    a = a.astype(np.int64)
    if np.any(a < minimum):
        raise ValueError(f"{name} must be at least {minimum}, got {x!r}")
    return a


def _as_prob_array(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.any((a < 0) | (a > 1)):
        raise ValueError(f"{name} must be a probability in [0, 1], got {x!r}")
    return a


def _check_geometry(sigma, width) -> tuple[np.ndarray, np.ndarray]:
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


def _check_views_inliers(views, inliers) -> tuple[np.ndarray, np.ndarray]:
    V = _as_int_array(views, "views", 2)
    n = _as_int_array(inliers, "inliers", 2)
    if np.any(n > V):
        raise ValueError(f"inliers must not exceed views (n ≤ V), got inliers={inliers!r}, views={views!r}")
    return V, n


# -- exact binomial tails in log space --------------------------------------------------------------------------------
def log1mexp(x) -> np.ndarray:
    """log(1 − exp(x)) for x ≤ 0, accurate at both ends (Mächler 2012)."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(x > -math.log(2.0), np.log(-np.expm1(x)), np.log1p(-np.exp(x)))


def _log_pmf_grid(N: np.ndarray, p: np.ndarray, j: np.ndarray) -> np.ndarray:
    """log Pr(X = j) for X ~ B(N, p); N, p (m, 1), j (1, J) → (m, J); −inf where j > N."""
    valid = j <= N
    jj = np.where(valid, j, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = gammaln(N + 1.0) - gammaln(jj + 1.0) - gammaln(N - jj + 1.0) + xlogy(jj, p) + xlog1py(N - jj, -p)
    return np.where(valid, out, -np.inf)


def _log_tail_sum(k: np.ndarray, N: np.ndarray, p: np.ndarray, upper: bool) -> np.ndarray:
    """log Σ_{j≥k} pmf (upper) or log Σ_{j<k} pmf (lower), for 1-d arrays; chunked to bound memory.

    Callers sum the side away from the mean (upper only where k ≥ N·p, lower only where k ≤ N·p), so the terms
    fall off from the first one at least like a Gaussian of the binomial's standard deviation sd = √(N p (1−p)), and
    faster than geometrically once past it. Summation stops after 40 + 15·sd terms: what is dropped is below
    exp(−100) of the first term, far under double precision, so the result is exact to rounding.
    """
    out = np.empty(k.shape, dtype=np.float64)
    if k.size == 0:
        return out
    avail = (N - k + 1) if upper else k
    sd = np.sqrt(N * p * (1.0 - p))
    length = np.minimum(avail, np.ceil(40.0 + 15.0 * sd).astype(np.int64))
    chunk = max(1, _MAX_GRID // max(1, int(length.max())))
    for s in range(0, k.size, chunk):
        sl = slice(s, s + chunk)
        Nc, pc, kc, lc = N[sl, None], p[sl, None], k[sl, None], length[sl, None]
        m = np.arange(int(lc.max()))[None, :]
        j = (kc + m) if upper else (kc - 1 - m)
        keep = m < lc
        lp = _log_pmf_grid(Nc, pc, np.where(keep, j, 0))
        lp = np.where(keep, lp, -np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[sl] = logsumexp(lp, axis=1)
    return out


def _flat_tail_args(k, N, p) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]:
    """Validated, broadcast and flattened (k, N, p) of a binomial tail, and the broadcast shape."""
    k = np.asarray(k)
    if not np.all(k == np.round(k)):
        raise ValueError(f"k must be an integer, got {k!r}")
    N = _as_int_array(N, "N", 0)
    p = _as_prob_array(p, "p")
    k, N, p = np.broadcast_arrays(k.astype(np.int64), N, p)
    return k.ravel(), N.ravel(), p.ravel(), k.shape


def log_binom_sf(k, N, p) -> np.ndarray:
    """log Pr(X ≥ k) for X ~ B(N, p), exact, broadcast over k, N, p.

    Note the convention: this is Pr(X ≥ k) (the paper's), i.e. scipy.stats.binom.sf(k − 1, N, p).
    Relative accuracy holds for any magnitude: the tail is summed term by term in log space.
    """
    k, N, p, shape = _flat_tail_args(k, N, p)
    out = np.empty(k.shape, dtype=np.float64)
    trivial = k <= 0
    empty = k > N
    one = (k == 1) & ~empty
    out[trivial] = 0.0
    out[empty & ~trivial] = -np.inf
    # Pr(X ≥ 1) = 1 − (1 − p)^N, in closed form (also the only case needing N in the hundred-thousands: Result 1).
    with np.errstate(divide="ignore", invalid="ignore"):
        out[one] = log1mexp(xlog1py(N[one], -p[one]))
    rest = ~(trivial | empty | one)
    if np.any(rest):
        kr, Nr, pr = k[rest], N[rest], p[rest]
        # Sum the side with the smaller share: the upper tail directly where it is below ~1/2 (relative accuracy),
        # otherwise 1 − lower tail. Deciding by the mean N·p keeps each sum short and accurate.
        use_upper = kr >= Nr * pr
        res = np.empty(kr.shape)
        if np.any(use_upper):
            res[use_upper] = _log_tail_sum(kr[use_upper], Nr[use_upper], pr[use_upper], upper=True)
        low = ~use_upper
        if np.any(low):
            res[low] = log1mexp(np.minimum(_log_tail_sum(kr[low], Nr[low], pr[low], upper=False), 0.0))
        out[rest] = res
    return out.reshape(shape)


def log_binom_cdf_below(k, N, p) -> np.ndarray:
    """log Pr(X < k) = log(1 − Pr(X ≥ k)) for X ~ B(N, p), exact and accurate when tiny (e.g. 1 − TP_p)."""
    k, N, p, shape = _flat_tail_args(k, N, p)
    out = np.empty(k.shape, dtype=np.float64)
    none = k <= 0
    allk = (k > N) & ~none
    out[none] = -np.inf
    out[allk] = 0.0
    rest = ~(none | allk)
    if np.any(rest):
        kr, Nr, pr = k[rest], N[rest], p[rest]
        use_lower = kr <= Nr * pr  # the lower tail is the small side: sum it directly
        res = np.empty(kr.shape)
        if np.any(use_lower):
            res[use_lower] = _log_tail_sum(kr[use_lower], Nr[use_lower], pr[use_lower], upper=False)
        up = ~use_lower
        if np.any(up):
            res[up] = log1mexp(np.minimum(log_binom_sf(kr[up], Nr[up], pr[up]), 0.0))
        out[rest] = res
    return out.reshape(shape)


# -- preliminaries and Result 1 ---------------------------------------------------------------------------------------
def pair_probability(sigma, width) -> np.ndarray:
    """q2 ≈ 2σw / w²: two uniform points in a pair of (rectified) w×w views triangulate within σ."""
    s, w = _check_geometry(sigma, width)
    return 2.0 * s * w / (w * w)


def support_probability(sigma, width) -> np.ndarray:
    """πσ² / w²: a uniform point in a further view lies within σ of a spurious triangulation's projection."""
    s, w = _check_geometry(sigma, width)
    return np.pi * s * s / (w * w)


def log_support_tail(views, inliers, sigma, width) -> np.ndarray:
    """log p_{n−2} = log Pr(X ≥ n − 2), X ~ B(V − 2, πσ²/w²)."""
    V, n = _check_views_inliers(views, inliers)
    return log_binom_sf(n - 2, V - 2, support_probability(sigma, width))


def log_q_n(views, inliers, sigma, width) -> np.ndarray:
    """log q_n = log(q2 · p_{n−2}): one given view pair yields a spurious triangulation with ≥ n inliers."""
    return np.log(pair_probability(sigma, width)) + log_support_tail(views, inliers, sigma, width)


def log_false_triangulation(views, inliers, sigma, width) -> np.ndarray:
    """Result 1: log FT_n = log Pr(Y ≥ 1), Y ~ B(C(V, 2), q_n)."""
    V, _ = _check_views_inliers(views, inliers)
    q = np.exp(log_q_n(views, inliers, sigma, width))
    return log_binom_sf(1, V * (V - 1) // 2, q)


def false_triangulation(views, inliers, sigma, width) -> np.ndarray:
    """Result 1: FT_n, the probability of a spurious triangulation with ≥ n inliers among uniform random points."""
    return np.exp(log_false_triangulation(views, inliers, sigma, width))


# -- Results 2 and 3 --------------------------------------------------------------------------------------------------
def log_point_rates(views, inliers, pck, sigma, width) -> tuple[np.ndarray, np.ndarray]:
    """Result 2: (log TP_p, log FP_p) with TP_p = Pr(Z ≥ n), Z ~ B(V, PCK), FP_p = (1 − TP_p) · FT_n."""
    V, n = _check_views_inliers(views, inliers)
    p = _as_prob_array(pck, "pck")
    log_tp = log_binom_sf(n, V, p)
    log_fp = log_binom_cdf_below(n, V, p) + log_false_triangulation(V, n, sigma, width)
    return log_tp, log_fp


def log_frame_rates(log_tp_point, log_fp_point, keypoints) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Result 3 from the per-point rates: (log TP, log FP, log FDR) for frames of P keypoints.

    FP = Σ_{k=1..P} C(P,k) TP_p^{P−k} FP_p^k = (TP_p + FP_p)^P − TP_p^P, evaluated as
    (TP_p + FP_p)^P · (1 − (TP_p / (TP_p + FP_p))^P) so FP_p ≪ TP_p loses nothing to cancellation.
    """
    P = _as_int_array(keypoints, "keypoints", 1)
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


# -- inverse questions ------------------------------------------------------------------------------------------------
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
    _as_prob_array(pck, "pck")
    n = int(_as_int_array(inliers, "inliers", 2))
    max_views = int(_as_int_array(max_views, "max_views", 2))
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
    V, n = _check_views_inliers(views, inliers)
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


# -- Monte Carlo on a real rig ----------------------------------------------------------------------------------------
def dome_rig(views: int, width: int = 368, *, radius: float = 250.0, field: float = 40.0,
             elevation_deg: tuple[float, float] = (-20.0, 60.0), seed: int | None = 0) -> Rig:
    """V cameras on a dome of `radius` (cm) around the origin, all looking at it, with w×w images.

    The focal length makes each image span `field` cm at the origin: like the detector's hand crop (w = 368 covering
    ≈ 2.2 hand sizes) rather than a whole HD frame. Camera directions follow a Fibonacci spiral between the two
    elevations (Panoptic-like: all around, mostly above the subject); `seed` jitters them (None: none).
    """
    V = int(_as_int_array(views, "views", 2))
    if radius <= 0 or field <= 0:
        raise ValueError("radius and field must be positive")
    rng = np.random.default_rng(seed)
    i = np.arange(V) + 0.5
    lo, hi = np.sin(np.radians(elevation_deg[0])), np.sin(np.radians(elevation_deg[1]))
    z = lo + (hi - lo) * i / V
    az = np.pi * (1 + 5**0.5) * i
    if seed is not None:
        az = az + rng.uniform(-0.1, 0.1, V)
    r = np.sqrt(1 - z * z)
    eyes = radius * np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)
    focal = width * radius / field
    K = intrinsics(focal, width, width)
    cams = []
    for v, eye in enumerate(eyes):
        R, t = look_at(eye, np.zeros(3), up=(0.0, 0.0, 1.0))
        cams.append(Camera(K, R, t, width=width, height=width, name=f"{v:02d}"))
    return Rig(cams)


@dataclass
class MonteCarlo:
    """Empirical false-triangulation rate: `count` of `trials` random points were accepted with ≥ n inliers."""

    count: int
    trials: int
    inliers: int
    sigma: float
    views: int
    width: int

    @property
    def rate(self) -> float:
        return self.count / self.trials

    @property
    def stderr(self) -> float:
        """Binomial standard error of `rate` (uses a Wilson-style floor so a zero count is not 'exact')."""
        r = (self.count + 0.5) / (self.trials + 1.0)
        return math.sqrt(r * (1 - r) / self.trials)

    def interval(self, z: float = 3.0) -> tuple[float, float]:
        """Wilson score interval for the rate at z standard deviations."""
        n, p = self.trials, self.rate
        den = 1 + z * z / n
        c = (p + z * z / (2 * n)) / den
        h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
        return max(0.0, c - h), min(1.0, c + h)

    @property
    def theory(self) -> float:
        return float(false_triangulation(self.views, self.inliers, self.sigma, self.width))


def random_detections(rig: Rig, trials: int, rng: np.random.Generator) -> np.ndarray:
    """(trials, V, 2) pixels uniform over each view's image (pixel-centre convention: [−0.5, w − 0.5))."""
    sizes = rig.sizes.astype(np.float64)  # (V, 2) width, height
    return rng.random((trials, len(rig), 2)) * sizes[None] - 0.5


def monte_carlo_false_triangulation(rig: Rig, inliers: int, sigma: float, trials: int, *, seed: int = 0,
                                    triangulator: Callable | None = None, all_pairs: bool = True,
                                    batch: int = 2000) -> MonteCarlo:
    """Fraction of uniform random detections (one per view, confidence 1) that the triangulator accepts.

    The triangulator defaults to `core.triangulate.triangulate` run per point (groups="points") with
    min_inliers = n and threshold σ. With `all_pairs` every view pair is a RANSAC hypothesis (when the triangulator
    takes `max_hypotheses`), which is what Result 1 counts; all_pairs=False keeps the triangulator's default budget.
    The images must be square (w × w) for the comparison with Result 1 to make sense.
    """
    V = len(rig)
    _check_views_inliers(V, inliers)
    w = int(rig.sizes[0, 0])
    if np.any(rig.sizes != w):
        raise ValueError("monte_carlo_false_triangulation: the theory needs square w×w images of one size")
    _check_geometry(sigma, w)
    trials = int(_as_int_array(trials, "trials", 1))
    if triangulator is None:
        from core.triangulate import triangulate as triangulator  # lazy: keeps the analytic part importable alone
    kwargs = dict(conf_threshold=0.2, sigma=float(sigma), min_inliers=int(inliers), groups="points")
    params = inspect.signature(triangulator).parameters
    if all_pairs and "max_hypotheses" in params:
        # Generous on purpose: core.triangulate tries every pair only while C(V, 2) <= max_hypotheses / 4.
        kwargs["max_hypotheses"] = 4 * (V * (V - 1) // 2)
    if "seed" in params:
        kwargs["seed"] = seed
    rng = np.random.default_rng(seed)
    count = 0
    done = 0
    while done < trials:
        m = min(batch, trials - done)
        pts = random_detections(rig, m, rng)[:, :, None, :]  # (F, V, 1, 2): one keypoint per frame
        conf = np.ones(pts.shape[:3])
        res = triangulator(pts, conf, rig, **kwargs)
        count += int(np.sum(np.all(np.isfinite(res.points3d), axis=-1)))
        done += m
    return MonteCarlo(count=count, trials=trials, inliers=int(inliers), sigma=float(sigma), views=V, width=w)


def exhaustive_false_triangulation(rig: Rig, inliers: int, sigma: float, trials: int, *, seed: int = 0,
                                   batch: int | None = None) -> MonteCarlo:
    """Reference counter independent of any RANSAC: a trial is a false triangulation when some view pair's
    linear (DLT, normalised coordinates) triangulation lies in front of both cameras and reprojects within σ in
    at least n views, the pair's own two included. Same uniform detections as `monte_carlo_false_triangulation`
    for the same seed.
    """
    V = len(rig)
    _check_views_inliers(V, inliers)
    w = int(rig.sizes[0, 0])
    _check_geometry(sigma, w)
    if rig.has_distortion:
        raise ValueError("exhaustive_false_triangulation supports distortion-free rigs only")
    ia, ib = np.triu_indices(V, 1)
    C = len(ia)
    batch = batch or max(1, 2_000_000 // (C * V))
    rng = np.random.default_rng(seed)
    # Normalised world frame for conditioning.
    c0 = rig.centers.mean(axis=0)
    s0 = float(np.sqrt(np.mean(np.sum((rig.centers - c0) ** 2, axis=1)))) or 1.0
    Rt = np.concatenate([rig.R, (rig.t + np.einsum("vij,j->vi", rig.R, c0))[:, :, None] / s0], axis=2)  # (V, 3, 4)
    Pn = rig.K @ Rt
    count = 0
    done = 0
    while done < trials:
        m = min(batch, trials - done)
        x = random_detections(rig, m, rng)  # (m, V, 2)
        rows = x[..., :, None] * Pn[None, :, 2:3, :] - Pn[None, :, :2, :]  # (m, V, 2, 4)
        A = np.concatenate([rows[:, ia], rows[:, ib]], axis=2)  # (m, C, 4, 4)
        _, _, vt = np.linalg.svd(A)
        Xh = vt[..., -1, :]  # (m, C, 4) in the normalised frame
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            X = Xh[..., :3] / Xh[..., 3:4] * s0 + c0  # (m, C, 3) world
        # NaN (never an inlier) where the point lies behind a camera or at infinity
        with np.errstate(invalid="ignore"):
            inl = reprojection_error(rig, X, x[:, :, None]).transpose(0, 2, 1) < sigma  # (m, C, V)
        pair_ok = inl[:, np.arange(C), ia] & inl[:, np.arange(C), ib]
        hit = np.any(pair_ok & (inl.sum(axis=-1) >= inliers), axis=1)
        count += int(hit.sum())
        done += m
    return MonteCarlo(count=count, trials=trials, inliers=int(inliers), sigma=float(sigma), views=V, width=w)
