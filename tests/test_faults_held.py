"""Faults the CLI and the store answer well, kept so that they stay answered: import validation and all-or-nothing
imports, resume after `kill -9` in detection and in training, two `round finish` processes at once, leases under
six reviewing processes, `--db` schema checks, checkpoint validation, image paths outside the capture, and
non-ASCII paths.

Each case tries the fault (through `app.cli.main` in process, or a real subprocess where a kill or a race is the
point), then checks the one clear line naming the file or flag, that the store is unchanged (row counts per table,
`PRAGMA integrity_check`), and that the rerun succeeds."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from core.synth.capture import write_capture, write_singles
from db.models import SCHEMA_VERSION
from db.store import Store
from tests.test_db_import import make_panoptic, table_counts
from tests.test_faults import integrity, run_cli

ROOT = Path(__file__).resolve().parents[1]
D0 = ROOT / "static" / "d0.pt"  # the shipped small CPM: the quickest real detector to run and fine-tune
CLI = "from app.cli import main\nsys.exit(main(sys.argv[1:]))"
START = ["--model", str(D0), "--window", "2", "--n-best", "4", "--no-progress"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A store with a 10-view, 6-frame synthetic capture and 8 singles (T0), copied by every case that needs one."""
    root = tmp_path_factory.mktemp("held")
    cap = write_capture(root / "cap", rig="dome10", frames=6, seed=3, width=160, height=120)
    singles = write_singles(root / "singles", count=8, seed=4, size=96)
    base = root / "base.db"
    assert main(["import", "panoptic", str(cap), "--db", str(base), "--no-progress"]) == 0
    assert main(["import", "singles", str(singles), "--db", str(base)]) == 0
    return {"root": root, "cap": cap, "singles": singles, "base": base}


def copy_store(world, folder: Path, name: str = "m.db") -> Path:
    """A private copy of the base store (through SQLite's backup: what sits in its write-ahead log comes along)."""
    folder.mkdir(parents=True, exist_ok=True)
    src, dst = sqlite3.connect(world["base"]), sqlite3.connect(folder / name)
    try:
        src.backup(dst)
    finally:
        src.close()
        dst.close()
    return folder / name


def run_mvboot(argv: list[str], *, patch: str = "", timeout: float = 240) -> subprocess.CompletedProcess:
    """`mvboot ARGV` in a fresh Python process; `patch` is code run before the CLI (to kill it at a chosen step)."""
    code = f"import sys\nsys.path.insert(0, {str(ROOT)!r})\n{patch}\n{CLI}"
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def lock_rows(db: Path) -> int:
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT COUNT(*) FROM meta WHERE key LIKE 'lock:%'").fetchone()[0]
    finally:
        con.close()


def round_status(db: Path, index: int = 0):
    with Store(db, create=False) as store:
        return store.get_round(index)


# -- import validation: one line naming the file, nothing stored, the rerun imports ------------------------------
def _truncated_calibration(cap: Path) -> None:
    c = cap / "calibration_tiny.json"
    c.write_text(c.read_text()[:300])


def _calibration_not_an_object(cap: Path) -> None:
    (cap / "calibration_tiny.json").write_text("[1, 2, 3]")


def _hand_file_binary(cap: Path) -> None:
    (cap / "hdHand3d" / "handRecon3D_hd00000001.json").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff not json")


def _hand_file_text(cap: Path) -> None:
    (cap / "hdHand3d" / "handRecon3D_hd00000002.json").write_text("people: [right_hand]")


def _hand_file_not_an_object(cap: Path) -> None:
    (cap / "hdHand3d" / "handRecon3D_hd00000003.json").write_text('"just a string"')


def _body_file_broken(cap: Path) -> None:
    (cap / "hdPose3d_stage1_coco19" / "body3DScene_00000000.json").write_text('{"bodies": [{"id": 3, "joints19": [1')


