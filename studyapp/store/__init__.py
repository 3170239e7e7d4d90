"""The study store: SQLite (WAL, foreign keys, durable commits) through SQLAlchemy 2.0, migrated by Alembic."""

from studyapp.store.db import Store, open_store

__all__ = ["Store", "open_store"]
