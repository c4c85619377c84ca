"""A write-ahead log damaged or deleted after its commits: the store refuses to open in one line instead of opening
without the committed transactions (SQLite would drop them silently); an intact or merely unfinished log opens."""

from __future__ import annotations

import subprocess
import sys

import pytest

from db.store import Store, StoreError
from db.wal import HEADER, wal_damage

WRITER = """
import os, sqlite3, sys
con = sqlite3.connect(sys.argv[1])
con.execute("PRAGMA wal_autocheckpoint=0")  # the commits stay in the -wal file
for k in range(3):
    con.execute("INSERT INTO meta (key, value) VALUES (?, 'v')", (f"committed-{k}",))
    con.commit()
if len(sys.argv) > 2:  # an unfinished last transaction: written to the log, never committed
    con.execute("PRAGMA cache_size=1")
    con.execute("BEGIN")
    con.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", [(f"open-{i}", "x" * 2000) for i in range(50)])
os._exit(0)  # killed after its commits: no checkpoint, no clean close
"""


@pytest.fixture
def crashed(tmp_path):
    """A store whose writer was killed after three commits: (db path, -wal path)."""
    db = tmp_path / "mvboot.db"
    Store(db).close()
    subprocess.run([sys.executable, "-c", WRITER, str(db)], check=True)
    wal = db.with_name(db.name + "-wal")
    assert wal.stat().st_size > HEADER
    return db, wal


def keys(db) -> set[str]:
    with Store(db, create=False) as store, store.session() as s:
        from sqlalchemy import text

        return {k for (k,) in s.execute(text("SELECT key FROM meta"))}


def test_an_intact_log_opens_with_every_commit(crashed):
    db, _ = crashed
    assert wal_damage(db) is None
    assert {"committed-0", "committed-1", "committed-2"} <= keys(db)


def test_an_unfinished_last_transaction_is_not_called_damage(tmp_path):
    db = tmp_path / "mvboot.db"
    Store(db).close()
    subprocess.run([sys.executable, "-c", WRITER, str(db), "unfinished"], check=True)
    assert wal_damage(db) is None
    got = keys(db)
    assert {"committed-0", "committed-1", "committed-2"} <= got and not any(k.startswith("open-") for k in got)


@pytest.mark.parametrize("where", ["header", "first frame"])
def test_a_log_damaged_after_its_commits_is_refused_in_one_line(crashed, where):
    db, wal = crashed
    data = bytearray(wal.read_bytes())
    data[12 if where == "header" else HEADER + 24 + 100] ^= 0xFF  # a page-size byte; a byte of the first page
    wal.write_bytes(bytes(data))
    before = (db.read_bytes(), wal.read_bytes())
    with pytest.raises(StoreError) as err:
        Store(db, create=False)
    msg = str(err.value)
    assert "\n" not in msg and str(wal) in msg and "would be lost" in msg and "move" in msg
    assert (db.read_bytes(), wal.read_bytes()) == before  # nothing touched: the log can still be put back
    for f in (wal, db.with_name(db.name + "-shm")):  # the way out the message names
        f.rename(f.with_name(f.name + ".damaged"))
    assert "committed-0" not in keys(db)  # opens, without the log's transactions


def test_a_log_deleted_after_its_commits_is_refused_while_its_index_remembers_them(crashed):
    db, wal = crashed
    wal.unlink()
    shm = db.with_name(db.name + "-shm")
    before = (db.read_bytes(), shm.read_bytes())
    with pytest.raises(StoreError) as err:
        Store(db, create=False)
    msg = str(err.value)
    assert "\n" not in msg and "is missing" in msg and "committed frame(s)" in msg and "would be lost" in msg
    assert (db.read_bytes(), shm.read_bytes()) == before
    assert "-shm aside" in msg
    shm.rename(shm.with_name(shm.name + ".moved"))  # the way out the message names
    assert "committed-0" not in keys(db)


def test_a_live_log_of_this_process_is_left_to_sqlite(tmp_path):
    """Another store object of this process has the file open and writing: its log is live, never damage."""
    db = tmp_path / "mvboot.db"
    with Store(db) as first:
        first.add_model("m1")
        with Store(db, create=False) as second:
            assert second.get_model("m1") is not None