@pytest.mark.parametrize("damage, named, problem", [
    (_truncated_calibration, "calibration_tiny.json", "not valid JSON"),
    (_calibration_not_an_object, "calibration_tiny.json", "cameras"),
    (_hand_file_binary, "handRecon3D_hd00000001.json", "not valid JSON"),
    (_hand_file_text, "handRecon3D_hd00000002.json", "not valid JSON"),
    (_hand_file_not_an_object, "handRecon3D_hd00000003.json", "people"),
    (_body_file_broken, "body3DScene_00000000.json", "not valid JSON"),
])
def test_a_malformed_capture_file_is_one_line_and_stores_nothing(tmp_path, capsys, damage, named, problem):
    cap = make_panoptic(tmp_path / "cap")
    db = tmp_path / "m.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = table_counts(db)
    good = {p: p.read_bytes() for p in cap.rglob("*.json")}
    damage(cap)
    rc, err = run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)
    assert rc == 1 and len(err) == 1 and named in err[0] and problem in err[0], err
    assert table_counts(db) == before and integrity(db) == "ok"
    for p, data in good.items():  # the rerun with the file repaired
        p.write_bytes(data)
    rc, err = run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)
    assert rc == 0 and table_counts(db)["image"] == 12 and table_counts(db)["hand3d"] == 6


def test_a_capture_without_its_images_folder_is_one_line(tmp_path, capsys):
    cap = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    shutil.move(cap / "hdImgs", tmp_path / "aside")
    db = tmp_path / "m.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = table_counts(db)
    rc, err = run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)
    assert rc == 1 and len(err) == 1 and str(cap / "hdImgs") in err[0] and "no images" in err[0], err
    assert table_counts(db) == before and integrity(db) == "ok"
    shutil.move(tmp_path / "aside", cap / "hdImgs")
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0
    assert table_counts(db)["image"] == 12


def test_one_cameras_missing_folder_and_wrong_sized_images_are_recorded_not_fatal(tmp_path, capsys):
    """A camera folder that is not there, and images of another size than the calibration says: the import goes on,
    warns naming the folder and the image, and records each (missing, size_mismatch); restoring them and importing
    again marks them ok, with nothing duplicated."""
    cap = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    shutil.move(cap / "hdImgs" / "00_02", tmp_path / "aside")
    small = cap / "hdImgs" / "00_00" / "00_00_00000001.jpg"
    good = small.read_bytes()
    cv2.imwrite(str(small), np.zeros((24, 32, 3), np.uint8))
    db = tmp_path / "m.db"
    rc, err = run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)
    assert rc == 0 and any("no image folder for camera(s) 00_02" in e for e in err), err
    assert any("5 of 12 images are not usable" in e for e in err), err
    with Store(db, create=False) as store:
        rows = {Path(r.path).name: r for r in store.images()}
    assert rows[small.name].status == "size_mismatch" and "32x24" in rows[small.name].message
    assert sum(r.status == "missing" for r in rows.values()) == 4 and integrity(db) == "ok"
    shutil.move(tmp_path / "aside", cap / "hdImgs" / "00_02")
    small.write_bytes(good)
    before = table_counts(db)
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0
    with Store(db, create=False) as store:
        assert {r.status for r in store.images()} == {"ok"}
    assert table_counts(db) == before


