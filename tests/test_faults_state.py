"""Faults of state a careless user or an attacker leaves behind: stores sharing a models folder, verdicts given while a
round trains, a `round finish` lock left by a killed process on another host, a models folder that cannot be
written, Ctrl-C during `round start`, free text without bounds, and temporary checkpoints left by a kill.

Each case tries the fault (through `app.cli.main` in process where the command is the point), then checks the one
clear line naming the file, flag or value, that nothing stored is lost (row counts, files byte for byte), that no
store is left stuck, and that the rerun succeeds; PostgreSQL cases run on the tests' throwaway server."""

from __future__ import annotations

import json
import logging
import os
import socket
import time
from datetime import timedelta
from pathlib import Path

import pytest
from sqlalchemy import delete

from app.loop import start as loop_start
from app.loop.common import PipelineError
from app.loop.detectors import load_detector, resolve_model
from app.loop.finish import checkpoint_path, finish_round
from app.loop.models_home import stored_models_dir
from app.loop.start import start_round
from core.synth.capture import write_capture, write_singles
from core.training import TrainConfig, load_singles, train
from db.models import Detection, Meta, utcnow
from db.panoptic import import_panoptic
from db.singles import import_singles
from db.store import Store, StoreError, locks
from tests.postgres import table_rows
from tests.test_faults import gt_detections, run_cli

CFG = TrainConfig(epochs=1, batch_size=8, augment=None)
QUEUE = {"window": 2, "n_best": 5}  # a round start that queues frames of the 10-frame capture


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A 10-view synthetic capture, 16 singles (T0) and a tiny trained d0, shared by every case."""
    root = tmp_path_factory.mktemp("state")
    cap = write_capture(root / "cap", rig="dome10", frames=10, seed=3, width=160, height=120)
    singles = write_singles(root / "singles", count=16, seed=4, size=96)
    d0 = root / "d0.pt"
    train(load_singles(singles), d0, TrainConfig(epochs=1, batch_size=8, augment=None, model={"input_size": 64}))
    return {"cap": cap, "singles": singles, "d0": d0}


def t0_round(world, db) -> Store:
    """A store (file path or URL) with T0 and round 0 in review, no candidates: `round finish` trains on T0."""
    store = Store(db)
    import_singles(store, world["singles"])
    model = resolve_model(store, str(world["d0"]))
    rnd = store.add_round(0, model_in_id=model.id, params={})
    store.update_round(rnd.index, status="review")
    return store


def queued_round(world, db) -> Store:
    """A store with the synthetic capture, d0's detections (ground truth + noise) and round 0's queue in review."""
    store = Store(db)
    cid = import_panoptic(store, world["cap"]).capture_id
    gt_detections(store, cid, resolve_model(store, str(world["d0"])).id)
    start_round(store, params=QUEUE)
    return store


def rows_of(store: Store) -> dict[str, int]:
    return table_rows(store.url)


def lock_value(store: Store, name: str = "round_finish:0") -> dict | None:
    with store.session() as s:
        row = s.get(Meta, f"lock:{name}")
        return None if row is None else json.loads(row.value)


def put_lock(store: Store, holder: dict, name: str = "round_finish:0") -> None:
    with store.session(write=True) as s:
        s.add(Meta(key=f"lock:{name}", value=json.dumps(holder)))


def ago(seconds: float) -> str:
    return (utcnow() - timedelta(seconds=seconds)).isoformat(timespec="seconds")


# -- 1. stores sharing a models folder -----------------------------------------------------------------------------
def test_two_stores_of_one_name_sharing_a_models_folder_keep_their_own_checkpoints(world, tmp_path, capsys,
                                                                                   monkeypatch):
    """Two stores named mvboot.db in different folders, both `round finish --models-dir shared`: each writes its own
    checkpoint, and the first store's registered model is the file it trained, byte for byte."""
    monkeypatch.chdir(tmp_path)
    dbs = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        t0_round(world, tmp_path / name / "mvboot.db").close()
        dbs.append(tmp_path / name / "mvboot.db")
    paths, data = [], []
    for db in dbs:
        rc, err = run_cli(["round", "finish", "--db", str(db), "--models-dir", "shared", "--epochs", "1",
                           "--no-progress"], capsys)
        assert rc == 0, err
        with Store(db, create=False) as store:
            model = store.get_model(store.get_round(0).model_out_id)
            paths.append(Path(model.path))
            data.append(paths[-1].read_bytes())
    assert paths[0] != paths[1] and all(p.parent == tmp_path / "shared" for p in paths)
    assert paths[0].read_bytes() == data[0]  # the second store wrote nothing over the first one's model
    for db in dbs:
        with Store(db, create=False) as store:
            assert load_detector(store.get_model(store.get_round(0).model_out_id)).num_keypoints == 21


