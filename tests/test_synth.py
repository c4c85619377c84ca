"""Tests of the synthetic hand generator (core/synth) and `mvboot synth`."""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from core.anatomy import BONE_FRACTION_RANGE
from core.camera import Camera, Rig, intrinsics, look_at
from core.formats.calibration import read_panoptic
from core.skeleton import bone_lengths, bones_over_limit
from core.synth import looks as lk
from core.synth import scene as sc
from core.synth.capture import (
    COCO19,
    joint_visibility,
    preview_sheet,
    render_single,
    write_capture,
    write_preview,
    write_singles,
)
from core.synth.hand import (
    ANGLE_HI,
    ANGLE_LO,
    HAND_LENGTH_RANGE_CM,
    POSE_NAMES,
    HandShape,
    forward_kinematics,
    sample_pose,
    view_angles,
)
from core.synth.motion import make_sequence
from core.synth.primitives import Scene
from core.synth.render import Renderer
from core.synth.rigs import CENTER, make_rig

SMALL = dict(rig="dome10", views=4, frames=3, width=160, height=120, seed=3)


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cap") / "c"
    write_capture(out, occluders=0.5, hands=2, **SMALL)
    return out


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# -- hand model -------------------------------------------------------------------------------------------
def test_bone_lengths_anthropometric_and_rigid():
    rng = np.random.default_rng(0)
    for _ in range(40):
        shape = HandShape.sample(rng)
        assert HAND_LENGTH_RANGE_CM[0] <= shape.length <= HAND_LENGTH_RANGE_CM[1]
        assert abs(shape.straight_length() - 0.985 * shape.length) < 1e-6
        straight = bone_lengths(forward_kinematics(shape, np.zeros((5, 4))).joints)
        frac = straight / shape.length
        assert np.all(frac >= BONE_FRACTION_RANGE[:, 0]) and np.all(frac <= BONE_FRACTION_RANGE[:, 1]), frac
        assert not bones_over_limit(forward_kinematics(shape, np.zeros((5, 4))).joints, unit_m=0.01).any()
        for name in POSE_NAMES:
            posed = bone_lengths(forward_kinematics(shape, sample_pose(rng, name)).joints)
            np.testing.assert_allclose(posed, straight, rtol=1e-9)  # bones are rigid


def test_poses_and_sequences_respect_joint_limits():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = sample_pose(rng)
        assert np.all(a >= ANGLE_LO) and np.all(a <= ANGLE_HI)
    seq = make_sequence(rng, 90, hands=2)
    for tr in seq.hands:
        assert np.all(tr.angles >= ANGLE_LO - 1e-9) and np.all(tr.angles <= ANGLE_HI + 1e-9)
        # Smooth at 30 fps: no joint jumps more than 4 cm between frames.
        assert np.nanmax(np.linalg.norm(np.diff(tr.joints, axis=0), axis=-1)) < 4.0
        # Rotations stay proper.
        np.testing.assert_allclose(np.linalg.det(tr.R), 1.0, atol=1e-9)
        # The forearm keeps its length.
        forearm = np.linalg.norm(tr.wrist - tr.elbow, axis=1)
        assert np.ptp(forearm) < 1e-6 and 20.0 < forearm[0] < 32.0


def test_fist_curls_towards_palm_and_left_mirrors_right():
    rng = np.random.default_rng(2)
    shape = HandShape.sample(rng, 19.0)
    fist = forward_kinematics(shape, sample_pose(rng, "fist", jitter_deg=0)).joints
    assert np.all(fist[[8, 12, 16, 20], 2] > 0)  # fingertips on the palm side (+z)
    flat = forward_kinematics(shape, np.zeros((5, 4))).joints
    assert np.all(flat[1:5, 1] < 0)  # right thumb on -y
    seq = make_sequence(np.random.default_rng(3), 5, hands=2)
    right, left = seq.hands
    for tr in seq.hands:
        local = (tr.joints[0] - tr.wrist[0]) @ tr.R[0]
        assert abs(local[9, 1]) < 1e-6 and local[9, 0] > 0  # x runs through the middle MCP
        assert (local[2, 1] < 0) == (tr.side == "right")  # thumb MCP on the thumb side


