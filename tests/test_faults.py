"""Faults and bad input at the command line and the store: every bad value is refused before anything is stored, no
typo creates a store, and no store is left stuck.

Each case tries the fault through the CLI (`app.cli.main` in process), then checks the one clear line on stderr
(naming the flag or file), the exit code, that the store is unchanged (row counts per table, `PRAGMA
integrity_check`), and that a rerun with good values succeeds."""

from __future__ import annotations

import json
import math
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from app.cli import main
from app.loop import start as loop_start
from app.loop.detectors import resolve_model
from app.loop.finish import build_labels
from app.loop.start import start_round
from core.detector.checkpoint import save_checkpoint
from core.detector.config import make_config
from core.detector.model import CPM
from core.params import PARAM_BOUNDS, BootstrapParams, param_flag
from core.synth.capture import write_capture
from db.panoptic import import_panoptic
from db.store import Store, StoreError
from tests.test_db_import import table_counts

GOOD = ["--window", "2", "--n-best", "5", "--no-progress"]  # a round start that queues frames on the base store


def integrity(db: Path) -> str:
    con = sqlite3.connect(db)
    try:
        return con.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        con.close()


def run_cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    """(exit code, stderr lines) of `mvboot ARGV` run in process; argparse refusals exit through SystemExit."""
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    return rc, capsys.readouterr().err.strip().splitlines()


