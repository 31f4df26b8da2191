"""studies, job_dependencies, jobs.study_id / jobs.study_step: a study's steps as jobs

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("reported_steps", sa.Integer(), nullable=False),
        sa.Column("idempotency_key", sa.String(200), nullable=True, unique=True),
        sa.Column("request_hash", sa.String(64), nullable=True),
        sa.Column("created_at", sa.Float(), nullable=False),
        sa.Column("updated_at", sa.Float(), nullable=False),
    )
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("study_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("study_step", sa.String(300), nullable=True))
        batch_op.create_foreign_key(
            "fk_jobs_study_id", "studies", ["study_id"], ["id"], ondelete="CASCADE"
        )
        batch_op.create_index("ix_jobs_study_id", ["study_id"])
    op.create_table(
        "job_dependencies",
        sa.Column(
            "job_id",
            sa.Integer(),
            sa.ForeignKey("jobs.id", ondelete="CASCADE"),
            primary_key=True,
        ),
        sa.Column(
            "needs_job_id",
            sa.Integer(),
            sa.ForeignKey("jobs.id", ondelete="CASCADE"),
            primary_key=True,
        ),
    )
    op.create_index("ix_job_dependencies_needs", "job_dependencies", ["needs_job_id"])


def downgrade() -> None:
    op.drop_index("ix_job_dependencies_needs", table_name="job_dependencies")
    op.drop_table("job_dependencies")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index("ix_jobs_study_id")
        batch_op.drop_constraint("fk_jobs_study_id", type_="foreignkey")
        batch_op.drop_column("study_step")
        batch_op.drop_column("study_id")
    op.drop_table("studies")
