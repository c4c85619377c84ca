"""Benchmark and validation of core/theory/results.py (paper §5).

    .venv/bin/python bench/theory.py [--scale 1.0] [--skip-mc]

1. Speed: `predict` vectorised over a (V, PCK) grid against a loop of scalar calls (baseline, same process), and the
   exact log-space tail against scipy.stats.binom.sf, with accuracy against mpmath where scipy loses digits.
2. Monte Carlo vs Result 1 on `dome_rig` (hand-crop geometry): uniform random detections in every view, counted by
   the project's triangulator (all pairs as hypotheses, and its default 60-hypothesis budget) and by the exhaustive
   pair-DLT reference. Ratio MC / theory with a 3-sigma Wilson interval.
3. Where the approximation is loose: per-pair consistency vs q2 = 2σ/w, third-view support vs πσ²/w², the fraction
   of spurious 3D points that project into another view's image, and the multiplicity E[Y | Y ≥ 1] (view pairs that
   find the same spurious point), which Result 1 treats as independent trials.
4. Field of view: the same (V, n, σ, w) with image fields from a hand crop to a whole room.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import binomial  # noqa: E402
from core import theory as th  # noqa: E402
from core.theory import montecarlo as tmc  # noqa: E402


def bench_speed() -> None:
    from scipy.stats import binom

    V = np.arange(2, 502)[:, None]
    pck = np.linspace(0, 1, 1001)[None, :]
    t = time.perf_counter()
    grid = th.predict(V, 2, pck, 4.0, 368.0, 21)
    t_vec = time.perf_counter() - t
    sub_v, sub_p = np.arange(2, 502, 25), np.linspace(0, 1, 11)
    t = time.perf_counter()
    for v in sub_v:
        for p in sub_p:
            th.predict(int(v), 2, float(p), 4.0, 368.0, 21)
    per_scalar = (time.perf_counter() - t) / (len(sub_v) * len(sub_p))
    n_grid = grid.fdr.size
    print("== speed: predict over V = 2..501 x 1001 PCK values (n = 2, σ = 4, w = 368, P = 21)")
    print(f"  vectorised grid: {t_vec * 1e3:.1f} ms for {n_grid} settings ({t_vec / n_grid * 1e6:.2f} µs each)")
    print(f"  scalar loop (baseline): {per_scalar * 1e6:.0f} µs per setting -> vectorised is "
          f"{per_scalar / (t_vec / n_grid):.0f}x faster per setting")

    rng = np.random.default_rng(0)
    N = rng.integers(0, 501, 200_000)
    k = rng.integers(0, 501, 200_000)
    p = rng.random(200_000) ** 4
    t = time.perf_counter()
    ours = binomial.log_binom_sf(k, N, p)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    ref = binom.logsf(k - 1, N, p)
    t_ref = time.perf_counter() - t
    finite = np.isfinite(ref) & (ref > -600)
    rel = np.abs(np.expm1(ours[finite] - ref[finite]))
    print(f"  exact log tail, 200k (k, N ≤ 500, p): ours {t_ours * 1e3:.0f} ms, scipy binom.logsf {t_ref * 1e3:.0f} ms "
          f"(ratio {t_ours / t_ref:.1f}x); median |rel diff| {np.median(rel):.1e}, "
          f"{np.mean(rel > 1e-8) * 100:.2f}% differ by >1e-8")
    under = ~np.isfinite(ref) & np.isfinite(ours)
    print(f"  tails below scipy's range (scipy logsf = -inf, ours finite): {under.sum()} of {len(k)}; "
          f"smallest ours = exp({ours[np.isfinite(ours)].min():.0f})")
    try:
        import mpmath

        worst = np.argsort(rel)[-3:]
        idx = np.flatnonzero(finite)[worst]
        for i in idx:
            with mpmath.workdps(60):
                pp = mpmath.mpf(float(p[i]))
                ex = mpmath.fsum(mpmath.binomial(int(N[i]), j) * pp**j * (1 - pp) ** (int(N[i]) - j)
                                 for j in range(max(int(k[i]), 0), int(N[i]) + 1))
                lex = float(mpmath.log(ex))
            print(f"    largest disagreement k={k[i]}, N={N[i]}, p={p[i]:.3g}: log ours {ours[i]:.12f}, "
                  f"scipy {ref[i]:.12f}, mpmath {lex:.12f}")
    except ImportError:
        pass


MC_CASES = [  # V, n, σ, w, trials at scale 1
    (5, 2, 4.0, 368, 20000),
    (5, 3, 8.0, 368, 60000),
    (8, 2, 4.0, 368, 10000),
    (8, 3, 8.0, 368, 30000),
    (10, 2, 10.0, 200, 10000),
    (10, 3, 10.0, 200, 10000),
    (10, 4, 10.0, 200, 40000),
    (12, 4, 14.0, 200, 20000),
    (12, 5, 16.0, 200, 40000),
    (20, 3, 6.0, 300, 10000),
    (31, 2, 4.0, 368, 3000),
    (31, 3, 4.0, 368, 8000),
    (31, 4, 6.0, 368, 10000),
]


def bench_mc(scale: float) -> None:
    print("\n== Monte Carlo vs Result 1 (dome_rig: radius 250 cm, image field 40 cm at the centre, w x w)")
    print(f"  {'V':>3} {'n':>2} {'σ':>5} {'w':>4} {'trials':>7} {'Result 1':>10} {'MC all pairs':>13} "
          f"{'ratio [3σ]':>17} {'MC 60 hyp':>10} {'ratio':>6} {'exhaustive':>11} {'ratio':>6} {'s':>5}")
    for V, n, s, w, T in MC_CASES:
        T = max(200, int(T * scale))
        rig = tmc.dome_rig(V, w)
        t = time.perf_counter()
        mc = tmc.monte_carlo_false_triangulation(rig, n, s, T, seed=0)
        dt = time.perf_counter() - t
        ft = mc.theory
        lo, hi = mc.interval(3.0)
        if V * (V - 1) // 2 > 60:
            mc60 = tmc.monte_carlo_false_triangulation(rig, n, s, T, seed=0, all_pairs=False)
            r60 = f"{mc60.rate:10.4g} {mc60.rate / ft:6.2f}"
        else:
            r60 = f"{'(=all)':>10} {'':>6}"
        if V <= 12:
            ex = tmc.exhaustive_false_triangulation(rig, n, s, T, seed=0)
            rex = f"{ex.rate:11.4g} {ex.rate / ft:6.2f}"
        else:
            rex = f"{'-':>11} {'':>6}"
        print(f"  {V:3d} {n:2d} {s:5.1f} {w:4d} {T:7d} {ft:10.4g} {mc.rate:13.4g} "
              f"{mc.rate / ft:5.2f} [{lo / ft:4.2f},{hi / ft:4.2f}] {r60} {rex} {dt:5.1f}")


def _decompose(rig, sigma: float, n: int, trials: int, seed: int = 0, batch: int = 200) -> dict:
    """Exhaustive pair-DLT statistics (see module docstring, part 3)."""
    V = len(rig)
    w = int(rig.sizes[0, 0])
    ia, ib = np.triu_indices(V, 1)
    C = len(ia)
    rng = np.random.default_rng(seed)
    c0 = rig.centers.mean(axis=0)
    s0 = float(np.sqrt(np.mean(np.sum((rig.centers - c0) ** 2, axis=1))))
    Rt = np.concatenate([rig.R, (rig.t + np.einsum("vij,j->vi", rig.R, c0))[:, :, None] / s0], axis=2)
    Pn = rig.K @ Rt
    others = np.ones((C, V), bool)
    others[np.arange(C), ia] = False
    others[np.arange(C), ib] = False
    n_pair = n_pairs_ok = n_support = n_inimg = n_other = 0
    Ys = []
    for _ in range(0, trials, batch):
        x = tmc.random_detections(rig, batch, rng)
        rows = x[..., :, None] * Pn[None, :, 2:3, :] - Pn[None, :, :2, :]
        A = np.concatenate([rows[:, ia], rows[:, ib]], axis=2)
        Xh = np.linalg.svd(A)[2][..., -1, :]
        h = np.einsum("vij,mcj->mcvi", Pn, Xh)
        z = h[..., 2] * np.sign(Xh[..., 3])[..., None]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = h[..., :2] / h[..., 2:3]
        err = np.linalg.norm(proj - x[:, None], axis=-1)
        inl = (z > 0) & (err < sigma)
        pair = inl[:, np.arange(C), ia] & inl[:, np.arange(C), ib]
        inimg = (z > 0) & np.all((proj >= -0.5) & (proj < w - 0.5), axis=-1)
        n_pair += pair.size
        n_pairs_ok += int(pair.sum())
        n_support += int((inl & others)[pair].sum())
        n_inimg += int((inimg & others)[pair].sum())
        n_other += int(pair.sum()) * (V - 2)
        Ys.append((pair & (inl.sum(-1) >= n)).sum(axis=1))
    Y = np.concatenate(Ys)
    hit = Y > 0
    return dict(pair=n_pairs_ok / n_pair, support=n_support / max(n_other, 1), in_image=n_inimg / max(n_other, 1),
                EY=float(Y.mean()), PY=float(hit.mean()), mult=float(Y[hit].mean()) if hit.any() else float("nan"),
                events=int(hit.sum()))


def bench_decomposition(scale: float) -> None:
    print("\n== Where the approximation is loose (exhaustive pair-DLT, dome_rig field 40 cm)")
    print(f"  {'V':>3} {'n':>2} {'σ':>5} {'w':>4} {'pair/q2':>8} {'support/(πσ²/w²)':>17} {'in-image':>9} "
          f"{'E[Y] meas/th':>13} {'Pr(Y≥1) meas/th':>16} {'E[Y|Y≥1]':>9} {'C(n,2)':>7} {'events':>7}")
    for V, n, s, w, T in [(10, 3, 10.0, 200, 6000), (10, 4, 10.0, 200, 20000), (12, 4, 14.0, 200, 10000),
                          (12, 5, 16.0, 200, 20000), (20, 3, 6.0, 300, 2000)]:
        T = max(200, int(T * scale))
        d = _decompose(tmc.dome_rig(V, w), s, n, T)
        q2 = 2 * s / w
        sup = math.pi * s * s / w**2
        EY_th = math.comb(V, 2) * math.exp(float(th.log_q_n(V, n, s, w)))
        ft = float(th.false_triangulation(V, n, s, w))
        print(f"  {V:3d} {n:2d} {s:5.1f} {w:4d} {d['pair'] / q2:8.2f} {d['support'] / sup:17.2f} {d['in_image']:9.2f} "
              f"{d['EY'] / EY_th:13.2f} {d['PY'] / ft:16.2f} {d['mult']:9.2f} {math.comb(n, 2):7d} {d['events']:7d}")


def bench_field(scale: float) -> None:
    print("\n== Field of view: the image spans `field` cm at the rig centre (radius 250 cm); 40 cm ~ a hand crop")
    print("   n=2 column: V = 5, σ = 4, w = 368; n=3, n=4 columns and the decomposition: V = 10, σ = 10, w = 200")
    print(f"  {'field cm':>8} {'n=2 ratio':>10} {'n=3 ratio':>10} {'n=4 ratio':>10} {'pair/q2':>8} "
          f"{'support/(πσ²/w²)':>17} {'in-image':>9}")
    for field in (20.0, 40.0, 100.0, 400.0):
        ratios = []
        for V, n, s, w, T in ((5, 2, 4.0, 368, 6000), (10, 3, 10.0, 200, 6000), (10, 4, 10.0, 200, 30000)):
            rig = tmc.dome_rig(V, w, field=field)
            mc = tmc.monte_carlo_false_triangulation(rig, n, s, max(200, int(T * scale)), seed=0)
            ratios.append(mc.rate / mc.theory)
        d = _decompose(tmc.dome_rig(10, 200, field=field), 10.0, 3, max(200, int(3000 * scale)))
        print(f"  {field:8.0f} {ratios[0]:10.2f} {ratios[1]:10.2f} {ratios[2]:10.2f} {d['pair'] / (2 * 10 / 200):8.2f} "
              f"{d['support'] / (math.pi * 100 / 200**2):17.2f} {d['in_image']:9.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every Monte Carlo size (default 1)")
    ap.add_argument("--skip-mc", action="store_true", help="only the analytic speed/accuracy part")
    args = ap.parse_args()
    t0 = time.perf_counter()
    bench_speed()
    if not args.skip_mc:
        bench_mc(args.scale)
        bench_decomposition(args.scale)
        bench_field(args.scale)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
