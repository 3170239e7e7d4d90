"""Alembic environment: run on the connection the app hands in (studyapp.store.db.migrate), any backend."""

from alembic import context

from studyapp.store.models import Base

config = context.config
target_metadata = Base.metadata


def run() -> None:
    connection = config.attributes.get("connection")
    if connection is None:
        raise RuntimeError("run this app's migrations through studyapp.store.db.migrate(engine)")
    _run(connection)


def _run(connection) -> None:  # type: ignore[no-untyped-def]
    # Batch mode is SQLite's way to alter a table (copy and move); other backends alter in place.
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


run()
