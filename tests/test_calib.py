"""Rig calibration from ChArUco board footage rendered through a rig with known cameras."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from app.cli import main
from core.calib import CalibrationInputError
from core.calib.bundle import Observations, bundle_adjust, jacobian_sparsity
from core.calib.charuco import BoardDetections, BoardSpec, detect_sources, open_sources
from core.calib.evaluate import noise_floor, rig_errors, truth_start
from core.calib.pipeline import CalibrationOptions, board_world, calibrate
from core.formats.calibration import load_calibration, read_panoptic
from core.synth.board import read_board_truth, write_board_capture

FRAMES = 60
BOARD_ARGS = ["--squares", "7x5", "--square-size", "4", "--marker-size", "3"]


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    """A ring of 5 cameras at 480×360 with mild distortion, 60 frames of the board as image folders."""
    out = tmp_path_factory.mktemp("board") / "ring5"
    write_board_capture(out, rig="ring8", views=5, frames=FRAMES, width=480, height=360, fmt="png", seed=3)
    return out


@pytest.fixture(scope="module")
def truth(footage):
    return read_panoptic(next(footage.glob("calibration_*.json")))


@pytest.fixture(scope="module")
def detections(footage):
    spec, _, _ = read_board_truth(footage)
    return detect_sources(open_sources([footage / "images"]), spec)


@pytest.fixture(scope="module")
def result(detections, footage):
    spec, _, _ = read_board_truth(footage)
    return calibrate(detections, spec)


def _project_truth(truth, footage):
    spec, Rb, tb = read_board_truth(footage)
    pts = np.einsum("fij,nj->fni", Rb, spec.object_points()) + tb[:, None]  # (F, N, 3) world
    return np.stack([cam.project(pts) for cam in truth], axis=1)  # (F, V, N, 2)


def test_rendered_corners_follow_the_camera_model(footage, truth, detections):
    """Detected corners sit on the true projections (distortion included): the renderer is exact."""
    err = detections.corners - _project_truth(truth, footage)
    seen = detections.seen
    assert seen.sum() > 0.3 * seen.size
    d = np.linalg.norm(err[seen], axis=-1)
    assert np.sqrt(np.mean(d ** 2)) < 0.3
    assert np.median(d) < 0.2
    assert np.abs(err[seen].mean(0)).max() < 0.05  # no half-pixel convention slip


@pytest.fixture(scope="module")
def floor(detections, footage, truth):
    spec, _, _ = read_board_truth(footage)
    return noise_floor(truth, detections, spec)[0]


def test_calibration_recovers_the_cameras(result, truth, floor):
    """Within fixed tolerances of the truth, and within 1.5x of the noise floor (the same adjustment started
    from the true cameras) for every camera."""
    e, f = rig_errors(result.rig, truth), rig_errors(floor, truth)
    assert np.max(e["centre"]) < 1.0          # cm
    assert np.max(e["rotation_deg"]) < 0.8
    assert np.max(e["focal_pct"]) < 1.5
    assert np.median(e["principal_px"]) < 6.0
    for key, slack in (("centre", 0.05), ("rotation_deg", 0.05), ("focal_pct", 0.05), ("principal_px", 0.5)):
        assert np.all(e[key] <= 1.5 * f[key] + slack), key
    assert result.bundle.history[-1]["rms"] < 0.3


def test_bundle_adjustment_improves_on_the_spanning_tree(result, truth):
    """The chained pairwise poses alone are worse than the adjusted rig."""
    from core.camera import Camera, Rig

    s = result.initial
    init = Rig([Camera(s.K[v], s.R[v], s.t[v], s.dist[v], c.width, c.height, c.name)
                for v, c in enumerate(result.rig)])
    before, after = rig_errors(init, truth), rig_errors(result.rig, truth)
    assert np.median(after["centre"]) < 0.7 * np.median(before["centre"])
    assert np.median(after["principal_px"]) <= np.median(before["principal_px"])


def test_bundle_from_the_truth_stays_there(detections, footage, truth):
    """Started from the true cameras, the adjustment moves them by no more than the noise allows."""
    spec, _, _ = read_board_truth(footage)
    start = truth_start(truth, detections, spec)
    obs = Observations.from_corners(detections.corners)
    res = bundle_adjust(start, obs, spec.object_points(), refine_intrinsics=False)
    moved = np.linalg.norm(res.state.t - start.t, axis=1)
    assert moved.max() < 0.3
    assert res.history[-1]["rms"] < 0.3


def test_jacobian_structure_matches_finite_differences(detections, footage, truth):
    spec, _, _ = read_board_truth(footage)
    start = truth_start(truth, detections, spec)
    obs = Observations.from_corners(detections.corners[:6])
    from core.calib.bundle import N_BOARD, N_CAM, RigState, pack, project

    state = RigState(start.K, start.dist, start.R, start.t, start.Rb[:6], start.tb[:6])
    x = pack(state)
    V, F = len(state.K), 6
    S = jacobian_sparsity(obs, V, F, np.ones(len(x), bool)).toarray()
    rng = np.random.default_rng(0)
    for col in rng.choice(len(x), 25, replace=False):
        xp = x.copy()
        xp[col] += 1e-6 * max(1.0, abs(x[col]))
        changed = np.abs(project(xp, V, F, obs, spec.object_points()) - project(x, V, F, obs, spec.object_points()))
        rows = changed.ravel() > 0
        assert not np.any(rows & ~S[:, col].astype(bool))
    assert S.shape == (2 * len(obs), V * N_CAM + F * N_BOARD)
    from core.calib.bundle import project_per_observation

    x[10:V * N_CAM:N_CAM] = -0.05  # some distortion, so every term of the model is exercised
    np.testing.assert_allclose(project(x, V, F, obs, spec.object_points()),
                               project_per_observation(x, V, F, obs, spec.object_points()), atol=1e-9)


def test_cli_writes_calibration_and_report(footage, truth, tmp_path):
    from db.store import Store

    db = tmp_path / "m.db"
    Store.open(db).add_capture("rig", tmp_path / "capture", "videos", meta={"source": "videos"})
    out = tmp_path / "calib.toml"
    rc = main(["calibrate", *BOARD_ARGS, str(footage / "images"), "--out", str(out), "--no-progress",
               "--import", "rig", "--db", str(db)])
    assert rc == 0
    meta = Store.open(db).get_capture("rig").meta
    assert meta["source"] == "videos"
    assert [c["camera"] for c in meta["calibration_report"]["cameras"]] == truth.names
    rig = load_calibration(out)
    assert np.max(rig_errors(rig, truth)["centre"]) < 1.0
    rep = json.loads((tmp_path / "calib_report" / "report.json").read_text())
    assert [c["camera"] for c in rep["cameras"]] == truth.names
    for c in rep["cameras"]:
        assert c["corners"] > 100 and c["frames"] > 5 and 0 < c["coverage"] <= 1
        assert c["rms_px"] < 0.5
        img = cv2.imread(str(tmp_path / "calib_report" / f"coverage_{c['camera']}.png"))
        assert img is not None and img.shape[1] > 100
    assert "<script" not in (tmp_path / "calib_report" / "report.html").read_text()
    # the Dashboard shows the imported report, one row per camera, store strings escaped
    from types import SimpleNamespace

    from app.ui.dashboard import dashboard_html

    with Store.open(db) as store:
        cap = store.get_capture("rig")
        bad = dict(cap.meta)
        bad["calibration_report"] = {**bad["calibration_report"], "cameras": [
            {**bad["calibration_report"]["cameras"][0], "camera": "<img src=x onerror=alert(1)>",
             "warnings": ["sees too little <b>"]}, *bad["calibration_report"]["cameras"][1:]]}
        page = dashboard_html(SimpleNamespace(store=store))
        assert page.count("<tr") - page.count("<tr><th") >= len(truth.names)
        assert all(n in page for n in truth.names) and "Calibration of capture rig" in page
        store.add_capture("rig", cap.root, cap.kind, meta=bad)
        page = dashboard_html(SimpleNamespace(store=store))
        assert "<img src=x" not in page and "&lt;img src=x onerror=alert(1)&gt;" in page
        assert "sees too little &lt;b&gt;" in page


def test_world_on_the_board(result, footage, truth):
    """--world board puts the origin on the board at the chosen frame."""
    spec, Rb, tb = read_board_truth(footage)
    det = result.detections
    k = int(np.argmax(det.counts.astype(bool).sum(1)))
    frame = int(det.frames[k])
    state = board_world(result.bundle.state, det, result.observations, result.bundle.inliers, frame)
    centres = -np.einsum("vji,vj->vi", state.R, state.t)
    want = (truth.centers - tb[frame]) @ Rb[frame]  # the true centres in the true board frame at that frame
    assert np.max(np.linalg.norm(centres - want, axis=1)) < 1.5
    assert np.allclose(state.Rb[k], np.eye(3), atol=1e-9) and np.allclose(state.tb[k], 0, atol=1e-9)
    with pytest.raises(CalibrationInputError, match="--world-frame 100000"):
        board_world(result.bundle.state, det, result.observations, result.bundle.inliers, 100000)


# -- bad input ----------------------------------------------------------------------------------------------
def _run_fails(capsys, args, out):
    rc = main(["calibrate", *args, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert not out.exists() and not out.with_name(out.stem + "_report").exists()
    return err[-1]


def test_camera_without_board(footage, tmp_path, capsys):
    inputs = tmp_path / "cams"
    shutil.copytree(footage / "images", inputs)
    blank = inputs / "99_99"
    blank.mkdir()
    for f in range(FRAMES):
        cv2.imwrite(str(blank / f"{f:06d}.png"), np.full((360, 480), 128, np.uint8))
    line = _run_fails(capsys, [*BOARD_ARGS, str(inputs)], tmp_path / "c.json")
    assert "camera 99_99" in line and f"no board found in {FRAMES} frames" in line


def test_unopenable_video(footage, tmp_path, capsys):
    bad = tmp_path / "00_07.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    cams = sorted((footage / "images").iterdir())
    line = _run_fails(capsys, [*BOARD_ARGS, *map(str, cams), str(bad)], tmp_path / "c.json")
    assert str(bad) in line and "cannot be opened as a video" in line


def test_wrong_board_size(footage, tmp_path, capsys):
    args = ["--squares", "5x4", "--square-size", "4", "--marker-size", "3", str(footage / "images")]
    line = _run_fails(capsys, args, tmp_path / "c.json")
    assert "few corners found" in line and "--squares" in line


def test_disconnected_camera(detections, footage):
    """A camera that never sees the board together with another one is named; the rest can be calibrated."""
    spec, _, _ = read_board_truth(footage)
    F = len(detections.frames)
    # the last camera's views moved to frames no other camera has; half of them, to keep the test short
    src = detections.corners[::2]
    h = len(src)
    corners = np.full((2 * h,) + detections.corners.shape[1:], np.nan)
    corners[:h, :4], corners[h:, 4] = src[:, :4], src[:, 4]
    markers = np.zeros((2 * h, 5), np.int64)
    markers[:h, :4], markers[h:, 4] = detections.markers[::2, :4], detections.markers[::2, 4]
    det = BoardDetections(detections.names, detections.sizes, np.arange(2 * h), corners, markers,
                          [set() for _ in range(5)])
    assert F >= 2 * h - 1
    with pytest.raises(CalibrationInputError, match=r"cameras 00_04 share no board views.*--drop-disconnected"):
        calibrate(det, spec)
    res = calibrate(det, spec, CalibrationOptions(drop_disconnected=True))
    assert res.rig.names == detections.names[:4] and list(res.dropped_cameras) == ["00_04"]


def test_board_spec_errors():
    with pytest.raises(ValueError, match="--marker-size"):
        BoardSpec((7, 5), 4.0, 5.0)
    with pytest.raises(ValueError, match="--dictionary"):
        BoardSpec((7, 5), 4.0, 3.0, "DICT_NOPE")
    with pytest.raises(ValueError, match="needs 55 markers"):
        BoardSpec((11, 10), 4.0, 3.0, "DICT_4X4_50")
