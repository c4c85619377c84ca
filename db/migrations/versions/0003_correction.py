"""A reviewer's corrected hand (schema version 3): the table `correction`, one row per accept verdict that carries
the joints a reviewer clicked and the hand re-triangulated with them. Labels may have source 'corrected'.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None
schema_version = 3


def upgrade() -> None:
    op.create_table("correction",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("verdict_id", sa.Integer(), nullable=False),
        sa.Column("triangulation_id", sa.Integer(), nullable=False),
        sa.Column("points", sa.LargeBinary(), nullable=False),
        sa.Column("inliers", sa.LargeBinary(), nullable=False),
        sa.Column("residuals", sa.LargeBinary(), nullable=False),
        sa.Column("reproj_error", sa.LargeBinary(), nullable=False),
        sa.Column("clicks", sa.LargeBinary(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["triangulation_id"], ["triangulation.id"]),
        sa.ForeignKeyConstraint(["verdict_id"], ["verdict.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("verdict_id"),
    )


def downgrade() -> None:
    op.drop_table("correction")
