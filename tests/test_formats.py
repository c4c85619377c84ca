"""Outside formats: COCO keypoints (write/read, store export with crops, import as T0), OpenPose JSON, tracks."""

import json

import cv2
import numpy as np
import pytest

from core.formats.coco import CATEGORY, CocoItem, build_coco, read_coco, visibility_flags, write_coco
from core.formats.openpose import frame_filename, parse_people, person_record, read_folder, write_frame_json
from core.formats.tracks import load_tracks_csv, load_tracks_npz, save_tracks_csv, save_tracks_npz
from core.skeleton import BONES, KEYPOINT_NAMES
from db.store import Store


def hand_kp(rng, cx=60.0, cy=50.0):
    return np.stack([cx + rng.uniform(-20, 20, 21), cy + rng.uniform(-20, 20, 21)], -1)


def test_coco_flags_skeleton_and_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    kp = hand_kp(rng)
    kp[3] = np.nan  # not labelled
    vis = np.ones(21, bool)
    vis[5] = False  # labelled, occluded
    w = np.ones(21)
    w[7] = 0  # weight 0 = not labelled
    flags = visibility_flags(kp[None], vis[None], w[None])[0]
    assert flags[3] == 0 and flags[7] == 0 and flags[5] == 1 and flags[0] == 2
    items = [CocoItem("a.jpg", 120, 100, kp, vis, "right", w), CocoItem("a.jpg", 120, 100, hand_kp(rng),
                                                                         np.ones(21, bool), "left")]
    d = build_coco(items)
    assert d["categories"] == [CATEGORY]
    cat = d["categories"][0]
    assert cat["keypoints"] == list(KEYPOINT_NAMES) and len(cat["skeleton"]) == 20
    assert cat["skeleton"][0] == [1, 2] and all(min(s) >= 1 and max(s) <= 21 for s in cat["skeleton"])
    assert [tuple(np.array(s) - 1) for s in cat["skeleton"]] == list(BONES)
    assert len(d["images"]) == 1 and len(d["annotations"]) == 2  # same file → one image entry
    a = d["annotations"][0]
    assert len(a["keypoints"]) == 63 and a["keypoints"][3 * 3: 3 * 3 + 3] == [0, 0, 0]
    assert a["num_keypoints"] == 19 and a["iscrowd"] == 0 and a["category_id"] == 1
    lab = np.isfinite(kp).all(-1) & (w > 0)
    x0, y0 = kp[lab].min(0)
    assert a["bbox"][:2] == pytest.approx([x0, y0], abs=1e-3)
    assert a["area"] == pytest.approx(a["bbox"][2] * a["bbox"][3], rel=1e-3)
    write_coco(tmp_path / "c.json", items)
    back = read_coco(tmp_path / "c.json")
    assert [b.hand for b in back] == ["right", "left"]
    assert np.allclose(back[0].keypoints[lab], kp[lab], atol=1e-3)
    assert np.isnan(back[0].keypoints[[3, 7]]).all()
    assert (back[0].visible == (flags == 2)).all()


def test_coco_reader_errors(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"images": [{"id": 1, "file_name": "x.jpg"}],
                             "annotations": [{"image_id": 1, "keypoints": [0] * 51}]}))
    with pytest.raises(ValueError, match=r"annotations\[0\].keypoints has 51 values, expected 63"):
        read_coco(p)
    p.write_text(json.dumps({"images": [], "annotations": [{"image_id": 4, "keypoints": [0] * 63}]}))
    with pytest.raises(ValueError, match="image_id 4 is not in 'images'"):
        read_coco(p)
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not readable JSON"):
        read_coco(p)


def test_openpose_keys_and_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    kp, cf = hand_kp(rng), rng.uniform(0.1, 1, 21)
    kp[4] = np.nan
    rec = person_record(right=(kp, cf))
    assert list(rec) == ["person_id", "pose_keypoints_2d", "face_keypoints_2d", "hand_left_keypoints_2d",
                         "hand_right_keypoints_2d", "pose_keypoints_3d", "face_keypoints_3d",
                         "hand_left_keypoints_3d", "hand_right_keypoints_3d"]
    assert rec["person_id"] == [-1] and rec["hand_left_keypoints_2d"] == [0.0] * 63
    r = np.array(rec["hand_right_keypoints_2d"]).reshape(21, 3)
    assert (r[4] == 0).all() and np.allclose(r[0], [kp[0, 0], kp[0, 1], cf[0]], atol=1e-4)
    assert frame_filename("cam1", 42) == "cam1_000000000042_keypoints.json"
    write_frame_json(tmp_path / frame_filename("cam1", 42), [rec])
    d = json.loads((tmp_path / "cam1_000000000042_keypoints.json").read_text())
    assert d["version"] == 1.3 and len(d["people"]) == 1
    back = read_folder(tmp_path)[42][0]
    assert back["left"] is None
    k2, c2 = back["right"]
    assert np.isnan(k2[4]).all() and np.allclose(k2[:4], kp[:4], atol=1e-3) and np.allclose(c2[:4], cf[:4], atol=1e-3)
    with pytest.raises(ValueError, match="expected 63"):
        parse_people([{"hand_right_keypoints_2d": [1, 2, 3]}])


