import numpy as np

from core.body import COCO19, occlusion_by_body
from core.bootstrap import triangulate_and_rank
from core.detect import hand_centers_from_body
from core.filters import filter_frames
from core.params import BootstrapParams
from core.relabel import finger_mask, reprojected_labels
from core.selection import select_candidates
from core.shadow_metrics import false_triangulations, simulated_finger_rejections
from core.skeleton import BONES, FINGERS
from core.triangulate import triangulate
from tests.conftest import ring_rig


def hand_track(F, rng, unit=100.0):
    """A hand-sized skeleton (cm) drifting slowly: realistic bone lengths and speeds."""
    base = np.zeros((21, 3))
    for p, c in BONES:
        base[c] = base[p] + rng.normal(0, 1.0, 3) + [0, 0, 2.5]
    drift = np.cumsum(rng.normal(0, 0.2, (F, 1, 3)), axis=0)
    return base[None] + drift


def observe(rig, X, rng, noise=0.7):
    x = rig.project(X) + rng.normal(0, noise, X.shape[:1] + (len(rig),) + X.shape[1:2] + (2,))
    return x, np.full(x.shape[:-1], 0.9)


def test_hand_center_rule():
    body = np.zeros((2, 19, 4))
    body[:, :, 3] = 1
    body[:, COCO19["r_elbow"], :3] = [0, 0, 0]
    body[:, COCO19["r_wrist"], :3] = [0, 0, 30]
    c = hand_centers_from_body(body, "right")
    np.testing.assert_allclose(c, [[0, 0, 34.5]] * 2)
    body[1, COCO19["r_wrist"], 3] = 0
    assert np.isnan(hand_centers_from_body(body)[1]).all()


def test_filters_pass_good_frames_and_name_the_bad_ones():
    rng = np.random.default_rng(0)
    rig = ring_rig(12, radius=250.0)  # centimetres, like Panoptic
    F = 30
    X = hand_track(F, rng)
    X[10, 8] += [0, 0, 9.0]  # a 9 cm fingertip bone: over the 5 cm limit and a velocity jump
    x, conf = observe(rig, X, rng)
    tri = triangulate(x, conf, rig)
    params = BootstrapParams()
    ff = filter_frames(tri, np.arange(F), params, unit_m=0.01)
    assert not ff.ok["bones"][10] and "bone" in ff.reason["bones"][10]
    assert not ff.ok["velocity"][10] and ff.ok["velocity"][9] and ff.ok["velocity"][11]
    good = np.delete(np.arange(F), 10)
    assert ff.passed[good].all()
    rec = ff.as_records()[10]
    assert rec["bones"]["ok"] is False and rec["inliers"]["ok"] is True and rec["inliers"]["value"] == 12
    # average inliers below 5: only 4 views see the hand
    conf2 = conf.copy()
    conf2[:, 4:] = 0.0
    ff2 = filter_frames(triangulate(x, conf2, rig), np.arange(F), params, unit_m=0.01)
    assert not ff2.ok["inliers"].any() and "average inliers 4.0" in ff2.reason["inliers"][0]


def test_select_best_per_window_then_n_best():
    scores = np.array([5, 9, 1, 7, 8, 2, 3, 10, 4, 6], float)
    passed = np.ones(10, bool)
    passed[7] = False
    fn = np.arange(10)
    sel = select_candidates(scores, passed, fn, window=3, n_best=10)
    # windows {0,1,2} -> 1, {3,4,5} -> 4, {6,7,8} -> 8 (7 failed), {9} -> 9; sorted by score
    assert list(sel) == [1, 4, 9, 8]
    assert list(select_candidates(scores, passed, fn, window=3, n_best=2)) == [1, 4]
    assert len(select_candidates(scores, np.zeros(10, bool), fn, 3, 5)) == 0


def test_n_best_default_is_100_per_3_minutes():
    p = BootstrapParams()
    assert p.n_best_for(5400) == 100 and p.n_best_for(60) == 2 and BootstrapParams(n_best=7).n_best_for(10) == 7


def test_labels_reproject_into_every_view_with_weights():
    rng = np.random.default_rng(1)
    rig = ring_rig(8, radius=250.0)
    X = hand_track(2, rng)
    X[1, 5] = np.nan
    occ = np.zeros((2, 8, 21), bool)
    occ[0, 3, 4] = True
    keep = finger_mask(np.array([[False, False, True, False, False], [False] * 5]))
    kp, w, vis = reprojected_labels(rig, X, occ, keep)
    assert kp.shape == (2, 8, 21, 2) and w.shape == (2, 8, 21)
    np.testing.assert_allclose(kp[0], rig.project(X[0]))
    assert w[0, 3, 4] == 0 and not vis[0, 3, 4] and w[0, 2, 4] == 1
    assert (w[0, :, list(FINGERS[2])] == 0).all() and (w[1, :, 5] == 0).all() and np.isnan(kp[1, :, 5]).all()