def test_a_checkpoint_file_another_model_registers_is_never_overwritten(world, tmp_path):
    """A model registered from the very file the round's checkpoint would be written to keeps its file; the round
    trains into another name."""
    store = t0_round(world, tmp_path / "m.db")
    folder = tmp_path / "models"
    target = checkpoint_path(store, folder, 1)
    target.write_bytes(world["d0"].read_bytes())
    other = resolve_model(store, str(target))  # registered: now its file
    before = target.read_bytes()
    rnd = finish_round(store, config=CFG, out_dir=folder, blend=None)
    assert rnd.status == "finished"
    out = Path(store.get_model(rnd.model_out_id).path)
    assert out != target and out.parent == folder and out.is_file()
    assert target.read_bytes() == before and load_detector(store.get_model(other.id)).num_keypoints == 21
    store.close()


def test_a_registered_model_whose_file_changed_is_refused_at_load_naming_it(world, tmp_path, capsys):
    """A model's file carries its sha256 in the store from registration; a file changed since is refused with one
    line naming it, and loads again once restored."""
    db = tmp_path / "m.db"
    store = Store(db)
    cid = import_panoptic(store, world["cap"]).capture_id
    ckpt = tmp_path / "mine.pt"
    ckpt.write_bytes(world["d0"].read_bytes())
    model = resolve_model(store, str(ckpt))
    assert len(store.get_model(model.id).training_set["sha256"]) == 64
    good = ckpt.read_bytes()
    ckpt.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))  # one bit flipped
    with pytest.raises(PipelineError) as err:
        load_detector(store.get_model(model.id))
    assert str(ckpt) in str(err.value) and "changed since it was registered" in str(err.value)
    store.close()
    before = table_rows(f"sqlite:///{db}")
    rc, lines = run_cli(["round", "start", "--db", str(db), "--model", str(model.id), "--window", "2", "--n-best",
                         "5", "--no-progress"], capsys)
    assert rc == 1 and len(lines) == 1 and str(ckpt) in lines[0] and "changed" in lines[0], lines
    after = table_rows(f"sqlite:///{db}")
    assert {k: after[k] for k in ("detection", "model", "verdict")} == \
        {k: before[k] for k in ("detection", "model", "verdict")}
    from app.cluster.work import DetectorSpec, DetectWorker
    from app.loop.detectors import DETECTORS

    with Store(db, create=False) as store:  # a detection worker (Ray's or in process) checks the file it loads too
        spec = DetectorSpec.of_model(store.get_model(model.id))
    DETECTORS.clear()
    _, error = DetectWorker(spec).ready()
    assert isinstance(error, PipelineError) and "changed since it was registered" in str(error)
    ckpt.write_bytes(good)  # restored: it loads again, and the round reruns
    assert DetectWorker(spec).ready()[1] is None
    with Store(db, create=False) as store:
        assert load_detector(store.get_model(model.id)).num_keypoints == 21
        gt_detections(store, cid, model.id)
    rc, lines = run_cli(["round", "start", "--db", str(db), "--no-progress"], capsys)
    assert rc == 0, lines


