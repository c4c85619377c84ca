"""T0 labels of every view of a frame from clicks in two of them (core.frame_labels)."""

import numpy as np
import pytest

from core.frame_labels import frame_labels
from tests.conftest import ring_rig


@pytest.fixture
def scene():
    rig = ring_rig(8)
    X = np.random.default_rng(5).normal(size=(21, 3)) * 0.05
    return rig, X, rig.project(X)


def test_two_clicked_views_label_every_view(scene):
    rig, X, truth = scene
    clicks = np.full((8, 21, 2), np.nan)
    clicks[[0, 3]] = truth[[0, 3]]
    out = frame_labels(rig, clicks)
    assert np.abs(out.points3d - X).max() < 1e-6
    assert out.proposed[[1, 2, 4, 5, 6, 7]].all() and not out.proposed[[0, 3]].any()
    assert np.abs(out.keypoints - truth).max() < 1e-6 and (out.weight == 1).all()
    assert (out.residuals[[0, 3]] < 1e-6).all() and np.isnan(out.residuals[1]).all()


def test_a_dropped_proposal_is_kept_as_not_visible_and_a_single_click_stays_in_its_view(scene):
    rig, X, truth = scene
    clicks = np.full((8, 21, 2), np.nan)
    clicks[[0, 3]] = truth[[0, 3]]
    clicks[3, 7] = np.nan  # joint 7 clicked in view 0 only
    dropped = np.zeros((8, 21), bool)
    dropped[5, 2] = True
    out = frame_labels(rig, clicks, dropped)
    assert not out.visible[5, 2] and out.weight[5, 2] == 1 and np.allclose(out.keypoints[5, 2], truth[5, 2])
    assert not out.triangulated[7] and out.weight[0, 7] == 1 and (out.weight[1:, 7] == 0).all()
    assert np.allclose(out.keypoints[0, 7], truth[0, 7])


def test_shapes_are_checked(scene):
    rig, X, truth = scene
    with pytest.raises(ValueError, match="clicks must be"):
        frame_labels(rig, np.zeros((7, 21, 2)))
