"""Visibility of bootstrap labels: rays from each camera against the triangulated hand's own capsules, stored with
the labels, exported as COCO v = 1 / 2 and carried into training."""

import json

import numpy as np
import pytest

from app.loop.finish import build_labels, samples_from_labels
from app.loop.review import auto_review
from app.loop.start import start_round
from core.camera import Camera, Rig, intrinsics, look_at
from core.formats.coco import visibility_flags
from core.relabel import reprojected_labels
from core.synth.capture import write_capture
from core.synth.hand import HandShape, forward_kinematics
from core.visibility import agreement, hand_length, joint_visibility, self_occlusion
from db.coco import export_training_coco
from db.panoptic import import_panoptic
from db.store import Store

THUMB_TIP, THUMB_IP = 4, 3


def thumb_over_palm() -> np.ndarray:
    """A flat right hand (local frame = world, cm) whose thumb rises over the middle of its palm (+z side)."""
    shape = HandShape.sample(np.random.default_rng(0), length=19.0)
    angles = np.zeros((5, 4))
    angles[0] = [5, 30, 60, 40]
    return forward_kinematics(shape, angles).joints[None]


def camera(eye, target, name, width=640, height=480, focal=800.0) -> Camera:
    R, t = look_at(np.asarray(eye, float), np.asarray(target, float), up=(1.0, 0.0, 0.0))
    return Camera(intrinsics(focal, width, height), R, t, np.zeros(5), width, height, name)


def test_thumb_in_front_of_the_palm_from_one_side_and_behind_it_from_the_other():
    X = thumb_over_palm()
    centre = X[0, [0, 5, 9, 13, 17]].mean(axis=0)
    tip = X[0, THUMB_TIP]
    assert tip[2] > 3 and np.linalg.norm(tip[:2] - centre[:2]) < 2.5  # the thumb tip hovers over the palm
    rig = Rig([camera(centre + [0, 0, 60], centre, "palm side"), camera(centre - [0, 0, 60], centre, "back side")])
    vis = joint_visibility(rig, X)
    assert vis[0, 0, THUMB_TIP] and vis[0, 0, THUMB_IP]  # seen from the palm's side: in front of it
    assert not vis[0, 1, THUMB_TIP] and not vis[0, 1, THUMB_IP]  # from the back: behind the palm
    assert vis[0, 1, 12] and vis[0, 0, 12]  # the straight middle fingertip is seen from both
    kp, w, v = reprojected_labels(rig, X, hidden=self_occlusion(rig, X))
    assert w[0, 1, THUMB_TIP] == 1 and not v[0, 1, THUMB_TIP]  # hidden joints keep their label
    flags = visibility_flags(kp[0], v[0], w[0])
    assert flags[0, THUMB_TIP] == 2 and flags[1, THUMB_TIP] == 1


def test_a_joint_outside_the_image_is_neither_visible_nor_labelled():
    X = thumb_over_palm()
    centre = X[0, [0, 5, 9, 13, 17]].mean(axis=0)
    # close and narrow, aimed at the wrist: the fingertips fall outside the image, the palm is clear of the thumb
    rig = Rig([camera(centre + [-6, 0, -25], X[0, 0], "close", width=160, height=160, focal=200.0)])
    kp, w, v = reprojected_labels(rig, X, hidden=self_occlusion(rig, X))
    outside = ~rig.in_image(kp)[0, 0]
    assert outside[12] and not outside[0]
    vis = joint_visibility(rig, X)[0, 0]
    assert not vis[outside].any() and vis[0]
    assert (w[0, 0, outside] == 0).all() and not v[0, 0, outside].any()
    assert (visibility_flags(kp[0], v[0], w[0])[0, outside] == 0).all()  # COCO: not labelled


def test_hand_length_from_the_palm_and_missing_joints():
    X = thumb_over_palm()
    assert hand_length(X)[0] == pytest.approx(19.0, rel=0.05)
    X[0, [5, 9, 13]] = np.nan
    assert hand_length(X)[0] == pytest.approx(19.0, rel=0.1)
    X[0, 0] = np.nan
    assert np.isnan(hand_length(X)[0]) and not self_occlusion(Rig([camera([0, 0, 60], [0, 0, 0], "a")]), X).any()


