import cv2
import numpy as np
import pytest

from core.camera import Camera, Rig, intrinsics, look_at, matrix_to_rodrigues, rodrigues_to_matrix
from tests.conftest import ring_rig


def _camera(dist=(-0.25, 0.08, 0.001, -0.002, 0.01)):
    R, t = look_at([2.0, 0.5, 0.3], [0, 0, 0])
    return Camera(intrinsics(1400, 1920, 1080), R, t, dist, 1920, 1080, "a")


def test_projection_matches_opencv():
    cam = _camera()
    X = np.random.default_rng(0).normal(size=(200, 3)) * 0.2
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(cam.project(X), ref[:, 0], atol=1e-8)


@pytest.mark.parametrize("dist", [(-0.25, 0.08, 0.001, -0.002, 0.01), (-0.4, 0.2, 0.002, 0.001, -0.05),
                                  (0.3, 0.1, 0, 0, 0), (0, 0, 0, 0, 0)])
def test_undistort_distort_round_trip(dist):
    cam = _camera(dist)
    rng = np.random.default_rng(1)
    px = np.stack([rng.uniform(0, 1920, 2000), rng.uniform(0, 1080, 2000)], -1)
    ideal = cam.undistort_pixels(px)
    np.testing.assert_allclose(cam.distort_pixels(ideal), px, atol=1e-5)
    # OpenCV's own undistortion (fixed-point, 5 iterations by default) agrees away from the strong corners.
    centre = np.linalg.norm(px - [960, 540], axis=-1) < 500
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K)[:, 0]
    np.testing.assert_allclose(ideal[centre], ref[centre], atol=0.05)


def test_rays_pass_through_points_and_centre():
    cam = _camera()
    X = np.random.default_rng(2).normal(size=(50, 3)) * 0.2
    rig = Rig([cam])  # the rays the triangulation casts: undistorted once, then turned into the world
    origin, d = cam.center, rig.normalized_to_rays(rig.normalized_undistorted(cam.project(X)[None]))[0]
    np.testing.assert_allclose(origin, cam.center)
    v = X - origin
    dist_to_ray = np.linalg.norm(v - np.sum(v * d, -1, keepdims=True) * d, axis=-1)
    assert dist_to_ray.max() < 1e-9


def test_rig_is_vectorised_over_views():
    rig = ring_rig(7)
    X = np.random.default_rng(3).normal(size=(4, 21, 3)) * 0.1
    x = rig.project(X)
    assert x.shape == (4, 7, 21, 2)
    for v, cam in enumerate(rig):
        np.testing.assert_allclose(x[:, v], cam.project(X), atol=1e-9)


def test_behind_camera_is_nan():
    cam = _camera((0, 0, 0, 0, 0))
    behind = cam.center + 2 * (cam.center - np.zeros(3))
    assert np.all(np.isnan(cam.project(behind[None])))


def test_rodrigues_round_trip_matches_opencv():
    rng = np.random.default_rng(4)
    for _ in range(20):
        r = rng.normal(size=3)
        r *= rng.uniform(0, np.pi) / np.linalg.norm(r)
        R = rodrigues_to_matrix(r)
        np.testing.assert_allclose(R, cv2.Rodrigues(r)[0], atol=1e-12)
        np.testing.assert_allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=1e-9)
    R = rodrigues_to_matrix(np.array([0, 0, np.pi]))
    np.testing.assert_allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=1e-9)


def test_validate_rejects_bad_cameras():
    good = _camera()
    with pytest.raises(ValueError, match="focal"):
        Camera(np.zeros((3, 3)), good.R, good.t).validate()
    with pytest.raises(ValueError, match="non-finite"):
        Camera(good.K, good.R, [np.nan, 0, 0]).validate()
    with pytest.raises(ValueError, match="rotation"):
        Camera(good.K, good.R * 2, good.t).validate()
    with pytest.raises(ValueError, match="distortion"):
        Camera(good.K, dist=np.zeros(8))


def test_scaled_camera_projects_scaled_pixels():
    cam = _camera()
    X = np.random.default_rng(5).normal(size=(30, 3)) * 0.2
    half = cam.scaled(0.5)
    np.testing.assert_allclose(half.project(X), (cam.project(X) + 0.5) * 0.5 - 0.5, atol=1e-9)
    assert (half.width, half.height) == (960, 540)


def test_rig_needs_cameras():
    with pytest.raises(ValueError):
        Rig([])
