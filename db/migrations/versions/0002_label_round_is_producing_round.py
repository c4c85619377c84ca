"""A bootstrap label's round_index names the round that produced it (schema version 2).

Schema version 1 stored the index of the training set the label joins (producing round + 1); each bootstrap label
with a triangulation gets that triangulation's round instead. Data only: no table changes.

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None
schema_version = 2

# the columns this step touches, as they are at this revision (never today's models)
_label = sa.table("label", sa.column("round_index", sa.Integer), sa.column("source", sa.String),
                  sa.column("triangulation_id", sa.Integer))
_triangulation = sa.table("triangulation", sa.column("id", sa.Integer), sa.column("round_id", sa.Integer))
_round = sa.table("round", sa.column("id", sa.Integer), sa.column("index", sa.Integer))


def _round_of_triangulation(offset: int = 0) -> sa.ScalarSelect:
    return (sa.select(_round.c.index + offset)
            .select_from(_triangulation.join(_round, _round.c.id == _triangulation.c.round_id))
            .where(_triangulation.c.id == _label.c.triangulation_id).scalar_subquery())


def _bootstrap_with_triangulation() -> sa.ColumnElement[bool]:
    return (_label.c.source == "bootstrap") & _label.c.triangulation_id.is_not(None)


def upgrade() -> None:
    op.execute(sa.update(_label).where(_bootstrap_with_triangulation()).values(round_index=_round_of_triangulation()))


def downgrade() -> None:
    op.execute(sa.update(_label).where(_bootstrap_with_triangulation())
               .values(round_index=_round_of_triangulation(offset=1)))
