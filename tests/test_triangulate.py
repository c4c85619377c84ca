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


def test_one_wrong_joint_leaves_the_fingers_other_joints_in_the_view(rig10):
    rng = np.random.default_rng(3)
    X = hands(1, rng, scale=0.08)
    x = rig10.project(X)
    view, joint = 4, FINGERS[1][2]  # index DIP wrong in view 4
    x[0, view, joint] += [24.0, -18.0]  # 30 px → finger mean error 7.5 px > σ
    conf = np.ones(x.shape[:-1])
    others = [j for j in FINGERS[1] if j != joint]
    tri = triangulate(x, conf, rig10, groups="fingers")
    assert tri.inliers[0, view, others].all() and not tri.inliers[0, view, joint]
    assert tri.inliers[0, view, list(FINGERS[2])].all()
    paper = triangulate(x, conf, rig10, groups="fingers", regate_joints=False)
    assert not paper.inliers[0, view, list(FINGERS[1])].any()  # the whole finger drops the view
    assert paper.inliers[0, view, list(FINGERS[2])].all()  # other fingers keep it
    by_point = triangulate(x, conf, rig10, groups="points")
    assert by_point.inliers[0, view, FINGERS[1][0]] and not by_point.inliers[0, view, joint]
    for t in (tri, paper):
        np.testing.assert_allclose(t.points3d, X, atol=1e-6)


def test_a_finger_off_as_a_whole_drops_its_view(rig10):
    rng = np.random.default_rng(9)
    X = hands(1, rng, scale=0.08)
    x = rig10.project(X)
    view, finger = 6, FINGERS[3]
    direction = np.array([0.6, 0.8])
    for j, off in zip(finger, (0.0, 3.5, 6.0, 9.0), strict=True):  # bent: base right, the rest off, one within σ
        x[0, view, j] += off * direction
    conf = np.ones(x.shape[:-1])
    tri = triangulate(x, conf, rig10)
    assert not tri.inliers[0, view, list(finger)].any()  # even the joint 3.5 px off, which points mode keeps
    assert triangulate(x, conf, rig10, groups="points").inliers[0, view, finger[1]]
    assert tri.inliers[0, view, list(FINGERS[2])].all()


def test_per_joint_candidates_keep_a_view_with_one_unsure_joint(rig10):
    rng = np.random.default_rng(10)
    X = hands(2, rng)
    x = rig10.project(X)
    conf = np.ones(x.shape[:-1])
    conf[:, :, FINGERS[0][3]] = 0.1  # the thumb tip below λ in every view
    x[1, 2, FINGERS[4][1]] = np.nan  # one little-finger joint missing in one view
    tri = triangulate(x, conf, rig10)
    assert tri.inliers[:, :, list(FINGERS[0][:3])].all() and not tri.valid[:, FINGERS[0][3]].any()
    assert tri.inliers[1, 2, [FINGERS[4][0], FINGERS[4][2], FINGERS[4][3]]].all()
    assert not tri.inliers[1, 2, FINGERS[4][1]]
    np.testing.assert_allclose(tri.points3d[:, [j for j in range(21) if j != FINGERS[0][3]]],
                               X[:, [j for j in range(21) if j != FINGERS[0][3]]], atol=1e-6)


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


# -- per-finger consensus, then per-joint re-gating ---------------------------------------------------------------
def hand_skeletons(F, rng, spread=0.1):
    """F sampled hands (F, 21, 3) in metres, randomly oriented, centred within ±spread of the origin."""
    from core.synth.hand import HandShape, forward_kinematics, sample_pose

    out = np.empty((F, 21, 3))
    for f in range(F):
        shape = HandShape.sample(rng)
        joints = forward_kinematics(shape, sample_pose(rng, shape=shape)).joints / 100.0
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        out[f] = (joints - joints.mean(0)) @ q.T + rng.uniform(-spread, spread, 3)
    return out


