"""Alembic environment for towerwatch.

The URL comes from the caller (``config.attributes["url"]`` or an open
``config.attributes["connection"]``) or from ``TOWERWATCH_DATABASE_URL``; nothing is hard-coded.
"""

from __future__ import annotations

import logging
import os
from logging.config import fileConfig
from typing import Any

from alembic import context
from sqlalchemy.engine import URL, Connection

from towerwatch.storage.engine import make_engine, normalize_url
from towerwatch.storage.models import Base

URL_ENV = "TOWERWATCH_DATABASE_URL"

config = context.config
if config.config_file_name is not None and not config.attributes.get("skip_logging_config"):
    fileConfig(config.config_file_name, disable_existing_loggers=False)
logger = logging.getLogger("alembic.env")

target_metadata = Base.metadata


def _database_url() -> URL:
    url = config.attributes.get("url") or os.environ.get(URL_ENV)
    if not url:
        raise RuntimeError(f"no database URL: pass config.attributes['url'] or set {URL_ENV}")
    return normalize_url(url)


def _process_revision_directives(_ctx: Any, _revision: Any, directives: list[Any]) -> None:
    # Dispatch's guard: an autogenerate run that finds no change writes no empty revision.
    if getattr(config.cmd_opts, "autogenerate", False):
        script = directives[0]
        if script.upgrade_ops.is_empty():
            directives[:] = []
            logger.info("no changes in schema detected; no revision written")


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        compare_type=True,
        render_as_batch=connection.dialect.name == "sqlite",
        process_revision_directives=_process_revision_directives,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_offline() -> None:
    """Emit SQL to stdout instead of running it (``alembic upgrade --sql``)."""
    url = _database_url()
    context.configure(
        url=url,
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=url.get_backend_name() == "sqlite",
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the migrations on a connection (the caller's, or one from the URL)."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    engine = make_engine(_database_url())
    try:
        with engine.connect() as conn:
            _configure(conn)
            conn.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