def test_tracks_npz_csv_round_trip(tmp_path):
    X = np.random.default_rng(2).normal(size=(6, 2, 21, 3)) * 10
    X[2, 1] = np.nan
    save_tracks_npz(tmp_path / "t.npz", points=X, frames=np.arange(10, 16), hands=["right", "left"])
    z = load_tracks_npz(tmp_path / "t.npz")
    assert z["points"].shape == (6, 2, 21, 3) and list(z["hands"]) == ["right", "left"]
    save_tracks_csv(tmp_path / "t.csv", points=X, frames=np.arange(10, 16), hands=["right", "left"])
    Y, frames, hands = load_tracks_csv(tmp_path / "t.csv")
    assert list(frames) == list(range(10, 16)) and hands == ["right", "left"]
    assert np.allclose(Y, X, atol=1e-4, equal_nan=True)
    assert (tmp_path / "t.csv").read_text().splitlines()[0] == \
        "frame,hand,joint,name,x,y,z,raw_x,raw_y,raw_z,n_inliers,reproj_error"


# -- store glue ----------------------------------------------------------------------------------------------------
@pytest.fixture
def coco_set(tmp_path):
    rng = np.random.default_rng(3)
    d = tmp_path / "set"
    (d / "img").mkdir(parents=True)
    items = []
    for i in range(4):
        im = np.full((100, 120, 3), 20 * i, np.uint8)
        kp = hand_kp(rng)
        for x, y in kp:
            cv2.circle(im, (int(round(x)), int(round(y))), 2, (255, 255, 255), -1)
        cv2.imwrite(str(d / "img" / f"{i}.jpg"), im)
        vis = rng.random(21) > 0.2
        kp2 = kp.copy()
        kp2[0] = np.nan if i == 0 else kp2[0]
        items.append(CocoItem(f"img/{i}.jpg", 120, 100, kp2, vis, "left" if i == 3 else "right"))
    write_coco(d / "hands.json", items)
    return d, items


def test_import_coco_as_t0_then_export_with_crops(tmp_path, coco_set):
    from app.cli import main
    from db.coco import export_training_coco, import_coco

    d, items = coco_set
    db = tmp_path / "m.db"
    assert main(["import", "coco", str(d / "hands.json"), "--db", str(db)]) == 0
    with Store(db) as store:
        labels = store.training_labels(manual=True)
        assert len(labels.label_ids) == 4 and set(labels.sources) == {"manual"}
        assert list(labels.hands) == [0, 0, 0, 1]
        assert labels.weight[0, 0] == 0 and labels.weight[1, 0] == 1
        assert np.allclose(labels.keypoints[1], items[1].keypoints, atol=1e-3)
        assert (labels.visible[2] == items[2].visible).all()
        import_coco(store, d / "hands.json")  # rerun: nothing new
        assert len(store.training_labels(manual=True).label_ids) == 4
        # export without crops: absolute image paths, same keypoints and flags
        r = export_training_coco(store, tmp_path / "plain")
        assert r["annotations"] == 4 and r["rounds"] == []
        back = read_coco(tmp_path / "plain" / "annotations.json")
        assert back[1].file_name == str(d / "img" / "1.jpg")
        assert np.allclose(back[2].keypoints, items[2].keypoints, atol=1e-3, equal_nan=True)
        assert (back[2].visible == items[2].visible).all() and back[3].hand == "left"
    # with crops through the CLI
    assert main(["export", "coco", "--db", str(db), "--out", str(tmp_path / "crops"), "--crops",
                 "--crop-size", "64"]) == 0
    back = read_coco(tmp_path / "crops" / "annotations.json")
    assert len(back) == 4 and back[0].width == 64
    crop = cv2.imread(str(tmp_path / "crops" / back[1].file_name))
    assert crop.shape == (64, 64, 3)
    kp = back[1].keypoints
    ok = np.isfinite(kp).all(-1)
    assert ok.all() and (kp >= 0).all() and (kp < 64).all()
    # the drawn dots are where the crop keypoints say
    vals = [crop[int(round(y)), int(round(x))].mean() for x, y in kp[ok]]
    assert np.median(vals) > 150


def test_export_openpose_from_stored_detections(tmp_path):
    from app.cli import main
    from tests.conftest import ring_rig

    rig = ring_rig(2, width=64, height=48, focal=60.0)
    db = tmp_path / "m.db"
    with Store(db) as store:
        cap = store.add_capture("c", tmp_path / "c", "panoptic")
        cams = store.set_cameras(cap.id, rig)
        fr = store.add_frames(cap.id, [5, 6])
        ids = store.add_images(cap.id, ["a", "b", "c", "d"], frame_ids=[fr[5], fr[5], fr[6], fr[6]],
                               camera_ids=[cams[0], cams[1], cams[0], cams[1]], statuses=["ok"] * 4)
        (tmp_path / "m.pt").write_bytes(b"")
        m = store.add_model("m", path=str(tmp_path / "m.pt"))
        kp = np.random.default_rng(0).uniform(0, 40, (4, 21, 2))
        store.bulk_add_detections(m.id, np.array(ids), kp, np.full((4, 21), 0.5))
        store.bulk_add_detections(m.id, np.array(ids[:1]), kp[:1] + 1, np.full((1, 21), 0.7), hands=1)
    assert main(["export", "openpose", "--db", str(db), "--model", "m", "--out", str(tmp_path / "op")]) == 0
    got = read_folder(tmp_path / "op" / "00")
    assert sorted(got) == [5, 6]
    assert np.allclose(got[5][0]["right"][0], kp[0], atol=1e-3) and np.allclose(got[5][0]["left"][1], 0.7)
    assert got[6][0]["left"] is None
    got1 = read_folder(tmp_path / "op" / "01")
    assert np.allclose(got1[6][0]["right"][0], kp[3], atol=1e-3)