def test_hand_seen_from_many_directions_over_a_sequence():
    rig = make_rig("dome10")
    seq = make_sequence(np.random.default_rng(4), 150, hands=1)
    tr = seq.hands[0]
    az, el = [], []
    for f in range(0, 150, 3):
        a, e = view_angles(tr.R[f], tr.wrist[f], rig.centers)
        az.append(a)
        el.append(e)
    az, el = np.concatenate(az), np.concatenate(el)
    hist, _, _ = np.histogram2d(az, el, bins=[np.linspace(-180, 180, 9), np.linspace(-90, 90, 5)])
    assert (hist > 0).sum() >= 26, hist  # of 32 azimuth x elevation cells
    assert (el > 45).mean() > 0.08 and (el < -45).mean() > 0.08  # palm and back views
    assert (np.abs(el) < 45).mean() > 0.3  # side and fingertip views


# -- renderer and ground truth ----------------------------------------------------------------------------
def _one_camera_scene(occluder: bool):
    rng = np.random.default_rng(5)
    shape = HandShape.sample(rng, 19.0)
    local = forward_kinematics(shape, np.zeros((5, 4))).joints
    eye = np.array([8.0, 0.0, 60.0])  # looking at the palm
    R, t = look_at(eye, np.array([8.0, 0, 0]), (1, 0, 0))
    rig = Rig([Camera(intrinsics(400, 200, 200), R, t, width=200, height=200, name="00_00")])
    scene = Scene()
    sc.add_hand(scene, shape, local, np.eye(3), np.zeros(3), False, sc.Skin.sample(rng))
    if occluder:  # a ball halfway between the camera and the index fingertip
        tip = local[8]
        mat = scene.materials.add([0.2, 0.5, 0.2])
        scene.ellipsoid(tip + (eye - tip) * 0.5, np.eye(3) * 1.5, mat)
    light = sc.sample_lighting(rng, np.array([0, 0, 1.0]))
    vr, lookup = Renderer(rig).render(scene, light, 0)
    Xc = local @ R.T + t
    ii = rig.in_image(rig.project(local))[0]
    return joint_visibility(lookup, Xc, shape, ii), vr


def test_visibility_from_depth_with_occluder():
    vis, vr = _one_camera_scene(False)
    assert vis.all()  # an open palm facing the camera shows every joint
    assert vr.box is not None and vr.alpha.max() > 0.99
    vis_occ, _ = _one_camera_scene(True)
    assert not vis_occ[8]  # hidden by the ball
    assert vis_occ[[0, 4, 12, 16, 20]].all()


def test_self_occlusion_from_the_back_of_a_fist():
    rng = np.random.default_rng(6)
    shape = HandShape.sample(rng, 19.0)
    local = forward_kinematics(shape, sample_pose(rng, "fist", jitter_deg=0)).joints
    eye = np.array([8.0, 0.0, -60.0])  # behind the hand: the curled fingertips are hidden
    R, t = look_at(eye, np.array([8.0, 0, 0]), (1, 0, 0))
    rig = Rig([Camera(intrinsics(400, 200, 200), R, t, width=200, height=200, name="00_00")])
    scene = Scene()
    sc.add_hand(scene, shape, local, np.eye(3), np.zeros(3), False, sc.Skin.sample(rng))
    _, lookup = Renderer(rig).render(scene, sc.sample_lighting(rng, np.array([0, 0, 1.0])), 0)
    vis = joint_visibility(lookup, local @ R.T + t, shape, np.ones(21, bool))
    assert not vis[[8, 12, 16]].any()
    assert vis[[5, 9, 13]].all()  # knuckles face the camera


