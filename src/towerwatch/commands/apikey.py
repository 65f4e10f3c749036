"""`towerwatch apikey create --role R --name N | revoke ID`: API keys (stored as digests)."""

from __future__ import annotations

import argparse
from typing import Any

from towerwatch.commands.database import add_database_options, database_url
from towerwatch.geometry.errors import InputError

ROLES = ("viewer", "operator", "admin")


def register(sub: Any) -> None:
    """Add the `apikey` subcommand."""
    p = sub.add_parser("apikey", help="create or revoke API keys")
    p.add_argument("action", choices=("create", "revoke"))
    p.add_argument("--role", choices=ROLES, help="create: the key's role")
    p.add_argument("--name", help="create: who or what uses the key (recorded on acks)")
    p.add_argument("--id", type=int, help="revoke: the key id")
    add_database_options(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Create a key (its token is printed once, never stored) or revoke one."""
    from towerwatch.storage.apikeys import ApiKeyNotFound, create_api_key, revoke_api_key
    from towerwatch.storage.engine import make_engine, make_session_factory

    if args.action == "create" and not (args.role and args.name):
        raise InputError("apikey create needs --role and --name")
    if args.action == "revoke" and args.id is None:
        raise InputError("apikey revoke needs --id")
    engine = make_engine(database_url(args))
    try:
        with make_session_factory(engine)() as session, session.begin():
            if args.action == "create":
                token, key = create_api_key(session, args.name, args.role)
                return {"id": key.id, "name": key.name, "role": key.role, "token": token}
            try:
                revoke_api_key(session, args.id)
            except ApiKeyNotFound:
                raise InputError(f"no API key with id {args.id}") from None
            return {"id": args.id, "revoked": True}
    finally:
        engine.dispose()
