"""Per-finger checks (core.fingers.checks): wrong fingers that pass the frame filters are flagged with a reason,
natural hands are not, and `review --auto` rejects the flagged fingers so their labels are left out."""

import warnings

import numpy as np
import pytest

from app.loop.finish import build_labels
from app.loop.review import auto_review
from app.loop.start import start_round
from core.filters import filter_frames
from core.fingers.checks import FINGER_CHECKS, RULE_CHECKS, check_fingers
from core.fingers.rules import FingerCheckParams, collapsed_fingers, long_phalanges, through_palm_fingers
from core.params import BootstrapParams
from core.skeleton import FINGER_NAMES, FINGERS
from core.synth.capture import write_capture
from core.synth.hand import POSE_NAMES, HandShape, forward_kinematics, sample_pose
from core.triangulate import Triangulation
from db.panoptic import import_panoptic
from db.store import Store

THUMB, INDEX, MIDDLE, RING, LITTLE = range(5)


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def hands(n: int, seed: int, pose: str | None = None, units_per_cm: float = 1.0, noise_cm: float = 0.0
          ) -> np.ndarray:
    """n natural hands (n, 21, 3) from the synthetic hand model: random shapes and poses (or `pose`), placed with
    a random rotation and offset, in world units of `units_per_cm`, with joint noise; every other hand is a left
    hand (mirrored)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        shape = HandShape.sample(rng)
        name = pose or POSE_NAMES[i % len(POSE_NAMES)]
        J = forward_kinematics(shape, sample_pose(rng, name, shape=shape)).joints
        if i % 2:
            J = J * np.array([1.0, -1.0, 1.0])
        J = J + rng.normal(0.0, noise_cm, J.shape)
        out.append((J @ random_rotation(rng).T + rng.uniform(-50, 50, 3)) * units_per_cm)
    return np.array(out)


def along(P: np.ndarray, chain, t: float) -> np.ndarray:
    """The point a fraction t along the polyline through joints `chain` of hand P (21, 3)."""
    pts = P[list(chain)]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
    s = t * seg.sum()
    k = min(int(np.searchsorted(np.cumsum(seg), s)), len(seg) - 1)
    u = (s - np.concatenate([[0.0], np.cumsum(seg)])[k]) / seg[k]
    return pts[k] + u * (pts[k + 1] - pts[k])


def lay_along(P: np.ndarray, finger: int, onto: int, from_joint: int = 1) -> np.ndarray:
    """Hand P with `finger`'s joints from `from_joint` on (1 = PIP/MCP, …) drawn along `onto`'s chain, as a detector
    that draws two fingers on one: spread over the part of `onto` from its base to its tip."""
    out = P.copy()
    ch = FINGERS[finger]
    n = len(ch) - from_joint
    for k, j in enumerate(ch[from_joint:]):
        out[j] = along(P, FINGERS[onto], (k + 1) / n * 0.95 if from_joint else k / (n - 1))
    return out


def test_natural_hands_are_not_flagged():
    """Many random poses, shapes, hands (left and right), orientations and units: ≤ 5 % of fingers flagged."""
    for units_per_cm, noise in ((1.0, 0.0), (0.01, 0.25), (10.0, 0.25)):  # cm, metres with 2.5 mm noise, mm
        P = hands(700, seed=1, units_per_cm=units_per_cm, noise_cm=noise)
        flags = check_fingers(P)
        assert flags.flagged.mean() <= 0.05, (units_per_cm, flags.flagged.mean(axis=0))
        for name in flags.by_check:
            assert flags.by_check[name].mean(axis=0).max() <= 0.05, (name, flags.by_check[name].mean(axis=0))
        assert all(set(r) <= set(FINGER_NAMES) for r in flags.reasons)
    # untriangulated joints (NaN), a frame with none, and no frames at all: no warnings, nothing made up
    P[np.random.default_rng(2).random(P.shape[:2]) < 0.1] = np.nan
    P[5] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flags = check_fingers(P)
    assert flags.flagged.mean() <= 0.05 and not flags.flagged[5].any()
    assert check_fingers(np.zeros((0, 21, 3))).flagged.shape == (0, 5)


def test_a_finger_drawn_along_another_is_flagged_and_the_other_is_not():
    """The little finger, or the thumb, lying along the extended index (its base where it belongs): the moved
    finger is flagged as collapsed onto the index, with that in its reason; the index is left alone."""
    base = hands(40, seed=2, pose="point")
    for finger in (LITTLE, THUMB, MIDDLE):
        P = np.array([lay_along(h, finger, INDEX) for h in base])
        flags = check_fingers(P)
        assert flags.by_check["collapsed"][:, finger].all(), finger
        assert not flags.flagged[:, INDEX].any()
        assert all("lies on the index" in r[FINGER_NAMES[finger]] for r in flags.reasons)
        _, onto, share = collapsed_fingers(P)
        assert (onto[:, finger] == INDEX).all() and (share[:, finger] >= 0.5).all()
    # the unmodified hands: nothing collapsed
    assert not collapsed_fingers(base)[0].any()


def test_two_fingers_on_one_flags_both_when_neither_base_tells():
    """Both chains the same, bases included (two fingers drawn on one): neither can be told right, both flagged."""
    P = hands(20, seed=3, pose="victory")
    Q = P.copy()
    Q[:, list(FINGERS[RING])] = P[:, list(FINGERS[MIDDLE])] + 0.05  # the ring drawn exactly on the middle finger
    flags = check_fingers(Q)
    assert flags.by_check["collapsed"][:, [MIDDLE, RING]].all()
    assert not flags.by_check["collapsed"][:, [THUMB, INDEX, LITTLE]].any()


def test_a_finger_folded_through_the_palm_is_flagged():
    """A fingertip (and DIP) drawn inside the palm — over it, within its thickness — is flagged as passing through
    the palm; the same fingers curled onto the palm's surface (a fist) are not."""
    P = hands(40, seed=4, pose="point")
    Q = P.copy()
    for h in range(len(P)):
        centre = (P[h, 0] + P[h, 9] + P[h, 13]) / 3  # the middle of the palm
        Q[h, 15] = centre + 0.1 * (P[h, 13] - P[h, 0])
        Q[h, 16] = centre
    flags = check_fingers(Q)
    assert flags.by_check["through_palm"][:, RING].all()
    assert all("passes through the palm" in r["ring"] for r in flags.reasons)
    assert flags.by_check["through_palm"][:, [THUMB, INDEX, MIDDLE, LITTLE]].mean() <= 0.05
    fists = hands(200, seed=5, pose="fist", noise_cm=0.2)
    assert through_palm_fingers(fists)[0].mean() <= 0.05


