"""The store's core: the engine, sessions, one joinable write transaction per thread, and the schema check on open
(db/migrations).

The areas (captures, truth, detections, rounds, review, labels, status) are mixins over this class; `db.store.Store`
combines them."""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Self

from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from db.engine import SchemaVersionError, StoreError, database_url, make_engine, refuse_damaged_wal, resolve_url
from db.migrations import prepare
from db.models import Base, Meta


class StoreCore:
    """Engine, sessions and transactions of a store; open with `Store.open(db)` or `Store(url_or_path)`."""

    def __init__(self, db: str | os.PathLike | None = None, create: bool = True, read_only: bool = False):
        url, self.path = database_url(db)
        self.url = resolve_url(db)
        self.read_only = bool(read_only)
        if self.read_only:
            if self.path is None:
                raise StoreError(f"{self.url}: only an SQLite file can be opened read-only")
            create = False
            # a file we may not write: SQLite reads it as it is, with no -wal or -shm beside it to create
            url = URL.create("sqlite", database=f"file:{self.path}?mode=ro&immutable=1", query={"uri": "true"})
        if not create and self.path is not None and not self.path.exists():
            raise StoreError(f"{self.path}: no mvboot store here (create one with `mvboot init --db {self.path}`, "
                             "or check the path)")
        if create and self.path is not None and not self.path.parent.is_dir():
            raise StoreError(f"{self.path}: cannot open the database: folder {self.path.parent} does not exist")
        if self.path is not None:
            refuse_damaged_wal(self.path)
        self.engine = make_engine(url, self.path, read_only=self.read_only)
        self._read = sessionmaker(bind=self.engine, expire_on_commit=False)
        self._write = sessionmaker(bind=self.engine.execution_options(mvboot_write=True), expire_on_commit=False)
        self._local = threading.local()  # .session: this thread's open write transaction, which calls join
        try:
            self._check_schema(create)
        except DBAPIError as exc:
            self.engine.dispose()
            why = " ".join(str(exc.orig).split())  # libpq's messages run over several lines
            raise StoreError(f"{self.url}: cannot open the database: {why}") from None
        except BaseException:
            self.engine.dispose()
            raise

    @classmethod
    def open(cls, db: str | os.PathLike | None = None, create: bool = True, read_only: bool = False) -> Self:
        """The store at `db`; with create=False a missing one is a StoreError naming `mvboot init`; read_only: an
        SQLite file this process may not write, read as it is (every write is refused with ReadOnlyStoreError)."""
        return cls(db, create=create, read_only=read_only)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    @contextmanager
    def session(self, write: bool = False) -> Iterator[Session]:
        """One transaction: committed on success, rolled back on any exception.

        Inside this thread's open write transaction (`transaction()`, or a write call) the call joins it instead:
        reads see its uncommitted rows, and a write runs in a savepoint, so a write that fails leaves the
        transaction as it was before that call (the caller decides whether the whole transaction fails)."""
        joined = getattr(self._local, "session", None)
        if joined is not None:
            if write:
                with joined.begin_nested():
                    yield joined
            else:
                yield joined
            return
        maker = self._write if write else self._read
        with maker() as s, s.begin():
            if not write:
                yield s
                return
            self._local.session = s
            try:
                yield s
            finally:
                self._local.session = None

    def transaction(self) -> contextlib.AbstractContextManager[Session]:
        """One write transaction for the block: every store call made in it on this thread joins it, and it is
        committed when the block ends, or rolled back, all of it, when the block raises (an import is all or
        nothing). Nested `transaction()` blocks join the outer one. Yields the SQLAlchemy session."""
        return self.session(write=True)

    # -- schema -------------------------------------------------------------------------------------------
    def _check_schema(self, create: bool) -> None:
        """Create, stamp or upgrade the schema (db/migrations), then check that every table and column is there."""
        prepare(self.engine, self.url, create, read_only=self.read_only)
        self._check_tables()

    def _check_tables(self) -> None:
        """StoreError naming what is missing when a table or column of the schema is gone (a damaged store)."""
        insp = inspect(self.engine)
        have = set(insp.get_table_names())
        missing = sorted(set(Base.metadata.tables) - have)
        if missing:
            raise StoreError(f"{self.url}: damaged mvboot database: table(s) {', '.join(missing)} missing "
                             "(restore a backup, or start a new store with another --db)")
        for name, table in Base.metadata.tables.items():
            cols = {c["name"] for c in insp.get_columns(name)}
            lost = [c.name for c in table.columns if c.name not in cols]
            if lost:
                raise StoreError(f"{self.url}: damaged mvboot database: table {name} lacks column(s) "
                                 f"{', '.join(lost)} (restore a backup, or start a new store with another --db)")

    def schema_version(self) -> int | None:
        with self.session() as s:
            row = s.get(Meta, "schema_version")
            if row is None:
                return None
            try:
                return int(row.value)
            except ValueError:
                raise SchemaVersionError(f"{self.url}: unreadable schema version {row.value!r}") from None

    # -- settings: rows of `meta` ----------------------------------------------------------------------------------
    def setting(self, key: str) -> str | None:
        """The store's setting `key` (a row of `meta`), or None."""
        with self.session() as s:
            row = s.get(Meta, key)
            return None if row is None else row.value

    def set_setting(self, key: str, value: str) -> None:
        """Record setting `key` (replacing its value)."""
        with self.session(write=True) as s:
            row = s.get(Meta, key)
            if row is None:
                s.add(Meta(key=key, value=str(value)))
            else:
                row.value = str(value)

    def setting_or_make(self, key: str, make) -> str:
        """Setting `key`, recorded as `make()` on its first use; two processes making it at once agree on one."""
        got = self.setting(key)
        if got is not None:
            return got
        try:
            with self.session(write=True) as s:
                row = s.get(Meta, key)  # another process may have made it meanwhile (SQLite serialises)
                if row is None:
                    row = Meta(key=key, value=str(make()))
                    s.add(row)
                return row.value
        except IntegrityError:  # PostgreSQL: another process inserted it first
            return self.setting_or_make(key, make)

    @property
    def display_url(self) -> str:
        """The store's URL as it may be printed (no password)."""
        return make_url(self.url).render_as_string(hide_password=True)

    @property
    def name(self) -> str:
        """A short name of the store: its file's stem, else its database's name."""
        if self.path is not None:
            return self.path.stem
        return Path(make_url(self.url).database or "store").stem

    def schema_revision(self) -> str | None:
        """The Alembic revision the store is at (db/migrations/versions)."""
        with self.engine.connect() as conn:
            return MigrationContext.configure(conn).get_current_revision()

    def journal_mode(self) -> str:
        with self.engine.connect() as conn:
            if self.engine.dialect.name != "sqlite":
                return ""
            return str(conn.exec_driver_sql("PRAGMA journal_mode").scalar())
