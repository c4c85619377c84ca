"""What only a PostgreSQL store has to show: connect errors in one line, claims that skip rows another transaction
has locked, and arrays stored as portable bytes. The shared store, review, pipeline and UI tests run on both
backends through the `db_url` fixture (tests/conftest.py)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from core.triangulate import Triangulation
from db.store import Store, StoreError
from tests.postgres import PASSWORD, PASSWORD_ROLE, ROLE


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


UNREACHABLE = {  # case: (URL from the server, words the line must carry)
    "refused port": (lambda pg: pg.url("postgres", port=_free_port()), "refused"),
    "unknown host": (lambda pg: f"postgresql+psycopg://{ROLE}@no-such-host.invalid:5432/postgres", "resolve"),
    "wrong password": (lambda pg: pg.url("postgres", role=PASSWORD_ROLE, password=PASSWORD + "-wrong"),
                       "password authentication failed"),
    "missing database": (lambda pg: pg.url("no_such_db"), 'database "no_such_db" does not exist'),
}


@pytest.mark.parametrize("case", list(UNREACHABLE))
def test_an_unreachable_server_is_one_line_naming_the_url(postgres, case, capsys):
    from app.cli import main

    make, words = UNREACHABLE[case]
    url = make(postgres)
    shown = url.replace(f":{PASSWORD}-wrong@", ":***@")
    with pytest.raises(StoreError) as err:
        Store(url, create=False)
    line = str(err.value)
    assert "\n" not in line and line.startswith(f"{shown}: cannot open the database") and words in line
    assert PASSWORD not in line
    assert main(["status", "--db", url]) == 1  # every command says the same, in one line
    out = capsys.readouterr().err.strip()
    assert "\n" not in out and shown in out and words in out and PASSWORD not in out


def test_a_server_that_never_answers_times_out_in_one_line():
    """A host that takes the TCP connection and then says nothing (a hung server, a wrong service): the connect gives
    up after its timeout with one line, instead of hanging every command."""
    import socket

    with socket.socket() as silent:  # the kernel accepts into the backlog; nobody ever speaks
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        url = f"postgresql+psycopg://{ROLE}@127.0.0.1:{silent.getsockname()[1]}/postgres"
        t0 = time.monotonic()
        with pytest.raises(StoreError, match="timeout") as err:
            Store(url, create=False)
    assert time.monotonic() - t0 < 30 and "\n" not in str(err.value) and str(err.value).startswith(url)


def test_a_driver_that_is_not_installed_is_one_line():
    with pytest.raises(StoreError, match="driver is not installed") as err:
        Store("postgresql+pg8000://u:secret@127.0.0.1:1/x", create=False)
    assert "\n" not in str(err.value) and "secret" not in str(err.value)


def test_the_password_role_can_open_a_store(postgres):
    """The refused login above is the password's fault: the same role with its password opens a store."""
    url = postgres.create_database()
    import psycopg

    with psycopg.connect(url.replace("postgresql+psycopg", "postgresql"), autocommit=True) as conn:
        db = url.rsplit("/", 1)[1]
        conn.execute(f'GRANT ALL ON DATABASE "{db}" TO {PASSWORD_ROLE}')
        conn.execute(f'ALTER DATABASE "{db}" OWNER TO {PASSWORD_ROLE}')
    with Store(postgres.url(url.rsplit("/", 1)[1], role=PASSWORD_ROLE, password=PASSWORD)) as store:
        assert store.status()["db"].startswith(f"postgresql+psycopg://{PASSWORD_ROLE}:***@")


def _queue(url: str, n: int = 3):
    store = Store(url)
    cap = store.add_capture("c", "/nonexistent")
    frames = store.add_frames(cap.id, range(n))
    rnd = store.add_round(0)
    return store, rnd.index, store.set_candidates(rnd.index, list(frames.values()))


def test_a_claim_skips_a_row_another_transaction_has_locked(postgres):
    """next_candidate takes the best row with FOR UPDATE SKIP LOCKED: a row locked by another server's claim in
    flight is passed over at once (not waited for, not handed out twice)."""
    import psycopg

    url = postgres.create_database()
    store, rid, cids = _queue(url)
    other = psycopg.connect(url.replace("postgresql+psycopg", "postgresql"))
    try:
        other.execute("SELECT id FROM candidate WHERE id = %s FOR UPDATE", (cids[0],))  # held, uncommitted
        got: list = []
        t = threading.Thread(target=lambda: got.append(store.next_candidate(rid, "ann")))
        t0 = time.monotonic()
        t.start()
        t.join(10)
        assert not t.is_alive() and time.monotonic() - t0 < 5  # did not wait for the lock
        assert got[0].id == cids[1]
        other.rollback()
        assert store.next_candidate(rid, "bob").id == cids[0]  # free again once the other transaction ended
    finally:
        other.close()
        store.close()