def test_distortion_rendered_consistently(tmp_path):
    """Captures with and without lens distortion store GT 2D = Rig.project of GT 3D."""
    for dist in ("none", "-0.25,0.05"):
        out = tmp_path / dist
        write_capture(out, rig="stereo2", frames=1, width=240, height=180, distortion=dist, seed=1)
        rig = read_panoptic(next(out.glob("calibration_*.json")))
        assert rig.has_distortion == (dist != "none")
        gt = np.load(out / "gt" / "hands2d.npz")
        np.testing.assert_allclose(gt["points2d"][0, :, 0], rig.project(np.load(out / "gt" / "hands3d.npz")
                                                                          ["points3d"][0, 0]), atol=1e-3)


# -- the capture layout -----------------------------------------------------------------------------------
def test_capture_layout_and_fields(capture):
    cal = list(capture.glob("calibration_*.json"))
    assert len(cal) == 1
    rig = read_panoptic(cal[0])
    assert len(rig) == 4 and rig.names == ["00_00", "00_01", "00_02", "00_03"]
    raw = json.loads(cal[0].read_text())
    assert set(raw["cameras"][0]) == {"name", "type", "resolution", "panel", "node", "K", "distCoef", "R", "t"}
    for name in rig.names:
        for f in range(3):
            assert (capture / "hdImgs" / name / f"{name}_{f:08d}.jpg").is_file()
    gt2 = np.load(capture / "gt" / "hands2d.npz")
    gt3 = np.load(capture / "gt" / "hands3d.npz")
    assert gt2["points2d"].shape == (3, 4, 2, 21, 2) and gt2["points2d"].dtype == np.float32
    assert gt2["visible"].shape == (3, 4, 2, 21) and gt2["visible"].dtype == bool
    assert gt2["in_image"].shape == (3, 4, 2, 21)
    assert gt2["azimuth_deg"].shape == gt2["elevation_deg"].shape == (3, 4, 2)
    assert list(gt2["camera_names"]) == rig.names and list(gt2["frames"]) == [0, 1, 2]
    assert gt3["points3d"].shape == (3, 2, 21, 3) and gt3["points3d"].dtype == np.float64
    meta = json.loads((capture / "meta.json").read_text())
    assert meta["generator"] == "mvboot.synth" and meta["seed"] == 3 and meta["params"]["frames"] == 3
    for f in range(3):
        hand = json.loads((capture / "hdHand3d" / f"handRecon3D_hd{f:08d}.json").read_text())
        assert list(hand) == ["people"] and len(hand["people"]) == 1
        person = hand["people"][0]
        assert person["id"] == 0 and set(person) == {"id", "right_hand", "left_hand"}
        for slot, side in enumerate(("right", "left")):
            h = person[f"{side}_hand"]
            assert set(h) == {"landmarks", "averageScore", "averageReproError", "visibility"}
            assert len(h["landmarks"]) == 63 and len(h["averageScore"]) == 21 and len(h["averageReproError"]) == 21
            np.testing.assert_allclose(np.reshape(h["landmarks"], (21, 3)), gt3["points3d"][f, slot], atol=1e-4)
            assert len(h["visibility"]) == 21
            for j, cams in enumerate(h["visibility"]):
                assert cams == [int(v) for v in np.flatnonzero(gt2["visible"][f, :, slot, j])]
        body = json.loads((capture / "hdPose3d_stage1_coco19" / f"body3DScene_{f:08d}.json").read_text())
        assert body["fpsType"] == "hd_29_97" and len(body["bodies"]) == 1
        j19 = np.reshape(body["bodies"][0]["joints19"], (19, 4))
        for side, slot in (("r", 0), ("l", 1)):
            wrist = j19[COCO19.index(f"{side}_wrist"), :3]
            elbow = j19[COCO19.index(f"{side}_elbow"), :3]
            np.testing.assert_allclose(wrist, gt3["points3d"][f, slot, 0], atol=1e-3)
            # The paper's hand box: centre 0.15 x forearm beyond the wrist lies inside the hand.
            centre = wrist + 0.15 * (wrist - elbow)
            hand = gt3["points3d"][f, slot]
            assert np.linalg.norm(centre - hand.mean(0)) < 8.0
        neck, nose = j19[COCO19.index("neck"), :3], j19[COCO19.index("nose"), :3]
        assert nose[1] < neck[1]  # y points down: the head is above the neck


