import numpy as np
import pytest

from core.camera import Camera, Rig
from core.crop import (
    boxes_from_hand_size,
    boxes_from_head,
    check_boxes,
    crop_images,
    crop_matrices,
    crop_to_image,
    hand_center_from_arm,
    image_to_crop,
    invert_affine,
    metric_boxes,
    tight_boxes,
    training_boxes,
)
from core.skeleton import mirror_x


def test_round_trip_exact_with_mirror_and_rotation():
    rng = np.random.default_rng(0)
    n = 50
    boxes = np.column_stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n), rng.uniform(20, 400, n)])
    mirror = rng.uniform(size=n) < 0.5
    angle = rng.uniform(-180, 180, n)
    M = crop_matrices(boxes, 128, mirror=mirror, angle_deg=angle)
    pts = rng.uniform(-100, 700, (n, 21, 2))
    back = crop_to_image(image_to_crop(pts, M), M)
    np.testing.assert_allclose(back, pts, atol=1e-9)
    np.testing.assert_allclose(invert_affine(invert_affine(M)), M, atol=1e-12)


def test_box_edges_map_to_crop_edges_and_mirror_is_mirror_x():
    box = np.array([[100.0, 50.0, 40.0]])
    M = crop_matrices(box, 128)
    corners = np.array([[[80.0, 30.0], [120.0, 70.0], [100.0, 50.0]]])
    np.testing.assert_allclose(image_to_crop(corners, M)[0], [[-0.5, -0.5], [127.5, 127.5], [63.5, 63.5]])
    pts = np.random.default_rng(1).uniform(80, 120, (1, 21, 2))
    Mm = crop_matrices(box, 128, mirror=True)
    np.testing.assert_allclose(image_to_crop(pts, Mm), mirror_x(image_to_crop(pts, M), 128), atol=1e-9)


@pytest.mark.parametrize("side", [40.0, 300.0])  # upsampling and the anti-aliased (area) path
def test_crop_pixels_agree_with_the_maps(side):
    h, w = 240, 320
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.dstack([xx, yy, xx + yy])  # linear images are reproduced exactly by bilinear and area sampling
    boxes = np.array([[160.0, 120.0, side], [150.3, 110.7, side]])
    M = crop_matrices(boxes, 32, mirror=np.array([False, True]), angle_deg=np.array([0.0, 17.0]))
    crops = crop_images(img, M, 32)
    u = np.stack(np.meshgrid(np.arange(32.0), np.arange(32.0)), -1).reshape(1, -1, 2).repeat(2, 0)
    src = crop_to_image(u, M)
    m = side / 32 + 2  # a crop pixel's footprint must lie inside the image (outside is black padding)
    inside = (src[..., 0] > m) & (src[..., 0] < w - 1 - m) & (src[..., 1] > m) & (src[..., 1] < h - 1 - m)
    assert inside.sum() > 500
    got = crops.reshape(2, -1, 3)
    err = np.abs(got[..., 0] - src[..., 0])[inside]
    assert err.max() < 0.05
    assert np.abs(got[..., 1] - src[..., 1])[inside].max() < 0.05


def test_paper_box_rules():
    np.testing.assert_allclose(hand_center_from_arm([10.0, 0.0], [0.0, 0.0]), [11.5, 0.0])
    kp = np.zeros((1, 21, 2))
    kp[0, :, 0] = np.linspace(10, 50, 21)
    kp[0, :, 1] = np.linspace(0, 20, 21)
    kp[0, 3] = np.nan
    np.testing.assert_allclose(tight_boxes(kp), [[10, 0, 50, 20]])
    np.testing.assert_allclose(training_boxes(kp), [[30, 10, 2.2 * 40]])
    np.testing.assert_allclose(boxes_from_head([[5.0, 6.0]], [100.0]), [[5, 6, 2.2 * 70]])
    np.testing.assert_allclose(boxes_from_hand_size([[5.0, 6.0]], [80.0]), [[5, 6, 2.2 * 80]])


def test_metric_boxes_project_the_hand_size_at_depth():
    K = np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]])
    cams = [Camera(K=K, width=640, height=480), Camera(K=K, t=np.array([0.0, 0.0, 100.0]), width=640, height=480)]
    b = metric_boxes(Rig(cams), np.array([0.0, 0.0, 100.0]), hand_size=20.0)
    np.testing.assert_allclose(b, [[320, 240, 2.2 * 200], [320, 240, 2.2 * 100]])


def test_check_boxes():
    check_boxes([[-10, -10, 30]], (100, 80))  # partly outside: fine
    with pytest.raises(ValueError, match="outside"):
        check_boxes([[300, 40, 30]], (100, 80))
    with pytest.raises(ValueError, match="invalid"):
        check_boxes([[10, 10, 0]], (100, 80))
    with pytest.raises(ValueError, match="invalid"):
        check_boxes([[np.nan, 10, 5]], (100, 80))
