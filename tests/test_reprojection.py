"""core.reprojection: the one reprojection error, its NaN rule, and agreement with the formulas it replaced."""

import warnings

import cv2
import numpy as np

from core.camera import Camera, Rig, intrinsics
from core.filters import filter_frames
from core.params import BootstrapParams
from core.reprojection import mean_error, median_per_view, pixel_distance, reprojection_error
from core.shadow_metrics import false_triangulations, simulated_finger_rejections
from core.skeleton import FINGERS
from core.triangulate import Triangulation, triangulate
from tests.conftest import ring_rig
from tests.test_bootstrap import hand_track, observe


def two_cameras() -> Rig:
    """f = 100 px, principal point (50, 50); camera 0 at the origin, camera 1 one unit along +x, both along +z."""
    K = intrinsics(100.0, 101, 101)
    return Rig([Camera(K, width=101, height=101), Camera(K, t=[-1.0, 0.0, 0.0], width=101, height=101)])


def test_known_geometry_vectorised_over_frames_and_views():
    rig = two_cameras()
    X = np.array([[[1.0, 2.0, 10.0]], [[0.0, 0.0, 5.0]]])  # (F=2, P=1, 3)
    # frame 0 projects to (60, 70) and (50, 70); frame 1 to (50, 50) and (30, 50)
    obs = np.array([[[[63.0, 74.0]], [[50.0, 70.0]]], [[[50.0, 50.0]], [[30.0, 38.0]]]])  # (F, V, P, 2)
    err = reprojection_error(rig, X, obs)
    assert err.shape == (2, 2, 1)
    np.testing.assert_allclose(err[..., 0], [[5.0, 0.0], [0.0, 12.0]], atol=1e-12)
    # one 3D hand against a stack of observation sets broadcasts too
    np.testing.assert_allclose(reprojection_error(rig, X[0], obs)[:, :, 0],
                               [[5.0, 0.0], [np.hypot(10, 20), np.hypot(20, 32)]])


def test_distortion_is_included_as_opencv_projects():
    rig = ring_rig(4, distortion=(-0.25, 0.08, 0.001, -0.002, 0.01))
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.2, 0.2, (7, 3))
    obs = rig.project(X) + rng.normal(0, 3.0, (4, 7, 2))
    want = np.stack([np.linalg.norm(cv2.projectPoints(X, cv2.Rodrigues(c.R)[0], c.t, c.K, c.dist)[0][:, 0] - o,
                                    axis=-1) for c, o in zip(rig, obs, strict=True)])
    np.testing.assert_allclose(reprojection_error(rig, X, obs), want, rtol=1e-9, atol=1e-9)


def test_nan_rule_missing_is_nan_never_zero():
    rig = two_cameras()
    X = np.array([[1.0, 2.0, 10.0], [np.nan, 0.0, 5.0], [0.0, 0.0, -5.0], [0.0, 0.0, 5.0]])  # (P=4, 3)
    obs = rig.project(np.where(np.isfinite(X), X, 0.0))  # exact wherever a projection exists
    obs[0, 3] = [np.nan, 50.0]  # a missing observation
    obs[1, 3] = [np.inf, 50.0]  # a non-finite one is missing too
    obs[:, 2] = [50.0, 50.0]  # point 2 is behind both cameras: no projection
    err = reprojection_error(rig, X, obs)
    np.testing.assert_allclose(err[:, 0], 0.0, atol=1e-12)  # exact observations: 0
    assert np.isnan(err[:, 1]).all()  # missing point
    assert np.isnan(err[:, 2]).all()  # behind the camera
    assert np.isnan(err[:, 3]).all()  # missing observations
    assert np.isnan(pixel_distance([np.inf, 0.0], [np.inf, 0.0])) and np.isnan(pixel_distance([1.0, 2.0], [np.nan, 2]))


