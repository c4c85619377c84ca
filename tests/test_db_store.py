"""The store API: schema, detections, triangulations, candidate leases, verdict lineage, labels, reliability."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import create_engine, text

from core.triangulate import Triangulation
from db.models import SCHEMA_VERSION, RoundStatus
from db.panoptic import import_panoptic
from db.store import LeaseError, SchemaVersionError, Store, StoredTriangulations, StoreError, resolve_url
from tests.postgres import table_rows
from tests.test_db_import import make_panoptic

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def loaded(tmp_path, db_url):
    """A store with a 3-view, 4-frame capture, a model and a round (on each backend)."""
    store = Store(db_url)
    rep = import_panoptic(store, make_panoptic(tmp_path / "cap"))
    model = store.add_model("d0", path="ckpt/d0.pt", architecture="cpm", training_set={"t0": "render"})
    rnd = store.add_round(0, model_in_id=model.id, params={"N": 3})
    return store, rep.capture_id, model.id, rnd.index


def test_sqlite_file_wal_foreign_keys(tmp_path):
    db = tmp_path / "m.db"
    store = Store(db)
    assert db.is_file() and store.journal_mode() == "wal"
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000
    with pytest.raises(Exception, match="FOREIGN KEY"):
        store.add_frames(999, [1])
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # persistent in the file
    con.close()


def test_resolve_url(monkeypatch, tmp_path):
    monkeypatch.delenv("MVBOOT_DB", raising=False)
    monkeypatch.chdir(tmp_path)
    assert resolve_url() == f"sqlite:///{tmp_path / 'mvboot.db'}"
    monkeypatch.setenv("MVBOOT_DB", "postgresql://u@h/db")
    assert resolve_url() == "postgresql://u@h/db"
    assert resolve_url("x.db") == f"sqlite:///{tmp_path / 'x.db'}"


def test_schema_version_mismatch(tmp_path):
    db = tmp_path / "m.db"
    Store(db).close()
    con = sqlite3.connect(db)
    con.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(SchemaVersionError, match=f"schema version 999 .* version {SCHEMA_VERSION}"):
        Store(db)
    other = tmp_path / "other.db"
    con = sqlite3.connect(other)
    con.execute("CREATE TABLE foo (x)")
    con.close()
    with pytest.raises(StoreError, match="not an mvboot database"):
        Store(other)


def test_models_and_rounds(loaded):
    store, _, mid, rid = loaded
    assert store.add_model("d0").id == mid  # exist_ok
    with pytest.raises(StoreError):
        store.add_model("d0", exist_ok=False)
    child = store.add_model("d1", parent_id=mid, architecture="cpm")
    store.update_model(child.id, metrics={"pck@0.2": 0.5})
    store.update_model(child.id, metrics={"pck@0.1": 0.3})
    assert store.get_model("d1").metrics == {"pck@0.2": 0.5, "pck@0.1": 0.3}
    assert store.get_model(child.id).parent_id == mid
    assert [m.name for m in store.models()] == ["d0", "d1"]
    assert store.add_round(0).index == rid
    store.update_round(rid, status="review", model_out_id=child.id, counts={"candidates": 3},
                       metrics={"x": np.float32(1.5)})
    r = store.get_round(0)
    assert (r.status, r.model_out_id, r.counts, r.metrics) == ("review", child.id, {"candidates": 3}, {"x": 1.5})
    store.add_round(1)
    assert store.get_round().index == 1 and [x.index for x in store.rounds()] == [0, 1]


def test_detections_roundtrip(loaded):
    store, cid, mid, _ = loaded
    grid = store.image_grid(cid)
    ids = grid.image_ids.ravel()[:-2]  # the last two views of the last frame: no detection
    n = len(ids)
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 64, (n, 21, 2)).astype(np.float32)
    cf = rng.uniform(0, 1, (n, 21)).astype(np.float32)
    bx = rng.uniform(0, 64, (n, 4)).astype(np.float32)
    assert store.bulk_add_detections(mid, ids, kp, cf, bx) == n
    det = store.get_detections(cid, mid)
    assert det.keypoints.shape == (4, 3, 21, 2) and det.confidence.shape == (4, 3, 21)
    np.testing.assert_array_equal(det.keypoints.reshape(-1, 21, 2)[:n], kp)
    np.testing.assert_array_equal(det.boxes.reshape(-1, 4)[:n], bx)
    assert np.isnan(det.keypoints[3, 1:]).all() and (det.confidence[3, 1:] == 0).all()
    assert det.found.sum() == n and not det.found[3, 2]
    # rerun: overwrite, no duplicates
    store.bulk_add_detections(mid, ids[:2], kp[:2] + 1, cf[:2])
    det2 = store.get_detections(cid, mid)
    np.testing.assert_array_equal(det2.keypoints[0, :2], kp[:2] + 1)
    assert store.status()["models"][0]["detections"] == n
    assert store.detected_image_ids(mid, cid) == {int(i) for i in ids}
    # left hand is separate; subset of frames in the given order
    assert not store.get_detections(cid, mid, hand=1).found.any()
    sub = store.get_detections(cid, mid, frame_ids=[int(grid.frame_ids[2]), int(grid.frame_ids[0])])
    np.testing.assert_array_equal(sub.keypoints[1], det2.keypoints[0])
    with pytest.raises(StoreError, match="shape"):
        store.bulk_add_detections(mid, ids[:2], kp[:3], cf[:2])


def test_bulk_detection_speed(tmp_path, db_url):
    """~10k detections (31 views x 330 frames) in one call: insert and read back (F, V) arrays quickly."""
    store = Store(db_url)
    cap = store.add_capture("big", tmp_path)
    from tests.test_db_import import make_rig
    rig = make_rig(31)
    cam_ids = store.set_cameras(cap.id, rig)
    frames = store.add_frames(cap.id, range(330))
    paths = [f"hdImgs/{c.name}/{c.name}_{f:08d}.jpg" for f in range(330) for c in rig]
    img = store.add_images(cap.id, paths, frame_ids=[frames[f] for f in range(330) for _ in rig],
                           camera_ids=[c for _ in range(330) for c in cam_ids], statuses=["ok"] * len(paths))
    m = store.add_model("d0")
    n = len(img)
    rng = np.random.default_rng(0)
    kp, cf, bx = rng.random((n, 21, 2)), rng.random((n, 21)), rng.random((n, 4))
    t0 = time.perf_counter()
    store.bulk_add_detections(m.id, img, kp, cf, bx)
    t_insert = time.perf_counter() - t0
    t0 = time.perf_counter()
    det = store.get_detections(cap.id, m.id)
    t_read = time.perf_counter() - t0
    print(f"\n{n} detections: bulk insert {t_insert * 1e3:.0f} ms, get_detections {t_read * 1e3:.0f} ms")
    np.testing.assert_allclose(det.keypoints.reshape(n, 21, 2), kp.astype(np.float32))
    assert t_insert < 5.0 and t_read < 5.0


def _hands3d(n: int, V: int, seed: int = 0) -> Triangulation:
    """A core Triangulation of n rows as `triangulate` returns one: failed joints NaN, errors float32-exact (the
    store keeps them as float32), residuals NaN where a view has no detection."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 21, 3))
    pts[0, 5] = np.nan
    inl = rng.random((n, V, 21)) > 0.3
    inl[0, :, 5] = False
    err = rng.random((n, 21)).astype(np.float32).astype(np.float64)
    err[0, 5] = np.nan
    res = rng.random((n, V, 21)).astype(np.float32).astype(np.float64)
    res[0, 1, 7] = np.nan
    return Triangulation(pts, inl, err, inl.sum(axis=1), res)


