"""Tests for core/theory/results.py (paper §5) and `mvboot theory`."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
from scipy.stats import binom

from app.cli import main
from core import theory as th
from core.theory import binomial
from core.theory import inverse as theory_inverse
from core.theory import montecarlo as tmc

mpmath = pytest.importorskip("mpmath")


def _exact_sf(k: int, N: int, p: float, dps: int = 60):
    """Pr(X ≥ k), X ~ B(N, p), in arbitrary precision (mpmath), as an mpf."""
    with mpmath.workdps(dps):
        p = mpmath.mpf(p)
        return mpmath.fsum(mpmath.binomial(N, j) * p**j * (1 - p) ** (N - j) for j in range(max(k, 0), N + 1))


# -- exact binomial tails -------------------------------------------------------------------------------------------
def test_log_binom_sf_matches_scipy_on_moderate_values():
    rng = np.random.default_rng(0)
    N = rng.integers(0, 501, 3000)
    k = rng.integers(-2, 505, 3000)
    p = rng.random(3000) ** 2
    k[:500] = np.round(N[:500] * p[:500]) + rng.integers(-3, 4, 500)  # around the mean, where both sides matter
    ours = np.exp(binomial.log_binom_sf(k, N, p))
    ref = binom.sf(k - 1, N, p)  # scipy's sf is Pr(X > k − 1) = Pr(X ≥ k)
    m = ref > 1e-200  # scipy itself loses digits deep in the subnormal-adjacent range
    np.testing.assert_allclose(ours[m], ref[m], rtol=1e-9, atol=0)
    assert np.all(ours[k <= 0] == 1.0)
    assert np.all(ours[k > N] == 0.0)
    below = np.exp(binomial.log_binom_cdf_below(k, N, p))
    ref_below = binom.cdf(k - 1, N, p)
    m = ref_below > 1e-200
    np.testing.assert_allclose(below[m], ref_below[m], rtol=1e-9, atol=0)


def test_log_binom_sf_broadcasts_and_keeps_shape():
    out = binomial.log_binom_sf(np.arange(4)[:, None], 10, np.array([0.1, 0.5, 0.9]))
    assert out.shape == (4, 3)
    assert np.ndim(binomial.log_binom_sf(2, 10, 0.3)) == 0
    np.testing.assert_allclose(out[2, 1], np.log(binom.sf(1, 10, 0.5)), rtol=1e-12)


@pytest.mark.parametrize("k,N,p", [(3, 498, 1e-9), (2, 498, 3.7e-13), (30, 500, 1e-6), (250, 500, 1e-8),
                                   (498, 500, 0.5), (1, 124750, 1e-20)])
def test_log_tail_stable_at_V500_with_tiny_probabilities(k, N, p):
    ours = float(binomial.log_binom_sf(k, N, p))
    with mpmath.workdps(80):
        exact = float(mpmath.log(_exact_sf(k, N, p, dps=80))) if N <= 500 else \
            float(mpmath.log(-mpmath.expm1(N * mpmath.log1p(-mpmath.mpf(p)))))
    assert math.isfinite(ours)
    assert ours < math.log(1e-12)
    assert ours == pytest.approx(exact, rel=1e-11, abs=1e-9)  # relative accuracy of the probability ~1e-9


def test_lower_tail_accurate_when_it_is_tiny():
    # 1 − TP_p for a good detector: Pr(B(500, 0.999999) < 3), far below 1e-2000; computed without cancellation.
    ours = float(binomial.log_binom_cdf_below(3, 500, 0.999999))
    with mpmath.workdps(60):
        q = mpmath.mpf(1) - mpmath.mpf(0.999999)
        exact = mpmath.log(mpmath.fsum(mpmath.binomial(500, j) * (1 - q) ** j * q ** (500 - j) for j in range(3)))
    assert ours == pytest.approx(float(exact), rel=1e-11)


def test_log1mexp_both_regimes():
    x = np.array([-1e-20, -1e-5, -0.5, -0.7, -5.0, -50.0])
    with mpmath.workdps(50):
        ref = [float(mpmath.log(1 - mpmath.exp(mpmath.mpf(v)))) for v in x]
    np.testing.assert_allclose(binomial.log1mexp(x), ref, rtol=1e-13)


# -- Result 1 -------------------------------------------------------------------------------------------------------
def test_preliminaries_follow_the_paper():
    assert th.pair_probability(4, 368) == pytest.approx(2 * 4 * 368 / 368**2)
    assert th.support_probability(4, 368) == pytest.approx(math.pi * 16 / 368**2)
    # p_0 = Pr(X ≥ 0) = 1, so q_2 = q2.
    assert math.exp(float(th.log_q_n(31, 2, 4, 368))) == pytest.approx(2 * 4 / 368, rel=1e-12)


def test_result1_against_direct_formula():
    for V, n, s, w in [(31, 3, 4, 368), (5, 2, 4, 368), (10, 4, 10, 200), (60, 5, 3, 500)]:
        q2 = 2 * s / w
        sup = math.pi * s * s / w**2
        p_n2 = binom.sf(n - 3, V - 2, sup)
        qn = q2 * p_n2
        ft = 1 - (1 - qn) ** math.comb(V, 2)
        assert float(th.false_triangulation(V, n, s, w)) == pytest.approx(ft, rel=1e-10)


def test_result1_tiny_for_large_rigs_many_inliers():
    # V = 500, n = 40, σ = 1 px, w = 1000 px: FT is astronomically small yet finite in log space.
    V, n, s, w = 500, 40, 1.0, 1000.0
    log_ft = float(th.log_false_triangulation(V, n, s, w))
    with mpmath.workdps(80):
        qn = mpmath.mpf(2 * s / w) * _exact_sf(n - 2, V - 2, math.pi * s * s / w**2, dps=80)
        exact = mpmath.log(-mpmath.expm1(math.comb(V, 2) * mpmath.log1p(-qn)))
    assert log_ft < -300
    assert log_ft == pytest.approx(float(exact), rel=1e-11)


# -- Results 2 and 3 ------------------------------------------------------------------------------------------------
def test_result2_point_rates():
    V, n, pck, s, w = 12, 4, 0.35, 6, 300
    pred = th.predict(V, n, pck, s, w, 1)
    tp = binom.sf(n - 1, V, pck)
    assert float(pred.tp_point) == pytest.approx(tp, rel=1e-10)
    assert float(pred.fp_point) == pytest.approx((1 - tp) * float(th.false_triangulation(V, n, s, w)), rel=1e-10)
    # P = 1: the frame is the point.
    assert float(pred.tp_frame) == pytest.approx(tp, rel=1e-10)
    assert float(pred.fp_frame) == pytest.approx(float(pred.fp_point), rel=1e-10)


@pytest.mark.parametrize("P", [1, 2, 3, 5, 7])
def test_result3_against_brute_force_enumeration(P):
    # Each keypoint independently: accepted-correct (TP_p), accepted-wrong (FP_p) or rejected. A frame is a true
    # positive when every keypoint is accepted-correct, a false positive when every keypoint is accepted and at
    # least one is wrong.
    V, n, pck, s, w = 6, 3, 0.55, 12, 200
    pred = th.predict(V, n, pck, s, w, P)
    tp_p, fp_p = float(pred.tp_point), float(pred.fp_point)
    assert fp_p > 1e-3  # a regime where FP terms matter
    rates = {"T": tp_p, "F": fp_p, "R": 1 - tp_p - fp_p}
    tp = fp = 0.0
    for outcome in itertools.product("TFR", repeat=P):
        prob = math.prod(rates[o] for o in outcome)
        if all(o == "T" for o in outcome):
            tp += prob
        elif all(o in "TF" for o in outcome):
            fp += prob
    assert float(pred.tp_frame) == pytest.approx(tp, rel=1e-12)
    assert float(pred.fp_frame) == pytest.approx(fp, rel=1e-10)
    paper_sum = sum(math.comb(P, k) * tp_p ** (P - k) * fp_p**k for k in range(1, P + 1))
    assert float(pred.fp_frame) == pytest.approx(paper_sum, rel=1e-10)
    assert float(pred.fdr) == pytest.approx(fp / (tp + fp), rel=1e-10)


def test_result3_no_cancellation_when_fp_is_tiny():
    # V = 31, PCK = 0.9: FP_p ~ 1e-25 ≪ TP_p ≈ 1; (TP_p + FP_p)^P − TP_p^P would be 0 in floating point.
    pred = th.predict(31, 3, 0.9, 4, 368, 21)
    tp_p, fp_p = float(pred.tp_point), float(pred.fp_point)
    assert 0 < fp_p < 1e-20
    with mpmath.workdps(80):
        a, b = mpmath.mpf(tp_p), mpmath.mpf(fp_p)
        exact = (a + b) ** 21 - a**21
    assert float(pred.fp_frame) == pytest.approx(float(exact), rel=1e-9)
    assert float(pred.fdr) == pytest.approx(float(exact / (a + b) ** 21), rel=1e-9)


def test_predict_is_vectorised():
    V = np.array([5, 12, 31])[:, None]
    pck = np.linspace(0.05, 0.95, 7)
    grid = th.predict(V, 3, pck, 4, 368, 21)
    assert grid.fdr.shape == (3, 7)
    for i, j in [(0, 0), (1, 3), (2, 6)]:
        one = th.predict(int(V[i, 0]), 3, float(pck[j]), 4, 368, 21)
        for key in th.Prediction.KEYS:
            assert getattr(grid, key)[i, j] == pytest.approx(float(getattr(one, key)), rel=1e-12)
    # Sanity of the shapes of Fig. 6: TP rises with PCK, FDR falls.
    assert np.all(np.diff(grid.tp_frame, axis=1) >= 0)
    assert np.all(np.diff(grid.fdr, axis=1) <= 0)


def test_extreme_detectors():
    perfect = th.predict(31, 3, 1.0, 4, 368, 21)
    assert perfect.tp_frame == 1.0 and perfect.fp_frame == 0.0 and perfect.fdr == 0.0
    useless = th.predict(31, 3, 0.0, 4, 368, 21)
    assert useless.tp_frame == 0.0
    assert float(useless.fp_frame) == pytest.approx(float(th.false_triangulation(31, 3, 4, 368)) ** 21, rel=1e-10)
    assert useless.fdr == 1.0


@pytest.mark.parametrize("kwargs,match", [
    (dict(views=31, inliers=3, pck=1.5), "pck"),
    (dict(views=31, inliers=3, pck=-0.1), "pck"),
    (dict(views=31, inliers=3, pck=float("nan")), "pck"),
    (dict(views=1, inliers=2, pck=0.5), "views"),
    (dict(views=4, inliers=5, pck=0.5), "inliers must not exceed"),
    (dict(views=4, inliers=1, pck=0.5), "inliers"),
    (dict(views=4.5, inliers=2, pck=0.5), "views must be an integer"),
    (dict(views=31, inliers=3, pck=0.5, sigma=0), "sigma"),
    (dict(views=31, inliers=3, pck=0.5, sigma=-2), "sigma"),
    (dict(views=31, inliers=3, pck=0.5, width=0), "width"),
    (dict(views=31, inliers=3, pck=0.5, sigma=300, width=368), "width / 2"),
    (dict(views=31, inliers=3, pck=0.5, keypoints=0), "keypoints"),
])
def test_bad_arguments_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        th.predict(**kwargs)


# -- inverse questions ----------------------------------------------------------------------------------------------
def _meets(V, n, pck, tp, fdr, s=4.0, w=368.0, P=21):
    pred = th.predict(V, n, pck, s, w, P)
    return (tp is None or pred.tp_frame >= tp) and (fdr is None or pred.fdr <= fdr)


@pytest.mark.parametrize("pck,n,tp,fdr", [(0.6, 3, 0.9, 0.01), (0.6, 3, None, 0.01), (0.3, 3, 0.9, 0.01),
                                          (0.5, 2, 0.95, 0.05), (0.4, 4, 0.99, 1e-4), (0.8, 5, 0.5, None)])
def test_min_views_is_minimal(pck, n, tp, fdr):
    V = theory_inverse.min_views(pck, n, 4, 368, 21, tp=tp, fdr=fdr)
    assert V is not None and V >= n
    assert _meets(V, n, pck, tp, fdr)
    # Minimal: V − 1 fails, and so does every smaller rig (FDR is not monotone in V, so all are checked).
    for smaller in range(max(n, 2), V):
        assert not _meets(smaller, n, pck, tp, fdr)


def test_min_views_none_when_unreachable():
    assert theory_inverse.min_views(0.05, 3, 4, 368, 21, tp=0.9, fdr=1e-6, max_views=40) is None
    with pytest.raises(ValueError, match="target"):
        theory_inverse.min_views(0.5, 3)


@pytest.mark.parametrize("V,n,tp,fdr", [(31, 3, 0.9, 0.01), (5, 2, 0.5, 0.1), (31, 4, None, 1e-6), (12, 3, 0.99, None)])
def test_min_pck_is_minimal(V, n, tp, fdr):
    p = theory_inverse.min_pck(V, n, 4, 368, 21, tp=tp, fdr=fdr)
    assert 0 < p < 1
    assert _meets(V, n, p, tp, fdr)
    assert not _meets(V, n, p - 1e-6, tp, fdr)


# -- CLI ------------------------------------------------------------------------------------------------------------
def test_cli_json_keys_and_values(capsys):
    rc = main(["theory", "--views", "31", "--inliers", "3", "--pck", "0.5", "--sigma", "4", "--width", "368",
               "--keypoints", "21", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["ft", "tp_point", "fp_point", "tp_frame", "fp_frame", "fdr"]
    assert all(isinstance(v, float) for v in out.values())
    pred = th.predict(31, 3, 0.5, 4, 368, 21)
    for k, v in out.items():
        assert v == pytest.approx(float(getattr(pred, k)), rel=1e-12)
    assert out["ft"] == pytest.approx(0.1026, abs=1e-4)


def test_cli_table(capsys):
    assert main(["theory", "--views", "5", "--inliers", "2", "--pck", "0.7"]) == 0
    out = capsys.readouterr().out
    for label in ("FT_n", "TP_p", "FP_p", "FDR", "V = 5"):
        assert label in out


def test_cli_recommend(capsys):
    assert main(["theory", "--recommend", "--pck", "0.6", "--fdr", "0.01", "--tp", "0.9", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["views"] == theory_inverse.min_views(0.6, 3, 4, 368, 21, tp=0.9, fdr=0.01)
    assert out["tp_frame"] >= 0.9 and out["fdr"] <= 0.01
    assert main(["theory", "--recommend", "--pck", "0.6", "--fdr", "0.01"]) == 0
    assert "views needed" in capsys.readouterr().out
    assert main(["theory", "--recommend", "--views", "31", "--fdr", "0.01", "--tp", "0.9", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["pck"] == pytest.approx(theory_inverse.min_pck(31, 3, 4, 368, 21, tp=0.9, fdr=0.01))


def test_cli_plot_writes_png(tmp_path, capsys):
    path = tmp_path / "fig6.png"
    assert main(["theory", "--plot", str(path)]) == 0
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 10_000
    assert str(path) in capsys.readouterr().out


@pytest.mark.parametrize("argv,match", [
    (["--pck", "1.5"], "pck must be a probability"),
    (["--views", "1"], "views must be at least 2"),
    (["--views", "3", "--inliers", "4"], "inliers must not exceed views"),
    (["--sigma", "0"], "sigma must be a positive"),
    (["--fdr", "0.01"], "--recommend"),
    (["--recommend", "--pck", "0.5"], "target"),
    (["--recommend", "--pck", "0.5", "--views", "31", "--fdr", "0.1"], "not both"),
    (["--recommend", "--pck", "0.05", "--fdr", "1e-6", "--tp", "0.9", "--max-views", "40"], "no rig of up to 40"),
])
def test_cli_bad_arguments_exit_1(argv, match, capsys):
    assert main(["theory", *argv]) == 1
    err = capsys.readouterr().err
    assert "mvboot theory: error:" in err and match in err


# -- Monte Carlo on a real rig --------------------------------------------------------------------------------------
def test_dome_rig_looks_at_the_centre_with_square_images():
    rig = tmc.dome_rig(12, 368)
    assert len(rig) == 12 and np.all(rig.sizes == 368)
    centre = rig.project(np.zeros((1, 3)))[:, 0]  # (V, 2)
    np.testing.assert_allclose(centre, 183.5, atol=1e-9)


def test_random_detections_are_uniform_over_the_image():
    rig = tmc.dome_rig(4, 100)
    x = tmc.random_detections(rig, 20000, np.random.default_rng(0))
    assert x.shape == (20000, 4, 2)
    assert x.min() >= -0.5 and x.max() < 99.5
    assert np.all(rig.in_image(x[:, :, None, :]))  # (T, V, 1, 2)
    hist, _ = np.histogram(x.ravel(), bins=10, range=(-0.5, 99.5))
    assert np.all(np.abs(hist / hist.mean() - 1) < 0.05)


# Ratio Monte Carlo / Result 1, measured on `dome_rig` (hand-crop geometry) with the project's triangulator
# (RANSAC over all pairs + refinement); see docs/theory.md and bench/theory.py. Fixed seeds: deterministic.
# n = 2: the theory underestimates (~1.65x): a pair passes when each view's reprojection error is < σ, i.e. for
#        epipolar distances up to ~2σ, not σ; n = 3: roughly right (0.7-0.8x); n ≥ 4: the theory overestimates
#        (~0.45x) because triangles of inliers are counted by several view pairs and spurious 3D points often
#        project outside other views' crops.
MC_CASES = [
    # V, n, sigma, w, trials, (lo, hi) bounds on MC / theory
    (5, 2, 4.0, 368, 3000, (1.4, 1.9)),
    (6, 2, 2.0, 400, 3000, (1.4, 1.9)),
    (10, 3, 10.0, 200, 3000, (0.55, 0.95)),
    (31, 3, 4.0, 368, 1200, (0.5, 1.0)),
    (12, 4, 14.0, 200, 3000, (0.3, 0.65)),
]


@pytest.mark.parametrize("V,n,sigma,w,trials,band", MC_CASES)
def test_monte_carlo_against_result1(V, n, sigma, w, trials, band):
    pytest.importorskip("core.triangulate")
    rig = tmc.dome_rig(V, w)
    mc = tmc.monte_carlo_false_triangulation(rig, n, sigma, trials, seed=0)
    ft = float(th.false_triangulation(V, n, sigma, w))
    assert mc.theory == pytest.approx(ft)
    assert mc.count >= 50  # enough events for the ratio to mean something
    ratio = mc.rate / ft
    assert band[0] <= ratio <= band[1], f"MC {mc.rate:.4g} vs Result 1 {ft:.4g}: ratio {ratio:.2f}"


def test_monte_carlo_error_grows_with_n():
    # The same rig and threshold: the theory goes from under- to over-estimating as n grows.
    pytest.importorskip("core.triangulate")
    V, sigma, w = 10, 10.0, 200
    rig = tmc.dome_rig(V, w)
    ratios = []
    for n in (2, 3, 4):
        mc = tmc.monte_carlo_false_triangulation(rig, n, sigma, 2000 if n < 4 else 6000, seed=1)
        ratios.append(mc.rate / float(th.false_triangulation(V, n, sigma, w)))
    assert ratios[0] > ratios[1] > ratios[2]


def test_triangulator_and_exhaustive_reference_agree_for_pairs():
    # n = 2 needs no RANSAC subtleties: "some pair triangulates within σ"; both counters see the same detections.
    pytest.importorskip("core.triangulate")
    rig = tmc.dome_rig(5, 368)
    a = tmc.monte_carlo_false_triangulation(rig, 2, 4.0, 1500, seed=3)
    b = tmc.exhaustive_false_triangulation(rig, 2, 4.0, 1500, seed=3)
    assert abs(a.count - b.count) <= 0.02 * b.count
    lo, hi = b.interval()
    assert lo <= b.rate <= hi


def test_monte_carlo_rejects_non_square_images():
    from core.camera import Camera, Rig, intrinsics

    rig = Rig([Camera(intrinsics(500, 640, 480), width=640, height=480) for _ in range(3)])
    with pytest.raises(ValueError, match="square"):
        tmc.monte_carlo_false_triangulation(rig, 2, 4.0, 10, triangulator=lambda *a, **k: None)
