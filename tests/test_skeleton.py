import numpy as np

from core.skeleton import (
    BONE_MAX_LENGTH_M,
    BONES,
    FINGERS,
    HAND,
    JOINT_TYPE_OF,
    JOINT_TYPES,
    KEYPOINT_NAMES,
    PARENTS,
    bone_lengths,
    bones_over_limit,
    finger_of,
    mirror_3d,
    mirror_x,
)


def test_openpose_order_and_names():
    assert len(KEYPOINT_NAMES) == 21 and KEYPOINT_NAMES[0] == "wrist"
    assert KEYPOINT_NAMES[1:5] == ("thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip")
    assert KEYPOINT_NAMES[5:9] == ("index_mcp", "index_pip", "index_dip", "index_tip")
    assert KEYPOINT_NAMES[17] == "little_mcp" and KEYPOINT_NAMES[20] == "little_tip"
    assert FINGERS[0] == (1, 2, 3, 4) and FINGERS[4] == (17, 18, 19, 20)
    assert HAND.index("middle_tip") == 12


def test_bones_form_a_tree_rooted_at_the_wrist():
    assert len(BONES) == 20 and PARENTS[0] == -1
    assert {c for _, c in BONES} == set(range(1, 21))
    for p, c in BONES:
        assert PARENTS[c] == p and p < c
    assert [finger_of(k) for k in (0, 1, 4, 5, 20)] == [-1, 0, 0, 1, 4]


def test_joint_types_cover_every_keypoint():
    assert set(JOINT_TYPE_OF) == set(JOINT_TYPES)
    assert JOINT_TYPE_OF[0] == "wrist" and JOINT_TYPE_OF[4] == "tip" and JOINT_TYPE_OF[7] == "dip"
    assert JOINT_TYPE_OF[3] == "pip_ip" and JOINT_TYPE_OF[5] == "cmc_mcp"


def test_bone_limits_follow_the_paper():
    limits = dict(zip(BONES, BONE_MAX_LENGTH_M, strict=True))
    assert limits[(0, 5)] == 0.15 and limits[(5, 6)] == 0.09 and limits[(6, 7)] == 0.05 and limits[(7, 8)] == 0.05
    assert limits[(2, 3)] == 0.09 and limits[(3, 4)] == 0.05
    hand = np.zeros((21, 3))
    for p, c in BONES:
        hand[c] = hand[p] + [0.0, 0.02, 0.0]
    assert not bones_over_limit(hand).any()
    hand[8] = hand[7] + [0, 0.06, 0]  # a 6 cm fingertip bone
    over = bones_over_limit(hand * 100, unit_m=0.01)  # the same hand in centimetres
    assert over.sum() == 1 and BONES[int(np.argmax(over))] == (7, 8)
    assert np.isclose(bone_lengths(hand)[BONES.index((7, 8))], 0.06)


def test_mirroring_is_an_involution():
    pts = np.random.default_rng(0).uniform(0, 640, (5, 21, 2))
    np.testing.assert_allclose(mirror_x(mirror_x(pts, 640), 640), pts)
    np.testing.assert_allclose(mirror_x(pts, 640)[..., 0], 639 - pts[..., 0])
    X = np.random.default_rng(1).normal(size=(21, 3))
    np.testing.assert_allclose(mirror_3d(mirror_3d(X)), X)
    np.testing.assert_allclose(bone_lengths(mirror_3d(X)), bone_lengths(X))