def _triangulate(store, cid, rid, n_frames=4, V=3):
    fids, _ = store.frames(cid)
    tri = _hands3d(n_frames, V)
    filters = [{"inliers": {"ok": True, "value": np.float64(5.5), "reason": ""},
                "bones": {"ok": i != 2, "value": 1.0, "reason": "" if i != 2 else "index bone too long"}}
               for i in range(n_frames)]
    ids = store.add_triangulations(rid, fids[:n_frames], tri, scores=np.arange(n_frames, dtype=float),
                                   passed=[i != 2 for i in range(n_frames)], filters=filters)
    return fids, ids, tri.points3d, tri.inliers


def _assert_same_tri(got: Triangulation, want: Triangulation) -> None:
    for name in ("points3d", "inliers", "reproj_error", "n_inliers", "residuals"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert got.reproj_error.dtype == want.reproj_error.dtype and got.residuals.dtype == want.residuals.dtype


def test_triangulations_round_trip_one_record(loaded):
    """What add_triangulations takes (a core Triangulation and the row keys) comes back from get_triangulations
    as the same record, bit for bit, on each backend; `rows` selects the same record for a subset."""
    store, cid, _, rid = loaded
    fids, numbers = store.frames(cid)
    frame_ids = fids[[0, 0, 1, 3]]
    hands, persons = [0, 1, 1, 0], [0, 0, 2, 1]
    tri = _hands3d(4, 3, seed=1)
    scores, passed = [3.5, 2.25, 1.0, 0.5], [True, False, True, False]
    filters = [{"reproj": {"ok": bool(ok), "value": 1.5 * i, "reason": "" if ok else "too far"}}
               for i, ok in enumerate(passed)]
    ids = store.add_triangulations(rid, frame_ids, tri, scores, passed, filters, hands=hands, persons=persons)
    rec = store.get_triangulations(rid)
    assert isinstance(rec, StoredTriangulations) and len(rec) == 4
    np.testing.assert_array_equal(rec.ids, ids)
    np.testing.assert_array_equal(rec.frame_ids, frame_ids)
    np.testing.assert_array_equal(rec.frame_numbers, np.asarray(numbers)[[0, 0, 1, 3]])
    np.testing.assert_array_equal(rec.capture_ids, [cid] * 4)
    np.testing.assert_array_equal(rec.hands, hands)
    np.testing.assert_array_equal(rec.persons, persons)
    _assert_same_tri(rec.tri, tri)
    assert rec.tri.fit_views is None
    np.testing.assert_array_equal(rec.scores, scores)
    np.testing.assert_array_equal(rec.passed, passed)
    assert rec.filters == filters
    # a subset, by mask or by indices in any order, is the same record for those rows
    sub = rec.rows(rec.passed)
    np.testing.assert_array_equal(sub.ids, [ids[0], ids[2]])
    _assert_same_tri(sub.tri, tri.frames(np.array([0, 2])))
    assert sub.filters == [filters[0], filters[2]]
    back = rec.rows([3, 1])
    np.testing.assert_array_equal(back.hands, [0, 1])
    np.testing.assert_array_equal(back.tri.points3d, tri.points3d[[3, 1]])
    _assert_same_tri(store.get_triangulations(rid, ids=[ids[3], ids[1]]).tri, tri.frames(np.array([1, 3])))
    assert len(store.get_triangulations(rid, ids=[])) == 0
    with pytest.raises(StoreError, match=r"points3d has shape \(3, 21, 3\)"):
        store.add_triangulations(rid, frame_ids, tri.frames(np.arange(3)), scores, passed)


def test_triangulations(loaded):
    store, cid, _, rid = loaded
    fids, ids, pts, inl = _triangulate(store, cid, rid)
    tri = store.get_triangulations(rid, capture_id=cid)
    np.testing.assert_array_equal(tri.ids, ids)
    np.testing.assert_array_equal(tri.tri.points3d, pts)
    np.testing.assert_array_equal(tri.tri.inliers, inl)
    assert tri.filters[2]["bones"]["reason"] == "index bone too long" and tri.filters[0]["inliers"]["value"] == 5.5
    assert list(tri.passed) == [True, True, False, True]
    assert len(store.get_triangulations(rid, passed_only=True)) == 3
    # rerun is idempotent (same ids), and refused once a verdict exists
    _, ids2, _, _ = _triangulate(store, cid, rid)
    assert ids2 == ids
    cands = store.set_candidates(rid, fids[:2], triangulation_ids=ids[:2])
    store.add_verdict(cands[0], "ann", "accept")
    with pytest.raises(StoreError, match="already have verdicts"):
        _triangulate(store, cid, rid)
    other = _hands3d(1, 3, seed=5)
    assert store.add_triangulations(rid, fids[:1], other, [0.0], [True], replace=False) == [ids[0]]
    np.testing.assert_array_equal(store.get_triangulations(rid, ids=ids[:1]).tri.points3d, pts[:1])  # kept


def test_candidates_leases_two_reviewers(loaded):
    store, cid, _, rid = loaded
    fids, tids, _, _ = _triangulate(store, cid, rid)
    cids = store.set_candidates(rid, fids[[3, 1, 0]], ranks=[0, 1, 2], triangulation_ids=tids[3:4] + tids[1:2]
                                + tids[0:1])
    a = store.next_candidate(rid, "ann")
    b = store.next_candidate(rid, "bob")
    assert a.id == cids[0] and b.id == cids[1] and a.frame_id == int(fids[3]) and a.triangulation_id == tids[3]
    assert store.next_candidate(rid, "ann").id == a.id  # a reload resumes the claim
    with pytest.raises(LeaseError, match="leased to 'ann'"):
        store.add_verdict(a.id, "bob", "accept")
    store.add_verdict(a.id, "ann", "accept", seconds=4.2)
    c = store.next_candidate(rid, "ann")
    assert c.id == cids[2]
    assert store.next_candidate(rid, "carl") is None  # everything is reviewed or leased
    assert store.release_candidate(b.id, "bob")
    assert store.next_candidate(rid, "carl").id == b.id
    # an expired lease can be taken over
    store.add_verdict(c.id, "ann", "reject", reason="blurry")
    store.add_verdict(b.id, "carl", "skip")
    assert store.next_candidate(rid, "ann").id == b.id  # nothing unreviewed is left: the skipped frame comes back
    assert store.release_candidate(b.id, "ann")
    # re-ranking keeps ids and verdicts; unreviewed candidates not listed are withdrawn
    cids2 = store.set_candidates(rid, fids[[0, 3, 2]])
    assert cids2[:2] == [cids[2], cids[0]]
    assert sorted(x.id for x in store.candidates(rid)) == sorted(cids2 + [b.id])  # b was reviewed: kept
    assert len(store.candidates(rid, active_only=False)) == 4
    store.set_candidates(rid, fids[[0]])  # frame 2's candidate, still unreviewed, is withdrawn (kept)
    assert int(fids[2]) not in [x.frame_id for x in store.candidates(rid)]
    assert int(fids[2]) in [x.frame_id for x in store.candidates(rid, active_only=False)]
    assert store.status()["rounds"][0]["by_decision"] == {"accept": 1, "reject": 1, "skip": 1}


def test_expired_lease_taken_over(loaded):
    store, cid, _, rid = loaded
    fids, _ = store.frames(cid)
    store.set_candidates(rid, fids[:1])
    a = store.next_candidate(rid, "ann", lease_seconds=-1)  # already expired
    assert store.next_candidate(rid, "bob").id == a.id
    assert store.next_candidate(rid, "ann") is None


def test_skipped_frames_come_back_at_the_end_of_the_queue(loaded):
    store, cid, _, rid = loaded
    fids, _ = store.frames(cid)
    cids = store.set_candidates(rid, fids[:3])
    first = store.next_candidate(rid, "ann")
    store.add_verdict(first.id, "ann", "skip")
    order = []
    for _ in range(2):
        c = store.next_candidate(rid, "ann")
        order.append(c.id)
        store.add_verdict(c.id, "ann", "accept")
    assert order == cids[1:]  # the unreviewed ones first
    back = store.next_candidate(rid, "ann")
    assert back.id == first.id  # then the skipped one
    store.add_verdict(back.id, "ann", "reject")
    assert store.next_candidate(rid, "ann") is None


def test_threads_never_share_a_candidate(tmp_path, db_url):
    store = Store(db_url)
    cap = store.add_capture("c", tmp_path)
    fr = store.add_frames(cap.id, range(40))
    rnd = store.add_round(0)
    store.set_candidates(rnd.index, list(fr.values()))
    claims: dict[str, list[int]] = {}
    errors = []

    def reviewer(name: str) -> None:
        try:
            got = claims.setdefault(name, [])
            while (c := store.next_candidate(rnd.index, name)) is not None:
                got.append(c.id)
                store.add_verdict(c.id, name, "accept")
        except Exception as exc:  # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=reviewer, args=(f"r{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    all_ids = [i for ids in claims.values() for i in ids]
    assert len(all_ids) == 40 and len(set(all_ids)) == 40
    assert len(store.standing_verdicts(rnd.index)) == 40


def test_verdict_undo_lineage(loaded):
    store, cid, _, rid = loaded
    fids, _ = store.frames(cid)
    cids = store.set_candidates(rid, fids[:3])
    c0 = store.next_candidate(rid, "ann")
    v1 = store.add_verdict(c0.id, "ann", "accept", rejected_fingers={"thumb": "tip off"}, seconds=3.0)
    c1 = store.next_candidate(rid, "ann")
    v2 = store.add_verdict(c1.id, "ann", "reject", reason="wrong hand")
    assert [e.candidate_id for e in store.standing_verdicts(rid)] == [cids[0], cids[1]]
    u = store.undo_last_verdict("ann")
    assert u.decision == "undo" and u.supersedes_id == v2.id
    assert store.next_candidate(rid, "ann").id == c1.id  # back to the undone frame
    eff = store.standing_verdicts(rid)
    assert [e.verdict_id for e in eff] == [v1.id] and eff[0].rejected_fingers == {"thumb": "tip off"}
    v3 = store.add_verdict(c1.id, "ann", "accept")
    assert v3.supersedes_id == u.id
    assert [v.id for v in store.verdict_history(c1.id)] == [v2.id, u.id, v3.id]
    # undo walks back: v3, then v1
    assert store.undo_last_verdict("ann").supersedes_id == v3.id
    assert store.undo_last_verdict("ann").supersedes_id == v1.id
    assert store.undo_last_verdict("ann") is None
    assert store.standing_verdicts(rid) == []
    assert table_rows(store.url)["verdict"] == 6  # nothing deleted
    with pytest.raises(StoreError, match="unknown finger"):
        store.add_verdict(cids[2], "ann", "accept", rejected_fingers=["pinkie"])
    with pytest.raises(StoreError, match="unknown decision"):
        store.add_verdict(cids[2], "ann", "maybe")
    # an auto review in one go
    vids = store.add_verdicts(cids, "auto", ["accept", "reject", "accept"], reasons=[None, "bones", None])
    assert [e.decision for e in store.standing_verdicts(rid)] == ["accept", "reject", "accept"]
    assert store.verdict_history(cids[0])[-1].id == vids[0]
    assert [e.candidate_id for e in store.standing_verdicts(rid, decisions=["accept"])] == [cids[0], cids[2]]


def test_labels_supersede_and_training_set(loaded):
    store, cid, _, rid = loaded
    grid = store.image_grid(cid)
    fids, tids, _, _ = _triangulate(store, cid, rid)
    cids = store.set_candidates(rid, fids[:1], triangulation_ids=tids[:1])
    v = store.add_verdict(cids[0], "ann", "accept")
    imgs = grid.image_ids[0]  # the 3 views of frame 0
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 64, (3, 21, 2))
    w = np.ones((3, 21))
    w[1, 5:9] = 0
    ids = store.add_labels(imgs, kp, w, source="bootstrap", round_index=0, triangulation_ids=[tids[0]] * 3,
                           verdict_ids=[v.id] * 3, created_by="round finish")
    assert store.add_labels(imgs, kp, w, source="bootstrap", round_index=0, triangulation_ids=[tids[0]] * 3,
                            verdict_ids=[v.id] * 3) == ids  # rerun: nothing new
    manual = store.add_labels(grid.image_ids[1, :1], kp[:1], np.ones((1, 21)), source="manual", created_by="ann")
    t = store.training_labels(rounds=[0])
    assert len(t.label_ids) == 4 and sorted(t.sources) == ["bootstrap"] * 3 + ["manual"]
    assert not t.visible[1, 5:9].any() and t.weight[1, 5] == 0
    assert len(store.training_labels().label_ids) == 1  # T0 only
    assert len(store.training_labels(rounds=[0], manual=False).label_ids) == 3
    # a corrected label supersedes the old one, which is kept
    kp2 = kp[:1] + 1
    new = store.add_labels(imgs[:1], kp2, w[:1], source="bootstrap", round_index=0, created_by="ann")
    hist = store.labels_for_image(int(imgs[0]), include_superseded=True)
    assert [lb.id for lb in hist] == [ids[0], new[0]]
    assert hist[0].superseded and hist[1].supersedes_id == ids[0] and not hist[1].superseded
    t = store.training_labels(rounds=[0])
    assert new[0] in t.label_ids and ids[0] not in t.label_ids
    np.testing.assert_allclose(t.keypoints[list(t.label_ids).index(new[0])], kp2[0], rtol=1e-6)
    assert store.supersede_labels(manual, "wrong person") == 1
    assert len(store.training_labels().label_ids) == 0
    # labels on a corrupt image are not used for training
    store.mark_image(int(imgs[2]), "corrupt", "bad")
    assert len(store.training_labels(rounds=[0]).label_ids) == 2
    st = store.status()
    assert {(x["source"], x["round_index"], x["superseded"]): x["count"] for x in st["labels"]} == {
        ("bootstrap", 0, False): 3, ("bootstrap", 0, True): 1, ("manual", None, True): 1}
    with pytest.raises(StoreError, match="round_index"):
        store.add_labels(imgs[:1], kp[:1], w[:1], source="bootstrap")


