"""Faults around files: result files are written whole or not at all, training survives bad images, one `round
finish` per round at a time, and importers, exporters and playback answer bad input with one clear line.

Each case tries the fault, checks the error, that the store is unchanged (row counts, `PRAGMA integrity_check`) and
the previous good output intact, then reruns and checks that the rerun succeeds."""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.loop import finish as loop_finish
from app.loop.common import PipelineError
from app.loop.detectors import resolve_model
from app.loop.finish import finish_round
from core.formats import atomic
from core.formats.calibration import write_panoptic
from core.formats.tracks import load_tracks_npz, save_tracks_npz
from core.synth.capture import write_singles
from core.training import TrainConfig, load_singles, train
from db.panoptic import CaptureImportError, import_panoptic
from db.singles import import_singles
from db.store import Store
from tests.test_db_import import make_panoptic, make_rig, table_counts
from tests.test_faults import integrity

CFG = TrainConfig(epochs=1, batch_size=8, augment=None)




def leftovers(folder: Path) -> list[str]:
    """Temporary files the atomic writers left behind (none, ever)."""
    return sorted(p.name for p in Path(folder).rglob("*") if ".tmp" in p.name)


def garble_inside(path: Path) -> bytes:
    """Overwrite a JPEG's image data with random bytes, keeping its header and end-of-image marker; returns the
    original bytes."""
    data = path.read_bytes()
    sos = data.index(b"\xff\xda")
    inside = np.random.default_rng(5).integers(0, 256, len(data) - sos - 40, dtype=np.uint8).tobytes()
    path.write_bytes(data[: sos + 20] + inside + data[-20:])
    return data


def truncating_write(monkeypatch, fraction: float = 0.5):
    """Make every atomic write put part of its bytes on disk and then fail, as a kill mid-write would."""
    def write(self, data):
        with open(self, "wb") as fh:
            fh.write(data[: int(len(data) * fraction)])
        raise OSError("killed mid-write (simulated)")

    monkeypatch.setattr(atomic.Path, "write_bytes", write)


# -- a tiny round ready to finish: T0 (singles) and a tiny d0 ----------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults_io")
    singles = write_singles(root / "singles", count=16, seed=4, size=96)
    d0 = root / "d0.pt"
    train(load_singles(singles), d0, TrainConfig(epochs=1, batch_size=8, augment=None, model={"input_size": 64}))
    return root, singles, d0


def round_in_review(tmp_path, tiny, copy_singles: bool = False):
    """A store with T0 and round 0 in review (no candidates: T_1 is empty, training uses T0)."""
    root, singles, d0 = tiny
    if copy_singles:  # a private copy, to damage its images
        import shutil

        singles = Path(shutil.copytree(singles, tmp_path / "singles"))
    db = tmp_path / "r.db"
    store = Store(db)
    import_singles(store, singles)
    model = resolve_model(store, str(d0))
    rnd = store.add_round(0, model_in_id=model.id, params={})
    store.update_round(rnd.index, status="review")
    return store, db, singles


# -- round finish: epochs, bad images, the lock, stale errors ------------------------------------------------------
@pytest.mark.parametrize("epochs", [0, -3])
def test_round_finish_refuses_non_positive_epochs_and_writes_nothing(tmp_path, tiny, epochs):
    store, db, _ = round_in_review(tmp_path, tiny)
    before = table_counts(db)
    with pytest.raises(PipelineError, match=f"--epochs {epochs}: must be a whole number of at least 1"):
        finish_round(store, epochs=epochs, out_dir=tmp_path / "models")
    with pytest.raises(PipelineError, match="--epochs 0"):
        finish_round(store, config=TrainConfig(epochs=0), out_dir=tmp_path / "models")
    assert table_counts(db) == before and integrity(db) == "ok"
    assert store.get_round(0).status == "review" and not (tmp_path / "models").exists()
    rnd = finish_round(store, config=CFG, out_dir=tmp_path / "models")  # the rerun
    assert rnd.status == "finished" and Path(store.get_model(rnd.model_out_id).path).is_file()


def test_cli_round_finish_epochs_zero_is_one_line(tmp_path, tiny, capsys):
    store, db, _ = round_in_review(tmp_path, tiny)
    before = table_counts(db)
    try:
        rc = main(["round", "finish", "--db", str(db), "--epochs", "0"])
    except SystemExit as exc:  # refused while parsing the flags
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc in (1, 2) and len(err) == 1 and "--epochs" in err[0] and "0" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"