# -- all or nothing: a failure midway leaves no partial capture ----------------------------------------------------
def test_a_failure_midway_through_an_import_writes_nothing(tmp_path, capsys, monkeypatch):
    """The write fails after images and frames are in the transaction (a full disk, say): nothing of the capture
    is left; the same holds for a re-import that would add frames to a stored capture."""
    import db.panoptic as P

    cap = make_panoptic(tmp_path / "cap", frames=(0, 1))
    db = tmp_path / "m.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0

    def disk_full(store, rows):  # images, frames and cameras are in the transaction by now
        raise OSError("No space left on device (simulated)")

    monkeypatch.setattr(P, "_write_hands3d", disk_full)
    before = table_counts(db)
    with pytest.raises(OSError, match="simulated"):
        main(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"])
    assert table_counts(db) == before and integrity(db) == "ok"
    monkeypatch.undo()
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0
    stored = table_counts(db)
    for n in (5, 6):  # two more frames on disk, then the re-import fails midway
        make_panoptic(tmp_path / "more", frames=(n,))
        for src in (tmp_path / "more" / "hdImgs").rglob("*.jpg"):
            shutil.copy(src, cap / "hdImgs" / src.parent.name / src.name)
        shutil.copy(tmp_path / "more" / "hdHand3d" / f"handRecon3D_hd{n:08d}.json", cap / "hdHand3d")
    monkeypatch.setattr(P, "_write_hands3d", disk_full)
    with pytest.raises(OSError, match="simulated"):
        main(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"])
    assert table_counts(db) == stored and integrity(db) == "ok"
    monkeypatch.undo()
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0
    assert table_counts(db)["frame"] == 4 and table_counts(db)["image"] == 12


def test_a_failure_midway_through_a_singles_import_writes_nothing(world, tmp_path, capsys, monkeypatch):
    db = tmp_path / "s.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = table_counts(db)

    def fail(*a, **k):
        raise OSError("No space left on device (simulated)")

    monkeypatch.setattr(Store, "add_labels", fail)  # the capture and its images are written by then
    with pytest.raises(OSError, match="simulated"):
        main(["import", "singles", str(world["singles"]), "--db", str(db)])
    assert table_counts(db) == before and integrity(db) == "ok"
    monkeypatch.undo()
    assert run_cli(["import", "singles", str(world["singles"]), "--db", str(db)], capsys)[0] == 0
    assert table_counts(db)["label"] == 8 and table_counts(db)["capture"] == 1


# -- kill -9 in detection and in training ------------------------------------------------------------------------
KILL_AFTER_FIRST_DETECTIONS = """
import os, signal
from db.store import Store
_orig = Store.bulk_add_detections
def _dying(self, *a, **k):
    out = _orig(self, *a, **k)
    os.kill(os.getpid(), signal.SIGKILL)  # the first batch of frames is committed, the rest is not
    return out
Store.bulk_add_detections = _dying
"""

KILL_AFTER_FIRST_EPOCH = """
import os, signal
import core.training.fit as T
_orig = T._write_checkpoint
def _dying(*a, **k):
    _orig(*a, **k)
    os.kill(os.getpid(), signal.SIGKILL)  # epoch 1's checkpoint is on disk, epoch 2 never runs
T._write_checkpoint = _dying
"""


def test_round_start_killed_during_detection_resumes_and_matches_an_uninterrupted_run(world, tmp_path, capsys):
    ref = copy_store(world, tmp_path / "ref")
    rc, err = run_cli(["round", "start", "--db", str(ref), *START], capsys)
    assert rc == 0, err
    db = copy_store(world, tmp_path / "kill")
    proc = run_mvboot(["round", "start", "--db", str(db), *START], patch=KILL_AFTER_FIRST_DETECTIONS)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert integrity(db) == "ok"
    partial = table_counts(db)
    assert 0 < partial["detection"] < table_counts(ref)["detection"]
    assert partial["triangulation"] == 0 and partial["candidate"] == 0
    assert round_status(db).status != "review"
    rc, err = run_cli(["round", "start", "--db", str(db), *START], capsys)  # the rerun completes
    assert rc == 0, err
    assert round_status(db).status == "review" and integrity(db) == "ok"
    done, expected = table_counts(db), table_counts(ref)
    assert {k: done[k] for k in ("detection", "triangulation", "candidate", "model", "round")} == \
        {k: expected[k] for k in ("detection", "triangulation", "candidate", "model", "round")}


def reviewed_round(world, folder: Path, capsys) -> Path:
    """A copy of the store with round 0 started and reviewed automatically: ready for `round finish`."""
    db = copy_store(world, folder)
    assert run_cli(["round", "start", "--db", str(db), *START, "--n-best", "2"], capsys)[0] == 0
    assert run_cli(["review", "--auto", "--db", str(db)], capsys)[0] == 0
    return db


def test_round_finish_killed_during_training_resumes_and_finishes_cleanly(world, tmp_path, capsys, monkeypatch):
    db = reviewed_round(world, tmp_path / "t", capsys)
    models_before = table_counts(db)["model"]
    proc = run_mvboot(["round", "finish", "--db", str(db), "--epochs", "2", "--no-progress"],
                      patch=KILL_AFTER_FIRST_EPOCH)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert integrity(db) == "ok" and table_counts(db)["model"] == models_before
    assert round_status(db).status == "training" and lock_rows(db) == 1  # the dead process's lock is left
    ckpt = next((tmp_path / "t" / "models").glob("m-*-d1.pt"))  # named after the store and its id
    assert ckpt.is_file() and not [p for p in ckpt.parent.iterdir() if ".tmp" in p.name]
    import core.training.fit as T

    epochs_written = []
    real_write = T._write_checkpoint
    monkeypatch.setattr(T, "_write_checkpoint", lambda out, payload, fmt: (epochs_written.append(payload["epoch"]),
                                                                           real_write(out, payload, fmt)))
    rc, err = run_cli(["round", "finish", "--db", str(db), "--epochs", "2", "--no-progress"], capsys)
    assert rc == 0, err
    assert epochs_written == [2]  # resumed from epoch 1's checkpoint, not trained afresh
    rnd = round_status(db)
    assert rnd.status == "finished" and "train_error" not in (rnd.metrics or {})
    assert table_counts(db)["model"] == models_before + 1 and lock_rows(db) == 0 and integrity(db) == "ok"
    with Store(db, create=False) as store:
        out = store.get_model(rnd.model_out_id)
    assert Path(out.path) == ckpt.resolve() and out.metrics["train"]["epochs_done"] == 2


def test_two_round_finish_processes_at_once_train_once(world, tmp_path, capsys):
    """Two real processes finish the same round at the same moment: one trains, the other is refused with one line
    naming the holder's process; the finished round carries no train_error and one new model."""
    db = reviewed_round(world, tmp_path / "two", capsys)
    models_before = table_counts(db)["model"]
    code = f"import sys\nsys.path.insert(0, {str(ROOT)!r})\n{CLI}"
    argv = [sys.executable, "-c", code, "round", "finish", "--db", str(db), "--epochs", "2", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    codes = sorted(p.returncode for p in procs)
    assert codes == [0, 1], [o[1][-1500:] for o in outs]
    winner = next(p for p in procs if p.returncode == 0)
    loser_err = next(o[1] for p, o in zip(procs, outs, strict=True) if p.returncode == 1).strip().splitlines()
    assert len(loser_err) == 1, loser_err
    assert "`round finish` of round 0 is already running" in loser_err[0]
    assert f"process {winner.pid} on {socket.gethostname()}" in loser_err[0] and "wait for it to end" in loser_err[0]
    rnd = round_status(db)
    assert rnd.status == "finished" and "train_error" not in (rnd.metrics or {})
    assert table_counts(db)["model"] == models_before + 1 and lock_rows(db) == 0 and integrity(db) == "ok"
    models = tmp_path / "two" / "models"
    names = [p.name for p in models.iterdir()]
    assert len(names) == 1 and re.fullmatch(r"m-[0-9a-f]{8}-d1\.pt", names[0]), names
    rc, _ = run_cli(["round", "finish", "--db", str(db), "--no-progress"], capsys)  # a later rerun: nothing to do
    assert rc == 0 and table_counts(db)["model"] == models_before + 1


# -- leases under six processes -----------------------------------------------------------------------------------
REVIEWER = """
import sys, time
sys.path.insert(0, {root!r})
from db.store import Store
name, rid, dies = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "dies"
s = Store({db!r}, create=False)
got = []
while True:
    c = s.next_candidate(rid, name, lease_seconds=1.0 if dies else 60.0)
    if c is None:
        if all(x.decision is not None for x in s.candidates(rid)):
            break
        time.sleep(0.1)  # someone holds a lease: wait for its verdict or its expiry
        continue
    if dies:
        print(c.id, flush=True)
        time.sleep(60)  # killed here, holding the lease
    s.add_verdict(c.id, name, "accept" if c.id % 3 else "reject")
    got.append(c.id)
print(" ".join(map(str, got)), flush=True)
"""


def test_six_reviewing_processes_never_share_a_frame_and_lose_no_verdict(tmp_path):
    """Six processes review one queue; a seventh claims a frame and is killed holding its lease. Every frame gets
    exactly one verdict, from the process it was served to, and the dead one's frame is served again once."""
    db = tmp_path / "m.db"
    store = Store(db)
    cap = store.add_capture("c", tmp_path)
    frames = store.add_frames(cap.id, range(90))
    rnd = store.add_round(0)
    store.set_candidates(rnd.index, list(frames.values()))
    code = REVIEWER.format(root=str(ROOT), db=str(db))
    doomed = subprocess.Popen([sys.executable, "-c", code, "doomed", str(rnd.index), "dies"], stdout=subprocess.PIPE,
                              text=True)
    held = int(doomed.stdout.readline())
    doomed.send_signal(signal.SIGKILL)
    doomed.wait()
    procs = [subprocess.Popen([sys.executable, "-c", code, f"r{i}", str(rnd.index), "lives"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(6)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-800:] for o in outs]
    served = {f"r{i}": [int(x) for x in out.split()] for i, (out, _) in enumerate(outs)}
    ids = [c for got in served.values() for c in got]
    assert len(ids) == 90 and len(set(ids)) == 90 and held in ids  # none twice, none lost, the dead one's re-served
    assert sum(bool(got) for got in served.values()) >= 2  # the processes did share the queue
    who = {c: name for name, got in served.items() for c in got}
    verdicts = store.standing_verdicts(rnd.index)
    assert len(verdicts) == 90 and table_counts(db)["verdict"] == 90
    assert all(who[v.candidate_id] == v.reviewer for v in verdicts)
    assert all(v.decision == ("accept" if v.candidate_id % 3 else "reject") for v in verdicts)
    assert integrity(db) == "ok"


# -- --db schema checks --------------------------------------------------------------------------------------------
COMMANDS = [["status"], ["init"], ["round", "start", "--no-progress"], ["review", "--auto"], ["round", "finish"],
            ["export", "coco", "--out", "x"], ["import", "singles", "SINGLES"]]


def _argv(cmd: list[str], world) -> list[str]:
    return [str(world["singles"]) if a == "SINGLES" else a for a in cmd]


def _foreign_sqlite(path: Path) -> None:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE invoice (id INTEGER PRIMARY KEY, total REAL)")
    con.execute("INSERT INTO invoice (total) VALUES (9.5)")
    con.commit()
    con.close()


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: "-".join(c[:2]))
def test_a_sqlite_file_of_another_program_is_named_and_left_alone(world, tmp_path, capsys, monkeypatch, cmd):
    monkeypatch.chdir(tmp_path)
    other = tmp_path / "invoices.db"
    _foreign_sqlite(other)
    data = other.read_bytes()
    rc, err = run_cli([*_argv(cmd, world), "--db", str(other)], capsys)
    assert rc == 1 and len(err) == 1 and str(other) in err[0] and "not an mvboot database" in err[0], err
    assert "invoice" in err[0]
    assert other.read_bytes() == data and integrity(other) == "ok"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["invoices.db"]  # no -wal, no export folder
    assert run_cli(["init", "--db", str(tmp_path / "mine.db")], capsys)[0] == 0  # the rerun on a store of its own


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: "-".join(c[:2]))
def test_a_store_of_a_newer_schema_is_named_and_left_alone(world, tmp_path, capsys, monkeypatch, cmd):
    monkeypatch.chdir(tmp_path)
    db = copy_store(world, tmp_path)
    con = sqlite3.connect(db)
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    before = table_counts(db)
    rc, err = run_cli([*_argv(cmd, world), "--db", str(db)], capsys)
    assert rc == 1 and len(err) == 1 and str(db) in err[0] and "schema version 99" in err[0], err
    assert "use a matching mvboot" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok" and not (tmp_path / "x").exists()
    con = sqlite3.connect(db)
    con.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))  # it runs
    con.commit()
    con.close()
    assert run_cli(["status", "--db", str(db)], capsys)[0] == 0


