"""Crop priors: each view's box and angle from a neighbouring frame's 3D hand or from the forearm."""

import numpy as np

from core.crop import apply_affine, crop_matrices, metric_boxes, tight_boxes
from core.crop_priors import forearm_angles, priors_from_hands, upright_angle, view_priors
from tests.conftest import ring_rig

HAND_SIZE, SCALE = 0.2, 2.2


def a_hand(rng, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A plausible 3D hand (21, 3) in metres: wrist, then four joints per finger fanning out along a random axis."""
    up = rng.normal(size=3)
    up /= np.linalg.norm(up)
    side = np.cross(up, rng.normal(size=3))
    side /= np.linalg.norm(side)
    X = [np.zeros(3)]
    for f in range(5):
        base = 0.09 * up + (f - 2) * 0.02 * side
        X += [base + k * 0.025 * up for k in range(4)]
    X = np.array(X)
    return X + np.asarray(centre)


def cropped(points, box, angle):
    M = crop_matrices(box[None], 224, angle_deg=np.array([angle]))
    return apply_affine(M, points[None])[0]


def test_upright_angle_turns_each_direction_up():
    d = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, -1.0], [0.0, 0.0], [np.nan, 1.0]])
    a = upright_angle(d)
    assert np.isnan(a[4:]).all()
    for di, ai in zip(d[:4], a[:4], strict=True):
        u = cropped(np.array([[0.0, 0.0], di * 10]), np.array([0.0, 0.0, 100.0]), ai)
        v = u[1] - u[0]
        assert np.allclose(v / np.linalg.norm(v), [0.0, -1.0], atol=1e-9)


def test_a_hand_prior_centres_each_view_on_the_hand_and_turns_wrist_to_middle_mcp_up():
    rng = np.random.default_rng(1)
    rig = ring_rig(8, distortion=(0, 0, 0, 0, 0))
    X = a_hand(rng)
    boxes, angles = priors_from_hands(rig, X[None], HAND_SIZE, SCALE)
    assert boxes.shape == (1, 8, 3) and angles.shape == (1, 8)
    uv = rig.project(X)  # (V, 21, 2)
    ok = np.isfinite(angles[0])
    assert ok.sum() >= 6
    for v in np.flatnonzero(ok):
        tb = tight_boxes(uv[v][None])[0]
        assert np.allclose(boxes[0, v, :2], (tb[:2] + tb[2:]) / 2)
        c = cropped(uv[v], boxes[0, v], angles[0, v])
        d = c[9] - c[0]
        assert np.allclose(d / np.linalg.norm(d), [0.0, -1.0], atol=1e-6)
    side = metric_boxes(rig, X.mean(axis=0)[None], HAND_SIZE, SCALE)[0, :, 2]
    assert np.allclose(boxes[0, :, 2], side)


def test_a_hand_prior_falls_back_on_the_mcps_and_stays_silent_where_it_knows_nothing():
    rng = np.random.default_rng(2)
    rig = ring_rig(6, distortion=(0, 0, 0, 0, 0))
    X = a_hand(rng)
    no_middle = X.copy()
    no_middle[9] = np.nan
    no_wrist = X.copy()
    no_wrist[0] = np.nan
    boxes, angles = priors_from_hands(rig, np.stack([X, no_middle, no_wrist, np.full_like(X, np.nan)]), HAND_SIZE,
                                      SCALE)
    mcp = rig.project(X)[:, [5, 13, 17]].mean(axis=1) - rig.project(X)[:, 0]  # the finite MCPs
    assert np.allclose(angles[1], upright_angle(mcp), equal_nan=True)
    assert np.isnan(angles[2]).all() and np.isfinite(boxes[2]).all()  # a box, but no direction without the wrist
    assert np.isnan(angles[3]).all() and np.isnan(boxes[3]).all()


def test_a_direction_along_the_optical_axis_gives_no_angle():
    rig = ring_rig(4, distortion=(0, 0, 0, 0, 0))
    cam = rig[0]
    axis = cam.R[2]  # the optical axis in world coordinates
    X = np.zeros((21, 3))
    X[1:] = 0.1 * axis  # every joint straight down the camera's line of sight from the wrist
    _, angles = priors_from_hands(rig, X[None], HAND_SIZE, SCALE)
    assert np.isnan(angles[0, 0])
    wrist, elbow = np.zeros((1, 3)), -0.25 * axis[None]
    b = metric_boxes(rig, wrist, HAND_SIZE, SCALE)
    a = forearm_angles(rig, wrist, elbow, b, SCALE)
    assert np.isnan(a[0, 0]) and np.isfinite(a[0, 1:]).all()


def test_forearm_angles_turn_elbow_to_wrist_up():
    rig = ring_rig(6, distortion=(0, 0, 0, 0, 0))
    wrist, elbow = np.array([[0.0, 0.0, 0.1]]), np.array([[0.2, 0.1, -0.1]])
    b = metric_boxes(rig, wrist, HAND_SIZE, SCALE)
    a = forearm_angles(rig, wrist, elbow, b, SCALE)
    uv = rig.project(np.concatenate([elbow, wrist]))  # (V, 2, 2)
    for v in range(6):
        c = cropped(uv[v], b[0, v], a[0, v])
        d = c[1] - c[0]
        assert np.allclose(d / np.linalg.norm(d), [0.0, -1.0], atol=1e-6)
    nan_arm = forearm_angles(rig, np.full((1, 3), np.nan), elbow, b, SCALE)
    assert np.isnan(nan_arm).all()


def test_view_priors_take_the_hand_where_asked_and_the_forearm_elsewhere():
    rng = np.random.default_rng(3)
    rig = ring_rig(6, distortion=(0, 0, 0, 0, 0))
    X = a_hand(rng)
    body_boxes = metric_boxes(rig, np.array([[0.01, 0.0, 0.0], [0.02, 0.0, 0.0]]), HAND_SIZE, SCALE)
    body_boxes[1, 2] = np.nan  # a view without a box stays without one
    arm = (np.zeros((2, 3)), np.array([[0.0, 0.0, -0.25]] * 2))
    boxes, angles = view_priors(rig, body_boxes, HAND_SIZE, SCALE, arm=arm, hand3d=X,
                                use_hand=np.array([False, True]))
    hb, ha = priors_from_hands(rig, X[None], HAND_SIZE, SCALE)
    assert np.allclose(boxes[0], body_boxes[0])
    assert np.allclose(angles[0], forearm_angles(rig, arm[0][:1], arm[1][:1], body_boxes[:1], SCALE)[0],
                       equal_nan=True)
    take = np.isfinite(ha[0])
    take[2] = False
    assert np.allclose(boxes[1, take], hb[0, take]) and np.allclose(angles[1, take], ha[0, take])
    assert np.isnan(boxes[1, 2]).all() and np.isnan(angles[1, 2])
    plain, none = view_priors(rig, body_boxes, HAND_SIZE, SCALE)
    assert np.isnan(none).all() and np.allclose(plain, body_boxes, equal_nan=True)


def test_a_hand_prior_that_projects_outside_a_view_leaves_that_views_own_box():
    rng = np.random.default_rng(5)
    rig = ring_rig(6, distortion=(0, 0, 0, 0, 0))
    X = a_hand(rng, centre=(0.0, 0.0, 40.0))  # a triangulation gone astray: far above the rig
    body_boxes = metric_boxes(rig, np.zeros((1, 3)), HAND_SIZE, SCALE)
    boxes, angles = view_priors(rig, body_boxes, HAND_SIZE, SCALE, hand3d=X, use_hand=np.array([True]))
    assert np.allclose(boxes, body_boxes) and np.isnan(angles).all()
