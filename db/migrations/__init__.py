"""Schema migrations of the store, with Alembic, run on `Store.open` (no alembic.ini: the configuration is built here).

Revisions live in db/migrations/versions/, one chain; each carries `schema_version`, the number it leaves in
`meta.schema_version` (what releases before Alembic check, so they refuse a store newer than they are instead of
misreading it). On open:

- an empty database gets today's tables (`create_all`) and is stamped at the head revision;
- a store with no `alembic_version` (made by an older release) is stamped at the revision of its
  `meta.schema_version`, then upgraded;
- a store at an older revision is upgraded to the head;
- a store at a revision this code does not know, or with a newer `meta.schema_version`, is refused in one line.

Every step runs in one write transaction on the store's own connection: an upgrade that fails midway leaves the
store at its old revision, as it was."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

from alembic.config import Config
from alembic.runtime.environment import EnvironmentContext
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError
from sqlalchemy import Connection, Engine, inspect, select, update

from db.engine import SchemaVersionError, StoreError
from db.models import SCHEMA_VERSION, Base, Meta, utcnow

MIGRATIONS_DIR = Path(__file__).resolve().parent
CREATE = "create"  # what `plan` returns for an empty database


def alembic_config(connection: Connection | None = None) -> Config:
    """An Alembic configuration for db/migrations; with `connection`, migrations run on it (in its transaction)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


@functools.cache
def script_directory() -> ScriptDirectory:
    return ScriptDirectory.from_config(alembic_config())


def head_revision() -> str:
    return script_directory().get_current_head()


def schema_version_of(revision: str) -> int:
    """The `meta.schema_version` a store at `revision` carries."""
    return int(script_directory().get_revision(revision).module.schema_version)


def revision_of_version() -> dict[int, str]:
    """{schema version: revision} along the chain."""
    return {schema_version_of(s.revision): s.revision for s in script_directory().walk_revisions()}


@dataclass
class SchemaState:
    tables: set[str]
    version: int | None  # meta.schema_version; None when the row is absent
    revision: str | None  # alembic_version; None when the table is absent or empty


def read_state(conn: Connection, url: str) -> SchemaState:
    tables = set(inspect(conn).get_table_names())
    version = None
    if "meta" in tables:
        text = conn.scalar(select(Meta.value).where(Meta.key == "schema_version"))
        if text is not None:
            try:
                version = int(text)
            except ValueError:
                raise SchemaVersionError(f"{url}: unreadable schema version {text!r}") from None
    revision = MigrationContext.configure(conn).get_current_revision() if "alembic_version" in tables else None
    return SchemaState(tables, version, revision)


def _unknown_version(url: str, version: int | None) -> SchemaVersionError:
    return SchemaVersionError(f"{url}: database schema version {version} but this mvboot uses version "
                              f"{SCHEMA_VERSION}; no migration is known between them (use a matching mvboot, "
                              "or a new --db)")


def _unknown_revision(url: str, revision: str) -> SchemaVersionError:
    return SchemaVersionError(f"{url}: database schema revision {revision!r} is newer than this mvboot knows (its "
                              f"newest is {head_revision()!r}); use a matching mvboot, or a new --db")


def plan(state: SchemaState, url: str, create: bool) -> str | None:
    """None when the store is up to date, CREATE for an empty database, else the revision to stamp it at and upgrade
    from (the head itself for a current store that an older release made, which only needs the stamp).

    The version row wins when it is behind the revision (an older release wrote the store since)."""
    if "meta" not in state.tables:
        if state.tables:
            raise StoreError(f"{url}: not an mvboot database (it has tables {sorted(state.tables)[:5]} "
                             "but no 'meta' table)")
        if not create:
            raise StoreError(f"{url}: no mvboot database here (run `mvboot init`)")
        return CREATE
    known = revision_of_version()
    if state.revision is not None:
        try:
            script_directory().get_revision(state.revision)
        except CommandError:
            raise _unknown_revision(url, state.revision) from None
    if state.version not in known:
        raise _unknown_version(url, state.version)
    start = state.revision or known[state.version]
    if schema_version_of(start) > state.version:
        start = known[state.version]
    return None if start == state.revision == head_revision() else start


def prepare(engine: Engine, url: str, create: bool, read_only: bool = False) -> None:
    """Bring the database at `engine` to the head revision (see the module's docstring), or refuse it."""
    with engine.connect() as conn:  # the common case, an up-to-date store, takes no write lock
        start = plan(read_state(conn, url), url, create)
    if start is None:
        return
    if read_only:
        raise StoreError(f"{url}: the store is at an older schema and open read-only, so it cannot be upgraded: "
                         "open it once where it can be written (any mvboot command does it)")
    with engine.execution_options(mvboot_write=True).begin() as conn:
        start = plan(read_state(conn, url), url, create)  # again, now that we hold the write lock
        if start == CREATE:
            _create(conn)
        elif start is not None:
            upgrade(conn, start)


def _create(conn: Connection) -> None:
    Base.metadata.create_all(conn)
    if conn.scalar(select(Meta.value).where(Meta.key == "schema_version")) is None:
        conn.execute(Meta.__table__.insert(), [{"key": "schema_version", "value": str(SCHEMA_VERSION)},
                                               {"key": "created_at", "value": utcnow().isoformat()}])
    MigrationContext.configure(conn).stamp(script_directory(), head_revision())


def upgrade(conn: Connection, start: str) -> None:
    """Stamp the store at `start` (where its data is) and run every later revision, in the caller's transaction."""
    script = script_directory()
    MigrationContext.configure(conn).stamp(script, start)

    def steps(revision, _context):  # noqa: ANN001 - what `alembic upgrade head` runs, from where the store is
        return script._upgrade_revs("head", revision)

    with EnvironmentContext(alembic_config(conn), script, fn=steps, destination_rev="head"):
        script.run_env()
    conn.execute(update(Meta).where(Meta.key == "schema_version")
                 .values(value=str(schema_version_of(head_revision()))))
