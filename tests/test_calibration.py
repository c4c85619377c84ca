import json

import numpy as np
import pytest

from core.formats.calibration import (
    CalibrationError,
    load_calibration,
    read_anipose,
    read_opencv,
    read_panoptic,
    save_calibration,
    write_anipose,
    write_opencv,
    write_panoptic,
)
from tests.conftest import ring_rig


def assert_same_rig(a, b, names=True):
    assert len(a) == len(b)
    for ca, cb in zip(a, b, strict=True):
        np.testing.assert_allclose(ca.K, cb.K, atol=1e-9)
        np.testing.assert_allclose(ca.R, cb.R, atol=1e-9)
        np.testing.assert_allclose(ca.t, cb.t, atol=1e-9)
        np.testing.assert_allclose(ca.dist, cb.dist, atol=1e-12)
        assert (ca.width, ca.height) == (cb.width, cb.height)
        if names:
            assert ca.name == cb.name


def test_panoptic_round_trip(tmp_path):
    rig = ring_rig(12)
    rig = type(rig)([type(c)(c.K, c.R, c.t, c.dist, c.width, c.height, f"00_{i:02d}") for i, c in enumerate(rig)])
    path = tmp_path / "calibration_seq.json"
    write_panoptic(path, rig, source="seq")
    data = json.loads(path.read_text())
    cam0 = data["cameras"][0]
    assert {"name", "type", "resolution", "panel", "node", "K", "distCoef", "R", "t"} <= set(cam0)
    assert (cam0["panel"], cam0["node"]) == (0, 0) and np.shape(cam0["t"]) == (3, 1)
    assert_same_rig(read_panoptic(path), rig)
    assert_same_rig(load_calibration(path), rig)


def test_panoptic_accepts_flat_t_and_filters_type(tmp_path):
    rig = ring_rig(3)
    path = tmp_path / "calibration_x.json"
    write_panoptic(path, rig)
    data = json.loads(path.read_text())
    for c in data["cameras"]:
        c["t"] = np.ravel(c["t"]).tolist()
    data["cameras"][1]["type"] = "vga"
    path.write_text(json.dumps(data))
    got = read_panoptic(path)
    assert len(got) == 2
    np.testing.assert_allclose(got[1].t, rig[2].t)
    assert len(read_panoptic(path, camera_type=None)) == 3


def test_anipose_round_trip_keeps_numeric_order(tmp_path):
    rig = ring_rig(12)
    path = tmp_path / "calibration.toml"
    write_anipose(path, rig)
    got = read_anipose(path)
    assert_same_rig(got, rig)
    # cam_10 and cam_11 must follow cam_9, not cam_1 (aniposelib sorts names as strings).
    assert [c.name for c in got] == [c.name for c in rig]


def test_anipose_sections_out_of_order(tmp_path):
    rig = ring_rig(11)
    path = tmp_path / "calibration.toml"
    write_anipose(path, rig)
    blocks = path.read_text().split("\n\n")
    cams, rest = blocks[:11], blocks[11:]
    path.write_text("\n\n".join(sorted(cams) + rest))  # string order: cam_0, cam_1, cam_10, cam_2, ...
    assert [c.name for c in read_anipose(path)] == [c.name for c in rig]


@pytest.mark.parametrize("suffix", [".json", ".yml"])
def test_opencv_round_trip(tmp_path, suffix):
    rig = ring_rig(4)
    path = tmp_path / f"calib{suffix}"
    write_opencv(path, rig)
    assert_same_rig(read_opencv(path), rig)
    assert_same_rig(load_calibration(path), rig)


def test_opencv_single_camera_with_rvec(tmp_path):
    rig = ring_rig(1)
    c = rig[0]
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"camera_matrix": c.K.tolist(), "distortion_coefficients": c.dist.tolist(),
                                "rvec": c.rvec.tolist(), "tvec": c.t.tolist(), "image_size": [c.width, c.height]}))
    assert_same_rig(read_opencv(path), rig, names=False)


def test_save_calibration_by_suffix(tmp_path):
    rig = ring_rig(3)
    for name in ("a.toml", "b.yaml", "calibration_c.json"):
        save_calibration(tmp_path / name, rig)
        assert_same_rig(load_calibration(tmp_path / name), rig)


def test_missing_field_names_file_and_field(tmp_path):
    path = tmp_path / "calibration_bad.json"
    write_panoptic(path, ring_rig(2))
    data = json.loads(path.read_text())
    del data["cameras"][1]["K"]
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError) as exc:
        read_panoptic(path)
    assert str(path) in str(exc.value) and "'K'" in str(exc.value) and "cameras[1]" in str(exc.value)


def test_malformed_fields(tmp_path):
    path = tmp_path / "calibration.toml"
    write_anipose(path, ring_rig(2))
    text = path.read_text()
    bad = text.replace("rotation = [", "rotation = [1.0, ", 1)
    path.write_text(bad)
    with pytest.raises(CalibrationError, match="rotation"):
        read_anipose(path)
    path.write_text(text.replace("matrix = [[", "matrix = [[0.0, 0.0, 0.0], [", 1).replace(
        "matrix = [[0.0, 0.0, 0.0], [", "matrix = [[", 0))
    p2 = tmp_path / "calibration_zero.json"
    write_panoptic(p2, ring_rig(1))
    d = json.loads(p2.read_text())
    d["cameras"][0]["K"] = [[0, 0, 0], [0, 0, 0], [0, 0, 1]]
    p2.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="focal"):
        read_panoptic(p2)
    d["cameras"][0]["K"] = "not a matrix"
    p2.write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="'K'"):
        read_panoptic(p2)


def test_unreadable_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.json")
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(p)
    p = tmp_path / "broken.toml"
    p.write_text("[cam_0\nsize=")
    with pytest.raises(CalibrationError, match="TOML"):
        load_calibration(p)
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        load_calibration(tmp_path / "x.txt")