def palm_normal(P: np.ndarray) -> np.ndarray:
    n = np.cross(P[..., 5, :] - P[..., 0, :], P[..., 17, :] - P[..., 0, :])
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_a_finger_bent_the_wrong_way_is_flagged():
    """An extended index with its PIP drawn high above the finger (MCP and PIP bent hard in opposite directions),
    or with its tip drawn back along the finger (the DIP folded onto itself): flagged, naming the joint."""
    P = hands(40, seed=8, pose="point")
    palm = np.linalg.norm(P[:, 9] - P[:, 0], axis=-1)[:, None]
    lifted = P.copy()
    lifted[:, 6] += 0.5 * palm * palm_normal(P)  # the PIP half a palm length off the finger
    flags = check_fingers(lifted)
    assert flags.by_check["bent_backwards"][:, INDEX].all()
    assert all("bends the wrong way at its" in r["index"] for r in flags.reasons)
    folded = P.copy()
    folded[:, 8] = P[:, 7] + 0.9 * (P[:, 6] - P[:, 7])  # the tip back over the middle phalanx
    flags = check_fingers(folded)
    assert flags.by_check["bent_backwards"][:, INDEX].all()
    assert all("at its DIP" in r["index"] for r in flags.reasons)
    assert not check_fingers(P).by_check["bent_backwards"].any()


def rotate(v: np.ndarray, axis: np.ndarray, deg: float) -> np.ndarray:
    """Vectors v (n, 3) rotated by `deg` about unit axes (n, 3) (Rodrigues)."""
    a = np.radians(deg)
    return (v * np.cos(a) + np.cross(axis, v) * np.sin(a)
            + axis * np.sum(axis * v, -1, keepdims=True) * (1 - np.cos(a)))


