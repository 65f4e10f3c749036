"""The database a command works on: from `--database-url` or from the tower config."""

from __future__ import annotations

import argparse
from typing import Any

from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError

from towerwatch.geometry.errors import InputError


def add_database_options(p: Any) -> None:
    """Add --config / --database-url to a subcommand parser."""
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--config", help="tower config file (its storage section is used)")
    g.add_argument("--database-url", help="sqlite:///PATH or postgresql+psycopg://USER@HOST/DB")


def database_url(args: argparse.Namespace) -> URL:
    """The SQLAlchemy URL the options name, with the config's secret password filled in."""
    if args.database_url:
        try:
            return make_url(args.database_url)
        except ArgumentError as exc:
            raise InputError(f"--database-url: {exc}") from None
    from towerwatch.config.loader import ConfigError, load_config

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    url = make_url(str(cfg.storage.database_url))
    if cfg.storage.database_password is not None:
        url = url.set(password=cfg.storage.database_password.get_secret_value())
    return url
