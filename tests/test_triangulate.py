import numpy as np
import pytest
from scipy.optimize import least_squares

from core.camera import Camera, Rig
from core.skeleton import FINGERS
from core.triangulate import dlt, triangulate, triangulate_dlt
from tests.conftest import ring_rig


def hands(F, rng, scale=0.1):
    return rng.uniform(-scale, scale, (F, 21, 3))


@pytest.mark.parametrize("groups", ["points", "fingers"])
def test_clean_round_trip_is_identity(rig10, groups):
    rng = np.random.default_rng(0)
    X = hands(6, rng)
    x = rig10.project(X)
    tri = triangulate(x, np.ones(x.shape[:-1]), rig10, groups=groups)
    np.testing.assert_allclose(tri.points3d, X, atol=1e-7)
    assert tri.inliers.all() and (tri.n_inliers == 10).all()
    assert np.nanmax(tri.reproj_error) < 1e-4 and np.nanmax(tri.residuals) < 1e-4


def test_dlt_weights_drop_views(rig10):
    X = np.array([[0.05, -0.02, 0.03]])
    u = rig10.undistort_pixels(rig10.project(X))[:, 0]  # (V, 2)
    u_bad = u.copy()
    u_bad[3] += 300
    w = np.ones(10)
    w[3] = 0
    np.testing.assert_allclose(dlt(u_bad, rig10.P, w), X[0], atol=1e-8)
    assert np.all(np.isnan(dlt(u_bad, rig10.P, np.eye(10)[0])))  # one view is not enough
    np.testing.assert_allclose(triangulate_dlt(rig10.project(X)[None], rig10)[0], X, atol=1e-8)


def test_ransac_recovers_truth_with_40_percent_outliers():
    rig = ring_rig(12)
    rng = np.random.default_rng(1)
    F = 40
    X = hands(F, rng)
    x = rig.project(X) + rng.normal(0, 1.0, (F, 12, 21, 2))
    bad = rng.random((F, 12, 21)) < 0.4
    x[bad] = rng.uniform([0, 0], [1920, 1080], (bad.sum(), 2))
    conf = np.full((F, 12, 21), 0.9)  # outliers are as confident as inliers: only geometry can tell
    tri = triangulate(x, conf, rig, groups="points")
    err = np.linalg.norm(tri.points3d - X, axis=-1)
    enough = (~bad).sum(axis=1) >= 3
    assert np.mean(err[enough] < 0.005) > 0.99
    inl = tri.inliers[:, :, :]
    assert np.mean(inl[bad]) < 0.01  # outliers almost never accepted
    assert np.mean(inl[~bad]) > 0.9


def test_confidence_threshold_excludes_views(rig10):
    rng = np.random.default_rng(2)
    X = hands(3, rng)
    x = rig10.project(X)
    conf = np.ones(x.shape[:-1])
    conf[:, :8] = 0.1  # only 2 views above λ
    tri = triangulate(x, conf, rig10, groups="points", min_inliers=3)
    assert np.all(np.isnan(tri.points3d)) and not tri.inliers.any()
    tri2 = triangulate(x, conf, rig10, groups="points", min_inliers=2)
    np.testing.assert_allclose(tri2.points3d, X, atol=1e-6)
    assert not tri2.inliers[:, :8].any()


def test_finger_grouping_rejects_view_with_one_wrong_joint(rig10):
    rng = np.random.default_rng(3)
    X = hands(1, rng, scale=0.08)
    x = rig10.project(X)
    view, joint = 4, FINGERS[1][2]  # index DIP wrong in view 4
    x[0, view, joint] += [12.0, -9.0]  # 15 px: the other 3 index joints are right → mean 3.75 px < σ ... so push more
    x[0, view, joint] += [12.0, -9.0]  # 30 px → finger mean error 7.5 px > σ
    conf = np.ones(x.shape[:-1])
    by_finger = triangulate(x, conf, rig10, groups="fingers")
    assert not by_finger.inliers[0, view, list(FINGERS[1])].any()  # the whole finger drops the view
    assert by_finger.inliers[0, view, list(FINGERS[2])].all()  # other fingers keep it
    by_point = triangulate(x, conf, rig10, groups="points")
    assert by_point.inliers[0, view, FINGERS[1][0]] and not by_point.inliers[0, view, joint]
    np.testing.assert_allclose(by_finger.points3d, X, atol=1e-6)


