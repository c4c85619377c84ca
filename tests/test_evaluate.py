import json

import numpy as np
import pytest

from core.evaluate import (
    mean_pixel_error,
    normalized_errors,
    outliers_by_view,
    pck,
    pck_curve,
    pck_per_joint_type,
    pck_per_keypoint,
    plot_summary,
    summarize,
    write_json,
)


def _handmade():
    """2 hands of 21 keypoints; hand 0 normaliser 100 px, hand 1 50 px; errors along x."""
    gt = np.zeros((2, 21, 2))
    err = np.zeros((2, 21))
    err[0] = 5.0  # 0.05 of 100
    err[0, 0] = 15.0  # wrist 0.15
    err[0, 4] = 25.0  # thumb tip 0.25
    err[1] = 7.5  # 0.15 of 50
    err[1, 8] = 50.0  # index tip 1.0
    pred = gt.copy()
    pred[..., 0] = err
    return pred, gt, np.array([100.0, 50.0]), err


def test_pck_matches_hand_computed_values():
    pred, gt, norm, err = _handmade()
    e = normalized_errors(pred, gt, norm)
    # @0.1: hand 0 has 19 within (all but wrist and thumb tip), hand 1 none
    assert pck(e, 0.1) == pytest.approx(19 / 42)
    # @0.2: hand 0: 20 (thumb tip out), hand 1: 20 (index tip out)
    assert pck(e, 0.2) == pytest.approx(40 / 42)
    assert pck(e, 0.15) == pytest.approx(19 / 42)  # strict inequality: 0.15 is not < 0.15
    per_kp = pck_per_keypoint(e, 0.2)
    assert per_kp[4] == 0.5 and per_kp[8] == 0.5 and per_kp[0] == 1.0
    jt = pck_per_joint_type(e, 0.1)
    assert jt["wrist"] == 0.0  # hand 0 wrist 0.15, hand 1 wrist 0.15
    assert jt["tip"] == pytest.approx(4 / 10)  # tips 4, 8, 12, 16, 20: hand 0 all but the thumb's
    assert jt["dip"] == pytest.approx(4 / 8)
    assert mean_pixel_error(pred, gt) == pytest.approx(err.mean())
    curve = pck_curve(e, [0.0, 0.1, 0.2, 2.0])
    np.testing.assert_allclose(curve, [0, 19 / 42, 40 / 42, 1.0])


def test_masks_and_missing_predictions():
    pred, gt, norm, _ = _handmade()
    gt[1, :10] = np.nan  # missing ground truth: not counted
    pred[0, 5] = np.nan  # missing prediction: wrong
    s = summarize(pred, gt, norm)
    g = s["groups"]["all"]
    assert g["keypoints"] == 32
    assert g["pck@0.1"] == pytest.approx(18 / 32)


def test_outliers_by_view_and_easy_hard_split(tmp_path):
    pred, gt, norm, _ = _handmade()
    az = np.array([10.0, -100.0])
    el = np.array([60.0, 0.0])
    e = normalized_errors(pred, gt, norm)
    ob = outliers_by_view(e, az, el, threshold=0.2)
    assert ob["rate"].shape == (6, 12)
    assert ob["rate"][5, 6] == pytest.approx(1 / 21)  # el 60..90, az 0..30
    assert ob["rate"][3, 2] == pytest.approx(1 / 21)  # el 0..30, az -120..-90
    assert np.isnan(ob["rate"][0, 0]) and ob["count"].sum() == 42
    s = summarize(pred, gt, norm, azimuth_deg=az, elevation_deg=el)
    assert s["groups"]["easy"]["pck@0.1"] == pytest.approx(19 / 21)
    assert s["groups"]["hard"]["pck@0.1"] == 0.0
    assert s["groups"]["hard"]["pck@0.2"] == pytest.approx(20 / 21)
    write_json(s, tmp_path / "m.json")
    back = json.loads((tmp_path / "m.json").read_text())
    assert back["outliers_by_view"]["rate"][0][0] is None
    plot_summary(s, tmp_path / "pck.png", title="test")
    assert (tmp_path / "pck.png").read_bytes()[:4] == b"\x89PNG"
