"""Hand boxes for detection (core.tracking): projected 3D hand centres, the whole-image fallback, the 3D track of
the hand from one frame's detections, and the single-video box tracker."""

import numpy as np
import pytest

from core.params import BootstrapParams
from core.tracking import box_corners, frame_boxes, next_box, parse_box, track_center, whole_image_boxes
from tests.conftest import ring_rig


def hand_points(center, spread=0.04, seed=0):
    """21 joints scattered around `center` (metres), a stand-in for a triangulated hand."""
    return np.asarray(center) + np.random.default_rng(seed).uniform(-spread, spread, (21, 3))


def test_box_corners_and_whole_image_boxes():
    b = np.array([[10.0, 20.0, 8.0], [0.0, 0.0, 2.0]])
    assert box_corners(b).tolist() == [[6.0, 16.0, 14.0, 24.0], [-1.0, -1.0, 1.0, 1.0]]
    whole = whole_image_boxes(np.array([[320, 240], [100, 200]]), 3)
    assert whole.shape == (3, 2, 3)
    assert whole[2].tolist() == [[159.5, 119.5, 240.0], [49.5, 99.5, 100.0]]


def test_frame_boxes_project_the_centre_with_a_metric_size_and_skip_what_is_done():
    rig = ring_rig(6, radius=2.5, width=640, height=480, focal=500.0, distortion=(0, 0, 0, 0, 0))
    p = BootstrapParams()
    c = np.array([[0.0, 0.0, 0.0], [0.1, -0.05, 0.02]])
    skip = np.zeros((2, 6), bool)
    skip[1, 3] = True
    boxes = frame_boxes(rig, c, p, unit_m=1.0, skip=skip)
    assert boxes.shape == (2, 6, 3) and np.isnan(boxes[1, 3]).all()
    uv = rig.project(c[:, None])[..., 0, :]  # (2, V, 2)
    ok = ~skip
    assert np.allclose(boxes[..., :2][ok], uv[ok])
    depth = rig.depth(c[:, None])[..., 0]
    f = (rig.K[:, 0, 0] + rig.K[:, 1, 1]) / 2
    assert np.allclose(boxes[..., 2][ok], (p.crop_scale * f * p.hand_size_m / depth)[ok])
    # a world unit of half a metre: the same 0.2 m hand is 0.4 units, twice the box at the same place
    halves = frame_boxes(rig, c, p, unit_m=0.5, skip=skip)
    assert np.allclose(halves[..., :2][ok], uv[ok]) and np.allclose(halves[..., 2][ok], 2 * boxes[..., 2][ok])
    # an unknown centre: the whole image
    lost = frame_boxes(rig, np.full((1, 3), np.nan), p, unit_m=1.0)
    assert np.allclose(lost, whole_image_boxes(rig.sizes, 1))


def test_frame_boxes_drop_boxes_outside_the_image():
    rig = ring_rig(8, radius=2.5, width=320, height=240, focal=300.0, distortion=(0, 0, 0, 0, 0))
    c = np.array([[1.8, 0.0, 0.0]])  # near the cameras on one side: in some views, out of the others
    p = BootstrapParams()
    boxes = frame_boxes(rig, c, p, unit_m=1.0)[0]
    uv = rig.project(c[:, None])[0, :, 0]
    z = rig.depth(c[:, None])[0, :, 0]
    half = p.crop_scale * (rig.K[:, 0, 0] + rig.K[:, 1, 1]) / 2 * p.hand_size_m / z / 2
    W, H = rig.sizes[:, 0], rig.sizes[:, 1]
    seen = (z > 0) & (uv[:, 0] + half > -0.5) & (uv[:, 0] - half < W - 0.5) & (uv[:, 1] + half > -0.5) & (
        uv[:, 1] - half < H - 0.5)
    assert seen.any() and not seen.all()
    assert (np.isfinite(boxes).all(axis=-1) == seen).all() and np.isnan(boxes[~seen]).all()


def test_track_center_triangulates_the_hand_and_falls_back_when_nothing_triangulates():
    rig = ring_rig(6, radius=2.5, width=640, height=480, focal=500.0, distortion=(0, 0, 0, 0, 0))
    X = hand_points([0.05, -0.02, 0.1])
    kp = rig.project(X)[None]  # (1, V, 21, 2)
    conf = np.full(kp.shape[:-1], 0.9)
    c = track_center(kp, conf, rig, BootstrapParams(), fallback=None)
    assert np.allclose(c, X.mean(axis=0), atol=1e-6)
    before = np.array([1.0, 2.0, 3.0])
    assert track_center(kp, np.zeros_like(conf), rig, BootstrapParams(), fallback=before) is before


def test_single_video_box_tracker():
    assert parse_box("10,20,30", 100, 80).tolist() == [10.0, 20.0, 30.0]
    assert parse_box(None, 100, 80).tolist() == [49.5, 39.5, 100.0]  # the whole image
    with pytest.raises(ValueError, match="--box '1,2': expected CX,CY,SIDE"):
        parse_box("1,2", 100, 80)
    kp = np.stack([np.linspace(40, 60, 21), np.linspace(30, 50, 21)], axis=-1)
    conf = np.full(21, 0.9)
    b = next_box(kp, conf, np.array([0.0, 0.0, 10.0]))
    assert np.allclose(b[:2], [50, 40]) and b[2] == pytest.approx(2.2 * 20)
    assert next_box(kp, np.where(np.arange(21) < 5, 0.9, 0.0), np.array([0.0, 0.0, 10.0])) is None  # too few
    tight = np.full((21, 2), 50.0)
    assert next_box(tight, conf, np.array([0.0, 0.0, 200.0]))[2] == 50.0  # a quarter of the last box at least