def joint_outliers(x, rng, share=0.35):
    """Independent outliers: half anywhere in the image, half 12–80 px off (a joint on the wrong finger)."""
    bad = rng.random(x.shape[:-1]) < share
    n = int(bad.sum())
    ang, r = rng.uniform(0, 2 * np.pi, n), rng.uniform(12.0, 80.0, n)
    near = x[bad] + np.stack([np.cos(ang), np.sin(ang)], -1) * r[:, None]
    x[bad] = np.where((rng.random(n) < 0.5)[:, None], rng.uniform([0, 0], [1920, 1080], (n, 2)), near)
    return bad


def finger_errors(x, rng, share=0.35):
    """Finger-correlated errors: a finger in a view shifted rigidly by 5–40 px, or bent about its base by 10–45°."""
    F, V = x.shape[:2]
    fingers = np.array(FINGERS)
    hit = rng.random((F, V, 5)) < share
    shift = rng.random((F, V, 5)) < 0.5
    ang = rng.uniform(0, 2 * np.pi, (F, V, 5))
    off = np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(5.0, 40.0, (F, V, 5, 1))
    b = np.radians(rng.uniform(10.0, 45.0, (F, V, 5)) * rng.choice([-1.0, 1.0], (F, V, 5)))[..., None]
    pts = x[:, :, fingers]
    rel = pts - pts[:, :, :, :1]
    bent = pts[:, :, :, :1] + np.stack([np.cos(b) * rel[..., 0] - np.sin(b) * rel[..., 1],
                                        np.sin(b) * rel[..., 0] + np.cos(b) * rel[..., 1]], -1)
    x[:, :, fingers] = np.where(hit[..., None, None], np.where(shift[..., None, None], pts + off[:, :, :, None], bent),
                                pts)
    bad = np.zeros(x.shape[:-1], bool)
    bad[:, :, fingers] = hit[..., None] & (shift[..., None] | (np.arange(4) > 0))
    return bad


def hand_data(V, errors, noise=1.5, distortion=(-0.1, 0.02, 0.001, -0.001, 0.0), spread=0.1, F=100, seed=0):
    rng = np.random.default_rng(seed)
    rig = ring_rig(V, distortion=distortion, seed=seed)
    X = hand_skeletons(F, rng, spread)
    clean = rig.project(X)
    x = clean + rng.normal(0, noise, clean.shape)
    x_right = x.copy()
    bad = errors(x, rng)
    conf = np.where(bad, rng.uniform(0.0, 0.6, bad.shape), rng.uniform(0.3, 1.0, bad.shape))
    if errors is finger_errors:  # as sure of a misplaced finger as of a right one: only geometry can tell
        conf = rng.uniform(0.3, 1.0, bad.shape)
    x[~np.all((clean >= 0) & (clean <= [1919, 1079]), axis=-1)] = np.nan
    bad &= ~(np.linalg.norm(x - x_right, axis=-1) <= 4.0)  # moved within σ: as right as the noise allows
    return rig, X, x, conf, bad


def scores(tri, X, x, conf, bad, rig):
    """untriangulated share where points mode triangulates, median error / true-inlier fit, true-inlier recall,
    share of the inliers that an error moved more than σ."""
    points = triangulate(x, conf, rig, groups="points")
    oracle = triangulate(np.where(bad[..., None], np.nan, x), np.ones(bad.shape), rig, groups="points", sigma=1e6)
    both = tri.valid & oracle.valid
    err = np.linalg.norm(tri.points3d - X, axis=-1)[both]
    oerr = np.linalg.norm(oracle.points3d - X, axis=-1)[both]
    true_inl = np.all(np.isfinite(x), -1) & (conf > 0.2) & ~bad
    return dict(untri=np.mean(~tri.valid[points.valid]), ratio=np.median(err) / np.median(oerr),
                recall=np.mean(tri.inliers[true_inl]), false=np.mean(bad[tri.inliers]))


def test_independent_joint_outliers_31_views_keep_good_joints():
    rig, X, x, conf, bad = hand_data(31, joint_outliers)
    s = scores(triangulate(x, conf, rig), X, x, conf, bad, rig)
    assert s["untri"] <= 0.01
    assert s["ratio"] <= 1.15
    assert s["recall"] > 0.95 and s["false"] < 0.002


