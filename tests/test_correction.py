"""Reviewer corrections re-triangulate the clicked joints with the clicks kept as inliers (core.correction)."""

import numpy as np
import pytest

from core.correction import correct_hand
from core.skeleton import FINGER_NAMES, FINGERS
from core.triangulate import triangulate
from tests.conftest import ring_rig


@pytest.fixture
def scene():
    """A 10-view rig, a true hand, detections 1 px off; in 6 of 10 views the index finger is detected where a
    finger 4 cm away would be (a consistent wrong finger: the robust solver keeps the wrong consensus)."""
    rig = ring_rig(10)
    rng = np.random.default_rng(3)
    X = rng.normal(size=(21, 3)) * 0.05
    truth = rig.project(X)  # (V, 21, 2)
    det = truth + rng.normal(size=truth.shape)
    index = list(FINGERS[FINGER_NAMES.index("index")])
    det[:6, index] = rig.project(X + np.array([0.04, -0.02, 0.01]))[:6, index]
    conf = np.full((10, 21), 0.9)
    tri = triangulate(det[None], conf[None], rig, sigma=4.0)
    return rig, X, truth, det, conf, tri, index


def test_two_clicks_fix_a_wrong_finger_and_keep_the_clicks_as_inliers(scene):
    rig, X, truth, det, conf, tri, index = scene
    before = np.linalg.norm(tri.points3d[0, index] - X[index], axis=-1)
    assert before.min() > 0.005  # the solver took the wrong consensus
    clicks = np.full((10, 21, 2), np.nan)
    clicks[0, index] = truth[0, index] + 0.5
    clicks[1, index] = truth[1, index] - 0.5
    out = correct_hand(rig, tri.points3d[0], tri.inliers[0], det, conf, clicks, sigma=4.0)
    after = np.linalg.norm(out.points3d[index] - X[index], axis=-1)
    assert after.max() < 0.1 * before.min()
    assert out.inliers[[0, 1]][:, index].all()  # the clicks are inliers
    assert out.inliers[6:, index].all() and not out.inliers[2:6, index].any()  # right detections join, wrong don't
    assert out.changed[index].all() and out.changed.sum() == len(index)
    others = [k for k in range(21) if k not in index]
    assert np.array_equal(out.points3d[others], tri.points3d[0, others])  # untouched joints keep the solver's point
    assert (out.residuals[[0, 1]][:, index] < 2.0).all()


def test_one_click_takes_its_depth_from_the_detections_that_agree(scene):
    rig, X, truth, det, conf, tri, index = scene
    clicks = np.full((10, 21, 2), np.nan)
    clicks[2, index] = truth[2, index]
    out = correct_hand(rig, tri.points3d[0], tri.inliers[0], det, conf, clicks, sigma=4.0)
    before = np.linalg.norm(tri.points3d[0, index] - X[index], axis=-1)
    err = np.linalg.norm(out.points3d[index] - X[index], axis=-1)
    assert err.max() < 0.15 * before.min()  # the click's ray met the 4 right views, not the 6 wrong ones
    assert out.inliers[2, index].all() and out.inliers[6:, index].sum(axis=0).min() >= 3


def test_one_click_without_any_other_view_is_reported_unresolved(scene):
    rig, X, truth, det, conf, tri, index = scene
    clicks = np.full((10, 21, 2), np.nan)
    clicks[0, 0] = truth[0, 0]
    out = correct_hand(rig, tri.points3d[0], tri.inliers[0], None, None, clicks)
    assert out.unresolved[0] and not out.changed[0]
    assert np.array_equal(out.points3d[0], tri.points3d[0, 0])


def test_shapes_are_checked(scene):
    rig, X, truth, det, conf, tri, index = scene
    with pytest.raises(ValueError, match="clicks must be"):
        correct_hand(rig, tri.points3d[0], tri.inliers[0], det, conf, np.zeros((9, 21, 2)))