def test_training_marks_and_skips_missing_and_corrupt_images(tmp_path, tiny, caplog):
    store, db, singles = round_in_review(tmp_path, tiny, copy_singles=True)
    images = sorted((singles / "images").iterdir())
    (images[1]).unlink()
    garble_inside(images[2])  # after the import, which probed it 'ok'
    caplog.set_level(logging.WARNING, logger="mvboot.loop")
    rnd = finish_round(store, config=CFG, out_dir=tmp_path / "models")
    assert rnd.status == "finished" and rnd.counts["unreadable_images"] == 2
    assert rnd.counts["train_samples"] == 16 - 2 - rnd.counts["held_out_labels"]  # T0's validation share apart
    rows = {Path(r.path).name: r for r in store.images()}
    assert rows[images[1].name].status == "missing" and "when training" in rows[images[1].name].message
    assert rows[images[2].name].status == "corrupt"
    assert sum(r.status == "ok" for r in rows.values()) == 14
    assert sum("left out" in m for m in caplog.messages) == 2
    assert integrity(db) == "ok"


def test_an_image_that_breaks_during_training_is_marked_and_the_rerun_succeeds(tmp_path, tiny, monkeypatch):
    """The check before training passes, then an image is unreadable inside training: the round stays in review with
    the error, the image is marked, and the rerun trains on the rest and leaves no stale train_error."""
    store, db, singles = round_in_review(tmp_path, tiny, copy_singles=True)
    victim = sorted((singles / "images").iterdir())[3]
    victim.write_bytes(b"\xff\xd8 not really a JPEG")
    monkeypatch.setattr(loop_finish, "image_problem", lambda path: None)
    with pytest.raises(ValueError, match=victim.name):
        finish_round(store, config=CFG, out_dir=tmp_path / "models")
    rnd = store.get_round(0)
    assert rnd.status == "review" and victim.name in rnd.metrics["train_error"]
    assert next(r for r in store.images() if Path(r.path) == victim).status == "corrupt"
    assert integrity(db) == "ok"
    monkeypatch.undo()
    rnd = finish_round(store, config=CFG, out_dir=tmp_path / "models")
    assert rnd.status == "finished" and "train_error" not in rnd.metrics
    assert rnd.counts["train_samples"] == 15 - rnd.counts["held_out_labels"]  # T0's validation share apart


def test_a_second_round_finish_is_refused_while_one_runs(tmp_path, tiny):
    store, db, _ = round_in_review(tmp_path, tiny)
    # a live process (this test's parent) holds the round's lock
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        import socket

        with sqlite3.connect(db) as con:
            con.execute("INSERT INTO meta (key, value) VALUES (?, ?)", ("lock:round_finish:0", json.dumps(
                {"pid": holder.pid, "host": socket.gethostname(), "since": "2026-01-01T00:00:00"})))
        before = table_counts(db)
        with pytest.raises(PipelineError, match=f"already running \\(process {holder.pid} on "):
            finish_round(store, config=CFG, out_dir=tmp_path / "models")
        assert table_counts(db) == before and integrity(db) == "ok"
        assert store.get_round(0).status == "review" and not (tmp_path / "models").exists()
    finally:
        holder.kill()
        holder.wait()
    # its holder is gone: the lock is taken over, the round finishes and the lock row goes
    rnd = finish_round(store, config=CFG, out_dir=tmp_path / "models")
    assert rnd.status == "finished"
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT COUNT(*) FROM meta WHERE key LIKE 'lock:%'").fetchone()[0] == 0


def test_checkpoints_go_through_unique_temporary_names(tmp_path, tiny, monkeypatch):
    """A kill while a checkpoint is written leaves the previous one whole and no temporary file; two writers of one
    checkpoint never share a temporary name."""
    import torch

    root, singles, d0 = tiny
    out = tmp_path / "ck.pt"
    samples = load_singles(singles)
    cfg = TrainConfig(epochs=1, batch_size=8, augment=None, model={"input_size": 64})
    train(samples, out, cfg)
    good = out.read_bytes()
    real_save = torch.save
    names = []

    def dying_save(obj, f, *a, **kw):
        names.append(Path(f).name)
        real_save(obj, f, *a, **kw)
        Path(f).write_bytes(Path(f).read_bytes()[:1000])
        raise OSError("killed mid-write (simulated)")

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(OSError, match="simulated"):
        train(samples, out, TrainConfig(**{**cfg.__dict__, "epochs": 2}), resume=True)
    assert out.read_bytes() == good and leftovers(tmp_path) == []
    with pytest.raises(OSError):
        train(samples, out, TrainConfig(**{**cfg.__dict__, "epochs": 2}), resume=True)
    assert len(set(names)) == 2 and all(n != "ck.pt.tmp" for n in names)
    monkeypatch.undo()
    summary = train(samples, out, TrainConfig(**{**cfg.__dict__, "epochs": 2}), resume=True)  # the rerun
    assert summary["epochs_done"] == 2


