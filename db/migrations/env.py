"""Alembic environment of the mvboot store.

`Store.open` runs the migrations on its own connection, inside its own write transaction (handed over as
`config.attributes["connection"]`), so an upgrade that fails midway leaves nothing behind. Run by hand (to write a
new revision with autogenerate, say), `-x db=PATH_OR_URL` names the store, as `--db` does."""

from __future__ import annotations

from alembic import context

from db.engine import database_url, make_engine
from db.models import Base


def _configure_and_run(connection) -> None:  # noqa: ANN001
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True,
                      transactional_ddl=True)
    with context.begin_transaction():
        context.run_migrations()


connection = context.config.attributes.get("connection")
if connection is not None:
    _configure_and_run(connection)
else:
    url, path = database_url(context.get_x_argument(as_dictionary=True).get("db"))
    engine = make_engine(url, path)
    try:
        with engine.execution_options(mvboot_write=True).begin() as conn:
            _configure_and_run(conn)
    finally:
        engine.dispose()