def test_simulated_reviewer_rejects_the_fingers_drawn_off():
    rng = np.random.default_rng(2)
    rig = ring_rig(8, radius=250.0)
    truth = hand_track(3, rng)
    gt2d = rig.project(truth)
    vis = np.ones(gt2d.shape[:-1], bool)
    X = truth.copy()
    X[0, FINGERS[1][3]] += [4.0, 0, 0]  # index tip 4 cm off: many px in every view
    X[1, 0] += [0, 3.0, 0]  # the wrist
    X[2, FINGERS[4][1]] = np.nan  # a pinky joint not triangulated
    vis[2, :, list(FINGERS[3])] = False  # the ring finger hidden in every view: nothing to judge
    X[2, FINGERS[3][0]] += [5.0, 0, 0]
    fingers, wrist = simulated_finger_rejections(rig, X, gt2d, vis, max_px=6.0)
    assert fingers.tolist() == [[False, True, False, False, False], [False] * 5,
                                [False, False, False, False, True]]
    assert wrist.tolist() == [False, True, False]
    ok, w_ok = simulated_finger_rejections(rig, truth, gt2d + rng.normal(0, 1.0, gt2d.shape), vis, max_px=6.0)
    assert not ok.any() and not w_ok.any()


def test_body_occlusion_blocks_rays_through_the_torso():
    rig = ring_rig(6, radius=250.0, distortion=(0, 0, 0, 0, 0))
    X = np.zeros((1, 21, 3))
    body = np.zeros((1, 19, 4))
    # a torso between camera 0 and the hand, 60 cm from the hand
    c0 = rig.centers[0]
    mid = c0 * 0.6
    body[0, COCO19["neck"]] = [*(mid + [0, 0, 30]), 1]
    body[0, COCO19["body_center"]] = [*(mid - [0, 0, 30]), 1]
    occ = occlusion_by_body(rig, X, body, 0.01, BootstrapParams())
    assert occ[0, 0].all()
    assert not occ[0, 3].any()  # the opposite camera is clear
    assert not occlusion_by_body(rig, X, None, 0.01, BootstrapParams()).any()


def test_round_on_arrays_and_false_triangulations():
    rng = np.random.default_rng(2)
    rig = ring_rig(10, radius=250.0)
    F = 40
    X = hand_track(F, rng)
    x, conf = observe(rig, X, rng)
    wrong = rng.random(x.shape[:-1]) < 0.2
    x[wrong] += rng.uniform(30, 80, (wrong.sum(), 2))
    res = triangulate_and_rank(x, conf, rig, np.arange(F), BootstrapParams(window=5, n_best=4), unit_m=0.01)
    assert len(res.queue) == 4 and res.filters.passed[res.queue].all()
    assert np.all(np.diff(res.scores[res.queue]) <= 0)
    gt = rig.project(X)
    bad, total = false_triangulations(rig, res.tri, gt, sigma=4.0)
    assert total > 0.8 * F * 21 and bad / total < 0.01  # per finger, 0.8⁴ of views are wholly right


def test_anatomy_filter_rejects_joints_behind_the_wrist():
    from core.filters import joints_behind_wrist

    rng = np.random.default_rng(1)
    rig = ring_rig(12, radius=250.0)
    F = 24
    X = hand_track(F, rng)
    axis = X[:, 9] - X[:, 0]
    # frame 7: the thumb tip folded back along the forearm, 0.8 palm lengths behind the wrist (consistent in all
    # views, so RANSAC accepts it)
    X[7, 4] = X[7, 0] - 0.8 * axis[7]
    depth = joints_behind_wrist(X)
    assert abs(depth[7] - 0.8) < 1e-9 and (np.delete(depth, 7) < 0).all()
    x, conf = observe(rig, X, rng)
    ff = filter_frames(triangulate(x, conf, rig), np.arange(F), BootstrapParams(), unit_m=0.01)
    assert not ff.ok["anatomy"][7] and "behind the wrist" in ff.reason["anatomy"][7]
    assert ff.ok["anatomy"][np.arange(F) != 7].all()
    # without a triangulated wrist the test has nothing to say (NaN passes)
    Y = X.copy()
    Y[:, 0] = np.nan
    assert np.isnan(joints_behind_wrist(Y)).all()