def test_a_verdict_waits_for_the_frames_row_lock_then_sees_the_new_state(postgres):
    """add_verdict locks the candidate row: while another transaction holds it, the verdict waits; when that one
    commits a verdict, the waiting one (made on the old state) is refused as stale instead of forking the chain."""
    import psycopg

    from db.store import StaleVerdictError

    url = postgres.create_database()
    store, rid, cids = _queue(url, 1)
    other = psycopg.connect(url.replace("postgresql+psycopg", "postgresql"))
    try:
        other.execute("SELECT id FROM candidate WHERE id = %s FOR UPDATE", (cids[0],))
        other.execute("INSERT INTO verdict (candidate_id, reviewer, decision, rejected_fingers, created_at) "
                      "VALUES (%s, 'bob', 'reject', '{}', now())", (cids[0],))
        other.execute("UPDATE candidate SET decision = 'reject' WHERE id = %s", (cids[0],))
        outcome: list = []

        def decide():
            try:
                outcome.append(store.add_verdict(cids[0], "ann", "accept", based_on=None))
            except StaleVerdictError as exc:
                outcome.append(exc)

        t = threading.Thread(target=decide)
        t.start()
        time.sleep(0.5)
        assert t.is_alive()  # waiting for the row
        other.commit()
        t.join(10)
        assert isinstance(outcome[0], StaleVerdictError) and "reject by bob" in str(outcome[0])
        assert [v.decision for v in store.verdict_history(cids[0])] == ["reject"]
    finally:
        other.close()
        store.close()


def test_an_undo_racing_another_undo_walks_further_back(postgres):
    """Two tabs of one reviewer press undo at once: the second waits for the frame's row, sees that its verdict was
    withdrawn meanwhile, and withdraws the one before (never the same verdict twice)."""
    import psycopg

    url = postgres.create_database()
    store, rid, cids = _queue(url, 2)
    v1 = store.add_verdict(cids[0], "ann", "accept")
    v2 = store.add_verdict(cids[1], "ann", "reject")
    other = psycopg.connect(url.replace("postgresql+psycopg", "postgresql"))
    try:
        other.execute("SELECT id FROM candidate WHERE id = %s FOR UPDATE", (cids[1],))  # the first tab's undo
        other.execute("INSERT INTO verdict (candidate_id, reviewer, decision, rejected_fingers, supersedes_id, "
                      "created_at) VALUES (%s, 'ann', 'undo', '{}', %s, now())", (cids[1], v2.id))
        other.execute("UPDATE candidate SET decision = NULL WHERE id = %s", (cids[1],))
        done: list = []
        t = threading.Thread(target=lambda: done.append(store.undo_last_verdict("ann", rid)))
        t.start()
        time.sleep(0.5)
        assert t.is_alive()  # waiting for the frame's row
        other.commit()
        t.join(10)
        assert done[0].supersedes_id == v1.id  # walked back past the verdict the other tab withdrew
        assert [v.decision for v in store.verdict_history(cids[1])] == ["reject", "undo"]
        assert store.standing_verdicts(rid) == []
    finally:
        other.close()
        store.close()


def test_arrays_are_little_endian_bytes_in_bytea(postgres):
    """Array columns hold the raw little-endian bytes of their declared dtype (bytea on PostgreSQL): any machine
    or client reads them back the same."""
    from sqlalchemy import text

    url = postgres.create_database()
    store, rid, _ = _queue(url, 2)
    fids, _ = store.frames(store.captures()[0].id)
    pts = np.random.default_rng(0).normal(size=(2, 21, 3))
    pts[0, 3] = np.nan
    inl = np.ones((2, 3, 21), bool)
    tri = Triangulation(pts, inl, np.zeros((2, 21)), inl.sum(axis=1), np.zeros((2, 3, 21)))
    ids = store.add_triangulations(rid, fids, tri, [0.0, 1.0], [True, True])
    with store.engine.connect() as conn:
        kind = conn.execute(text("SELECT data_type FROM information_schema.columns "
                                 "WHERE table_name = 'triangulation' AND column_name = 'points'")).scalar()
        blob = conn.execute(text("SELECT points FROM triangulation WHERE id = :i"), {"i": ids[0]}).scalar()
    assert kind == "bytea"
    assert len(blob) == 21 * 3 * 8  # the column's "<f8" (21, 3), nothing else around it
    np.testing.assert_array_equal(np.frombuffer(bytes(blob), dtype="<f8").reshape(21, 3), pts[0])  # NaN kept
    np.testing.assert_array_equal(store.get_triangulations(rid).tri.points3d, pts)
    store.close()


def test_two_takers_of_a_store_lock_at_once_get_one_clear_refusal(postgres):
    """The second taker's insert waits on the first's uncommitted lock row, then reads it and is refused with
    LockHeld (not a primary-key error)."""
    from db.models import Meta
    from db.store.locks import LockHeld, store_lock

    url = postgres.create_database()
    first, second = Store(url), Store(url)
    outcome: list[BaseException | str] = []

    def take_second() -> None:
        try:
            with store_lock(second, "round_finish", "finishing round 0"):
                outcome.append("taken")
        except BaseException as exc:  # noqa: BLE001 - the test reports what happened
            outcome.append(exc)

    with first.session(write=True) as s:  # a taker that has inserted its row and not yet committed
        s.add(Meta(key="lock:round_finish", value='{"pid": 1, "host": "elsewhere", "since": "now"}'))
        s.flush()
        t = threading.Thread(target=take_second)
        t.start()
        time.sleep(1.0)
        assert t.is_alive() and not outcome  # blocked on the unique key, not refused early
    t.join(30)
    assert len(outcome) == 1 and isinstance(outcome[0], LockHeld), outcome
    assert "already running" in str(outcome[0]) and "elsewhere" in str(outcome[0])
