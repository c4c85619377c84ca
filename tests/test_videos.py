"""Video ingest (db/videos.py, `mvboot import videos`) and single-view video detection (`mvboot detect-video`)."""

import json

import cv2
import numpy as np
import pytest

from core.formats.calibration import save_calibration
from db.store import Store
from db.videos import VideoImportError, import_videos
from tests.conftest import ring_rig

W, H = 64, 48


def write_video(path, n, fps=25.0, value=lambda i: 40 + 12 * i, size=(W, H)):
    """An MJPG .avi (or mp4v .mp4) whose frame i is a flat grey of value(i) (frame index readable back)."""
    cc = "MJPG" if str(path).endswith(".avi") else "mp4v"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*cc), fps, size)
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((size[1], size[0], 3), value(i) % 256, np.uint8))
    w.release()
    return path


@pytest.fixture
def rig():
    return ring_rig(3, radius=250.0, width=W, height=H, focal=60.0)


def untouched(store, tmp_path, out):
    assert store.captures() == []
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.importing-")]


@pytest.mark.parametrize("fmt", ["calibration_rig.json", "calib.toml", "calib.yml"])
def test_import_videos_frames_offsets_and_layout(tmp_path, rig, fmt):
    calib = tmp_path / fmt
    save_calibration(calib, rig)
    vids = [write_video(tmp_path / "00.avi", 12), write_video(tmp_path / "01.avi", 14),
            write_video(tmp_path / "02.mp4", 12)]
    out = tmp_path / "cap"
    with Store(tmp_path / "m.db") as store:
        rep = import_videos(store, calib, vids, out_dir=out, name="sess", frame_step=2, start=1, end=9,
                            offsets={"01": 2})
        assert rep.kind == "videos" and rep.cameras == 3 and rep.frames == 4 and rep.images == 12
        assert rep.images_by_status == {"ok": 12}
        cap = store.get_capture(rep.capture_id)
        assert cap.kind == "videos" and cap.unit == "cm" and cap.meta["fps"] == pytest.approx(25.0)
        _, numbers = store.frames(cap.id)
        assert list(numbers) == [1, 3, 5, 7]
        assert store.rig(cap.id).names == ["00", "01", "02"]
        assert (out / "calibration_sess.json").is_file() and (out / "import.json").is_file()
        for n in (1, 7):
            for cam, off in (("00", 0), ("01", 2), ("02", 0)):
                im = cv2.imread(str(out / "hdImgs" / cam / f"{cam}_{n:08d}.jpg"))
                assert abs(float(im.mean()) - (40 + 12 * (n + off))) < 5  # the right source frame (12 apart)
        # the capture works with the rest of the pipeline
        grid = store.image_grid(cap.id)
        assert grid.ok.all() and grid.image_ids.shape == (4, 3)


def test_import_image_folders_and_cli(tmp_path, rig):
    from app.cli import main

    calib = tmp_path / "calib.toml"
    save_calibration(calib, rig)
    dirs = []
    for cam in rig.names:
        d = tmp_path / "frames" / cam
        d.mkdir(parents=True)
        for i in range(5):
            cv2.imwrite(str(d / f"img{i}.png"), np.full((H, W, 3), 30 * i, np.uint8))
        dirs.append(str(d))
    out = tmp_path / "cap"
    db = tmp_path / "m.db"
    assert main(["import", "videos", "--calib", str(calib), *dirs, "--out", str(out), "--db", str(db)]) == 0
    with Store(db) as store:
        (cap,) = store.captures()
        assert cap.kind == "videos" and len(store.frames(cap.id)[1]) == 5
    im = cv2.imread(str(out / "hdImgs" / "02" / "02_00000003.jpg"))
    assert abs(float(im.mean()) - 90) < 3


