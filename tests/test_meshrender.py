"""The second renderer (core/meshrender): a capture the importer reads with its ground truth, deterministic, whose
truth matches its pictures, and whose hands a real detector finds; its code shares nothing of core/synth's look."""

import ast
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.meshrender.capture import write_mesh_capture
from db.panoptic import import_panoptic
from db.store import Store

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mesh_cap(tmp_path_factory):
    return write_mesh_capture(tmp_path_factory.mktemp("mesh") / "cap", views=8, frames=6, seed=2, width=240,
                              height=180)


def test_the_importer_reads_it_with_its_ground_truth(mesh_cap, tmp_path):
    with Store(tmp_path / "m.db") as store:
        rep = import_panoptic(store, mesh_cap)
        assert rep.images == 48 and rep.hands2d_gt == 48 and rep.bodies3d == 6
        cap = store.get_capture(rep.capture_id)
        assert cap.kind == "synthetic" and cap.unit_m == 0.01
        gt = store.get_gt_hands2d(rep.capture_id)
        assert gt["has"][:, :, 0].all() and np.isfinite(gt["elevation_deg"][:, :, 0]).all()


def test_same_seed_same_bytes_other_seed_other_pictures(mesh_cap, tmp_path):
    again = write_mesh_capture(tmp_path / "again", views=8, frames=6, seed=2, width=240, height=180)
    other = write_mesh_capture(tmp_path / "other", views=8, frames=6, seed=3, width=240, height=180)
    a = sorted((mesh_cap / "hdImgs").rglob("*.jpg"))
    assert [p.read_bytes() for p in a] == [(again / p.relative_to(mesh_cap)).read_bytes() for p in a]
    assert a[0].read_bytes() != (other / a[0].relative_to(mesh_cap)).read_bytes()
    with pytest.raises(FileExistsError, match="not empty"):
        write_mesh_capture(other, views=8, frames=6, seed=4, width=240, height=180)


def test_visible_joints_lie_on_the_drawn_hand_and_views_of_both_classes_occur(mesh_cap):
    gt = np.load(mesh_cap / "gt" / "hands2d.npz")
    names = [str(n) for n in gt["camera_names"]]
    on_hand, total = 0, 0
    for f in range(6):
        for v, name in enumerate(names):
            img = cv2.imread(str(mesh_cap / "hdImgs" / name / f"{name}_{f:08d}.jpg")).astype(np.float64)
            vis = gt["visible"][f, v, 0]
            pts = gt["points2d"][f, v, 0][vis]
            # skin: red above blue, as the skin model makes it (backgrounds are drawn at random)
            for x, y in pts:
                b, g, r = img[int(round(y)), int(round(x))]
                on_hand += r > b
                total += 1
    assert total > 100 and on_hand / total > 0.85
    el = np.abs(gt["elevation_deg"][:, :, 0])
    assert (el >= 45).any() and (el < 45).any()
    assert 60 < np.median(gt["hand_size_px"][:, :, 0]) < 160


def test_a_real_detector_finds_its_hands(mesh_cap, mediapipe_models):
    from core.crop import training_boxes
    from core.detector.landmark import LandmarkDetector

    gt = np.load(mesh_cap / "gt" / "hands2d.npz")
    names = [str(n) for n in gt["camera_names"]]
    images, boxes, kps, norm = [], [], [], []
    for f in range(6):
        for v, name in enumerate(names):
            if not gt["in_image"][f, v, 0].all():
                continue
            im = cv2.cvtColor(cv2.imread(str(mesh_cap / "hdImgs" / name / f"{name}_{f:08d}.jpg")), cv2.COLOR_BGR2RGB)
            images.append(im)
            kp = gt["points2d"][f, v, 0].astype(np.float64)
            boxes.append(training_boxes(kp[None])[0])
            kps.append(kp)
            norm.append(gt["hand_size_px"][f, v, 0])
    det = LandmarkDetector.load(mediapipe_models["mediapipe"])
    pred, _ = det.detect(images, np.array(boxes), "right")
    err = np.linalg.norm(pred - np.array(kps), axis=-1) / np.array(norm)[:, None]
    assert len(images) >= 30 and (err < 0.2).mean() > 0.5  # a hand, if not one it was made on


def test_no_appearance_code_of_the_first_renderer_is_imported():
    for path in (ROOT / "core" / "meshrender").glob("*.py"):
        tree = ast.parse(path.read_text())
        mods = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        mods += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in mods if m.startswith("core.synth")], (path, mods)
