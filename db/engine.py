"""Opening a store: `--db` paths and URLs told apart, the SQLAlchemy engine (SQLite: WAL on mvboot files, foreign
keys, BEGIN IMMEDIATE with a bounded, backed-off wait for the write lock), bulk upserts, and the store's errors."""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, OperationalError
from sqlalchemy.orm import DeclarativeBase, Session
from sqlalchemy.pool import StaticPool

from db.arrays import NDArray
from db.wal import wal_damage

DEFAULT_DB = "mvboot.db"
ENV_VAR = "MVBOOT_DB"


class StoreError(ValueError):
    """A store operation that cannot be done; the message says why."""


class SchemaVersionError(StoreError):
    """The database was written by a different schema version."""


class StaleVerdictError(StoreError):
    """A verdict based on a state of the candidate that is no longer current (another tab or reviewer decided)."""


class LeaseError(StoreError):
    """The candidate is leased to another reviewer."""


class ReadOnlyStoreError(StoreError):
    """A write on a store opened read-only."""


# -- opening ----------------------------------------------------------------------------------------------
log = logging.getLogger("mvboot.store")
LOCK_ENV_VAR = "MVBOOT_LOCK_TIMEOUT"
LOCK_TIMEOUT_S = 120.0  # how long a write waits for another process's write lock before giving up (SQLite)
_BUSY_SLICE_S = 2.0  # SQLite's own busy wait per try; between tries we back off and say that we wait


def _target(db: str | os.PathLike | None) -> str:
    return str(db) if db is not None else os.environ.get(ENV_VAR) or DEFAULT_DB


def database_url(db: str | os.PathLike | None = None) -> tuple[URL, Path | None]:
    """(the SQLAlchemy URL, the database file or None) for `db`, else $MVBOOT_DB, else ./mvboot.db.

    A value with '://' is a URL (StoreError when SQLAlchemy cannot read it or has no such dialect); anything else
    is a file path, kept as it is (a path with '?' or '%' names that very file, never a URL query)."""
    target = _target(db)
    if "://" in target:
        try:
            url = make_url(target)
            url.get_dialect()
        except (ArgumentError, NoSuchModuleError, ValueError) as exc:
            raise StoreError(f"--db {target!r}: not a database URL SQLAlchemy can use ({exc}); give a file path, "
                             "or a URL such as sqlite:///path/to/mvboot.db") from None
        file = url.database if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:") \
            else None
        if url.get_backend_name() == "sqlite" and str(url.query.get("mode", "")).lower() == "ro":
            raise StoreError(f"--db {target!r}: read-only SQLite URLs (mode=ro) are not supported: the store writes "
                             "its schema check, leases and verdicts; give the file itself, on a writable folder")
        return url, None if file is None else _resolved(file, target)
    if target == ":memory:":
        return URL.create("sqlite"), None
    path = _resolved(target, target)
    return URL.create("sqlite", database=str(path)), path


def _resolved(file: str, target: str) -> Path:
    """The absolute store file; StoreError in one line where the path cannot be resolved (a symlink loop)."""
    try:
        return Path(file).expanduser().resolve()
    except (RuntimeError, OSError) as exc:  # RuntimeError: a symlink loop, before Python 3.13
        raise StoreError(f"--db {target!r}: the path cannot be resolved ({exc})") from None


def resolve_url(db: str | os.PathLike | None = None) -> str:
    """`db` (a path or URL), else $MVBOOT_DB, else ./mvboot.db, as a URL string (for messages and display)."""
    url, path = database_url(db)
    if path is not None:
        return "sqlite:///" + str(path)
    return url.render_as_string(hide_password=True)


def lock_timeout_s() -> float:
    """The stated limit on waiting for a write lock: $MVBOOT_LOCK_TIMEOUT seconds, else LOCK_TIMEOUT_S."""
    text = os.environ.get(LOCK_ENV_VAR)
    if not text:
        return LOCK_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not (0 <= value < 1e7):
        raise StoreError(f"${LOCK_ENV_VAR}={text!r}: expected seconds, a number >= 0")
    return value


