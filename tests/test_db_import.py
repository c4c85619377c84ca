"""Importing Panoptic-layout captures (and synthetic ones with gt/) into the store."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from core.camera import Camera, Rig, intrinsics, look_at
from core.formats.calibration import write_panoptic
from db.panoptic import CaptureImportError, import_panoptic, probe_image
from db.store import Store

W, H = 64, 48


def make_rig(n_views: int = 3) -> Rig:
    cams = []
    for i in range(n_views):
        a = 2 * np.pi * i / n_views
        R, t = look_at(np.array([300 * np.cos(a), 300 * np.sin(a), 100.0]), np.zeros(3))
        cams.append(Camera(intrinsics(80.0, W, H), R, t, np.array([0.01, 0, 0, 0, 0]), W, H, f"00_{i:02d}"))
    return Rig(cams)


def make_panoptic(root: Path, n_views: int = 3, frames=(0, 1, 2, 3), seq: str = "tiny", hands: bool = True,
                  bodies: bool = True, synthetic: bool = False) -> Path:
    """A tiny Panoptic capture: calibration, JPEGs, hand and body JSON (and gt/ when synthetic)."""
    root.mkdir(parents=True, exist_ok=True)
    rig = make_rig(n_views)
    write_panoptic(root / f"calibration_{seq}.json", rig, source=seq)
    rng = np.random.default_rng(0)
    for cam in rig:
        d = root / "hdImgs" / cam.name
        d.mkdir(parents=True, exist_ok=True)
        for f in frames:
            cv2.imwrite(str(d / f"{cam.name}_{f:08d}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    pts = rng.normal(0, 5, (len(frames), 2, 21, 3))
    if hands:
        (root / "hdHand3d").mkdir(exist_ok=True)
        for i, f in enumerate(frames):
            person = {"id": 0, "right_hand": {"landmarks": pts[i, 0].ravel().tolist(), "averageScore": [0.5] * 21,
                                              "averageReproError": [1.0] * 21, "visibility": [[0, 1]] * 21}}
            if i % 2 == 0:
                person["left_hand"] = {"landmarks": pts[i, 1].ravel().tolist(), "averageScore": [0.4] * 21}
            (root / "hdHand3d" / f"handRecon3D_hd{f:08d}.json").write_text(json.dumps({"people": [person]}))
    if bodies:
        (root / "hdPose3d_stage1_coco19").mkdir(exist_ok=True)
        for f in frames:
            body = {"version": 1, "univTime": 0, "fpsType": "hd_29_97",
                    "bodies": [{"id": 3, "joints19": rng.normal(0, 50, (19, 4)).ravel().tolist()}]}
            (root / "hdPose3d_stage1_coco19" / f"body3DScene_{f:08d}.json").write_text(json.dumps(body))
    if synthetic:
        (root / "gt").mkdir(exist_ok=True)
        F, V = len(frames), n_views
        p2 = rng.uniform(0, W, (F, V, 2, 21, 2)).astype(np.float32)
        p2[:, :, 1] = np.nan  # no left hand
        np.savez(root / "gt" / "hands2d.npz", points2d=p2, visible=np.ones((F, V, 2, 21), bool),
                 in_image=np.ones((F, V, 2, 21), bool), azimuth_deg=np.full((F, V, 2), 10.0),
                 elevation_deg=np.full((F, V, 2), 60.0), hand_size_px=np.full((F, V, 2), 25.0),
                 frames=np.array(frames), camera_names=np.array(rig.names))
        p3 = pts.copy()
        p3[:, 1] = np.nan
        np.savez(root / "gt" / "hands3d.npz", points3d=p3, frames=np.array(frames))
        (root / "meta.json").write_text(json.dumps({"generator": "test", "version": 1, "seed": 0}))
    return root


def table_counts(db: Path) -> dict[str, int]:
    con = sqlite3.connect(db)
    try:
        names = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        return {n: con.execute(f"SELECT COUNT(*) FROM {n}").fetchone()[0] for n in names}
    finally:
        con.close()


def test_import_reimport_idempotent(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap")
    db = tmp_path / "m.db"
    store = Store(db)
    rep = import_panoptic(store, cap_dir)
    assert (rep.cameras, rep.frames, rep.images, rep.new_images) == (3, 4, 12, 12)
    assert rep.images_by_status == {"ok": 12}
    assert rep.hands3d == 4 + 2 and rep.bodies3d == 4 and rep.kind == "panoptic"
    cap = store.get_capture(rep.capture_id)
    assert cap.unit == "cm" and cap.unit_m == 0.01 and cap.name == "tiny"
    rig = store.rig(rep.capture_id)
    assert rig.names == ["00_00", "00_01", "00_02"]
    np.testing.assert_allclose(rig.P, make_rig().P)
    grid = store.image_grid(rep.capture_id)
    assert grid.image_ids.shape == (4, 3) and grid.ok.all()
    assert Path(grid.paths[2][1]).name == "00_01_00000002.jpg" and Path(grid.paths[2][1]).is_file()
    fids, h3, score = store.get_hands3d(rep.capture_id)
    assert h3.shape == (4, 2, 21, 3) and np.isfinite(h3[:, 0]).all() and np.isnan(h3[1, 1]).all()
    assert np.allclose(score[0, 0], 0.5)
    bodies = store.get_bodies(rep.capture_id)
    assert len(bodies) == 4 and bodies[int(fids[0])][1].shape == (1, 19, 4)

    before = table_counts(db)
    rep2 = import_panoptic(store, cap_dir)
    assert rep2.capture_id == rep.capture_id and rep2.new_images == 0 and rep2.new_frames == 0
    assert table_counts(db) == before
    # a new frame on disk is added on re-import, nothing else duplicated
    for cam in rig:
        cv2.imwrite(str(cap_dir / "hdImgs" / cam.name / f"{cam.name}_00000009.jpg"), np.zeros((H, W, 3), np.uint8))
    rep3 = import_panoptic(store, cap_dir)
    assert (rep3.frames, rep3.new_frames, rep3.new_images) == (5, 1, 3)


def test_missing_and_corrupt_images_recorded(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    (cap_dir / "hdImgs/00_01/00_01_00000002.jpg").unlink()
    p = cap_dir / "hdImgs/00_02/00_02_00000001.jpg"
    p.write_bytes(p.read_bytes()[:200])  # truncated
    (cap_dir / "hdImgs/00_00/00_00_00000003.jpg").write_bytes(b"not an image")
    store = Store(tmp_path / "m.db")
    warnings = []
    rep = import_panoptic(store, cap_dir, warn=warnings.append)
    assert rep.images_by_status == {"ok": 9, "missing": 1, "corrupt": 2}
    assert warnings and "not usable" in warnings[-1]
    rows = {Path(r.path).name: r for r in store.images(rep.capture_id) if r.status != "ok"}
    assert rows["00_01_00000002.jpg"].status == "missing"
    assert "truncated" in rows["00_02_00000001.jpg"].message
    assert rows["00_00_00000003.jpg"].status == "corrupt"
    grid = store.image_grid(rep.capture_id)
    assert grid.ok.sum() == 9 and grid.status[2][1] == "missing"
    # lazily discovered problem
    ok_id = int(grid.image_ids[0, 0])
    store.mark_image(ok_id, "corrupt", "cv2.imread returned None")
    assert store.image_grid(rep.capture_id).ok.sum() == 8
    # fixing the file and re-importing marks it ok again
    cv2.imwrite(str(cap_dir / "hdImgs/00_01/00_01_00000002.jpg"), np.zeros((H, W, 3), np.uint8))
    rep2 = import_panoptic(store, cap_dir)
    assert rep2.images_by_status["ok"] == 10 and rep2.new_images == 0


def test_probe_image(tmp_path):
    p = tmp_path / "a.jpg"
    cv2.imwrite(str(p), np.zeros((30, 40, 3), np.uint8))
    assert probe_image(p) == ("ok", 40, 30, None)
    q = tmp_path / "a.png"
    cv2.imwrite(str(q), np.zeros((30, 40, 3), np.uint8))
    assert probe_image(q) == ("ok", 40, 30, None)
    q.write_bytes(q.read_bytes()[:-12])
    assert probe_image(q)[0] == "corrupt"
    assert probe_image(tmp_path / "nope.jpg")[0] == "missing"
    (tmp_path / "e.jpg").write_bytes(b"")
    assert probe_image(tmp_path / "e.jpg")[0] == "corrupt"


def test_size_mismatch_recorded(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    cv2.imwrite(str(cap_dir / "hdImgs/00_00/00_00_00000000.jpg"), np.zeros((H // 2, W // 2, 3), np.uint8))
    rep = import_panoptic(Store(tmp_path / "m.db"), cap_dir)
    assert rep.images_by_status == {"ok": 11, "size_mismatch": 1}


@pytest.mark.parametrize("breakage,needle", [
    (lambda d: (d / "calibration_tiny.json").write_text("{not json"), "not valid JSON"),
    (lambda d: (d / "calibration_tiny.json").write_text(json.dumps({"cameras": [{"name": "00_00", "type": "hd"}]})),
     "resolution"),
])
def test_bad_calibration_names_file_and_stores_nothing(tmp_path, breakage, needle):
    cap_dir = make_panoptic(tmp_path / "cap")
    breakage(cap_dir)
    db = tmp_path / "m.db"
    store = Store(db)
    before = table_counts(db)
    with pytest.raises(ValueError, match="calibration_tiny.json") as exc:
        import_panoptic(store, cap_dir)
    assert needle in str(exc.value)
    assert table_counts(db) == before and before["capture"] == 0


def test_bad_hand_file_rolls_back(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap")
    bad = cap_dir / "hdHand3d" / "handRecon3D_hd00000002.json"
    bad.write_text(json.dumps({"people": [{"id": 0, "right_hand": {"landmarks": [1, 2, 3]}}]}))
    db = tmp_path / "m.db"
    store = Store(db)
    with pytest.raises(CaptureImportError, match=r"handRecon3D_hd00000002.json.*landmarks has 3 values"):
        import_panoptic(store, cap_dir)
    assert table_counts(db)["image"] == 0 and table_counts(db)["capture"] == 0


def test_calibration_change_refused(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    store = Store(tmp_path / "m.db")
    import_panoptic(store, cap_dir)
    rig = make_rig()
    rig.cameras[1].K[0, 0] += 5
    write_panoptic(cap_dir / "calibration_tiny.json", Rig(rig.cameras))
    with pytest.raises(ValueError, match="calibration changed"):
        import_panoptic(store, cap_dir)


def test_no_calibration_and_no_images(tmp_path):
    store = Store(tmp_path / "m.db")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaptureImportError, match="no calibration"):
        import_panoptic(store, tmp_path / "empty")
    d = tmp_path / "noimg"
    d.mkdir()
    write_panoptic(d / "calibration_x.json", make_rig())
    with pytest.raises(CaptureImportError, match="no images"):
        import_panoptic(store, d)


def test_synthetic_capture_gt(tmp_path):
    cap_dir = make_panoptic(tmp_path / "syn", synthetic=True, bodies=False, hands=False)
    store = Store(tmp_path / "m.db")
    rep = import_panoptic(store, cap_dir)
    assert rep.kind == "synthetic" and rep.hands2d_gt == 4 * 3 and rep.hands3d == 4
    assert store.get_capture(rep.capture_id).meta["generator"] == "test"
    gt = store.get_gt_hands2d(rep.capture_id)
    z = np.load(cap_dir / "gt" / "hands2d.npz")
    np.testing.assert_array_equal(gt["points"][:, :, 0], z["points2d"][:, :, 0])
    assert gt["has"][:, :, 0].all() and not gt["has"][:, :, 1].any()
    assert np.all(gt["elevation_deg"][:, :, 0] == 60.0) and np.all(gt["hand_size_px"][:, :, 0] == 25.0)
    _, h3, _ = store.get_hands3d(rep.capture_id, source="synthetic")
    np.testing.assert_allclose(h3[:, 0], np.load(cap_dir / "gt" / "hands3d.npz")["points3d"][:, 0])


def test_import_singles(tmp_path):
    d = tmp_path / "singles"
    (d / "images").mkdir(parents=True)
    items = []
    rng = np.random.default_rng(1)
    for i in range(3):
        cv2.imwrite(str(d / "images" / f"{i:06d}.jpg"), np.zeros((32, 32, 3), np.uint8))
        items.append({"image": f"images/{i:06d}.jpg", "width": 32, "height": 32, "hand": "left" if i else "right",
                      "keypoints": rng.uniform(0, 32, (21, 2)).tolist(), "visible": [True] * 20 + [False],
                      "azimuth_deg": 5.0, "elevation_deg": 70.0, "hand_size_px": 20.0})
    (d / "labels.json").write_text(json.dumps({"version": 1, "items": items}))
    db = tmp_path / "m.db"
    assert main(["import", "singles", str(d), "--db", str(db)]) == 0
    assert main(["import", "singles", str(d), "--db", str(db)]) == 0
    store = Store(db)
    t0 = store.training_labels()
    assert len(t0.label_ids) == 3 and list(t0.hands) == [0, 1, 1] and not t0.visible[:, 20].any()
    np.testing.assert_allclose(t0.keypoints[1], np.array(items[1]["keypoints"]), rtol=1e-6)
    assert store.images(image_ids=[int(t0.image_ids[0])])[0].path.endswith("000000.jpg")


def test_cli_init_import_status(tmp_path, capsys, monkeypatch):
    cap_dir = make_panoptic(tmp_path / "cap")
    monkeypatch.setenv("MVBOOT_DB", str(tmp_path / "env.db"))
    assert main(["init"]) == 0
    assert main(["import", "panoptic", str(cap_dir), "--frames", "0:3"]) == 0
    assert "3 frames" in capsys.readouterr().out
    assert main(["status", "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["captures"][0]["images"] == 9 and st["captures"][0]["hands3d"] == 5
    assert main(["status"]) == 0
    assert "tiny" in capsys.readouterr().out
    (cap_dir / "calibration_tiny.json").write_text("[]")
    assert main(["import", "panoptic", str(cap_dir)]) == 1
    assert "calibration_tiny.json" in capsys.readouterr().err
    assert main(["status", "--db", str(tmp_path / "none.db")]) == 1  # status never creates a database
    assert not (tmp_path / "none.db").exists()