def test_bad_inputs_raise_clear_errors_and_leave_store_untouched(tmp_path, rig):
    calib = tmp_path / "calibration_rig.json"
    save_calibration(calib, rig)
    out = tmp_path / "cap"
    a, b = write_video(tmp_path / "00.avi", 10), write_video(tmp_path / "01.avi", 10)
    with Store(tmp_path / "m.db") as store:
        # different lengths
        c = write_video(tmp_path / "02.avi", 8)
        with pytest.raises(VideoImportError, match=r"different lengths.*00 10, 01 10, 02 8.*--end 8"):
            import_videos(store, calib, [a, b, c], out_dir=out)
        untouched(store, tmp_path, out)
        # different frame rates
        c = write_video(tmp_path / "fps" / "02.avi", 10, fps=30.0) if (tmp_path / "fps").mkdir() is None else None
        with pytest.raises(VideoImportError, match="different frame rates.*02 30.000 fps"):
            import_videos(store, calib, [a, b, c], out_dir=out)
        untouched(store, tmp_path, out)
        # names that match no camera: both sets listed
        x = write_video(tmp_path / "left_cam.avi", 10)
        with pytest.raises(VideoImportError, match=r"left_cam match no camera.*has 00, 01, 02.*inputs are 00, 01, "
                                                   r"left_cam"):
            import_videos(store, calib, [a, b, x], out_dir=out)
        untouched(store, tmp_path, out)
        # wrong frame size
        s = write_video(tmp_path / "size" / "02.avi", 10, size=(32, 24)) if (tmp_path / "size").mkdir() is None \
            else None
        with pytest.raises(VideoImportError, match="02.avi is 32x24 but calibration_rig.json says 64x48"):
            import_videos(store, calib, [a, b, s], out_dir=out)
        untouched(store, tmp_path, out)
        # an unreadable frame in an image folder (found while extracting: the temp folder is removed)
        d = tmp_path / "02"
        d.mkdir()
        for i in range(10):
            cv2.imwrite(str(d / f"f{i:02d}.jpg"), np.zeros((H, W, 3), np.uint8))
        (d / "f06.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
        with pytest.raises(VideoImportError, match=r"camera 02: .*f06.jpg \(frame 6\) cannot be decoded"):
            import_videos(store, calib, [a, b, d], out_dir=out)
        untouched(store, tmp_path, out)
        # a truncated video
        t = tmp_path / "trunc" / "02.avi"
        t.parent.mkdir()
        write_video(t, 10)
        raw = t.read_bytes()
        t.write_bytes(raw[: len(raw) // 2])
        with pytest.raises(VideoImportError):
            import_videos(store, calib, [a, b, t], out_dir=out)
        untouched(store, tmp_path, out)
        # an existing output folder is never overwritten
        out.mkdir()
        (out / "keep.txt").write_text("x")
        with pytest.raises(FileExistsError):
            import_videos(store, calib, [a, b], out_dir=out)
        assert store.captures() == [] and (out / "keep.txt").is_file()


# -- detect-video -------------------------------------------------------------------------------------------------
class BlobDetector:
    """Finds the bright square in the box: keypoints spread around it, confident only when it is inside the box."""

    def __init__(self):
        self.boxes = []

    def detect(self, images, boxes, hands):
        self.boxes.append(np.array(boxes))
        kp, cf = [], []
        offs = np.stack([np.cos(np.arange(21)), np.sin(np.arange(21))], -1) * np.linspace(2, 8, 21)[:, None]
        for im, (cx, cy, s) in zip(images, boxes, strict=True):
            ys, xs = np.nonzero(im[..., 0] > 128)
            c = np.array([xs.mean(), ys.mean()])
            inside = abs(c[0] - cx) < s / 2 and abs(c[1] - cy) < s / 2
            kp.append(c + offs)
            cf.append(np.full(21, 0.9 if inside else 0.05))
        return np.array(kp), np.array(cf)


def test_detect_video_tracks_and_writes_openpose(tmp_path):
    from app.loop.video import detect_video

    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (160, 120))
    centres = [(30 + 8 * i, 40 + 3 * i) for i in range(12)]
    for x, y in centres:
        im = np.zeros((120, 160, 3), np.uint8)
        im[y - 4:y + 4, x - 4:x + 4] = 255
        w.write(im)
    w.release()
    det = BlobDetector()
    r = detect_video(path, det, out_video=tmp_path / "out.mp4", json_file=tmp_path / "out.json",
                     json_dir=tmp_path / "op")
    assert r["frames"] == 12 and r["fps"] > 0
    assert np.allclose(det.boxes[0][0], [79.5, 59.5, 160])  # first frame: the whole image
    for i in range(1, 12):  # then centred on the previous frame's hand
        assert np.allclose(det.boxes[i][0][:2], np.array(centres[i - 1]) - 0.5, atol=2.5)
    files = sorted((tmp_path / "op").iterdir())
    assert [f.name for f in files[:2]] == ["clip_000000000000_keypoints.json", "clip_000000000001_keypoints.json"]
    d = json.loads(files[3].read_text())
    person = d["people"][0]
    assert set(person) == {"person_id", "pose_keypoints_2d", "face_keypoints_2d", "hand_left_keypoints_2d",
                           "hand_right_keypoints_2d", "pose_keypoints_3d", "face_keypoints_3d",
                           "hand_left_keypoints_3d", "hand_right_keypoints_3d"}
    rk = np.array(person["hand_right_keypoints_2d"]).reshape(21, 3)
    assert np.allclose(rk[:, :2], r["keypoints"][3, 0], atol=1e-3) and np.allclose(rk[:, 2], 0.9)
    assert person["hand_left_keypoints_2d"] == [0.0] * 63  # not detected: zeros, as OpenPose writes
    seq = json.loads((tmp_path / "out.json").read_text())
    assert len(seq["frames"]) == 12 and seq["frames"][3]["people"] == d["people"]
    cap = cv2.VideoCapture(str(tmp_path / "out.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    ok, frame = cap.read()
    assert ok and frame.shape == (120, 160, 3)


def test_detect_video_cli_with_a_checkpoint(tmp_path, capsys):
    from app.cli import main
    from core.detector import Detector
    from core.detector.checkpoint import save_checkpoint

    d = Detector.random("cpu", input_size=64)
    save_checkpoint(tmp_path / "d.pt", {"config": d.config.to_dict(), "state_dict": d.model.state_dict()})
    write_video(tmp_path / "v.avi", 4, size=(96, 80))
    assert main(["detect-video", str(tmp_path / "v.avi"), "--model", str(tmp_path / "d.pt"), "--json",
                 str(tmp_path / "v.json"), "--hand", "both"]) == 0
    out = capsys.readouterr().out
    assert "frames/s" in out and "4 frames 96x80" in out
    seq = json.loads((tmp_path / "v.json").read_text())
    assert len(seq["frames"]) == 4 and seq["hands"] == ["right", "left"]
    assert main(["detect-video", str(tmp_path / "nope.avi"), "--model", str(tmp_path / "d.pt"), "--json",
                 str(tmp_path / "x.json")]) == 1