# -- checkpoints given as --model ---------------------------------------------------------------------------------
def _truncated(path: Path) -> None:
    path.write_bytes(D0.read_bytes()[: D0.stat().st_size // 2])


def _random_bytes(path: Path) -> None:
    path.write_bytes(np.random.default_rng(7).integers(0, 256, 20_000, dtype=np.uint8).tobytes())


def _json(path: Path) -> None:
    path.write_text(json.dumps({"config": {"arch": "cpu"}, "state_dict": {}}))


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _foreign_torch(path: Path) -> None:
    import torch

    torch.save({"weights": torch.zeros(3)}, path)


def _onnx_named_pt(path: Path) -> None:
    path.write_bytes(b"\x08\x07\x12\x07pytorch\x1a\x032.0" + bytes(200))


@pytest.mark.parametrize("damage, problem", [
    (_truncated, "not a readable detector checkpoint"), (_random_bytes, "not a readable detector checkpoint"),
    (_json, "not a readable detector checkpoint"), (_empty, "not a readable detector checkpoint"),
    (_foreign_torch, "not an mvboot detector checkpoint"), (_onnx_named_pt, "not a readable detector checkpoint"),
], ids=["truncated", "random", "json", "empty", "foreign", "onnx"])
def test_a_bad_checkpoint_as_model_is_one_line_and_registers_nothing(tmp_path, capsys, damage, problem):
    db = tmp_path / "m.db"  # a 3-view, 4-frame capture: the rerun's detection is quick
    assert run_cli(["import", "panoptic", str(make_panoptic(tmp_path / "cap")), "--db", str(db), "--no-progress"],
                   capsys)[0] == 0
    bad = tmp_path / "given model.pt"
    damage(bad)
    before = table_counts(db)
    for argv in (["round", "start", "--db", str(db), "--model", str(bad), "--no-progress"],
                 ["export", "openpose", "--db", str(db), "--model", str(bad), "--out", str(tmp_path / "op")]):
        rc, err = run_cli(argv, capsys)
        assert rc == 1 and len(err) == 1 and str(bad) in err[0] and problem in err[0], err
        assert table_counts(db) == before and integrity(db) == "ok"
    assert round_status(db) is None and not (tmp_path / "op").exists()
    rc, err = run_cli(["round", "start", "--db", str(db), *START], capsys)  # the rerun with a good checkpoint
    assert rc == 0 and round_status(db).status == "review", err


# -- image paths outside the capture --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../../evil", "..", "a/b", "", "back\\slash", "00\n01", "tab\tname"])
def test_a_camera_name_that_is_not_a_plain_folder_name_is_refused(tmp_path, capsys, name):
    """Camera names become image folders (hdImgs/NAME) and export folders (openpose out/NAME): `../../evil` would
    read and write outside them."""
    cap = make_panoptic(tmp_path / "cap", hands=False, bodies=False)
    calib = cap / "calibration_tiny.json"
    good = calib.read_text()
    doc = json.loads(good)
    doc["cameras"][1]["name"] = name
    calib.write_text(json.dumps(doc))
    db = tmp_path / "m.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = table_counts(db)
    rc, err = run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)
    assert rc == 1 and len(err) == 1 and str(calib) in err[0], err
    assert f"camera name {name!r} is not a plain folder name" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"
    calib.write_text(good)
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0


@pytest.mark.parametrize("image, problem", [
    ("../outside.jpg", "points outside the images folder"),
    ("../../../../../../etc/passwd", "points outside the images folder"),
    ("images/../../outside.jpg", "points outside the images folder"),
    ("/etc/hostname", "an absolute path"),
])
def test_singles_labels_pointing_outside_their_folder_are_refused(world, tmp_path, capsys, image, problem):
    singles = Path(shutil.copytree(world["singles"], tmp_path / "set" / "singles"))
    cv2.imwrite(str(tmp_path / "set" / "outside.jpg"), np.zeros((96, 96, 3), np.uint8))  # a real image outside
    labels = singles / "labels.json"
    good = labels.read_text()
    doc = json.loads(good)
    doc["items"][5]["image"] = image
    labels.write_text(json.dumps(doc))
    db = tmp_path / "s.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = table_counts(db)
    rc, err = run_cli(["import", "singles", str(singles), "--db", str(db)], capsys)
    assert rc == 1 and len(err) == 1 and str(labels) in err[0] and "items[5].image" in err[0], err
    assert problem in err[0] and repr(image) in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"
    labels.write_text(good)
    assert run_cli(["import", "singles", str(singles), "--db", str(db)], capsys)[0] == 0
    with Store(db, create=False) as store:
        assert all(Path(r.path).resolve().is_relative_to(singles.resolve()) for r in store.images())


@pytest.mark.parametrize("file_name", ["../outside.jpg", "../../../../../../etc/passwd", "a/../../outside.jpg"])
def test_coco_file_names_pointing_outside_the_images_folder_are_refused(tmp_path, capsys, file_name):
    folder = tmp_path / "set" / "coco"
    folder.mkdir(parents=True)
    cv2.imwrite(str(folder / "hand.jpg"), np.zeros((64, 64, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "set" / "outside.jpg"), np.zeros((64, 64, 3), np.uint8))
    kp = np.random.default_rng(2).uniform(5, 60, (21, 2))
    ann = [{"id": i + 1, "image_id": i + 1, "category_id": 1, "num_keypoints": 21,
            "keypoints": np.column_stack([kp, np.full(21, 2)]).ravel().tolist()} for i in range(2)]
    doc = {"images": [{"id": 1, "file_name": "hand.jpg", "width": 64, "height": 64},
                      {"id": 2, "file_name": file_name, "width": 64, "height": 64}],
           "annotations": ann, "categories": [{"id": 1, "name": "hand", "keypoints": [str(i) for i in range(21)]}]}
    path = folder / "hands.json"
    path.write_text(json.dumps(doc))
    db = tmp_path / "c.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = table_counts(db)
    rc, err = run_cli(["import", "coco", str(path), "--db", str(db)], capsys)
    assert rc == 1 and len(err) == 1 and str(path) in err[0] and repr(file_name) in err[0], err
    assert "points outside the images folder" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"
    doc["images"][1]["file_name"] = "hand2.jpg"
    shutil.copy(folder / "hand.jpg", folder / "hand2.jpg")
    path.write_text(json.dumps(doc))
    rc, err = run_cli(["import", "coco", str(path), "--db", str(db)], capsys)
    assert rc == 0 and table_counts(db)["label"] == 2, err


def test_export_openpose_writes_only_inside_its_folder(world, tmp_path, capsys):
    """Every file an export writes lies under --out (camera names are plain folder names by the check above)."""
    db = copy_store(world, tmp_path / "s")
    assert run_cli(["round", "start", "--db", str(db), *START], capsys)[0] == 0
    out = tmp_path / "exports" / "op"
    with Store(db, create=False) as store:
        model_id = store.get_round(0).model_in_id
    assert run_cli(["export", "openpose", "--db", str(db), "--model", str(model_id), "--out", str(out)],
                   capsys)[0] == 0
    written = [p for p in (tmp_path / "exports").rglob("*") if p.is_file()]
    assert written and all(p.resolve().is_relative_to(out.resolve()) for p in written)


# -- non-ASCII paths ------------------------------------------------------------------------------------------------
def test_a_capture_and_a_store_under_non_ascii_names_with_spaces_import_and_run(world, tmp_path, capsys):
    place = tmp_path / "Müller's Aufnahmen 手 ñ"
    cap = Path(shutil.copytree(world["cap"], place / "séance 1 — main"))
    singles = Path(shutil.copytree(world["singles"], place / "éléments T0"))
    db = place / "magasin de données.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0
    assert run_cli(["import", "singles", str(singles), "--db", str(db)], capsys)[0] == 0
    with Store(db, create=False) as store:
        assert {r.status for r in store.images()} == {"ok"}
        assert {store.get_capture(c["id"]).root for c in store.status()["captures"]} == {str(cap), str(singles)}
    rc, err = run_cli(["round", "start", "--db", str(db), *START], capsys)
    assert rc == 0 and round_status(db).status == "review", err
    assert run_cli(["review", "--auto", "--db", str(db)], capsys)[0] == 0
    capsys.readouterr()
    assert main(["status", "--json", "--db", str(db)]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["db"] == f"sqlite:///{db}" and st["rounds"][0]["status"] == "review"
    out = place / "export à plat"
    assert run_cli(["export", "coco", "--db", str(db), "--out", str(out)], capsys)[0] == 0
    names = [a["file_name"] for a in json.loads((out / "annotations.json").read_text(encoding="utf-8"))["images"]]
    assert names and all(Path(n).is_file() for n in names)
    before = table_counts(db)  # the rerun of the imports changes nothing
    assert run_cli(["import", "panoptic", str(cap), "--db", str(db), "--no-progress"], capsys)[0] == 0
    assert run_cli(["import", "singles", str(singles), "--db", str(db)], capsys)[0] == 0
    assert table_counts(db) == before and integrity(db) == "ok"