def test_refinement_reaches_the_least_squares_optimum():
    rig = ring_rig(8, distortion=(-0.3, 0.1, 0.002, -0.001, 0.0))
    rng = np.random.default_rng(4)
    X = hands(5, rng)
    x = rig.project(X) + rng.normal(0, 2.0, (5, 8, 21, 2))
    tri = triangulate(x, np.ones(x.shape[:-1]), rig, groups="points", sigma=50.0)
    for f in range(2):
        for p in range(0, 21, 5):
            views = np.flatnonzero(tri.inliers[f, :, p])

            def resid(Xp, f=f, p=p, views=views):
                return (rig.project(Xp[None])[views, 0] - x[f, views, p]).ravel()

            opt = least_squares(resid, X[f, p], xtol=1e-14, ftol=1e-14).x
            c_opt = np.sum(resid(opt) ** 2)
            c_ours = np.sum(resid(tri.points3d[f, p]) ** 2)
            assert c_ours <= c_opt * (1 + 1e-4) + 1e-9


def test_score_is_sum_of_inlier_confidences(rig10):
    rng = np.random.default_rng(5)
    X = hands(2, rng)
    x = rig10.project(X)
    conf = rng.uniform(0.3, 1.0, x.shape[:-1])
    tri = triangulate(x, conf, rig10)
    np.testing.assert_allclose(tri.score(conf), conf.sum(axis=(1, 2)))


def test_non_finite_detections_are_missing_views(rig10):
    rng = np.random.default_rng(6)
    X = hands(2, rng)
    x = rig10.project(X)
    x[0, :3, 0] = np.nan
    x[1, 5, 2] = np.inf
    conf = np.ones(x.shape[:-1])
    conf[0, 4, 1] = np.nan
    tri = triangulate(x, conf, rig10, groups="points")
    np.testing.assert_allclose(tri.points3d, X, atol=1e-6)
    assert not tri.inliers[0, :3, 0].any() and not tri.inliers[1, 5, 2] and not tri.inliers[0, 4, 1]
    x[0, :9, 7] = np.nan  # one view left → NaN for that point only
    tri = triangulate(x, conf, rig10, groups="points")
    assert np.all(np.isnan(tri.points3d[0, 7])) and np.isnan(tri.reproj_error[0, 7])
    assert np.isfinite(tri.points3d[0, 8]).all()


def test_bad_inputs_raise_clear_errors(rig10):
    x = np.zeros((2, 10, 21, 2))
    c = np.ones((2, 10, 21))
    with pytest.raises(ValueError, match=r"\(F, V, P, 2\)"):
        triangulate(x[0], c, rig10)
    with pytest.raises(ValueError, match="conf"):
        triangulate(x, c[:, :5], rig10)
    with pytest.raises(ValueError, match="9 cameras"):
        triangulate(x, c, rig10[:9])
    with pytest.raises(ValueError, match="P = 21"):
        triangulate(x[:, :, :5], c[:, :, :5], rig10, groups="fingers")
    with pytest.raises(ValueError, match="groups"):
        triangulate(x, c, rig10, groups="hands")
    with pytest.raises(ValueError, match="sigma"):
        triangulate(x, c, rig10, sigma=0)
    cams = list(rig10)
    cams[2] = Camera(np.zeros((3, 3)), cams[2].R, cams[2].t, name="broken")
    with pytest.raises(ValueError, match="broken"):
        triangulate(x, c, Rig(cams))
    cams[2] = Camera(rig10[2].K, rig10[2].R, [np.inf, 0, 0], name="inf")
    with pytest.raises(ValueError, match="non-finite"):
        triangulate(x, c, cams)


def test_any_number_of_points_and_a_plain_camera_list():
    rig = ring_rig(5)
    rng = np.random.default_rng(7)
    X = rng.uniform(-0.1, 0.1, (3, 4, 3))
    tri = triangulate(rig.project(X), np.ones((3, 5, 4)), list(rig), groups="points")
    np.testing.assert_allclose(tri.points3d, X, atol=1e-6)
