"""Run the project's alembic migrations programmatically (``towerwatch db upgrade``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import URL

from towerwatch.storage.engine import make_engine, normalize_url

logger = logging.getLogger(__name__)

ALEMBIC_DIR_ENV = "TOWERWATCH_ALEMBIC_DIR"


class MigrationsNotFound(RuntimeError):
    """The alembic directory could not be located."""


def alembic_dir() -> Path:
    """Locate the alembic directory: env override, shipped in the package, or the repo top."""
    candidates: list[Path] = []
    override = os.environ.get(ALEMBIC_DIR_ENV)
    if override:
        candidates.append(Path(override))
    here = Path(__file__).resolve()
    candidates.append(here.parent / "alembic")  # shipped inside the package
    candidates.append(here.parents[3] / "alembic")  # src/towerwatch/storage -> repo top
    for candidate in candidates:
        if (candidate / "env.py").is_file():
            return candidate
    raise MigrationsNotFound(
        "no alembic directory (looked in " + ", ".join(str(c) for c in candidates) + ")"
    )


def alembic_config(url: str | URL) -> Config:
    """An alembic Config pointing at the project's migrations, carrying the URL."""
    config = Config()
    config.set_main_option("script_location", str(alembic_dir()))
    config.attributes["url"] = normalize_url(url)
    return config


def upgrade(url: str | URL, revision: str = "head") -> None:
    """Upgrade the database at url to revision (default: head)."""
    logger.info("database upgrade to %s", revision)
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str | URL, revision: str = "base") -> None:
    """Downgrade the database at url to revision (default: base, i.e. empty)."""
    logger.info("database downgrade to %s", revision)
    command.downgrade(alembic_config(url), revision)


def current_revision(url: str | URL) -> str | None:
    """The revision the database is at, or None for an unmigrated database."""
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def head_revision() -> str | None:
    """The newest revision of the project's migrations."""
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    return script.get_current_head()
