"""Schema migrations (db/migrations): a store of the previous schema upgrades in place and keeps every row; a newer
revision is refused in one line; an upgrade that fails midway leaves the old revision, reopenable; the revisions
build exactly today's tables. On SQLite and PostgreSQL (`db_url`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Connection, inspect, text

from db.engine import database_url, make_engine
from db.migrations import alembic_config, head_revision, schema_version_of, script_directory
from db.models import SCHEMA_VERSION, Base
from db.store import SchemaVersionError, Store
from tests.postgres import table_rows

# The tables as schema version 1 wrote them (an SQLite store of that release, dumped; {pk}, {blob} and {ts} are
# the only words that differ on PostgreSQL). Kept here, never derived from today's models.
V1_TABLES = """
CREATE TABLE meta (
    "key" VARCHAR(64) NOT NULL,
    value TEXT NOT NULL,
    PRIMARY KEY ("key")
);
CREATE TABLE capture (
    id {pk},
    name VARCHAR(200) NOT NULL,
    root VARCHAR(1000) NOT NULL,
    kind VARCHAR(32) NOT NULL,
    unit VARCHAR(16) NOT NULL,
    unit_m FLOAT NOT NULL,
    calibration_file VARCHAR(1000),
    meta JSON NOT NULL,
    created_at {ts} NOT NULL,
    updated_at {ts} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (root)
);
CREATE TABLE model (
    id {pk},
    name VARCHAR(200) NOT NULL,
    path VARCHAR(1000),
    architecture VARCHAR(200),
    parent_id INTEGER,
    training_set JSON NOT NULL,
    metrics JSON NOT NULL,
    created_at {ts} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (name),
    FOREIGN KEY(parent_id) REFERENCES model (id)
);
CREATE TABLE camera (
    id {pk},
    capture_id INTEGER NOT NULL,
    "index" INTEGER NOT NULL,
    name VARCHAR(64) NOT NULL,
    type VARCHAR(16) NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    "K" {blob} NOT NULL,
    "R" {blob} NOT NULL,
    t {blob} NOT NULL,
    dist {blob} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (capture_id, name),
    UNIQUE (capture_id, "index"),
    FOREIGN KEY(capture_id) REFERENCES capture (id)
);
CREATE INDEX ix_camera_capture_id ON camera (capture_id);
CREATE TABLE frame (
    id {pk},
    capture_id INTEGER NOT NULL,
    number INTEGER NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (capture_id, number),
    FOREIGN KEY(capture_id) REFERENCES capture (id)
);
CREATE INDEX ix_frame_capture_id ON frame (capture_id);
CREATE TABLE round (
    id {pk},
    "index" INTEGER NOT NULL,
    model_in_id INTEGER,
    model_out_id INTEGER,
    status VARCHAR(32) NOT NULL,
    params JSON NOT NULL,
    counts JSON NOT NULL,
    metrics JSON NOT NULL,
    created_at {ts} NOT NULL,
    updated_at {ts} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE ("index"),
    FOREIGN KEY(model_in_id) REFERENCES model (id),
    FOREIGN KEY(model_out_id) REFERENCES model (id)
);
CREATE TABLE image (
    id {pk},
    capture_id INTEGER NOT NULL,
    frame_id INTEGER,
    camera_id INTEGER,
    path VARCHAR(1000) NOT NULL,
    width INTEGER,
    height INTEGER,
    status VARCHAR(16) NOT NULL,
    message TEXT,
    checked_at {ts},
    extra JSON NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (capture_id, path),
    FOREIGN KEY(capture_id) REFERENCES capture (id),
    FOREIGN KEY(frame_id) REFERENCES frame (id),
    FOREIGN KEY(camera_id) REFERENCES camera (id)
);
CREATE INDEX ix_image_frame_camera ON image (frame_id, camera_id);
CREATE INDEX ix_image_capture_id ON image (capture_id);
CREATE TABLE hand3d (
    id {pk},
    frame_id INTEGER NOT NULL,
    person INTEGER NOT NULL,
    hand INTEGER NOT NULL,
    source VARCHAR(32) NOT NULL,
    points {blob} NOT NULL,
    score {blob},
    reproj_error {blob},
    extra JSON NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (frame_id, person, hand, source),
    FOREIGN KEY(frame_id) REFERENCES frame (id)
);
CREATE INDEX ix_hand3d_frame_id ON hand3d (frame_id);
CREATE TABLE body3d (
    id {pk},
    frame_id INTEGER NOT NULL,
    body_id INTEGER NOT NULL,
    joints {blob} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (frame_id, body_id),
    FOREIGN KEY(frame_id) REFERENCES frame (id)
);
CREATE INDEX ix_body3d_frame_id ON body3d (frame_id);
CREATE TABLE triangulation (
    id {pk},
    round_id INTEGER NOT NULL,
    frame_id INTEGER NOT NULL,
    person INTEGER NOT NULL,
    hand INTEGER NOT NULL,
    points {blob} NOT NULL,
    inliers {blob} NOT NULL,
    reproj_error {blob} NOT NULL,
    residuals {blob},
    score FLOAT NOT NULL,
    passed BOOLEAN NOT NULL,
    filters JSON NOT NULL,
    created_at {ts} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (round_id, frame_id, person, hand),
    FOREIGN KEY(round_id) REFERENCES round (id),
    FOREIGN KEY(frame_id) REFERENCES frame (id)
);
CREATE INDEX ix_triangulation_round_id ON triangulation (round_id);
CREATE INDEX ix_triangulation_frame_id ON triangulation (frame_id);
CREATE TABLE hand2d_gt (
    id {pk},
    image_id INTEGER NOT NULL,
    hand INTEGER NOT NULL,
    points {blob} NOT NULL,
    visible {blob} NOT NULL,
    in_image {blob} NOT NULL,
    azimuth_deg FLOAT,
    elevation_deg FLOAT,
    hand_size_px FLOAT,
    PRIMARY KEY (id),
    UNIQUE (image_id, hand),
    FOREIGN KEY(image_id) REFERENCES image (id)
);
CREATE INDEX ix_hand2d_gt_image_id ON hand2d_gt (image_id);
CREATE TABLE detection (
    id {pk},
    model_id INTEGER NOT NULL,
    image_id INTEGER NOT NULL,
    person INTEGER NOT NULL,
    hand INTEGER NOT NULL,
    keypoints {blob} NOT NULL,
    confidence {blob} NOT NULL,
    box {blob},
    created_at {ts} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (model_id, image_id, person, hand),
    FOREIGN KEY(model_id) REFERENCES model (id),
    FOREIGN KEY(image_id) REFERENCES image (id)
);
CREATE INDEX ix_detection_image_id ON detection (image_id);
CREATE TABLE candidate (
    id {pk},
    round_id INTEGER NOT NULL,
    frame_id INTEGER NOT NULL,
    person INTEGER NOT NULL,
    hand INTEGER NOT NULL,
    triangulation_id INTEGER,
    rank INTEGER NOT NULL,
    active BOOLEAN NOT NULL,
    decision VARCHAR(16),
    lease_reviewer VARCHAR(200),
    lease_expires_at {ts},
    created_at {ts} NOT NULL,
    PRIMARY KEY (id),
    UNIQUE (round_id, frame_id, person, hand),
    FOREIGN KEY(round_id) REFERENCES round (id),
    FOREIGN KEY(frame_id) REFERENCES frame (id),
    FOREIGN KEY(triangulation_id) REFERENCES triangulation (id)
);
CREATE INDEX ix_candidate_queue ON candidate (round_id, active, decision, rank);
CREATE TABLE verdict (
    id {pk},
    candidate_id INTEGER NOT NULL,
    reviewer VARCHAR(200) NOT NULL,
    decision VARCHAR(16) NOT NULL,
    rejected_fingers JSON NOT NULL,
    reason TEXT,
    seconds FLOAT,
    supersedes_id INTEGER,
    created_at {ts} NOT NULL,
    PRIMARY KEY (id),
    FOREIGN KEY(candidate_id) REFERENCES candidate (id),
    UNIQUE (supersedes_id),
    FOREIGN KEY(supersedes_id) REFERENCES verdict (id)
);
CREATE INDEX ix_verdict_candidate_id ON verdict (candidate_id);
CREATE INDEX ix_verdict_reviewer ON verdict (reviewer);
CREATE TABLE label (
    id {pk},
    image_id INTEGER NOT NULL,
    person INTEGER NOT NULL,
    hand INTEGER NOT NULL,
    keypoints {blob} NOT NULL,
    weight {blob} NOT NULL,
    visible {blob} NOT NULL,
    source VARCHAR(16) NOT NULL,
    round_index INTEGER,
    triangulation_id INTEGER,
    verdict_id INTEGER,
    created_by VARCHAR(200),
    created_at {ts} NOT NULL,
    supersedes_id INTEGER,
    superseded BOOLEAN NOT NULL,
    superseded_reason TEXT,
    PRIMARY KEY (id),
    FOREIGN KEY(image_id) REFERENCES image (id),
    FOREIGN KEY(triangulation_id) REFERENCES triangulation (id),
    FOREIGN KEY(verdict_id) REFERENCES verdict (id),
    FOREIGN KEY(supersedes_id) REFERENCES label (id)
);
CREATE INDEX ix_label_active ON label (superseded, source, round_index);
CREATE INDEX ix_label_image_id ON label (image_id);
"""
V1_NAMES = ["meta", "capture", "model", "camera", "frame", "round", "image", "body3d", "hand3d", "triangulation",
            "detection", "candidate", "hand2d_gt", "verdict", "label"]
ADDED_TABLES = ["correction", "frame_label"]  # created by revisions after version 1
NOW = "2026-01-02 03:04:05.000000"


def _engine(url: str):
    return make_engine(*database_url(url))


def _blob(arr, dtype: str) -> bytes:
    return np.ascontiguousarray(arr, dtype=dtype).tobytes()


def _create_v1_tables(conn: Connection) -> None:
    pg = conn.dialect.name == "postgresql"
    sql = V1_TABLES.format(pk="SERIAL NOT NULL" if pg else "INTEGER NOT NULL", blob="BYTEA" if pg else "BLOB",
                           ts="TIMESTAMP" if pg else "DATETIME")
    for statement in sql.split(";"):
        if statement.strip():
            conn.exec_driver_sql(statement)


def _insert(conn: Connection, table: str, **values) -> None:
    cols = ", ".join(f'"{k}"' for k in values)
    conn.execute(text(f'INSERT INTO "{table}" ({cols}) VALUES ({", ".join(":" + k for k in values)})'), values)


def _fill_v1(conn: Connection, version: int) -> None:
    """One of everything: a 2-view capture with 2 frames, a model, two rounds with a triangulation, a candidate
    and an accept each, a manual label and each round's bootstrap label (round_index as version 1 wrote it: the
    producing round + 1; version 2 wrote the producing round)."""
    shift = 1 if version == 1 else 0
    _insert(conn, "meta", key="schema_version", value=str(version))
    _insert(conn, "meta", key="created_at", value=NOW)
    _insert(conn, "capture", name="cap", root="/data/cap", kind="panoptic", unit="cm", unit_m=0.01,
            calibration_file="calibration_cap.json", meta="{}", created_at=NOW, updated_at=NOW)
    for v in range(2):
        _insert(conn, "camera", capture_id=1, index=v, name=f"00_0{v}", type="hd", width=640, height=480,
                K=_blob(np.diag([500.0 + v, 500.0, 1.0]), "<f8"), R=_blob(np.eye(3), "<f8"),
                t=_blob([v, 0, 0], "<f8"), dist=_blob(np.zeros(5), "<f8"))
    for f in range(2):
        _insert(conn, "frame", capture_id=1, number=10 + f)
        for v in range(2):
            _insert(conn, "image", capture_id=1, frame_id=f + 1, camera_id=v + 1,
                    path=f"hdImgs/00_0{v}/00_0{v}_{10 + f:08d}.jpg", width=640, height=480, status="ok",
                    extra="{}")
    _insert(conn, "body3d", frame_id=1, body_id=0, joints=_blob(np.ones((19, 4)), "<f4"))
    _insert(conn, "hand3d", frame_id=1, person=0, hand=0, source="panoptic", points=_blob(np.ones((21, 3)), "<f8"),
            extra="{}")
    _insert(conn, "hand2d_gt", image_id=1, hand=0, points=_blob(np.ones((21, 2)), "<f4"),
            visible=_blob(np.ones(21), "|b1"), in_image=_blob(np.ones(21), "|b1"))
    _insert(conn, "model", name="d0", path="d0.pt", training_set="{}", metrics=json.dumps({"pck": 0.5}),
            created_at=NOW)
    _insert(conn, "detection", model_id=1, image_id=1, person=0, hand=0, keypoints=_blob(np.ones((21, 2)), "<f4"),
            confidence=_blob(np.ones(21), "<f4"), created_at=NOW)
    for r in range(2):
        _insert(conn, "round", index=r, model_in_id=1, status="finished", params="{}", counts="{}", metrics="{}",
                created_at=NOW, updated_at=NOW)
        _insert(conn, "triangulation", round_id=r + 1, frame_id=r + 1, person=0, hand=0,
                points=_blob(np.ones((21, 3)), "<f8"), inliers=_blob(np.ones((2, 21)), "|b1"),
                reproj_error=_blob(np.ones(21), "<f4"), score=1.0, passed=True, filters="{}", created_at=NOW)
        _insert(conn, "candidate", round_id=r + 1, frame_id=r + 1, person=0, hand=0, triangulation_id=r + 1, rank=0,
                active=True, decision="accept", created_at=NOW)
        _insert(conn, "verdict", candidate_id=r + 1, reviewer="ann", decision="accept", rejected_fingers="{}",
                created_at=NOW)
    labels = [dict(image_id=1, source="manual", round_index=None, triangulation_id=None, verdict_id=None)]
    labels += [dict(image_id=2 * r + 2, source="bootstrap", round_index=r + shift, triangulation_id=r + 1,
                    verdict_id=r + 1) for r in range(2)]
    for lb in labels:
        _insert(conn, "label", person=0, hand=0, keypoints=_blob(np.full((21, 2), 5.0), "<f4"),
                weight=_blob(np.ones(21), "<f4"), visible=_blob(np.ones(21), "|b1"), created_by="t",
                created_at=NOW, superseded=False, **lb)


def _old_store(url: str, version: int) -> None:
    engine = _engine(url)
    try:
        with engine.begin() as conn:
            _create_v1_tables(conn)
            _fill_v1(conn, version)
    finally:
        engine.dispose()


def _label_rounds(url: str) -> list:
    engine = _engine(url)
    try:
        with engine.connect() as conn:
            return [r[0] for r in conn.execute(text("SELECT round_index FROM label ORDER BY id"))]
    finally:
        engine.dispose()


def _schema_diff(url: str) -> list:
    engine = _engine(url)
    try:
        with engine.connect() as conn:
            return compare_metadata(MigrationContext.configure(conn), Base.metadata)
    finally:
        engine.dispose()


@pytest.mark.parametrize("version", [1, 2])
def test_a_store_of_an_older_release_upgrades_in_place_and_keeps_every_row(db_url, version):
    """A store written before Alembic (meta.schema_version, no alembic_version) is stamped at its version's
    revision and upgraded: every row is still there, round 1's bootstrap labels now name the round that made
    them, and the store reads and writes through today's API."""
    _old_store(db_url, version)
    before = table_rows(db_url)
    shift = 1 if version == 1 else 0  # version 1 stored the training set's index, the producing round + 1
    assert "alembic_version" not in before and _label_rounds(db_url) == [None, shift, 1 + shift]
    with Store(db_url, create=False) as store:
        assert store.schema_revision() == head_revision() and store.schema_version() == SCHEMA_VERSION
        after = table_rows(db_url)
        added = {t: after.pop(t) for t in set(after) - set(before) - {"alembic_version"}}
        assert added == {t: 0 for t in ADDED_TABLES}  # the tables later revisions create start empty
        assert after.pop("alembic_version") == 1 and after == before
        assert _label_rounds(db_url) == [None, 0, 1]
        assert store.training_labels(rounds=[0], manual=False).triangulation_ids.tolist() == [1]
        assert store.rig(1).cameras[1].K[0, 0] == 501.0
        assert [r["labels"] for r in store.status()["rounds"]] == [1, 1]
        assert store.add_model("d1").id == 2  # new rows after the old ones
    assert _schema_diff(db_url) == []
    with Store(db_url, create=False) as store:  # reopened: nothing runs twice
        assert _label_rounds(db_url) == [None, 0, 1] and store.schema_revision() == head_revision()