def _processes_with_open(path: Path, include_self: bool = False) -> list[str]:
    """'PID (command)' of the other processes (and this one, with include_self) that have the database (or its WAL)
    open, where /proc tells."""
    names = {str(path), str(path) + "-wal", str(path) + "-shm"}
    out = []
    proc = Path("/proc")
    if not proc.is_dir():
        return out
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit() or (int(pid_dir.name) == os.getpid() and not include_self):
            continue
        try:
            if any(os.readlink(fd) in names for fd in (pid_dir / "fd").iterdir()):
                cmd = " ".join((pid_dir / "cmdline").read_bytes().decode(errors="replace").replace("\0", " ").split())
                out.append(f"{pid_dir.name} ({cmd[:80]})")
        except OSError:  # gone, or not ours to look at
            continue
    return out


def not_writable(path: Path) -> bool:
    """Whether this process may not write an existing SQLite file or its folder (where SQLite keeps -wal and
    -shm): such a store can only be read (Store(read_only=True))."""
    return path.exists() and not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK | os.X_OK))


def refuse_damaged_wal(path: Path) -> None:
    """Refuse (one line) to open an SQLite store whose `-wal` file holds committed transactions SQLite could not
    read (db.wal); a log that a process (this one too) has open is live, not damaged, and is left to SQLite."""
    why = wal_damage(path)
    if why and not _processes_with_open(path, include_self=True):
        raise StoreError(f"{why}; the store was not opened, so nothing is lost yet: put back the file it was, or move "
                         f"{path.name}-wal and {path.name}-shm aside to open the store without those transactions")


def _locked_message(path: Path | None, limit: float) -> str:
    where = str(path) if path is not None else "the database"
    holders = _processes_with_open(path) if path is not None else []
    who = (f"; processes with it open: {', '.join(holders[:5])}" if holders else
           "; SQLite does not say which process holds the lock, and no other process of this user has it open")
    return (f"{where}: another connection kept the write lock for the whole limit of {limit:g} s "
            f"(${LOCK_ENV_VAR} changes it){who}")


def _is_locked(exc: BaseException) -> bool:
    text = str(getattr(exc, "orig", exc)).lower()
    return "database is locked" in text or "database is busy" in text


def _begin_with_retry(conn, sql: str, path: Path | None, busy_s: float) -> None:  # noqa: ANN001
    """BEGIN (IMMEDIATE) that waits for another process's write lock with backoff, up to lock_timeout_s().

    Each try lets SQLite wait up to `busy_s` (its busy handler); between tries we sleep 0.05 s, doubling to 1 s."""
    limit = lock_timeout_s()
    t0 = time.monotonic()
    delay, retried = 0.05, False
    try:
        while True:
            try:
                conn.exec_driver_sql(sql)
                return
            except OperationalError as exc:
                waited = time.monotonic() - t0
                if not _is_locked(exc):
                    raise
                if waited >= limit:
                    raise StoreError(_locked_message(path, limit)) from None
                if not retried:
                    log.warning("%s: waiting for another connection's write lock (up to %g s)", path or "database",
                                limit)
                    retried = True
                time.sleep(min(delay, limit - waited))
                delay = min(delay * 2, 1.0)
                left_ms = max(1, int(min(busy_s, limit - (time.monotonic() - t0)) * 1000))
                conn.exec_driver_sql(f"PRAGMA busy_timeout={left_ms}")  # the last try ends at the limit
    finally:
        if retried:
            conn.exec_driver_sql(f"PRAGMA busy_timeout={int(busy_s * 1000)}")


