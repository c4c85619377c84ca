"""The learned per-finger verifier (core.fingers.verifier): its features measure what they say, its fit recovers a
known model, the shipped parameters load and record what they were trained on, and as a finger check it leaves
natural hands seen by agreeing views alone and flags a finger the views draw on another, with its evidence."""

import json

import numpy as np
import pytest

from core.fingers.checks import RULE_CHECKS, check_fingers
from core.fingers.features import finger_features
from core.fingers.rules import FingerCheckParams
from core.fingers.verifier import (
    DEFAULT_PATH,
    FEATURE_NAMES,
    FingerVerifier,
    fit_logistic,
    load_verifier,
    shipped_verifier,
)
from core.skeleton import FINGERS
from core.synth.hand import HandShape, forward_kinematics, sample_pose
from core.synth.rigs import CENTER, make_rig
from core.triangulate import triangulate

THUMB, INDEX, MIDDLE, RING, LITTLE = range(5)
RIG = make_rig("dome31", width=320, height=240)


def natural_hands(n: int, seed: int, pose: str = "open") -> np.ndarray:
    """n natural hands (n, 21, 3) in cm at the rig's centre, random shapes, poses of `pose` and orientations."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        shape = HandShape.sample(rng)
        J = forward_kinematics(shape, sample_pose(rng, pose, shape=shape)).joints
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.diag(r))
        q = q if np.linalg.det(q) > 0 else -q
        out.append((J - J[9]) @ q.T + CENTER)
    return np.array(out)


def seen(true: np.ndarray, drawn: np.ndarray, share: float, seed: int, noise_px: float = 1.0):
    """Triangulated hands from detections of `true` (n, 21, 3) in every view, except that a share of the views
    (the same for every frame) draw the hand `drawn` instead, with pixel noise."""
    rng = np.random.default_rng(seed)
    V = len(RIG)
    wrong_views = rng.permutation(V)[: int(round(share * V))]
    kp = RIG.project(true)  # (n, V, 21, 2)
    kp[:, wrong_views] = RIG.project(drawn)[:, wrong_views]
    kp = kp + rng.normal(0.0, noise_px, kp.shape)
    conf = np.full(kp.shape[:-1], 0.9)
    return triangulate(kp, conf, RIG)


def lay_little_on_index(P: np.ndarray) -> np.ndarray:
    """Hands with the little finger's PIP, DIP and tip drawn along the index finger (a detector's two-on-one)."""
    Q = P.copy()
    index = P[:, list(FINGERS[INDEX])]
    for k, j in enumerate(FINGERS[LITTLE][1:]):
        Q[:, j] = index[:, k + 1] + 0.05 * (index[:, k] - index[:, k + 1])
    return Q


def rules(P: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v for k, v in check_fingers(P).by_check.items() if k in RULE_CHECKS}


def test_features_measure_what_they_say():
    """A little finger laid on the index lies on a neighbour along most of its length and is close to it; views
    that draw it elsewhere lower its inlier share; a natural finger does neither."""
    P = natural_hands(20, seed=1)
    X = finger_features(P, np.ones((20, 3, 21), bool), np.ones((20, 3, 21)), rules(P))
    Q = lay_little_on_index(P)
    Y = finger_features(Q, np.ones((20, 3, 21), bool), np.ones((20, 3, 21)), rules(Q))
    k = {n: FEATURE_NAMES.index(n) for n in FEATURE_NAMES}
    assert X.shape == (20, 5, len(FEATURE_NAMES))
    assert (X[:, LITTLE, k["on_neighbour"]] < 0.2).all() and (Y[:, LITTLE, k["on_neighbour"]] > 0.6).all()
    assert np.median(Y[:, LITTLE, k["neighbour_distance"]]) < 0.5 * np.median(X[:, LITTLE, k["neighbour_distance"]])
    assert (Y[:, LITTLE, k["is_little"]] == 1).all() and (Y[:, LITTLE, k["is_index"]] == 0).all()

    tri = seen(P, Q, 0.4, seed=2)
    Z = finger_features(tri.points3d, tri.inliers, tri.residuals, rules(tri.points3d))
    share, dis = k["inlier_share"], k["disagreeing_views"]
    assert np.median(Z[:, LITTLE, share]) < 0.75 and np.median(Z[:, MIDDLE, share]) > 0.9
    assert np.median(Z[:, LITTLE, dis]) > 0.3 and np.median(Z[:, MIDDLE, dis]) < 0.1


def test_fit_recovers_a_known_logistic_model():
    """Labels drawn from a known logistic model: the fit recovers its weights and bias."""
    rng = np.random.default_rng(0)
    Z = rng.normal(size=(40_000, 4))
    w, b = np.array([1.5, -2.0, 0.0, 0.5]), -1.0
    y = (rng.uniform(size=len(Z)) < 1 / (1 + np.exp(-(Z @ w + b)))).astype(float)
    w_hat, b_hat = fit_logistic(Z, y, l2=0.1)
    assert np.abs(w_hat - w).max() < 0.1 and abs(b_hat - b) < 0.1
    # A feature whose sign is fixed the other way is held at 0; the free ones are refit and keep theirs.
    w_sign, _ = fit_logistic(Z, y, l2=0.1, signs=np.array([0, 1, 0, 1]))
    assert w_sign[1] == 0.0 and w_sign[0] > 0.5 and w_sign[3] > 0.2


def test_the_shipped_verifier_loads_and_records_its_training(tmp_path):
    """The package's JSON has every feature, records the seeds and command it was trained with, round-trips
    through save/load, and a bad file is refused in one line naming it."""
    v = shipped_verifier()
    assert v.features == FEATURE_NAMES and 0 < v.threshold < 1
    seeds = {c["seed"] for c in v.trained_on["captures"]}
    assert seeds and not seeds & {0, 5, 7, 11, 23}  # never a seed the evaluation uses
    assert "train_finger_verifier.py" in v.trained_on["command"]
    v.save(tmp_path / "v.json")
    w = load_verifier(tmp_path / "v.json")
    assert np.array_equal(w.weights, v.weights) and w.threshold == v.threshold
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"model": "logistic", "features": ["x"]}))
    with pytest.raises(ValueError, match="bad.json"):
        load_verifier(bad)
    with pytest.raises(ValueError, match="missing.json"):
        load_verifier(tmp_path / "missing.json")
    assert json.loads(DEFAULT_PATH.read_text())["features"] == list(FEATURE_NAMES)


def test_the_verifier_is_a_check_only_when_asked_and_given_the_views():
    """Off by default (the rules alone decide) and without the triangulation: it flags nothing."""
    P = lay_little_on_index(natural_hands(5, seed=3))
    tri = seen(P, P, 0.0, seed=3)
    assert not check_fingers(P, FingerCheckParams(verifier=True)).by_check["verifier"].any()
    off = check_fingers(P, tri=tri)
    assert not off.by_check["verifier"].any() and off.wrong_chance is None


def test_natural_hands_seen_by_agreeing_views_pass_and_a_finger_drawn_on_another_is_flagged(tmp_path):
    """Natural hands that every view draws alike: at most 5 % of fingers flagged by the verifier. The little
    finger drawn along the index in 60 % of the views (triangulated there, the other views disagreeing): a higher
    chance of being wrong than any natural little finger; with a verifier whose threshold lies below that, it is
    flagged with its chance and its strongest evidence, and the natural hands still are not."""
    on = FingerCheckParams(verifier=True)
    P = natural_hands(40, seed=4)
    tri = seen(P, P, 0.0, seed=4)
    good = check_fingers(tri.points3d, on, tri)
    assert good.by_check["verifier"].mean() <= 0.05
    assert good.wrong_chance.shape == (40, 5)

    bad_tri = seen(P, lay_little_on_index(P), 0.6, seed=5)
    bad = check_fingers(bad_tri.points3d, on, bad_tri)
    assert bad.flagged[:, LITTLE].all()  # the rules catch it in any case
    assert bad.wrong_chance[:, LITTLE].min() > good.wrong_chance[:, LITTLE].max()

    v = shipped_verifier()
    cut = (bad.wrong_chance[:, LITTLE].min() + good.wrong_chance[:, LITTLE].max()) / 2
    FingerVerifier(**{**v.__dict__, "threshold": float(cut)}).save(tmp_path / "v.json")
    lowered = FingerCheckParams(verifier=True, verifier_path=str(tmp_path / "v.json"))
    flags = check_fingers(bad_tri.points3d, lowered, bad_tri)
    assert flags.by_check["verifier"][:, LITTLE].all()
    assert all("chance of being wrong: its strongest evidence is that" in r["little"] for r in flags.reasons)
    assert not check_fingers(tri.points3d, lowered, tri).by_check["verifier"][:, LITTLE].any()


def test_contributions_explain_the_probability():
    """The log-odds are the bias plus the features' contributions, so the reason names what moved them."""
    v = shipped_verifier()
    x = np.random.default_rng(0).normal(size=(7, len(FEATURE_NAMES)))
    z = v.bias + v.contributions(x).sum(-1)
    assert np.allclose(v.probability(x), 1 / (1 + np.exp(-z)))
    assert isinstance(v, FingerVerifier)