# -- exports, mocap outputs, playback --------------------------------------------------------------------------------
def exported_store(tmp_path, tiny):
    root, singles, _ = tiny
    db = tmp_path / "e.db"
    with Store(db) as store:
        import_singles(store, singles)
    return db


def test_export_coco_killed_mid_write_keeps_the_previous_file(tmp_path, tiny, monkeypatch, capsys):
    db = exported_store(tmp_path, tiny)
    out = tmp_path / "coco"
    assert main(["export", "coco", "--db", str(db), "--out", str(out), "--crops", "--crop-size", "64"]) == 0
    good = (out / "annotations.json").read_bytes()
    crop = sorted((out / "images").iterdir())[0]
    good_crop = crop.read_bytes()
    truncating_write(monkeypatch)
    with pytest.raises(OSError, match="simulated"):
        main(["export", "coco", "--db", str(db), "--out", str(out), "--crops", "--crop-size", "64"])
    assert (out / "annotations.json").read_bytes() == good and crop.read_bytes() == good_crop
    assert leftovers(out) == []
    monkeypatch.undo()
    assert main(["export", "coco", "--db", str(db), "--out", str(out)]) == 0  # the rerun
    assert len(json.loads((out / "annotations.json").read_text())["annotations"]) == 16


@pytest.mark.parametrize("size", ["100000", "-5", "4"])
def test_export_coco_crop_size_is_bounded(tmp_path, tiny, capsys, size):
    db = exported_store(tmp_path, tiny)
    before = table_counts(db)
    assert main(["export", "coco", "--db", str(db), "--out", str(tmp_path / "c"), "--crops", "--crop-size",
                 size]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--crop-size {size}: must be 0 (native size) or 8 to 4096 px" in err[0]
    assert not (tmp_path / "c").exists() and table_counts(db) == before


def test_export_openpose_unknown_model_is_one_line(tmp_path, tiny, capsys):
    db = exported_store(tmp_path, tiny)
    before = table_counts(db)
    assert main(["export", "openpose", "--db", str(db), "--model", "nope", "--out", str(tmp_path / "op")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--model nope" in err[0] and "neither a registered model nor a checkpoint" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok" and not (tmp_path / "op").exists()


def tracks(F=5):
    pts = np.random.default_rng(1).normal(size=(F, 1, 21, 3))
    return {"points": pts, "frames": np.arange(F), "hands": ["right"]}


def test_tracks_npz_killed_mid_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "mocap" / "tracks.npz"
    save_tracks_npz(path, **tracks())
    good = path.read_bytes()

    def dying_savez(fh, **arrays):
        fh.write(b"PK\x03\x04 half an archive")
        raise OSError("killed mid-write (simulated)")

    monkeypatch.setattr(np, "savez_compressed", dying_savez)
    with pytest.raises(OSError, match="simulated"):
        save_tracks_npz(path, **tracks(9))
    assert path.read_bytes() == good and leftovers(tmp_path) == []
    monkeypatch.undo()
    save_tracks_npz(path, **tracks(9))
    assert load_tracks_npz(path)["points"].shape == (9, 1, 21, 3)


def test_mocap_frame_files_killed_mid_write_keep_the_previous_ones(tmp_path, monkeypatch):
    from core.formats.panoptic import write_hand_frames

    d = tmp_path / "hdHand3d"
    pts = tracks()["points"]
    files = write_hand_frames(d, np.arange(5), pts)
    good = [f.read_bytes() for f in files]
    truncating_write(monkeypatch)
    with pytest.raises(OSError, match="simulated"):
        write_hand_frames(d, np.arange(5), pts + 1)
    assert [f.read_bytes() for f in files] == good and leftovers(tmp_path) == []
    for f in files:
        json.loads(f.read_text())


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_play_on_a_damaged_tracks_file_is_one_line(tmp_path, capsys, damage):
    path = tmp_path / "tracks.npz"
    save_tracks_npz(path, **tracks())
    data = path.read_bytes()
    path.write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": os.urandom(300)}[damage])
    assert main(["play", str(tmp_path), "--port", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tracks.npz: not a readable tracks file" in err[0] and "rerun `mvboot mocap`" in err[0]
    save_tracks_npz(path, **tracks())  # the rerun of mocap gives a file playback reads
    assert load_tracks_npz(path)["points"].shape == (5, 1, 21, 3)


# -- importers: bad calibrations, hand files, frame ranges, garbage JPEGs --------------------------------------------
def import_fails(tmp_path, cap_dir, match):
    db = tmp_path / "i.db"
    store = Store(db)
    before = table_counts(db)
    with pytest.raises(CaptureImportError, match=match):
        import_panoptic(store, cap_dir)
    assert table_counts(db) == before and integrity(db) == "ok"
    return store


def calibration_file(cap_dir: Path) -> Path:
    return next(cap_dir.glob("calibration_*.json"))


@pytest.mark.parametrize("fault, match", [
    ("duplicate", r"calibration_tiny\.json: two cameras are named '00_00'; camera names must be unique"),
    ("zero_size", r"calibration_tiny\.json: cameras\[1\] \(00_01\) field 'resolution' is 0x0; an image size"),
    ("huge_k", r"calibration_tiny\.json: cameras\[0\] \(00_00\): camera '00_00': K has a focal length or principal "
               r"point beyond 1e\+06 px \(1e\+308\)"),
])
def test_bad_calibrations_are_refused_naming_the_file(tmp_path, fault, match):
    cap_dir = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    calib = calibration_file(cap_dir)
    doc = json.loads(calib.read_text())
    if fault == "duplicate":
        doc["cameras"][1]["name"] = "00_00"
    elif fault == "zero_size":
        doc["cameras"][1]["resolution"] = [0, 0]
    else:
        doc["cameras"][0]["K"][0][0] = 1e308
    good = calib.read_text()
    calib.write_text(json.dumps(doc))
    store = import_fails(tmp_path, cap_dir, match)
    calib.write_text(good)
    assert import_panoptic(store, cap_dir).cameras == 3  # the rerun with the file fixed


@pytest.mark.parametrize("value, shown", [(None, "None"), ("abc", "'abc'"), (1.5, "1.5"), (True, "True")])
def test_hand_file_ids_must_be_whole_numbers(tmp_path, value, shown):
    cap_dir = make_panoptic(tmp_path / "cap", bodies=False)
    f = cap_dir / "hdHand3d" / "handRecon3D_hd00000001.json"
    doc = json.loads(f.read_text())
    good = f.read_text()
    doc["people"][0]["id"] = value
    f.write_text(json.dumps(doc))
    store = import_fails(tmp_path, cap_dir, rf"handRecon3D_hd00000001\.json: people\[0\]\.id is {shown}, "
                                           "expected a whole number")
    f.write_text(good)
    assert import_panoptic(store, cap_dir).hands3d == 6


def test_deeply_nested_json_is_one_clear_error(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap", bodies=False)
    f = cap_dir / "hdHand3d" / "handRecon3D_hd00000002.json"
    f.write_text('{"people": ' + "[" * 100_000 + "]" * 100_000 + "}")
    import_fails(tmp_path, cap_dir, r"handRecon3D_hd00000002\.json: JSON nested too deeply to read")
    calib = calibration_file(cap_dir)
    calib.write_text("[" * 100_000 + "]" * 100_000)
    import_fails(tmp_path, cap_dir, r"calibration_tiny\.json: JSON nested too deeply to read")


def test_frame_ranges_are_checked_against_the_capture(tmp_path, capsys):
    cap_dir = make_panoptic(tmp_path / "cap", hands=False, bodies=False)  # frames 0..3
    db = tmp_path / "f.db"
    assert main(["init", "--db", str(db)]) == 0
    before = table_counts(db)
    assert main(["import", "panoptic", str(cap_dir), "--db", str(db), "--frames", "5000:6000", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none of the requested frames exist (the capture has 4 frames, numbered 0 to 3)" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"
    # a huge range costs nothing: it is tested by membership, never expanded
    assert main(["import", "panoptic", str(cap_dir), "--db", str(db), "--frames", "1:1000000000000",
                 "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "reach past the capture's frames 0 to 3; 3 frames imported" in out.err
    assert "3 frames (3 new)" in out.out


def test_a_jpeg_with_garbage_inside_is_recorded_corrupt_at_import(tmp_path):
    cap_dir = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    p = cap_dir / "hdImgs" / "00_01" / "00_01_00000002.jpg"
    data = garble_inside(p)
    store = Store(tmp_path / "j.db")
    rep = import_panoptic(store, cap_dir)
    assert rep.images_by_status == {"ok": 11, "corrupt": 1}
    row = next(r for r in store.images(rep.capture_id) if r.status != "ok")
    assert Path(row.path).name == p.name and "garbled" in row.message
    p.write_bytes(data)  # the rerun with the file restored
    assert import_panoptic(store, cap_dir).images_by_status == {"ok": 12}


def test_calibration_writers_are_atomic(tmp_path, monkeypatch):
    path = tmp_path / "calibration_x.json"
    write_panoptic(path, make_rig(3))
    good = path.read_bytes()
    truncating_write(monkeypatch)
    with pytest.raises(OSError, match="simulated"):
        write_panoptic(path, make_rig(4))
    assert path.read_bytes() == good and leftovers(tmp_path) == []
