"""A frame labelled in several views at once (schema version 4): the table `frame_label`, one row per hand a person
labelled on every view of a multiview frame, with the clicks, the drops, the triangulated joints and its labels.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None
schema_version = 4


def upgrade() -> None:
    op.create_table("frame_label",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("frame_id", sa.Integer(), nullable=False),
        sa.Column("person", sa.Integer(), nullable=False),
        sa.Column("hand", sa.Integer(), nullable=False),
        sa.Column("points", sa.LargeBinary(), nullable=False),
        sa.Column("clicks", sa.LargeBinary(), nullable=False),
        sa.Column("dropped", sa.LargeBinary(), nullable=False),
        sa.Column("label_ids", sa.JSON(), nullable=False),
        sa.Column("created_by", sa.String(length=200), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["frame_id"], ["frame.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index(op.f("ix_frame_label_frame_id"), "frame_label", ["frame_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_frame_label_frame_id"), table_name="frame_label")
    op.drop_table("frame_label")