# -- 2. verdicts while a round trains ------------------------------------------------------------------------------
@pytest.mark.parametrize("status", ["training", "finished"])
def test_verdicts_on_a_training_or_finished_round_are_refused(world, db_url, capsys, status):
    """review --auto, review --simulated and the store's add_verdict / add_verdicts (the UI's) on a round that
    trains (its labels are built) or is finished: one line, no verdict stored; once back in review they are taken."""
    store = queued_round(world, db_url)
    rnd = store.get_round(0)
    cands = store.candidates(rnd.index)
    assert cands
    store.update_round(rnd.index, status=status)
    before = rows_of(store)
    for argv in (["review", "--auto"], ["review", "--simulated", "6"]):
        rc, err = run_cli([*argv, "--db", db_url], capsys)
        assert rc == 1 and len(err) == 1 and f"round 0 is {status}" in err[0] and "not stored" in err[0], err
    with pytest.raises(StoreError, match=f"round 0 is {status}"):
        store.add_verdict(cands[0].id, "ana", "accept")
    with pytest.raises(StoreError, match=f"round 0 is {status}"):
        store.add_verdicts([c.id for c in cands], "ana", ["accept"] * len(cands))
    assert rows_of(store) == before and store.get_round(0).status == status
    store.update_round(rnd.index, status="review")  # e.g. the training failed: the round is open again
    rc, err = run_cli(["review", "--auto", "--db", db_url], capsys)
    assert rc == 0, err
    assert all(c.decision is not None for c in store.candidates(rnd.index))
    # an undo changes what the labels are built from: closed too once the round trains or is finished
    store.update_round(rnd.index, status=status)
    before = rows_of(store)
    with pytest.raises(StoreError, match=f"round 0 is {status}"):
        store.undo_last_verdict("auto", rnd.index)
    assert rows_of(store) == before
    store.update_round(rnd.index, status="review")
    assert store.undo_last_verdict("auto", rnd.index) is not None
    store.close()


def test_verdicts_while_round_finish_holds_its_lock_are_refused(world, db_url, capsys):
    """`round finish` takes its lock, then builds the labels, then says 'training': a verdict in between would not
    become a label either, so the lock row closes verdicts too."""
    store = queued_round(world, db_url)
    rnd = store.get_round(0)
    put_lock(store, {"pid": 4242, "host": "trainer-2", "since": ago(1), "heartbeat": ago(1)})
    before = rows_of(store)
    rc, err = run_cli(["review", "--auto", "--db", db_url], capsys)
    assert rc == 1 and len(err) == 1 and "round 0 is being finished" in err[0] and "not stored" in err[0], err
    assert "mvboot round unlock --round 0" in err[0]
    assert rows_of(store) == before and store.get_round(0).status == "review"
    with store.session(write=True) as s:  # that finish failed and let go of its lock: the round is open again
        s.delete(s.get(Meta, "lock:round_finish:0"))
    assert run_cli(["review", "--auto", "--db", db_url], capsys)[0] == 0
    assert all(c.decision is not None for c in store.candidates(rnd.index))
    store.close()


# -- 3. a finish lock left on another host ---------------------------------------------------------------------------
def test_a_lock_holder_heartbeats(tmp_path, monkeypatch):
    monkeypatch.setattr(locks, "HEARTBEAT_SECONDS", 0.2)
    store = Store(tmp_path / "m.db")
    with locks.store_lock(store, "round_finish:0", "`round finish` of round 0"):
        first = lock_value(store)
        time.sleep(1.5)
        later = lock_value(store)
    assert first["host"] == socket.gethostname() and first["pid"] == os.getpid()
    assert later["heartbeat"] > first["heartbeat"] and later["since"] == first["since"]
    assert lock_value(store) is None
    store.close()


def test_a_finish_lock_of_a_killed_process_on_another_host_is_taken_over_after_its_timeout(world, postgres, tmp_path,
                                                                                          caplog):
    """PostgreSQL: `round finish` killed -9 on another host left its lock and the round 'training'. While its
    heartbeat is fresh a finish is refused naming the holder and the way out; once the heartbeat is older than the
    stated timeout the next finish takes it over, says so in one line, and finishes the round."""
    url = postgres.create_database()
    store = t0_round(world, url)
    store.update_round(0, status="training")
    put_lock(store, {"pid": 4242, "host": "trainer-2", "since": ago(3600), "heartbeat": ago(5)})
    before = rows_of(store)
    with pytest.raises(PipelineError) as err:
        finish_round(store, config=CFG, out_dir=tmp_path / "models")
    line = str(err.value)
    assert "\n" not in line and "already running (process 4242 on trainer-2" in line
    assert "last heartbeat" in line and "mvboot round unlock --round 0" in line
    assert f"{locks.STALE_SECONDS:g} s" in line
    assert rows_of(store) == before and lock_value(store)["host"] == "trainer-2"
    with store.session(write=True) as s:  # its last heartbeat is now older than the timeout
        row = s.get(Meta, "lock:round_finish:0")
        row.value = json.dumps({"pid": 4242, "host": "trainer-2", "since": ago(3600),
                                "heartbeat": ago(locks.STALE_SECONDS + 60)})
    caplog.set_level(logging.WARNING)
    rnd = finish_round(store, config=CFG, out_dir=tmp_path / "models")
    assert rnd.status == "finished" and lock_value(store) is None
    taken = [r.getMessage() for r in caplog.records if "took over" in r.getMessage()]
    assert len(taken) == 1 and "process 4242 on trainer-2" in taken[0] and "heartbeat" in taken[0]
    store.close()