def test_summaries_skip_nan_and_are_nan_where_nothing_is_left():
    err = np.array([[[1.0, np.nan], [3.0, np.nan], [np.nan, np.nan]]])  # (F=1, V=3, P=2)
    inl = np.array([[[True, True], [False, True], [True, True]]])
    np.testing.assert_array_equal(mean_error(err), [[2.0, np.nan]])
    np.testing.assert_array_equal(mean_error(err, inl), [[1.0, np.nan]])  # per joint over the inlier views
    np.testing.assert_array_equal(mean_error(np.array([[2.0, np.nan, 4.0]]), axis=-1), [3.0])
    np.testing.assert_array_equal(median_per_view(err[0]), [1.0, 3.0, np.nan])
    stack = np.concatenate([err, [[[5.0, 7.0], [np.nan, 1.0], [np.nan, np.nan]]]])  # (N=2, V, P)
    np.testing.assert_array_equal(median_per_view(stack), [5.0, 2.0, np.nan])  # each camera over N and P


# -- agreement with the formulas the call sites used before ------------------------------------------------------
def synthetic_round(seed=2, F=30, V=10):
    """A hand track in a 10-view ring (cm), with 20 % of the detections 30–80 px off and one view missing."""
    rng = np.random.default_rng(seed)
    rig = ring_rig(V, radius=250.0)
    X = hand_track(F, rng)
    x, conf = observe(rig, X, rng)
    wrong = rng.random(x.shape[:-1]) < 0.2
    x[wrong] += rng.uniform(30, 80, (wrong.sum(), 2))
    x[:, 3, FINGERS[2]] = np.nan
    return rig, X, x, conf, triangulate(x, conf, rig)


def test_triangulation_residuals_are_the_reprojection_error():
    rig, _, x, _, tri = synthetic_round()
    # before: the distance of the Gauss–Newton reprojections to the detections, NaN where failed or missing
    proj = np.stack([cv2.projectPoints(np.where(tri.valid[..., None], tri.points3d, 0.0).reshape(-1, 3),
                                       cv2.Rodrigues(c.R)[0], c.t, c.K, c.dist)[0].reshape(len(x), -1, 2)
                     for c in rig], axis=1)
    old = np.where(np.all(np.isfinite(x), -1) & tri.valid[:, None], np.linalg.norm(proj - x, axis=-1), np.nan)
    np.testing.assert_allclose(tri.residuals, old, rtol=1e-7, atol=1e-7, equal_nan=True)
    n = tri.inliers.sum(axis=1)
    old_mean = np.where(tri.valid, np.sum(np.where(tri.inliers, old, 0.0), axis=1) / np.maximum(n, 1), np.nan)
    np.testing.assert_allclose(tri.reproj_error, old_mean, rtol=1e-7, atol=1e-7, equal_nan=True)
    assert np.isnan(tri.residuals[:, 3, FINGERS[2]]).all()  # the missing view: NaN, never 0