def test_gt2d_equals_projection_of_gt3d(capture):
    rig = read_panoptic(next(capture.glob("calibration_*.json")))
    gt2 = np.load(capture / "gt" / "hands2d.npz")
    p3 = np.load(capture / "gt" / "hands3d.npz")["points3d"]
    for f in range(p3.shape[0]):
        for slot in range(2):
            proj = rig.project(p3[f, slot])
            np.testing.assert_allclose(gt2["points2d"][f, :, slot], proj, atol=1e-3)
            np.testing.assert_array_equal(gt2["in_image"][f, :, slot], rig.in_image(proj))
    assert not (gt2["visible"] & ~gt2["in_image"]).any()


def test_hand_is_large_and_in_view_with_defaults(tmp_path):
    out = tmp_path / "d"
    write_capture(out, rig="dome10", frames=4, seed=2)
    gt2 = np.load(out / "gt" / "hands2d.npz")
    p = gt2["points2d"][:, :, 0]
    inside = gt2["in_image"][:, :, 0].mean()
    assert inside > 0.9
    height = np.nanmax(p[..., 1], -1) - np.nanmin(p[..., 1], -1)
    size = np.maximum(height, np.nanmax(p[..., 0], -1) - np.nanmin(p[..., 0], -1))
    assert 60 < np.median(size) < 250
    assert 100 < np.median(gt2["hand_size_px"][:, :, 0]) < 250


def test_determinism(tmp_path, capture):
    again = tmp_path / "again"
    write_capture(again, occluders=0.5, hands=2, **SMALL)
    assert _digest(again) == _digest(capture)
    forked = tmp_path / "forked"
    write_capture(forked, occluders=0.5, hands=2, workers=2, **SMALL)
    assert _digest(forked) == _digest(capture)
    s1, s2 = tmp_path / "s1", tmp_path / "s2"
    write_singles(s1, count=4, seed=9)
    write_singles(s2, count=4, seed=9)
    assert _digest(s1) == _digest(s2)


def test_singles_labels(tmp_path):
    out = write_singles(tmp_path / "s", count=6, seed=1, size=128)
    data = json.loads((out / "labels.json").read_text())
    assert data["version"] == 1 and len(data["items"]) == 6
    import cv2

    for it in data["items"]:
        assert set(it) == {"image", "width", "height", "hand", "keypoints", "visible", "azimuth_deg",
                           "elevation_deg", "hand_size_px"}
        img = cv2.imread(str(out / it["image"]))
        assert img.shape == (it["height"], it["width"], 3) == (128, 128, 3)
        kp = np.array(it["keypoints"])
        assert kp.shape == (21, 2) and len(it["visible"]) == 21 and it["hand"] in ("left", "right")
        B = (kp.max(0) - kp.min(0)).max()
        assert 128 / 2.2 * 0.8 < B < 128 / 2.2 * 1.2  # the paper's 2.2 B crop
        assert -90 <= it["elevation_deg"] <= 90 and it["hand_size_px"] > 0


def test_preview_writes_png(tmp_path, capture):
    sheet = preview_sheet(capture, frame=1, tile_width=80)
    assert sheet.ndim == 3 and sheet.shape[1] == 2 * 80
    out = write_preview(capture, 2, tmp_path / "sheet.png", tile_width=80)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="frame 99"):
        preview_sheet(capture, frame=99)