def test_independent_joint_outliers_8_views_as_good_as_every_pair():
    rig, X, x, conf, bad = hand_data(8, joint_outliers, seed=1)
    s = scores(triangulate(x, conf, rig), X, x, conf, bad, rig)
    every = scores(triangulate(x, conf, rig, max_hypotheses=4 * 28), X, x, conf, bad, rig)
    assert s["untri"] <= 0.01 and s["ratio"] <= 1.15
    assert s["untri"] <= every["untri"] and s["ratio"] <= every["ratio"] * 1.005 and s["recall"] >= every["recall"]


@pytest.mark.parametrize("V", [31, 8])
def test_finger_correlated_errors_as_good_as_the_whole_finger_gate(V):
    rig, X, x, conf, bad = hand_data(V, finger_errors, seed=2)
    s = scores(triangulate(x, conf, rig), X, x, conf, bad, rig)
    before = scores(triangulate(x, conf, rig, regate_joints=False), X, x, conf, bad, rig)
    assert s["ratio"] <= before["ratio"] * 1.01 and s["false"] <= before["false"] + 0.005
    assert s["untri"] <= max(before["untri"], 0.01)
    assert s["recall"] >= before["recall"] + 0.02  # a bent finger's base joint stays, a far-off joint leaves alone


def test_distortion_and_2px_noise_refit_widens_where_sigma_is_tight():
    rig, X, x, conf, bad = hand_data(31, joint_outliers, noise=2.0, distortion=(-0.3, 0.1, 0.002, -0.001, 0.0),
                                     spread=0.4, seed=3)
    tri = triangulate(x, conf, rig)
    s = scores(tri, X, x, conf, bad, rig)
    assert s["untri"] <= 0.01 and s["ratio"] <= 1.15
    assert 4.0 < tri.fit_gate <= 8.0  # σ cuts ~13 % of true inliers at 2 px noise: the refit's gate widens
    fit_true = np.mean(tri.fit_views[np.all(np.isfinite(x), -1) & (conf > 0.2) & ~bad])
    assert fit_true > s["recall"] + 0.05
    # the inliers (Eq. 7, the filters) are still the views within σ of the returned point: the joint's own
    # residual, or its finger's mean residual (the paper's rule)
    finger_mean = np.stack([tri.residuals[:, :, list(f)].mean(-1) for f in FINGERS], -1).repeat(4, axis=-1)
    within = tri.residuals < 4.0
    within[:, :, 1:] |= finger_mean < 4.0
    assert tri.inliers.sum() > 0.8 * np.sum(np.isfinite(x).all(-1) & (conf > 0.2) & ~bad)
    assert np.all(within[tri.inliers])
    assert np.all(tri.inliers <= tri.fit_views)
    np.testing.assert_array_equal(tri.n_inliers, tri.inliers.sum(axis=1))
    sub = tri.frames(np.arange(3))
    assert sub.fit_views.shape == (3, 31, 21) and sub.fit_gate == tri.fit_gate


def test_distortion_and_2px_noise_8_views():
    rig, X, x, conf, bad = hand_data(8, joint_outliers, noise=2.0, distortion=(-0.3, 0.1, 0.002, -0.001, 0.0),
                                     spread=0.4, seed=4)
    s = scores(triangulate(x, conf, rig), X, x, conf, bad, rig)
    points = scores(triangulate(x, conf, rig, groups="points"), X, x, conf, bad, rig)
    assert s["untri"] <= 0.01 and s["ratio"] <= min(1.15, points["ratio"])


def test_no_widening_where_sigma_is_ample(rig10):
    rng = np.random.default_rng(8)
    X = hand_skeletons(40, rng)
    x = rig10.project(X) + rng.normal(0, 0.5, (40, 10, 21, 2))
    tri = triangulate(x, np.ones(x.shape[:-1]), rig10)
    assert tri.fit_gate == 4.0
    np.testing.assert_array_equal(tri.fit_views, tri.inliers)