def test_shadow_mode_counts_agree_with_the_old_formulas():
    rig, X, _, _, tri = synthetic_round()
    gt = rig.project(X)
    gt[:5, :, 0] = np.nan  # some truth unknown
    # before: points filled with 0 before projecting, then masked
    valid = tri.valid
    err = np.linalg.norm(rig.project(np.where(valid[..., None], tri.points3d, 0.0)) - gt, axis=-1)
    use = tri.inliers & np.isfinite(err)
    n = use.sum(axis=1)
    judged = valid & (n > 0)
    mean_err = np.where(use, err, 0.0).sum(axis=1) / np.maximum(n, 1)
    old = int((judged & (mean_err > 4.0)).sum()), int(judged.sum())
    assert false_triangulations(rig, tri, gt, 4.0) == old and old[1] > 0

    pts = tri.points3d.copy()
    pts[1, FINGERS[1][3]] += [4.0, 0, 0]
    vis = np.ones(gt.shape[:-1], bool)
    vis[2, :, list(FINGERS[3])] = False
    e = np.linalg.norm(rig.project(np.where(np.isfinite(pts), pts, 0.0)) - gt, axis=-1)
    e = np.where(np.isfinite(pts).all(-1)[:, None, :], e, np.inf)
    e = np.where(vis & np.isfinite(gt).all(-1), e, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        worst = np.stack([e[..., 0]] + [np.nanmax(e[..., list(ch)], axis=-1) for ch in FINGERS], axis=-1)
        wrong = np.nan_to_num(np.nanmedian(worst, axis=1), nan=0.0) > 6.0
    fingers, wrist = simulated_finger_rejections(rig, pts, gt, vis, 6.0)
    np.testing.assert_array_equal(fingers, wrong[:, 1:])
    np.testing.assert_array_equal(wrist, wrong[:, 0])
    assert fingers[1, 1]


def test_average_error_filter_skips_a_missing_error_instead_of_counting_it_as_zero():
    rig, _, _, _, tri = synthetic_round()
    params = BootstrapParams()
    ff = filter_frames(tri, np.arange(len(tri.points3d)), params, unit_m=0.01)
    valid = tri.valid
    old = np.nansum(np.where(valid, tri.reproj_error, 0.0), 1) / np.maximum(valid.sum(1), 1)
    np.testing.assert_allclose(ff.value["reproj"], old, rtol=1e-12)  # the same wherever every error is known
    # A triangulated joint whose error is unknown (NaN) counted as a perfect 0 before, pulling the average down;
    # now the average is over the known errors.
    err = tri.reproj_error.copy()
    err[0, 1:] = np.nan
    err[0, 0] = 6.0
    holed = Triangulation(tri.points3d, tri.inliers, err, tri.n_inliers, tri.residuals)
    ff = filter_frames(holed, np.arange(len(err)), params, unit_m=0.01)
    assert ff.value["reproj"][0] == 6.0 and not ff.ok["reproj"][0]


def test_per_view_medians_agree_with_the_ui_formulas():
    _, _, _, _, tri = synthetic_round()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        frame_old = np.nanmedian(tri.residuals[0], axis=1)  # the Verify view's per-view residual
        res = tri.residuals
        camera_old = np.nanmedian(res.transpose(1, 0, 2).reshape(res.shape[1], -1), axis=1)  # the Dashboard's
    np.testing.assert_array_equal(median_per_view(tri.residuals[0]), frame_old)
    np.testing.assert_array_equal(median_per_view(tri.residuals), camera_old)


def test_theory_reference_counter_inliers_as_before():
    import core.theory.montecarlo as tmc

    rig = tmc.dome_rig(6, 368)
    x = tmc.random_detections(rig, 400, np.random.default_rng(0))  # (m, V, 2)
    ia, ib = np.triu_indices(len(rig), 1)
    c0 = rig.centers.mean(axis=0)
    s0 = float(np.sqrt(np.mean(np.sum((rig.centers - c0) ** 2, axis=1))))
    Pn = rig.K @ np.concatenate([rig.R, (rig.t + np.einsum("vij,j->vi", rig.R, c0))[:, :, None] / s0], axis=2)
    rows = x[..., :, None] * Pn[None, :, 2:3, :] - Pn[None, :, :2, :]
    Xh = np.linalg.svd(np.concatenate([rows[:, ia], rows[:, ib]], axis=2))[2][..., -1, :]  # (m, C, 4)
    # and a point behind camera 0 (beyond it, seen from the dome's centre), projected onto each detection in view 0
    behind = np.append(2.0 * (rig.centers[0] - c0) / s0, 1.0)
    Xh = np.concatenate([Xh, np.broadcast_to(-behind, (len(x), 1, 4))], axis=1)  # sign: homogeneous, either way
    x[:, 0] = rig.project(c0[None])[0, 0]  # where its mirror image through the camera centre, the dome's centre, lies
    # before: homogeneous projection, in front of the camera by the sign of the homogeneous depth
    h = np.einsum("vij,mcj->mcvi", Pn, Xh)
    with np.errstate(divide="ignore", invalid="ignore"):
        old = (h[..., 2] * np.sign(Xh[..., 3])[..., None] > 0) & (
            np.linalg.norm(h[..., :2] / h[..., 2:3] - x[:, None], axis=-1) < 8.0)
        X = Xh[..., :3] / Xh[..., 3:4] * s0 + c0
        new = reprojection_error(rig, X, x[:, :, None]).transpose(0, 2, 1) < 8.0
    np.testing.assert_array_equal(new, old)
    assert old.any() and not old.all() and not new[:, -1, 0].any()
