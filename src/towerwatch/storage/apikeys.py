"""API key service: create, authenticate, revoke; keys are stored only as SHA-256 digests.

A token carries 256 random bits (``secrets.token_urlsafe(32)``), so a plain SHA-256 digest
is as strong as a slow KDF would be for it, and a lookup costs one indexed query per request.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from datetime import datetime, timedelta

from sqlalchemy import select
from sqlalchemy.orm import Session

from towerwatch.storage.models import ROLES, ApiKey, Audit, utcnow

logger = logging.getLogger(__name__)

TOKEN_PREFIX = "tw_"
TOKEN_BYTES = 32
MAX_TOKEN_CHARS = 256
LAST_USED_RESOLUTION = timedelta(minutes=1)
ROLE_RANK = {name: rank for rank, name in enumerate(ROLES)}


class ApiKeyNotFound(LookupError):
    """No API key has the given id."""


def token_digest(token: str) -> str:
    """The SHA-256 hex digest under which a token is stored."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def role_at_least(role: str, min_role: str) -> bool:
    """Whether role is min_role or above (viewer < operator < admin)."""
    return ROLE_RANK.get(role, -1) >= ROLE_RANK[min_role]


def create_api_key(session: Session, name: str, role: str) -> tuple[str, ApiKey]:
    """Create a key; returns the plaintext token (shown once, never stored) and the row."""
    if role not in ROLE_RANK:
        raise ValueError(f"unknown role {role!r} (use one of {', '.join(ROLES)})")
    if not name or len(name) > 128:
        raise ValueError("name must have 1 to 128 characters")
    token = TOKEN_PREFIX + secrets.token_urlsafe(TOKEN_BYTES)
    key = ApiKey(name=name, role=role, digest=token_digest(token), revoked=False)
    session.add(key)
    session.flush()
    logger.info("api key %s (%s) created with role %s", key.id, name, role)
    return token, key


def authenticate(session: Session, token: str, now: datetime | None = None) -> ApiKey | None:
    """The live key of a token, or None (unknown, malformed or revoked).

    ``last_used`` is written at most once per minute per key, so polling clients do not turn
    every read into a write.
    """
    if not token or len(token) > MAX_TOKEN_CHARS:
        return None
    digest = token_digest(token)
    key = session.scalars(select(ApiKey).where(ApiKey.digest == digest)).one_or_none()
    if key is None or not hmac.compare_digest(key.digest, digest) or key.revoked:
        return None
    stamp = now or utcnow()
    if key.last_used is None or stamp - key.last_used >= LAST_USED_RESOLUTION:
        key.last_used = stamp
        session.flush()
    return key


def revoke_api_key(session: Session, key_id: int, who: str = "cli") -> ApiKey:
    """Revoke a key for good (idempotent), with an audit row; ApiKeyNotFound if unknown."""
    key = session.get(ApiKey, key_id, with_for_update=True)
    if key is None:
        raise ApiKeyNotFound(key_id)
    if not key.revoked:
        key.revoked = True
        session.add(Audit(who=who, action="apikey.revoke", target=f"apikey:{key_id}"))
        session.flush()
        logger.info("api key %s (%s) revoked", key_id, key.name)
    return key