def test_a_store_at_a_revision_this_code_does_not_know_is_refused_in_one_line(db_url):
    Store(db_url).close()
    engine = _engine(db_url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = 'f00d0099'"))
    before = table_rows(db_url)
    with pytest.raises(SchemaVersionError) as err:
        Store(db_url)
    message = str(err.value)
    assert "\n" not in message and "'f00d0099' is newer than this mvboot knows" in message
    assert "use a matching mvboot" in message and table_rows(db_url) == before
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = :v"), {"v": head_revision()})
    engine.dispose()
    Store(db_url).close()


def test_an_upgrade_that_fails_midway_leaves_the_old_revision_and_reopens(db_url, monkeypatch):
    _old_store(db_url, 1)
    before = table_rows(db_url)
    step = script_directory().get_revision("0002").module
    real = step.upgrade

    def half_done():
        real()  # the labels are renumbered inside the transaction, then the step fails
        raise RuntimeError("power cut (simulated)")

    monkeypatch.setattr(step, "upgrade", half_done)
    with pytest.raises(RuntimeError, match="simulated"):
        Store(db_url, create=False)
    assert table_rows(db_url) == before and _label_rounds(db_url) == [None, 1, 2]  # as it was, no alembic_version
    monkeypatch.undo()
    with Store(db_url, create=False) as store:
        assert store.schema_revision() == head_revision() and _label_rounds(db_url) == [None, 0, 1]


def test_the_revisions_build_todays_tables(db_url):
    """Every revision from an empty database gives exactly the tables of db/models.py (a model change without a
    revision fails here), as does a new store (create_all, stamped at the head)."""
    engine = _engine(db_url)
    try:
        with engine.begin() as conn:
            command.upgrade(alembic_config(conn), "head")
    finally:
        engine.dispose()
    assert _schema_diff(db_url) == []
    fresh = db_url.replace("m.db", "fresh.db") if db_url.startswith("sqlite") else None
    if fresh:
        with Store(fresh) as store:
            assert store.schema_revision() == head_revision()
            assert set(inspect(store.engine).get_table_names()) == set(V1_NAMES) | set(ADDED_TABLES) | {
                "alembic_version"}
        assert _schema_diff(fresh) == []


def test_each_revision_raises_the_schema_version_by_one():
    """meta.schema_version (what releases before Alembic read) follows the chain 1, 2, ...; its head is
    SCHEMA_VERSION."""
    chain = list(reversed(list(script_directory().walk_revisions())))
    assert [schema_version_of(s.revision) for s in chain] == list(range(1, len(chain) + 1))
    assert schema_version_of(head_revision()) == SCHEMA_VERSION