def test_a_lock_without_a_heartbeat_from_another_host_is_not_judged_by_time(postgres):
    """A lock row of an mvboot without heartbeats (or one that cannot be read) is never taken over by age."""
    url = postgres.create_database()
    store = Store(url)
    put_lock(store, {"pid": 7, "host": "old-host", "since": ago(10**6)})
    with pytest.raises(locks.LockHeld, match="already running \\(process 7 on old-host"):
        with locks.store_lock(store, "round_finish:0", "`round finish` of round 0"):
            pass
    store.close()


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_round_unlock_clears_the_lock_after_confirmation_and_the_round_resumes(world, tmp_path, capsys,
                                                                             monkeypatch, backend, request):
    """`mvboot round unlock` clears a finish lock by hand: refused without --yes when stdin is not a terminal,
    asks on a terminal, and leaves the round resumable (back in review): the next finish trains it."""
    url = (f"sqlite:///{tmp_path / 'm.db'}" if backend == "sqlite"
           else request.getfixturevalue("postgres").create_database())
    store = t0_round(world, url)
    store.update_round(0, status="training")
    put_lock(store, {"pid": 4242, "host": "trainer-2", "since": ago(600), "heartbeat": ago(30)})
    before = rows_of(store)
    monkeypatch.setattr("sys.stdin.isatty", lambda: False)
    rc, err = run_cli(["round", "unlock", "--db", url], capsys)
    assert rc == 1 and len(err) == 1 and "--yes" in err[0] and "trainer-2" in err[0], err
    assert rows_of(store) == before and lock_value(store) is not None
    monkeypatch.setattr("sys.stdin.isatty", lambda: True)
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    rc, err = run_cli(["round", "unlock", "--db", url, "--round", "0"], capsys)
    assert rc == 1 and lock_value(store) is not None and store.get_round(0).status == "training"
    asked = []
    monkeypatch.setattr("builtins.input", lambda prompt: asked.append(prompt) or "y")
    rc, err = run_cli(["round", "unlock", "--db", url, "--round", "0"], capsys)
    assert rc == 0, err
    assert len(asked) == 1 and "process 4242 on trainer-2" in asked[0]
    assert lock_value(store) is None and store.get_round(0).status == "review"
    rc, err = run_cli(["round", "unlock", "--db", url, "--yes"], capsys)  # nothing left to clear
    assert rc == 0 and lock_value(store) is None
    rnd = finish_round(store, config=CFG, out_dir=tmp_path / "models")
    assert rnd.status == "finished"
    store.close()


def test_round_unlock_refuses_a_live_holder_on_this_host(world, tmp_path, capsys):
    store = t0_round(world, tmp_path / "m.db")
    store.update_round(0, status="training")
    put_lock(store, {"pid": os.getpid(), "host": socket.gethostname(), "since": ago(60), "heartbeat": ago(1)})
    rc, err = run_cli(["round", "unlock", "--db", str(tmp_path / "m.db"), "--yes"], capsys)
    assert rc == 1 and len(err) == 1 and f"process {os.getpid()}" in err[0] and "alive" in err[0], err
    assert lock_value(store) is not None and store.get_round(0).status == "training"
    store.close()