# -- bad input --------------------------------------------------------------------------------------------
def test_bad_rigs_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="focal"):
        write_capture(tmp_path / "a", rig="dome10", frames=1, focal=0)
    with pytest.raises(ValueError, match="focal"):
        write_capture(tmp_path / "a", rig="dome10", frames=1, focal=-5)
    with pytest.raises(ValueError, match="inside the hand"):
        write_capture(tmp_path / "a", rig="dome10", frames=1, distance=10)
    with pytest.raises(ValueError, match="unknown rig"):
        make_rig("dome7")
    with pytest.raises(ValueError, match="distortion"):
        make_rig("ring8", distortion="1,2,3,4,5,6")
    with pytest.raises(ValueError, match="distortion"):
        make_rig("ring8", distortion="fisheye")
    with pytest.raises(ValueError, match="views"):
        make_rig("ring8", views=0)
    assert not (tmp_path / "a").exists()  # nothing written for an impossible rig
    assert np.linalg.norm(make_rig("ring8").centers - CENTER, axis=1).min() > 90


def test_output_folder_rules(tmp_path, capture):
    with pytest.raises(FileExistsError, match="different"):
        write_capture(capture, **{**SMALL, "frames": 2})
    before = _digest(capture)
    with pytest.raises(FileExistsError, match="different"):
        write_singles(capture, count=2)
    assert _digest(capture) == before  # nothing overwritten
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        write_capture(other, **SMALL)
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(FileExistsError, match="not a folder"):
        write_capture(a_file, **SMALL)
    # --force replaces a different capture.
    forced = tmp_path / "forced"
    write_capture(forced, **{**SMALL, "frames": 2})
    write_capture(forced, force=True, **SMALL)
    assert json.loads((forced / "meta.json").read_text())["params"]["frames"] == 3
    assert len(list((forced / "hdHand3d").iterdir())) == 3


def test_unwritable_output_folder(tmp_path):
    import os

    if os.geteuid() == 0:
        target = Path("/sys/mvboot_synth_test")  # read-only even for root
        if target.exists():
            pytest.skip("cannot find an unwritable folder")
    else:
        locked = tmp_path / "locked"
        locked.mkdir()
        locked.chmod(0o500)
        target = locked / "out"
    with pytest.raises(PermissionError, match="mvboot_synth_test|out"):
        write_capture(target, **SMALL)