@pytest.fixture(scope="module")
def labelled_round(tmp_path_factory):
    """A small rendered capture through a round with detections from the truth (+ noise), reviewed by the filters
    and labelled: (store, capture id, truth visible (F, V, 21), labels)."""
    root = tmp_path_factory.mktemp("vis")
    cap = write_capture(root / "cap", rig="dome10", frames=8, seed=5, width=240, height=180)
    store = Store(root / "v.db")
    cid = import_panoptic(store, cap).capture_id
    model = store.add_model("truth-plus-noise", path=str(root / "none.pt"), architecture="simulated")
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    rng = np.random.default_rng(0)
    pts = gt["points"][:, :, 0].astype(np.float64)
    kp = np.where(np.isfinite(pts), pts + rng.normal(0, 0.8, pts.shape), 0.0)
    conf = np.where(gt["in_image"][:, :, 0], 0.9, 0.05)
    store.bulk_add_detections(model.id, grid.image_ids.ravel(), kp.reshape(-1, 21, 2), conf.reshape(-1, 21))
    rnd = start_round(store, model=model.id, params={"window": 1, "n_best": 8, "min_avg_inliers": 3})
    auto_review(store, rnd.index)
    assert build_labels(store, rnd.index) > 0
    labels = store.training_labels(rounds=[rnd.index], manual=False)
    pos = {int(i): fv for fv, i in np.ndenumerate(grid.image_ids) if i >= 0}
    fv = np.array([pos[int(i)] for i in labels.image_ids])
    truth = gt["visible"][fv[:, 0], fv[:, 1], 0] & gt["in_image"][fv[:, 0], fv[:, 1], 0]
    yield store, root, truth, labels
    store.close()


def test_stored_visibility_agrees_with_the_renderer(labelled_round):
    _, _, truth, labels = labelled_round
    a = agreement(labels.visible, truth, labels.weight > 0)
    assert a["n"] > 1000 and a["all_visible_baseline"] < 0.8  # plenty of hidden joints among the labelled ones
    assert a["agreement"] >= 0.9 and a["on_hidden"] >= 0.8 and a["on_visible"] >= 0.9
    assert not (labels.visible & (labels.weight == 0)).any()  # only labelled joints are visible


def test_coco_export_writes_hidden_joints_as_v1(labelled_round):
    store, root, _, labels = labelled_round
    out = export_training_coco(store, root / "coco", manual=False)
    doc = json.loads((root / "coco" / "annotations.json").read_text())
    assert out["annotations"] == len(labels.label_ids)
    v = np.array([a["keypoints"][2::3] for a in doc["annotations"]])
    expected = np.where(labels.weight > 0, np.where(labels.visible, 2, 1), 0)
    np.testing.assert_array_equal(v, expected)
    assert (v == 1).sum() > 0.1 * (v > 0).sum() and (v == 2).any()


def test_training_keeps_hidden_joints_weighted_and_carries_visibility(labelled_round):
    _, _, _, labels = labelled_round
    samples = samples_from_labels(labels)
    w = np.stack([s.weights for s in samples])
    vis = np.stack([s.meta["visible"] for s in samples])
    np.testing.assert_array_equal(vis, labels.visible)
    assert (~vis & (labels.weight > 0)).sum() > 100  # hidden labelled joints to learn from
    np.testing.assert_array_equal(w > 0, labels.weight > 0)  # missing labels (weight 0) stay out of the loss
    assert (w[~vis & (labels.weight > 0)] == 1).all()  # hidden joints are still learnt (the default)
    half = np.stack([s.weights for s in samples_from_labels(labels, occluded_weight=0.25)])
    np.testing.assert_allclose(half, np.where(labels.visible, 1.0, 0.25) * labels.weight)
    with pytest.raises(ValueError, match="occluded_weight"):
        samples_from_labels(labels, occluded_weight=-1)