# -- 4. a models folder that cannot be written -------------------------------------------------------------------------
def _read_only_folder(tmp_path: Path) -> Path:
    if os.geteuid() != 0:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o555)
        return folder
    folder = Path("/sys/kernel")  # root writes anywhere chmod allows: a read-only system folder instead
    if not folder.is_dir() or os.access(folder, os.W_OK) and _probe_ok(folder):
        pytest.skip("no read-only folder to try as root")
    return folder


def _probe_ok(folder: Path) -> bool:
    try:
        (folder / ".probe").write_bytes(b"")
        (folder / ".probe").unlink()
        return True
    except OSError:
        return False


@pytest.mark.parametrize("kind", ["read-only", "cannot be created"])
def test_round_finish_refuses_a_models_dir_it_cannot_write_before_training_and_recording_it(world, tmp_path,
                                                                                           capsys, kind):
    db = tmp_path / "m.db"
    t0_round(world, db).close()
    if kind == "read-only":
        bad = _read_only_folder(tmp_path)
    else:
        (tmp_path / "afile").write_text("")
        bad = tmp_path / "afile" / "models"  # under a file: cannot be made
    before = table_rows(f"sqlite:///{db}")
    rc, err = run_cli(["round", "finish", "--db", str(db), "--models-dir", str(bad), "--epochs", "1",
                       "--no-progress"], capsys)
    assert rc == 1 and len(err) == 1 and str(bad) in err[0] and "cannot write" in err[0], err
    assert table_rows(f"sqlite:///{db}") == before
    with Store(db, create=False) as store:
        assert stored_models_dir(store) is None and store.get_round(0).status == "review"
        assert not (store.get_round(0).metrics or {}).get("train_error")
    rc, err = run_cli(["init", "--db", str(db), "--models-dir", str(bad)], capsys)  # nor recorded by init
    assert rc == 1 and len(err) == 1 and str(bad) in err[0]
    with Store(db, create=False) as store:
        assert stored_models_dir(store) is None
    good = tmp_path / "good"
    rc, err = run_cli(["round", "finish", "--db", str(db), "--models-dir", str(good), "--epochs", "1",
                       "--no-progress"], capsys)
    assert rc == 0, err
    with Store(db, create=False) as store:
        assert stored_models_dir(store) == good and store.get_round(0).status == "finished"
        assert Path(store.get_model(store.get_round(0).model_out_id).path).parent == good
    assert [p.name for p in good.iterdir() if "probe" in p.name] == []