def test_a_zig_zag_or_overbent_thumb_is_flagged():
    """A thumb bent 45° at its MCP and then 50° the other way at its IP (a zig-zag), or bent 120° at its IP:
    flagged at the IP. The same thumb bent both ways the same way, within its limits, is not."""
    P = hands(40, seed=11, pose="open")
    b1 = P[:, 2] - P[:, 1]
    axis = np.cross(b1, palm_normal(P))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    l2, l3 = (np.linalg.norm(P[:, j + 1] - P[:, j], axis=-1)[:, None] for j in (2, 3))

    def thumb(mcp_deg, ip_deg):
        Q = P.copy()
        d2 = rotate(b1 / np.linalg.norm(b1, axis=-1, keepdims=True), axis, mcp_deg)
        Q[:, 3] = Q[:, 2] + l2 * d2
        Q[:, 4] = Q[:, 3] + l3 * rotate(d2, axis, ip_deg)
        return check_fingers(Q)

    for mcp, ip in ((45, -50), (20, 120)):
        flags = thumb(mcp, ip)
        assert flags.by_check["bent_backwards"][:, THUMB].all(), (mcp, ip)
        assert all("bends the wrong way at its IP" in r["thumb"] for r in flags.reasons)
    assert not thumb(45, 50).by_check["bent_backwards"][:, THUMB].any()


def test_a_thumb_drawn_through_the_curled_fingers_is_flagged_but_a_pinch_is_not():
    """A fist whose thumb is drawn extended forward through the curled middle finger (the detector's picture of a
    hidden, tucked thumb) is flagged as passing through the middle finger; thumb tip on index tip is not."""
    P = hands(40, seed=9, pose="fist")
    Q = P.copy()
    target = P[:, 10]  # the curled middle finger's PIP
    for k, j in enumerate((2, 3, 4)):
        Q[:, j] = P[:, 1] + (k + 1) / 3 * (target - P[:, 1])
    flags = check_fingers(Q)
    assert flags.by_check["thumb_through_finger"][:, THUMB].mean() >= 0.95
    assert sum("passes through the middle finger" in r.get("thumb", "") for r in flags.reasons) >= 38
    for pose in ("pinch", "ok"):
        pinches = hands(200, seed=10, pose=pose, noise_cm=0.2)
        assert check_fingers(pinches).by_check["thumb_through_finger"][:, THUMB].mean() <= 0.05


def test_a_bone_drawn_too_long_is_flagged():
    """A tucked thumb whose tip the detector draws out on the extended fingers (its last bone twice as long), or an
    index fingertip drawn 2.5 × as far from its DIP: flagged as bone_too_long, naming the bone; bones within
    anthropometric ranges, noisy or scaled to a child's hand, are not."""
    P = hands(60, seed=12)
    Q = P.copy()
    Q[:, 4] = P[:, 3] + 2.0 * (P[:, 4] - P[:, 3])
    Q[:, 8] = P[:, 7] + 2.5 * (P[:, 8] - P[:, 7])
    flags = check_fingers(Q)
    assert flags.by_check["bone_too_long"][:, [THUMB, INDEX]].all()
    assert all("its IP → tip bone is" in r["thumb"] and "its DIP → tip bone is" in r["index"] for r in flags.reasons)
    assert not flags.by_check["bone_too_long"][:, [MIDDLE, RING, LITTLE]].any()
    _, ratio, bone = long_phalanges(Q)
    assert (ratio[:, THUMB] > 1.5).all() and (bone[:, [THUMB, INDEX]] == 2).all()
    for units_per_cm in (0.01, 0.6):
        assert not long_phalanges(hands(300, seed=13, units_per_cm=units_per_cm, noise_cm=0.25))[0].any()
    # a wrist triangulated 40 % of the way towards the knuckles shortens the palm, not every bone
    short_palm = P.copy()
    short_palm[:, 0] += 0.4 * (P[:, 9] - P[:, 0])
    assert not long_phalanges(short_palm)[0].any()


def test_thresholds_are_relative_to_the_hand():
    """The same wrong hand in centimetres, metres, or scaled to a child's hand: the same flags."""
    P = np.array([lay_along(h, LITTLE, INDEX) for h in hands(10, seed=6, pose="point")])
    ref = check_fingers(P).flagged
    for s in (0.01, 10.0, 0.6):
        assert (check_fingers(P * s).flagged == ref).all()
    assert ref[:, LITTLE].all()
    # the distance is the hand's own: a chain one finger's width beside the index is not on it
    Q = P.copy()
    Q[:, list(FINGERS[LITTLE][1:])] += 0.8 * (P[:, 9:10] - P[:, 5:6])  # a knuckle spacing towards the middle
    assert not check_fingers(Q).by_check["collapsed"][:, LITTLE].any()