def gt_detections(store: Store, cid: int, model_id: int, seed: int = 0) -> None:
    """Detections = ground truth + 0.8 px noise, stored for the model, so a round needs no detector run."""
    rng = np.random.default_rng(seed)
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    pts = gt["points"][:, :, 0].astype(np.float64)
    kp = np.where(np.isfinite(pts), pts + rng.normal(0, 0.8, pts.shape), 0.0)
    conf = np.where(gt["in_image"][:, :, 0], 0.9, 0.05)
    store.bulk_add_detections(model_id, grid.image_ids.ravel(), kp.reshape(-1, 21, 2), conf.reshape(-1, 21))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A store with a 10-view synthetic capture and d0 (a small untrained CPM checkpoint) whose detections are
    stored (ground truth + noise): the starting point every case copies."""
    root = tmp_path_factory.mktemp("faults")
    cap = write_capture(root / "cap", rig="dome10", frames=10, seed=3, width=160, height=120)
    d0 = root / "d0.pt"
    cfg = make_config("cpu", input_size=64)
    torch.manual_seed(0)
    save_checkpoint(d0, {"config": cfg.to_dict(), "state_dict": CPM(cfg).state_dict(), "metrics": []})
    base = root / "base.db"
    with Store(base) as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        gt_detections(store, cid, model.id)
    return {"root": root, "cap": cap, "d0": d0, "base": base}


@pytest.fixture
def db(world, tmp_path) -> Path:
    """A private copy of the base store."""
    path = tmp_path / "m.db"
    shutil.copy(world["base"], path)
    return path


def round_row(db: Path, index: int = 0):
    with Store(db, create=False) as store:
        return store.get_round(index)


# -- round parameters ------------------------------------------------------------------------------------------------
BAD_PARAMS = [
    ("--sigma", "nan"), ("--sigma", "-1"), ("--sigma", "inf"), ("--n-best", "0"), ("--n-best", "-5"),
    ("--n-best", "1e12"), ("--n-best", "1000000000000"), ("--window", "0"), ("--window", "-3"),
    ("--conf-threshold", "2"), ("--conf-threshold", "-0.1"), ("--hand-size-m", "0"), ("--hand-size-m", "-1"),
    ("--hand-size-m", "1e9"), ("--min-avg-inliers", "nan"), ("--max-avg-reproj-px", "0"), ("--min-keypoints", "22"),
    ("--min-inliers", "1"), ("--min-label-inliers", "-1"), ("--crop-scale", "0"), ("--fps", "-30"),
    ("--max-occluded-fraction", "1.5"), ("--velocity-factor", "0"), ("--round", "-1"), ("--capture", "0"),
]


@pytest.mark.parametrize("flag,value", BAD_PARAMS)
def test_round_start_refuses_a_bad_parameter_before_anything_is_written(db, capsys, flag, value):
    before = table_counts(db)
    rc, err = run_cli(["round", "start", "--db", str(db), flag, value, "--no-progress"], capsys)
    assert rc == 2 and len(err) == 1, err
    assert f"argument {flag}" in err[0] and repr(value) in err[0] and "must be" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"
    rc, err = run_cli(["round", "start", "--db", str(db), *GOOD], capsys)  # the rerun with good values
    assert rc == 0 and round_row(db).status == "review"


def test_min_inliers_beyond_the_captures_views_is_refused_at_round_start(db, capsys):
    before = table_counts(db)
    rc, err = run_cli(["round", "start", "--db", str(db), "--min-inliers", "1000", *GOOD], capsys)
    assert rc == 1 and len(err) == 1
    assert "--min-inliers 1000" in err[0] and "has 10 views" in err[0] and "at most 10" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok" and round_row(db) is None
    rc, _ = run_cli(["round", "start", "--db", str(db), "--min-inliers", "10", *GOOD], capsys)
    assert rc == 0 and round_row(db).params["min_inliers"] == 10


@pytest.mark.parametrize("argv", [
    ["review", "--simulated", "-1"], ["review", "--simulated", "nan"], ["review", "--round", "-2", "--auto"],
    ["bootstrap", "--auto", "--rounds", "0"], ["bootstrap", "--auto", "--epochs", "0"],
    ["bootstrap", "--simulated", "0"], ["bootstrap", "--auto", "--sigma", "-1"],
    ["round", "finish", "--epochs", "0"], ["round", "finish", "--epochs", "-1"], ["round", "finish", "--epochs", "1.5"],
    ["round", "finish", "--eval-capture", "-1"], ["round", "report", "--round", "x"],
])
def test_numeric_flags_of_the_round_commands_are_checked(db, capsys, argv):
    before = table_counts(db)
    rc, err = run_cli([*argv, "--db", str(db)], capsys)
    assert rc == 2 and len(err) == 1 and "argument --" in err[0] and "must be" in err[0], err
    assert table_counts(db) == before and integrity(db) == "ok"


@pytest.mark.parametrize("argv", [
    ["synth", "capture", "--frames", "0"], ["synth", "capture", "--views", "-2"], ["synth", "singles", "--count", "0"],
    ["synth", "singles", "--size", "1e9"], ["serve", "--port", "70000"], ["serve", "--lease", "0"],
    ["serve", "--epochs", "0"], ["demo", "--frames", "0"], ["demo", "--n-best", "0"], ["demo", "--sigma", "nan"],
    ["demo", "--window", "-3"], ["train", "--epochs", "0"], ["train", "--lr", "-1"], ["train", "--val-fraction", "1"],
    ["train", "--batch-size", "0"], ["eval", "--threads", "0"], ["detect", "--threads", "-1"],
    ["detect-video", "--track-conf", "2"], ["detect-video", "--start", "-5"],
    ["import", "videos", "--frame-step", "0"], ["import", "videos", "--quality", "101"],
])
def test_numeric_flags_of_the_other_commands_are_checked(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    rc, err = run_cli(argv, capsys)
    assert rc == 2 and len(err) == 1 and argv[-2] in err[0] and "must be" in err[0], err
    assert not any(tmp_path.iterdir())  # nothing written, no store, no folder


def test_every_round_parameter_has_a_checked_range():
    for name, bound in PARAM_BOUNDS.items():
        bad = [math.nan, math.inf]
        if bound.lo is not None:
            bad.append(bound.lo - 1)
        if bound.hi is not None:
            bad.append(bound.hi * 10 + 1)
        for value in bad:
            with pytest.raises(ValueError, match=f"^{param_flag(name)} .*must be"):
                BootstrapParams(**{name: value})
    with pytest.raises(ValueError, match="--min-keypoints 2.5: must be an integer"):
        BootstrapParams(min_keypoints=2.5)
    with pytest.raises(ValueError, match="--groups"):
        BootstrapParams(groups="hands")
    assert BootstrapParams(window=4.0).window == 4 and isinstance(BootstrapParams(window=4.0).window, int)


def test_a_round_stored_with_a_bad_value_is_not_stuck(db, capsys):
    """A store written before the checks (sigma -1, or NaN that JSON kept as null) reruns: a plain rerun says which
    value is wrong; the rerun that sets it, or the default for the null, succeeds."""
    with Store(db) as store:
        store.add_round(0, model_in_id=store.models()[0].id, params={"sigma": -1, "window": 2, "n_best": 5})
    before = table_counts(db)
    rc, err = run_cli(["round", "start", "--db", str(db), "--no-progress"], capsys)
    assert rc == 1 and len(err) == 1 and "--sigma -1: must be a finite number in (0, 1000] px" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok"
    rc, _ = run_cli(["round", "start", "--db", str(db), "--sigma", "4", "--no-progress"], capsys)
    assert rc == 0 and round_row(db).params["sigma"] == 4.0 and round_row(db).status == "review"
    with Store(db) as store:
        store.add_round(1, model_in_id=store.models()[0].id, params={"sigma": None, "window": 2})
    rc, err = run_cli(["round", "start", "--db", str(db), "--round", "1", "--no-progress"], capsys)
    assert rc == 0, err
    assert round_row(db, 1).params["sigma"] == BootstrapParams().sigma


# -- a round with verdicts keeps its parameters ----------------------------------------------------------------------
def test_round_start_after_verdicts_refuses_new_parameters_and_reruns_with_the_same(db, capsys):
    assert run_cli(["round", "start", "--db", str(db), *GOOD], capsys)[0] == 0
    # without verdicts a rerun may change the parameters (the queue is recomputed)
    assert run_cli(["round", "start", "--db", str(db), *GOOD, "--sigma", "5"], capsys)[0] == 0
    assert round_row(db).params["sigma"] == 5.0
    assert run_cli(["review", "--auto", "--db", str(db)], capsys)[0] == 0
    before, params = table_counts(db), round_row(db).params
    for change in (["--sigma", "6"], ["--window", "3"], ["--hands", "right,left"]):
        rc, err = run_cli(["round", "start", "--db", str(db), *GOOD, *change], capsys)
        assert rc == 1 and len(err) == 1 and "round 0 already has verdicts" in err[0] and change[0] in err[0]
        assert "start round 1" in err[0]
        assert table_counts(db) == before and integrity(db) == "ok" and round_row(db).params == params
    rc, err = run_cli(["round", "start", "--db", str(db), *GOOD, "--model", str(db.parent / "other.pt")], capsys)
    assert rc == 1 and "already has verdicts" in err[0] and "--model" in err[0] and table_counts(db) == before
    # the same parameters (given again or not at all): rerunnable, nothing changes
    assert run_cli(["round", "start", "--db", str(db), *GOOD, "--sigma", "5"], capsys)[0] == 0
    assert run_cli(["round", "start", "--db", str(db), "--no-progress"], capsys)[0] == 0
    assert round_row(db).params == params and round_row(db).status == "review"
    counts = table_counts(db)
    assert counts["triangulation"] == before["triangulation"] and counts["verdict"] == before["verdict"]


# -- models ----------------------------------------------------------------------------------------------------------
def test_a_checkpoint_that_does_not_load_is_not_registered(world, db, tmp_path, capsys):
    ckpt = torch.load(world["d0"], map_location="cpu", weights_only=True)
    ckpt["config"]["stage_channels"] = 64  # a valid config that does not match the weights
    bad = tmp_path / "wrong-config.pt"
    torch.save(ckpt, bad)
    before = table_counts(db)
    rc, err = run_cli(["round", "start", "--db", str(db), "--model", str(bad), *GOOD], capsys)
    assert rc == 1 and len(err) == 1 and str(bad) in err[0] and "does not load" in err[0]
    assert table_counts(db) == before and integrity(db) == "ok" and round_row(db) is None
    rc, _ = run_cli(["round", "start", "--db", str(db), "--model", str(world["d0"]), *GOOD], capsys)
    assert rc == 0 and round_row(db).status == "review"


def test_a_failed_detection_does_not_leave_the_round_detecting(db, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("detector crashed")

    monkeypatch.setattr(loop_start, "detect_capture", boom)
    with Store(db) as store:
        with pytest.raises(RuntimeError):
            start_round(store, params={"window": 2, "n_best": 5})
        rnd = store.get_round(0)
        assert rnd.status == "started" and "detector crashed" in rnd.metrics["start_error"]
    monkeypatch.undo()
    with Store(db) as store:
        assert start_round(store).status == "review"


# -- a typo creates no store -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv", [
    ["status"], ["review", "--auto"], ["round", "start", "--no-progress"], ["round", "finish"], ["round", "report"],
    ["bootstrap", "--auto"], ["serve"], ["export", "coco", "--out", "x"], ["export", "openpose", "--model", "1",
                                                                       "--out", "x"], ["mocap"],
])
def test_commands_other_than_init_and_import_do_not_create_a_store(tmp_path, capsys, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    typo = tmp_path / "typo.db"
    rc, err = run_cli([*argv, "--db", str(typo)], capsys)
    assert rc == 1 and len(err) == 1 and str(typo) in err[0] and "mvboot init" in err[0], err
    assert not any(tmp_path.iterdir())
    monkeypatch.setenv("MVBOOT_DB", str(typo))  # the default store ($MVBOOT_DB) is not created either
    rc, err = run_cli(argv, capsys)
    assert rc == 1 and "mvboot init" in err[0] and not any(tmp_path.iterdir())
    assert run_cli(["init", "--db", str(typo)], capsys)[0] == 0 and typo.is_file()  # the rerun after init
    assert run_cli(["status", "--db", str(typo)], capsys)[0] == 0


@pytest.mark.parametrize("name", ["a?b.db", "50%.db", "x%20y.db", "q?mode=ro.db"])
def test_a_path_with_question_mark_or_percent_stays_that_path(tmp_path, capsys, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    rc, _ = run_cli(["init", "--db", name], capsys)
    assert rc == 0 and sorted(p.name for p in tmp_path.iterdir()) == [name]
    assert integrity(tmp_path / name) == "ok"
    capsys.readouterr()
    assert main(["status", "--json", "--db", name]) == 0
    assert json.loads(capsys.readouterr().out)["db"] == "sqlite:///" + str(tmp_path / name)


@pytest.mark.parametrize("url", ["a://b.db", "sqlite+nope:///x.db", "://x.db"])
def test_a_bad_url_is_one_line(tmp_path, capsys, monkeypatch, url):
    monkeypatch.chdir(tmp_path)
    for cmd in (["init"], ["status"]):
        rc, err = run_cli([*cmd, "--db", url], capsys)
        assert rc == 1 and len(err) == 1 and repr(url) in err[0] and "URL" in err[0], err
    assert not any(tmp_path.rglob("*"))
    good = "sqlite:///" + str(tmp_path / "u.db")  # the rerun with a good URL
    assert run_cli(["init", "--db", good], capsys)[0] == 0 and (tmp_path / "u.db").is_file()


# -- a damaged store ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("damage,named", [("DROP TABLE verdict", "verdict"), ("DROP TABLE label", "label"),
                                          ("ALTER TABLE round DROP COLUMN metrics", "metrics")])
def test_a_dropped_table_or_column_is_named_by_init_and_every_command(db, tmp_path, capsys, damage, named):
    con = sqlite3.connect(db)
    con.execute(damage)
    con.commit()
    con.close()
    before = table_counts(db)
    for argv in (["init"], ["status"], ["round", "start", *GOOD], ["review", "--auto"]):
        rc, err = run_cli([*argv, "--db", str(db)], capsys)
        assert rc == 1 and len(err) == 1 and "damaged mvboot database" in err[0] and named in err[0], err
        assert table_counts(db) == before and integrity(db) == "ok"
    fresh = tmp_path / "new.db"  # what the message advises: another store
    assert run_cli(["init", "--db", str(fresh)], capsys)[0] == 0


# -- a locked store ----------------------------------------------------------------------------------------------------
HOLD = """
import sqlite3, sys, time
con = sqlite3.connect(sys.argv[1], isolation_level=None)
con.execute("BEGIN IMMEDIATE")
print("locked", flush=True)
time.sleep(float(sys.argv[2]))
con.execute("ROLLBACK")
"""


def hold_write_lock(db: Path, seconds: float) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(db), str(seconds)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_locked_store_waits_up_to_the_limit_then_says_who_has_it_open(db, capsys, monkeypatch):
    monkeypatch.setenv("MVBOOT_LOCK_TIMEOUT", "3")
    before = table_counts(db)
    holder = hold_write_lock(db, 30)
    try:
        t0 = time.monotonic()
        rc, err = run_cli(["round", "start", "--db", str(db), *GOOD], capsys)
        waited = time.monotonic() - t0
    finally:
        holder.kill()
        holder.wait()
    assert rc == 1 and len(err) == 1, err
    assert "write lock for the whole limit of 3 s" in err[0] and "MVBOOT_LOCK_TIMEOUT" in err[0]
    assert f"processes with it open: {holder.pid}" in err[0]
    assert 3 <= waited < 6
    assert table_counts(db) == before and integrity(db) == "ok"
    rc, _ = run_cli(["round", "start", "--db", str(db), *GOOD], capsys)  # the rerun once the lock is gone
    assert rc == 0 and round_row(db).status == "review"


def test_a_lock_shorter_than_the_limit_is_waited_out(db, capsys, monkeypatch):
    monkeypatch.setenv("MVBOOT_LOCK_TIMEOUT", "20")
    holder = hold_write_lock(db, 3)
    try:
        t0 = time.monotonic()
        rc, err = run_cli(["round", "start", "--db", str(db), *GOOD], capsys)
        waited = time.monotonic() - t0
    finally:
        holder.wait()
    assert rc == 0, err
    assert waited >= 2.5 and round_row(db).status == "review"


def test_a_bad_lock_limit_is_one_line(db, capsys, monkeypatch):
    monkeypatch.setenv("MVBOOT_LOCK_TIMEOUT", "soon")
    rc, err = run_cli(["status", "--db", str(db)], capsys)
    assert rc == 1 and len(err) == 1 and "MVBOOT_LOCK_TIMEOUT" in err[0]


# -- one meaning for a label's round ---------------------------------------------------------------------------------
def test_status_shows_the_labels_of_the_round_that_made_them(db, capsys):
    assert run_cli(["round", "start", "--db", str(db), *GOOD], capsys)[0] == 0
    assert run_cli(["review", "--auto", "--db", str(db)], capsys)[0] == 0
    with Store(db) as store:
        n = build_labels(store, 0)
        assert n > 0 and len(store.training_labels(rounds=[0], manual=False).label_ids) == n
        assert len(store.training_labels(rounds=[1], manual=False).label_ids) == 0
    capsys.readouterr()
    assert main(["status", "--json", "--db", str(db)]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["rounds"][0]["index"] == 0 and st["rounds"][0]["labels"] == n
    assert [(lb["source"], lb["round_index"], lb["count"]) for lb in st["labels"]] == [("bootstrap", 0, n)]
    capsys.readouterr()
    assert main(["status", "--db", str(db)]) == 0
    table = capsys.readouterr().out.split("\nlabels\n")[1].splitlines()
    assert table[2].split() == ["bootstrap", "0", "standing", str(n)]


def test_an_old_store_with_training_set_indices_is_read_as_the_producing_round(db, capsys):
    """Before schema version 2, build_labels stored round_index = round + 1 (the training set's index). Such a store
    is migrated once on open: each bootstrap label gets its triangulation's round."""
    assert run_cli(["round", "start", "--db", str(db), *GOOD], capsys)[0] == 0
    assert run_cli(["review", "--auto", "--db", str(db)], capsys)[0] == 0
    with Store(db) as store:
        n = build_labels(store, 0)
    con = sqlite3.connect(db)
    con.execute("UPDATE label SET round_index = round_index + 1 WHERE source = 'bootstrap'")  # the old meaning
    con.execute("UPDATE meta SET value = '1' WHERE key = 'schema_version'")
    for table in ("correction", "frame_label"):  # made by later revisions: a version-1 store has none
        con.execute(f"DROP TABLE {table}")
    con.commit()
    con.close()
    with Store(db, create=False) as store:
        assert len(store.training_labels(rounds=[0], manual=False).label_ids) == n
        assert store.status()["rounds"][0]["labels"] == n
        assert build_labels(store, 0) == n  # the rebuild reuses the same rows
    assert table_counts(db)["label"] == n and integrity(db) == "ok"


def test_store_api_refuses_a_missing_store_without_creating_it(tmp_path):
    with pytest.raises(StoreError, match="mvboot init"):
        Store.open(tmp_path / "none.db", create=False)
    assert not (tmp_path / "none.db").exists()


def test_finger_checks_are_round_parameters_stored_and_checked(db, capsys):
    """--finger-* flags reach the per-finger checks and are stored with the round; a rerun without them keeps them;
    a value out of range is one line naming the flag, before anything is stored."""
    rc, err = run_cli(["round", "start", "--db", str(db), *GOOD, "--finger-collapse-distance", "1.5",
                       "--finger-max-phalanx-ratio", "1.01"], capsys)
    assert rc == 0, err
    with Store(db) as store:
        rnd = store.get_round(0)
        fc = rnd.params["finger_checks"]
        assert fc["collapse_distance"] == 1.5 and fc["max_phalanx_ratio"] == 1.01 and fc["verifier"] is False
        flagged = sum(len((f or {}).get("fingers", {}).get("flagged") or {})
                      for f in store.get_triangulations(rnd.index).filters)
    # the same detections with the default thresholds flag fewer fingers: the stored thresholds were used
    rc, err = run_cli(["round", "start", "--db", str(db), *GOOD, "--finger-collapse-distance", "0.1",
                       "--finger-max-phalanx-ratio", "1.5"], capsys)
    assert rc == 0, err
    with Store(db) as store:
        rnd = store.get_round(0)
        default = sum(len((f or {}).get("fingers", {}).get("flagged") or {})
                      for f in store.get_triangulations(rnd.index).filters)
        assert flagged > default
    rc, err = run_cli(["round", "start", "--db", str(db), *GOOD], capsys)  # a rerun keeps the stored thresholds
    assert rc == 0, err
    with Store(db) as store:
        assert store.get_round(0).params["finger_checks"]["collapse_distance"] == 0.1
    before = table_counts(db)
    rc, err = run_cli(["round", "start", "--db", str(db), *GOOD, "--finger-collapse-distance", "-1"], capsys)
    assert rc == 2 and len(err) == 1 and "--finger-collapse-distance" in err[0] and "(0, 2]" in err[0], err
    assert table_counts(db) == before
