"""Exact binomial tails in log space, and the integer/probability argument checks the theory modules share.

Every tail is an exact binomial sum (no normal approximation) evaluated in log space, so results stay accurate for
N up to several hundred and probabilities far below 1e-300. Functions broadcast over arrays of parameters.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gammaln, logsumexp, xlog1py, xlogy

_MAX_GRID = 4_000_000  # bound on elements × terms in one exact binomial summation


# -- validation -------------------------------------------------------------------------------------------------------
def as_int_array(x, name: str, minimum: int) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == bool or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
        raise ValueError(f"{name} must be an integer, got {x!r}")
    a = a.astype(np.int64)
    if np.any(a < minimum):
        raise ValueError(f"{name} must be at least {minimum}, got {x!r}")
    return a


def as_prob_array(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.any((a < 0) | (a > 1)):
        raise ValueError(f"{name} must be a probability in [0, 1], got {x!r}")
    return a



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
    N = as_int_array(N, "N", 0)
    p = as_prob_array(p, "p")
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

