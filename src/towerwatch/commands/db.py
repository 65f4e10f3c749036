"""`towerwatch db upgrade|downgrade|current`: database migrations (alembic)."""

from __future__ import annotations

import argparse
from typing import Any

from towerwatch.commands.database import add_database_options, database_url


def register(sub: Any) -> None:
    """Add the `db` subcommand."""
    p = sub.add_parser("db", help="apply or inspect database migrations")
    p.add_argument("action", choices=("upgrade", "downgrade", "current"))
    p.add_argument("--revision", default=None, help="target (default: head, or base to go down)")
    add_database_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Migrate and report the revision the database is at."""
    from towerwatch.storage import migrate

    url = database_url(args)
    if args.action == "upgrade":
        migrate.upgrade(url, args.revision or "head")
    elif args.action == "downgrade":
        migrate.downgrade(url, args.revision or "base")
    return {"revision": migrate.current_revision(url), "head": migrate.head_revision()}