# -- 5. Ctrl-C during round start ----------------------------------------------------------------------------------
def test_ctrl_c_during_round_start_puts_the_round_back_and_keeps_the_detections(world, tmp_path, capsys,
                                                                               monkeypatch):
    db = tmp_path / "m.db"
    with Store(db) as store:
        cid = import_panoptic(store, world["cap"]).capture_id
        model = resolve_model(store, str(world["d0"]))
    real = loop_start.detect_capture

    def interrupted(store, model_row, capture_id, *a, **kw):
        """Stores the first half of the views' detections, then the user presses Ctrl-C."""
        gt_detections(store, capture_id, model_row.id)
        grid = store.image_grid(capture_id)
        keep = grid.image_ids[: len(grid.image_ids) // 2].ravel()
        with store.session(write=True) as s:
            s.execute(delete(Detection).where(Detection.image_id.not_in([int(i) for i in keep])))
        raise KeyboardInterrupt

    monkeypatch.setattr(loop_start, "detect_capture", interrupted)
    rc, err = run_cli(["round", "start", "--db", str(db), "--model", str(world["d0"]), "--window", "2",
                       "--n-best", "5", "--no-progress"], capsys)
    assert rc == 130 and len(err) == 1, err
    assert "interrupted" in err[0] and "rerun `mvboot round start` to continue" in err[0]
    with Store(db, create=False) as store:
        rnd = store.get_round(0)
        assert rnd.status == "started" and "KeyboardInterrupt" in rnd.metrics["start_error"]
        kept = store.detected_image_ids(model.id, cid)
    assert 0 < len(kept) < table_rows(f"sqlite:///{db}")["image"]
    monkeypatch.setattr(loop_start, "detect_capture", real)
    with Store(db, create=False) as store:  # the rest from the truth too (d0 is untrained): the rerun continues
        gt_detections(store, cid, model.id)
    rc, err = run_cli(["round", "start", "--db", str(db), "--window", "2", "--n-best", "5", "--no-progress"], capsys)
    assert rc == 0, err
    with Store(db, create=False) as store:
        assert store.get_round(0).status == "review" and store.candidates(0)


# -- 6. free text without bounds -----------------------------------------------------------------------------------
def test_verdict_reasons_and_reviewer_names_are_bounded(world, db_url, capsys):
    store = queued_round(world, db_url)
    rnd = store.get_round(0)
    cands = store.candidates(rnd.index)
    before = rows_of(store)
    huge = "x" * 10_000_000
    with pytest.raises(StoreError, match="reason .*10000000 characters.*at most 2000"):
        store.add_verdict(cands[0].id, "ana", "reject", reason=huge)
    with pytest.raises(StoreError, match="reason .*at most 2000"):
        store.add_verdict(cands[0].id, "ana", "accept", rejected_fingers={"thumb": huge})
    with pytest.raises(StoreError, match="reviewer name .*101 characters.*at most 100"):
        store.add_verdict(cands[0].id, "r" * 101, "accept")
    with pytest.raises(StoreError, match="reason .*at most 2000"):
        store.add_verdicts([cands[0].id], "ana", ["reject"], reasons=[huge])
    with pytest.raises(StoreError, match="reviewer name .*at most 100"):
        store.add_verdicts([cands[0].id], "r" * 101, ["reject"])
    with pytest.raises(StoreError, match="reviewer name .*at most 100"):
        store.next_candidate(rnd.index, "r" * 101)
    assert rows_of(store) == before
    rc, err = run_cli(["review", "--auto", "--reviewer", "r" * 101, "--db", db_url], capsys)
    assert rc == 2 and len(err) == 1 and "--reviewer" in err[0] and "at most 100" in err[0], err
    assert rows_of(store) == before
    v = store.add_verdict(cands[0].id, "r" * 100, "reject", reason="y" * 2000)  # the limits themselves are fine
    assert len(v.reason) == 2000
    rc, err = run_cli(["review", "--auto", "--reviewer", "bot", "--db", db_url], capsys)
    assert rc == 0, err
    store.close()


# -- 7. a temporary checkpoint left by a kill --------------------------------------------------------------------------
def test_an_orphan_temporary_checkpoint_is_removed_by_the_next_write_of_that_checkpoint(world, tmp_path):
    store = t0_round(world, tmp_path / "m.db")
    folder = tmp_path / "models"
    out = checkpoint_path(store, folder, 1)
    tuned = out.with_name(f"{out.stem}-tuned.pt")
    orphans = [folder / f".{out.name}.k1ll3d.tmp.pt", folder / f".{tuned.name}.x9y8z7.tmp.pt"]
    for p in orphans:
        p.write_bytes(os.urandom(1 << 20))  # what a kill -9 inside torch.save leaves
    foreign = folder / ".other-store-d1.pt.abcdef.tmp.pt"  # another checkpoint's: not ours to remove
    foreign.write_bytes(b"x" * 100)
    rnd = finish_round(store, config=CFG, out_dir=folder)  # MediaPipe-free d0: the CPM is not blended
    assert rnd.status == "finished" and Path(store.get_model(rnd.model_out_id).path).is_file()
    assert not any(p.exists() for p in orphans) and foreign.exists()
    assert sorted(p.name for p in folder.iterdir() if ".tmp" in p.name) == [foreign.name]
    store.close()


def test_the_orphan_is_removed_while_a_write_of_another_checkpoint_runs_beside_it(world, tmp_path):
    """Only the orphans of the checkpoint about to be written go: a live writer of another checkpoint keeps its
    temporary file."""
    store = t0_round(world, tmp_path / "m.db")
    folder = tmp_path / "models"
    out = checkpoint_path(store, folder, 1)
    live = folder / f".{out.name[:-3]}x.pt.live01.tmp.pt"  # a longer name sharing the prefix
    live.write_bytes(b"y")
    orphan = folder / f".{out.name}.dead01.tmp.pt"
    orphan.write_bytes(b"z" * 1000)
    again = checkpoint_path(store, folder, 1)
    assert again == out and not orphan.exists() and live.exists()
    store.close()