def test_cli(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "cli"
    assert main(["synth", "capture", "--rig", "stereo2", "--frames", "2", "--resolution", "160x120",
                 "--out", str(out), "--seed", "1"]) == 0
    assert (out / "meta.json").is_file()
    assert main(["synth", "preview", str(out), "--frame", "1", "--out", str(tmp_path / "p.png")]) == 0
    assert (tmp_path / "p.png").is_file()
    assert main(["synth", "singles", "--count", "2", "--out", str(tmp_path / "s"), "--size", "96"]) == 0
    assert main(["synth", "capture", "--rig", "stereo2", "--frames", "3", "--out", str(out)]) == 1
    assert "different" in capsys.readouterr().err
    assert main(["synth", "capture", "--rig", "dome10", "--frames", "1", "--focal", "0",
                 "--out", str(tmp_path / "z")]) == 1
    assert "focal" in capsys.readouterr().err


def test_distorted_render_matches_projection():
    """A small ball rendered through a strongly distorted lens appears where Rig.project puts its centre."""
    eye = np.array([0.0, 0.0, -80.0])
    R, t = look_at(eye, np.zeros(3), (0, -1, 0))
    K = intrinsics(300, 320, 240)
    dist = np.array([-0.5, 0.08, 0.002, -0.001, 0.0])
    rig = Rig([Camera(K, R, t, dist, 320, 240, "00_00")])
    ball = np.array([32.0, 22.0, 0.0])  # far off-axis, where the distortion is strong
    scene = Scene()
    scene.ellipsoid(ball, np.eye(3) * 1.0, scene.materials.add([0.8, 0.6, 0.5]))
    vr, _ = Renderer(rig).render(scene, sc.sample_lighting(np.random.default_rng(0), np.array([0, -1.0, 0])), 0)
    x0, y0, _, _ = vr.box
    ys, xs = np.mgrid[0:vr.alpha.shape[0], 0:vr.alpha.shape[1]]
    w = vr.alpha / vr.alpha.sum()
    centroid = np.array([(xs * w).sum() + x0, (ys * w).sum() + y0])
    expected = rig.project(ball[None])[0, 0]
    undistorted = Rig([Camera(K, R, t, np.zeros(5), 320, 240)]).project(ball[None])[0, 0]
    assert np.linalg.norm(expected - undistorted) > 10  # the lens moves it a lot
    assert np.linalg.norm(centroid - expected) < 0.6


def test_contact_poses_touch_thumb_to_index():
    rng = np.random.default_rng(8)
    shape = HandShape.sample(rng, 19.0)
    for name in ("pinch", "ok"):
        a = sample_pose(rng, name, jitter_deg=0, shape=shape)
        assert np.all(a >= ANGLE_LO) and np.all(a <= ANGLE_HI)
        j = forward_kinematics(shape, a).joints
        assert np.linalg.norm(j[4] - j[8]) < 2.0  # thumb and index pads meet


# -- look variants ----------------------------------------------------------------------------------------
def test_default_look_makes_the_standard_draws():
    """Look "default" must reproduce the sampling from before looks existed: values pinned from that code."""
    look = lk.LOOKS["default"]
    r = np.random.default_rng(0)
    light = look.sample_lighting(r, np.array([0, -1.0, 0]))
    skin = look.sample_skin(r)
    sensor = look.sample_sensor(r)
    np.testing.assert_allclose([light.key, light.fill, light.ambient, light.wrap],
                               [0.929223, 0.530024, 0.23052, 0.464351], atol=1e-6)
    np.testing.assert_allclose(light.color, [0.996604, 0.986377, 1.017019], atol=1e-6)
    np.testing.assert_allclose(skin.dorsal, [0.780128, 0.58996, 0.470166], atol=1e-6)
    np.testing.assert_allclose([sensor.gain, sensor.noise, sensor.blur], [0.939914, 3.682498, 0.582471], atol=1e-6)
    assert abs(r.random() - 0.615385) < 1e-6  # and the stream is where it was
    # The sleeve as the capture drew it before (a 70 % coin, then start and colour).
    for seed in range(6):
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        old = (float(a.uniform(7.0, 20.0)), sc.srgb_to_linear(sc.random_color(a))) if a.random() < 0.7 else None
        new = look.sample_sleeve(b, 0.7, (7.0, 20.0))
        assert (old is None) == (new is None) and a.random() == b.random()
        if old is not None:
            assert old[0] == new[0] and np.array_equal(old[1], new[1])
    # Crops of the default look: camera draws (after skin and sleeve) and image means (after light, background,
    # sensor) pinned from the pre-look renderer.
    pinned = [("left", 34.451, -105.859, [141.6, 127.9, 170.4]), ("right", 32.157, 134.657, [141.1, 146.4, 152.1]),
              ("left", 30.569, 44.089, [169.9, 66.2, 166.2])]
    for i, (hand, size_px, az, mean) in enumerate(pinned):
        img, label = render_single(np.random.default_rng([7, 11, i]), 48, 0.5)
        img2, label2 = render_single(np.random.default_rng([7, 11, i]), 48, 0.5, lk.LOOKS["default"])
        assert np.array_equal(img, img2) and label == label2
        assert (label["hand"], label["hand_size_px"], label["azimuth_deg"]) == (hand, size_px, az)
        np.testing.assert_allclose(img.reshape(-1, 3).mean(0), mean, atol=0.5)


def test_default_look_writes_the_same_bytes(tmp_path, capture):
    kw = dict(occluders=0.5, hands=2, **SMALL)
    write_capture(tmp_path / "d", look="default", **kw)
    assert _digest(tmp_path / "d") == _digest(capture)
    assert "look" not in json.loads((capture / "meta.json").read_text())["params"]
    assert not (capture / "gt" / "looks.json").exists()
    write_singles(tmp_path / "s1", count=3, seed=9, size=48)
    write_singles(tmp_path / "s2", count=3, seed=9, size=48, look=["default"])
    assert _digest(tmp_path / "s1") == _digest(tmp_path / "s2")


_LUM = np.array([0.299, 0.587, 0.114])
_LAPLACE = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


@functools.cache
def _look_stats(name: str, n: int = 8, size: int = 96) -> dict:
    """Statistics of `n` crops and backgrounds of a look: skin at the palm keypoints, image mean, R/B, sensor
    noise (Immerkaer's estimate on the grey image), background std and gradient magnitude."""
    import cv2

    look = lk.LOOKS[name]
    skin, means, noise = [], [], []
    for i in range(n):
        img, label = render_single(np.random.default_rng([5, 11, i]), size, 0.0, look)
        palm = [0, 5, 9, 13, 17]
        kp = np.round(np.array(label["keypoints"])[palm]).astype(int)
        ok = np.array(label["visible"])[palm] & np.all((kp >= 1) & (kp < size - 1), 1)
        skin += [img[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).mean(0) for x, y in kp[ok]]
        means.append(img.reshape(-1, 3).mean(0))
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
        noise.append(np.sqrt(np.pi / 2) / 6 * np.abs(cv2.filter2D(grey, -1, _LAPLACE))[1:-1, 1:-1].mean())
    bgs = [look.make_background(np.random.default_rng([5, 3, i]), size, size).astype(np.float32) for i in range(n)]
    grads = [np.hypot(cv2.Sobel(g, -1, 1, 0), cv2.Sobel(g, -1, 0, 1)).mean()
             for g in (cv2.cvtColor(b, cv2.COLOR_RGB2GRAY) for b in bgs)]
    skin, mean = np.mean(skin, 0), np.mean(means, 0)
    return {"skin": float(skin @ _LUM), "skin_rb": float(skin[0] / skin[2]), "lum": float(mean @ _LUM),
            "rb": float(mean[0] / mean[2]), "noise": float(np.mean(noise)),
            "bg_std": float(np.mean([b.reshape(-1, 3).std(0).mean() for b in bgs])), "bg_grad": float(np.mean(grads))}


# What each preset claims to change, as (statistic, test against the default look's value).
_CLAIMS = {
    "studio": [("bg_std", lambda v, d: v < 0.25 * d), ("noise", lambda v, d: v < 0.8 * d)],
    "warm-indoor": [("rb", lambda v, d: v > d + 0.25), ("bg_grad", lambda v, d: v > 2.0 * d)],
    "dark-skin-sleeve": [("skin", lambda v, d: v < d - 25)],
    "lab-noisy": [("noise", lambda v, d: v > 1.8 * d), ("bg_std", lambda v, d: v < 0.6 * d)],
    "dim": [("lum", lambda v, d: v < 0.7 * d)],
}


def test_every_look_changes_what_it_claims_and_keeps_a_natural_hand():
    assert set(lk.LOOKS) == {"default"} | set(_CLAIMS)  # a new preset needs its claim here
    base = _look_stats("default")
    for name, claims in _CLAIMS.items():
        st = _look_stats(name)
        for key, ok in claims:
            assert ok(st[key], base[key]), (name, key, st[key], base[key])
    for name in lk.LOOKS:
        st = _look_stats(name)
        assert 40 < st["skin"] < 220 and st["skin_rb"] > 1.2, (name, st)  # skin: neither clipped nor grey/blue
    # The families behind the claims, straight from the samplers.
    r = np.random.default_rng(1)
    dark = [lk.LOOKS["dark-skin-sleeve"].sample_skin(r).dorsal.mean() for _ in range(20)]
    light = [lk.LOOKS["dim"].sample_skin(r).dorsal.mean() for _ in range(20)]
    assert max(dark) < min(light)
    assert all(lk.LOOKS["dark-skin-sleeve"].sample_sleeve(r, 0.6, (6.0, 20.0)) is not None for _ in range(20))
    assert all(lk.LOOKS["lab-noisy"].sample_sensor(r).blur >= 1.0 for _ in range(20))


def test_look_specs_and_bad_names(tmp_path):
    assert lk.parse_looks(None) == ("default",)
    assert lk.parse_looks("studio, dim,studio") == ("studio", "dim")
    assert lk.parse_looks("all,-lab-noisy") == lk.parse_looks("-lab-noisy") == lk.training_looks("lab-noisy")
    assert "lab-noisy" not in lk.training_looks("lab-noisy") and "default" in lk.training_looks("lab-noisy")
    assert lk.training_looks(["dim", "studio"], include_default=False) == ("warm-indoor", "dark-skin-sleeve",
                                                                           "lab-noisy")
    with pytest.raises(ValueError, match="unknown look 'sunset'.*known looks: default, studio"):
        write_singles(tmp_path / "bad", count=2, look="studio,sunset")
    with pytest.raises(ValueError, match="unknown look 'sunset'"):
        write_capture(tmp_path / "bad", look=["sunset"], **SMALL)
    with pytest.raises(ValueError, match="leaves no look"):
        lk.parse_looks("studio,-studio")
    with pytest.raises(ValueError, match="unknown background 'beach'"):
        lk.Look("x", background="beach")
    with pytest.raises(ValueError, match="unknown look"):
        lk.training_looks("sunset")
    assert not (tmp_path / "bad").exists()


def test_mixed_looks_per_crop_and_per_frame(tmp_path):
    out = write_singles(tmp_path / "mix", count=6, seed=3, size=48, look="studio,lab-noisy")
    items = json.loads((out / "labels.json").read_text())["items"]
    names = [it["look"] for it in items]
    assert set(names) == {"studio", "lab-noisy"}
    assert json.loads((out / "meta.json").read_text())["params"]["look"] == "studio,lab-noisy"
    alone = write_singles(tmp_path / "studio", count=6, seed=3, size=48, look="studio")
    for it in json.loads((alone / "labels.json").read_text())["items"]:
        assert it["look"] == "studio"
    for i, name in enumerate(names):  # crop i of the mix is crop i of the set in its look alone
        if name == "studio":
            assert (out / items[i]["image"]).read_bytes() == (alone / items[i]["image"]).read_bytes()
    kw = dict(rig="stereo2", frames=4, width=96, height=72, seed=1)
    cap = write_capture(tmp_path / "cmix", look="dim,warm-indoor", **kw)
    doc = json.loads((cap / "gt" / "looks.json").read_text())
    assert doc["looks"] == ["dim", "warm-indoor"] and len(doc["frames"]) == 4
    assert set(doc["frames"]) == set(doc["looks"])
    dim = write_capture(tmp_path / "cdim", look="dim", **kw)
    for f, name in enumerate(doc["frames"]):
        rel = f"hdImgs/00_00/00_00_{f:08d}.jpg"
        assert ((cap / rel).read_bytes() == (dim / rel).read_bytes()) == (name == "dim")
    # Another look is a different capture: refused without --force, and the message names the look.
    with pytest.raises(FileExistsError, match="look='dim', this run look='studio'"):
        write_capture(dim, look="studio", **kw)
    plain = write_capture(tmp_path / "plain", **kw)
    with pytest.raises(FileExistsError, match="look='default', this run look='dim'"):
        write_capture(plain, look="dim", **kw)


def test_cli_look_flag(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "s"
    assert main(["synth", "singles", "--count", "3", "--size", "48", "--out", str(out), "--look", "all,-default"]) == 0
    items = json.loads((out / "labels.json").read_text())["items"]
    assert all(it["look"] in lk.LOOKS and it["look"] != "default" for it in items)
    cap = tmp_path / "c"
    assert main(["synth", "capture", "--rig", "stereo2", "--frames", "1", "--resolution", "96x72", "--out", str(cap),
                 "--look", "lab-noisy"]) == 0
    assert json.loads((cap / "meta.json").read_text())["params"]["look"] == "lab-noisy"
    capsys.readouterr()
    for cmd in ("singles", "capture"):
        with pytest.raises(SystemExit) as exc:
            main(["synth", cmd, "--out", str(tmp_path / "z"), "--look", "studio,sunset"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert "argument --look: unknown look 'sunset'" in err and "studio" in err and "lab-noisy" in err
    assert not (tmp_path / "z").exists()