_KILL_SCRIPT = """
import os, signal, sys
sys.path.insert(0, {root!r})
import db.panoptic as P
from db.store import Store
orig = P._write_hands3d
def killer(store, rows):
    orig(store, rows)  # written into the import's transaction (each call executes its SQL)
    os.kill(os.getpid(), signal.SIGKILL)  # mid-transaction: images, frames and hands already written
P._write_hands3d = killer
P.import_panoptic(Store({db!r}), {cap!r})
"""


def test_kill_mid_import_leaves_store_consistent(tmp_path, db_url):
    cap = make_panoptic(tmp_path / "cap")
    db = db_url
    store = Store(db)
    store.add_model("d0")
    proc = subprocess.run([sys.executable, "-c", _KILL_SCRIPT.format(root=str(ROOT), db=str(db), cap=str(cap))],
                          capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    if store.path is not None:  # SQLite: the file itself is sound
        con = sqlite3.connect(store.path)
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        con.close()
    counts = table_rows(db)
    assert counts["capture"] == counts["image"] == counts["frame"] == counts["hand3d"] == 0 and counts["model"] == 1
    rep = import_panoptic(Store(db), cap)  # a rerun completes
    assert rep.images == 12


def test_verdict_committed_before_return(loaded):
    """Another connection (another process, say) sees a verdict as soon as add_verdict returns."""
    store, cid, _, rid = loaded
    fids, _ = store.frames(cid)
    c = store.set_candidates(rid, fids[:1])[0]
    v = store.add_verdict(c, "ann", "accept")
    other = create_engine(store.url)
    with other.connect() as con:
        assert con.execute(text("SELECT decision FROM verdict WHERE id = :v"), {"v": v.id}).one() == ("accept",)
    other.dispose()


def test_status_counts(loaded, db_url):
    store, cid, mid, rid = loaded
    st = store.status()
    assert st["captures"][0]["frames"] == 4 and st["captures"][0]["images_by_status"] == {"ok": 12}
    assert st["models"][0]["name"] == "d0" and st["rounds"][0]["index"] == 0
    assert st["db"] == resolve_url(db_url)


def test_undo_returns_reviewer_to_previous_frame(loaded):
    store, cid, _, rid = loaded
    fids, _ = store.frames(cid)
    cids = store.set_candidates(rid, fids[:3])
    store.add_verdict(store.next_candidate(rid, "ann").id, "ann", "accept")
    on = store.next_candidate(rid, "ann")
    assert on.id == cids[1]
    store.undo_last_verdict("ann", round_index=rid)
    assert store.next_candidate(rid, "ann").id == cids[0]  # the undone frame, claimed again
    assert store.next_candidate(rid, "bob").id == cids[1]  # ann's claim on the next one was released
    assert store.get_candidate(cids[0]).lease_reviewer == "ann"


def test_calls_inside_a_transaction_join_it_and_it_is_all_or_nothing(loaded):
    """store.transaction(): calls inside join it (a read sees its rows, a nested block joins), another store on the
    same database sees nothing until it commits, and a raise in the block leaves nothing."""
    store, cid, mid, rid = loaded
    other = Store(store.url)
    with store.transaction():
        model = store.add_model("d1")
        assert store.get_model("d1").id == model.id  # joined: the uncommitted row is visible here
        with store.transaction():
            store.update_model(model.id, metrics={"pck": 0.5})
        assert other.get_model("d1") is None  # not committed yet
    assert other.get_model("d1").metrics == {"pck": 0.5}
    with pytest.raises(RuntimeError, match="midway"), store.transaction():
        store.add_model("d2")
        store.add_round(1, model_in_id=mid)
        raise RuntimeError("midway")
    assert other.get_model("d2") is None and other.get_round(1) is None
    other.close()


def test_a_failed_call_inside_a_transaction_leaves_the_rest_of_it(loaded):
    """A write that fails inside a transaction is undone on its own (a savepoint), so a caller that handles the
    error keeps what the block wrote before it."""
    store, cid, mid, rid = loaded
    fids, _ = store.frames(cid)
    cands = store.set_candidates(rid, fids[:2])
    with store.transaction():
        store.add_model("kept")
        with pytest.raises(StoreError, match="no candidate with id 999999"):
            store.add_verdicts([cands[0], 999999], "ann", ["accept", "accept"])  # the first is written, then fails
    assert store.get_model("kept") is not None
    assert store.verdict_history(cands[0]) == [] and store.get_candidate(cands[0]).decision is None


def test_other_threads_do_not_join_a_transaction(loaded):
    store, cid, mid, rid = loaded
    seen = []
    with store.transaction():
        store.add_model("mine")
        t = threading.Thread(target=lambda: seen.append(store.get_model("mine")))
        t.start()
        t.join()
    assert seen == [None] and store.get_model("mine") is not None


_CLAIM_SCRIPT = """
import sys
sys.path.insert(0, {root!r})
from db.store import Store
s = Store({db!r})
got = []
while (c := s.next_candidate({rid}, sys.argv[1])) is not None:
    got.append(c.id)
    s.add_verdict(c.id, sys.argv[1], "accept")
print(" ".join(map(str, got)))
"""


def test_processes_never_share_a_candidate(tmp_path, db_url):
    db = db_url
    store = Store(db)
    cap = store.add_capture("c", tmp_path)
    fr = store.add_frames(cap.id, range(60))
    rnd = store.add_round(0)
    store.set_candidates(rnd.index, list(fr.values()))
    code = _CLAIM_SCRIPT.format(root=str(ROOT), db=str(db), rid=rnd.index)
    procs = [subprocess.Popen([sys.executable, "-c", code, f"p{i}"], stdout=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=60)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    ids = [int(x) for out in outs for x in out.split()]
    assert len(ids) == 60 and len(set(ids)) == 60
    assert len(store.standing_verdicts(rnd.index)) == 60


def test_not_a_database_file(tmp_path):
    bad = tmp_path / "text.db"
    bad.write_text("hello, this is not SQLite" * 100)
    with pytest.raises(StoreError, match="cannot open the database"):
        Store(bad)
    with pytest.raises(StoreError, match="cannot open"):
        Store(tmp_path / "no" / "such" / "dir" / "m.db")


def test_a_round_status_outside_the_vocabulary_is_refused(loaded):
    store, _, _, rid = loaded
    with pytest.raises(StoreError, match="round status 'reviewing'"):
        store.update_round(rid, status="reviewing")
    assert store.get_round(0).status == "started"
    store.update_round(rid, status=RoundStatus.REVIEW)
    assert store.get_round(0).status == "review"


def test_the_store_takes_a_hand_by_name_or_slot(tmp_path):
    import numpy as np

    from db.store import Store, StoreError

    with Store(tmp_path / "h.db") as store:
        cap = store.add_capture("c", tmp_path / "c", kind="images")
        (tmp_path / "c").mkdir()
        ids = store.add_images(cap.id, ["a.png", "b.png"], widths=[8, 8], heights=[8, 8], statuses=["ok", "ok"])
        kp, w = np.zeros((2, 21, 2)), np.ones((2, 21))
        by_name = store.add_labels(ids, kp, w, source="manual", hands=["left", "right"])
        assert [store.labels_for_image(i)[0].hand for i in ids] == [1, 0]
        assert store.add_labels(ids, kp, w, source="manual", hands=[1, 0]) == by_name  # the same labels, reused
        with pytest.raises(StoreError, match="hand 'middle'"):
            store.add_labels(ids, kp, w, source="manual", hands="middle")
        with pytest.raises(StoreError, match="hand 2"):
            store.add_labels(ids, kp, w, source="manual", hands=2)