def test_filter_records_carry_flagged_fingers_without_failing_the_frame():
    """The filter record's "fingers" entry: ok, value (number flagged), reason, flagged {name: reason}; the frame's
    `passed` does not depend on it."""
    P = hands(6, seed=7, pose="open")
    P[3] = lay_along(P[3], LITTLE, INDEX)
    F, V = len(P), 8
    tri = Triangulation(P, np.ones((F, V, 21), bool), np.full((F, 21), 1.0), np.full((F, 21), V),
                        np.full((F, V, 21), 1.0))
    ff = filter_frames(tri, np.arange(F), BootstrapParams(velocity_factor=1000), unit_m=0.01)
    recs = ff.as_records()
    assert recs[3]["fingers"]["ok"] is False and recs[3]["fingers"]["value"] == 1
    assert set(recs[3]["fingers"]["flagged"]) == {"little"}
    assert "little: lies on the index" in recs[3]["fingers"]["reason"]
    assert all(r["fingers"] == {"ok": True, "value": 0, "reason": "", "flagged": {}} for i, r in enumerate(recs)
               if i != 3)
    assert "fingers" not in ff.ok and ff.passed[3] == ff.passed[2]


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return write_capture(tmp_path_factory.mktemp("fc") / "cap", rig="dome10", frames=8, seed=3, width=240,
                         height=180)


def test_auto_review_rejects_the_flagged_finger_and_its_labels_drop_it(capture, tmp_path):
    """Detections = truth + noise, except the little finger drawn along the index in every view: the round's
    filter records flag the little finger, `review --auto` accepts the frames with the little finger rejected
    (with the check's reason), and the labels give its joints weight 0 while the index keeps its labels."""
    with Store(tmp_path / "f.db") as store:
        cid = import_panoptic(store, capture).capture_id
        model = store.add_model("truth-d0", path=str(capture / "meta.json"), architecture="simulated")
        gt = store.get_gt_hands2d(cid)
        grid = store.image_grid(cid)
        _, X, _ = store.get_hands3d(cid, source="synthetic")
        X = np.array([lay_along(h, LITTLE, INDEX) for h in X[:, 0]])  # (F, 21, 3) with the wrong little finger
        kp = store.rig(cid).project(X) + np.random.default_rng(0).normal(0, 0.5, gt["points"][:, :, 0].shape)
        conf = np.where(gt["in_image"][:, :, 0], 0.9, 0.05)
        store.bulk_add_detections(model.id, grid.image_ids.ravel(), kp.reshape(-1, 21, 2), conf.reshape(-1, 21))
        rnd = start_round(store, model=model.id, params={"window": 1, "n_best": 8, "min_avg_inliers": 3})
        tris = store.get_triangulations(rnd.index)
        recs = [r["fingers"] for r, ok in zip(tris.filters, tris.passed, strict=True) if ok]
        assert recs and all(set(r["flagged"]) == {"little"} for r in recs)
        out = auto_review(store)
        assert out["accepted"] == len(store.candidates(rnd.index)) > 0 and out["fingers_rejected"] == out["accepted"]
        vs = store.standing_verdicts(rnd.index)
        assert all(set(v.rejected_fingers) == {"little"} and "lies on the index" in v.rejected_fingers["little"]
                   for v in vs)
        assert build_labels(store) > 0
        labels = store.training_labels(rounds=[0], manual=False)
        assert (labels.weight[:, list(FINGERS[LITTLE])] == 0).all()
        assert (labels.weight[:, list(FINGERS[INDEX])] > 0).any()


def test_the_verifier_check_is_listed_and_off_by_default():
    """FINGER_CHECKS lists the rules and the verifier; every check has its flags, the verifier's all False unless
    asked for (the rules decide by default)."""
    assert FINGER_CHECKS == RULE_CHECKS + ("verifier",) and not FingerCheckParams().verifier
    flags = check_fingers(hands(6, seed=2))
    assert set(flags.by_check) == set(FINGER_CHECKS) and not flags.by_check["verifier"].any()