def make_engine(url: URL, path: Path | None = None, read_only: bool = False) -> Engine:
    if url.get_backend_name() != "sqlite":
        kwargs: dict[str, Any] = {"pool_pre_ping": True}
        if url.get_backend_name() == "postgresql":
            # a server that never answers would hang every command; viser runs up to 32 callback threads
            kwargs.update(connect_args={"connect_timeout": 10}, pool_size=8, max_overflow=40)
        try:
            return create_engine(url, **kwargs)
        except ModuleNotFoundError as exc:
            raise StoreError(f"{url.render_as_string(hide_password=True)}: cannot open the database: its driver "
                             f"is not installed ({exc}); for PostgreSQL install psycopg 3 "
                             "(pip install 'mvboot[postgresql]') and use postgresql+psycopg://...") from None
    memory = path is None
    busy_s = min(_BUSY_SLICE_S, lock_timeout_s())
    kwargs: dict[str, Any] = {"connect_args": {"check_same_thread": False, "timeout": busy_s}}
    if memory:
        kwargs["poolclass"] = StaticPool
    else:  # viser runs callbacks in a pool of up to 32 threads; SQLite connections are cheap
        kwargs.update(pool_size=8, max_overflow=40)
    engine = create_engine(url, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record):  # noqa: ANN001
        dbapi_conn.isolation_level = None  # we emit BEGIN ourselves (see _on_begin)
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(busy_s * 1000)}")
        tables = {r[0] for r in cur.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not memory and not read_only and (not tables or "meta" in tables):  # another program's: left as it is
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")  # a committed verdict survives power loss too
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn):  # noqa: ANN001
        write = conn.get_execution_options().get("mvboot_write", False)
        if write and read_only:
            raise ReadOnlyStoreError(f"{path}: the store is open read-only (this process may not write the file "
                                     "or its folder): nothing can be stored")
        _begin_with_retry(conn, "BEGIN IMMEDIATE" if write else "BEGIN", path, busy_s)

    return engine


# -- bulk writes ------------------------------------------------------------------------------------------
_UPSERT_BATCH = 5000  # rows per executemany


def upsert(s: Session, model: type[DeclarativeBase], rows: list[dict[str, Any]], keys: list[str],
           update_cols: list[str]) -> None:
    """INSERT ... ON CONFLICT (keys) DO UPDATE/NOTHING as one driver-level executemany (SQLite, PostgreSQL).

    Values go through each column's bind processor once per value, except pre-encoded array bytes
    (db.arrays.encode_many), which go straight to the driver; Python-side column defaults are filled in."""
    if not rows:
        return
    conn = s.connection()
    dialect = conn.dialect
    if dialect.name not in ("sqlite", "postgresql"):  # pragma: no cover
        raise StoreError(f"upsert is not implemented for {dialect.name}")
    table = model.__table__
    cols = [c for c in table.columns if c.name in rows[0] or (c.default is not None and not c.primary_key)]
    procs = []
    for c in cols:
        if isinstance(c.type, NDArray):
            nd = c.type
            procs.append(lambda v, nd=nd: v if v is None or isinstance(v, bytes) else nd.process_bind_param(v, None))
        else:
            procs.append(c.type.dialect_impl(dialect).bind_processor(dialect))
    defaults = {}
    for c in cols:
        if c.default is not None and not c.primary_key:
            defaults[c.name] = c.default
    names = [c.name for c in cols]
    quote = dialect.identifier_preparer.quote
    if dialect.paramstyle == "qmark":
        marks = ", ".join("?" for _ in names)
    elif dialect.paramstyle in ("pyformat", "format"):
        marks = ", ".join("%s" for _ in names)
    else:  # pragma: no cover
        raise StoreError(f"unsupported driver paramstyle {dialect.paramstyle}")
    sql = (f"INSERT INTO {quote(table.name)} ({', '.join(quote(n) for n in names)}) VALUES ({marks}) "
           f"ON CONFLICT ({', '.join(quote(k) for k in keys)}) ")
    sql += ("DO UPDATE SET " + ", ".join(f"{quote(c)} = excluded.{quote(c)}" for c in update_cols)
            if update_cols else "DO NOTHING")
    columns = []  # column-wise: one pass per column, then zip into row tuples
    for name, proc in zip(names, procs, strict=True):
        if name in rows[0]:
            vals = [r[name] for r in rows]
        else:  # a Python-side default, evaluated once for the whole batch
            d = defaults[name]
            vals = [d.arg(None) if d.is_callable else d.arg] * len(rows)
        if proc is not None:
            last_in: Any = object()
            last_out: Any = None
            out = []
            for v in vals:
                if v is None:
                    out.append(None)
                    continue
                if v is not last_in:  # shared values (one `now`, one {}) are processed once
                    last_in, last_out = v, proc(v)
                out.append(last_out)
            vals = out
        columns.append(vals)
    params = list(zip(*columns, strict=True))
    for i in range(0, len(params), _UPSERT_BATCH):
        conn.exec_driver_sql(sql, params[i:i + _UPSERT_BATCH])
