"""An index that covers the dashboard's participants-by-status count.

The dashboard counts participants by status, outcome (screened out or not) and platform
(debug or not) every few seconds (app/services/dashboard.py). With the outcome in the
grouping, migration 0003's index (study_id, status, platform) no longer covers it and each
count read every participant row; this one does, so the count reads the index alone.

Revision ID: 0007
Revises: 0002
Create Date: 2026-12-15
"""

from alembic import op

revision = "0007"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_participants_study_status_outcome", "participants",
                    ["study_id", "status", "outcome", "platform"])


def downgrade() -> None:
    op.drop_index("ix_participants_study_status_outcome", table_name="participants")
