"""Request dependencies of the API and their ``Annotated`` aliases.

The app keeps its session factory, cursor key, monitor and data directory on ``app.state``
(set by ``create_app``); nothing here is built at import time. Routes list their key
dependency first, so a caller without a valid key gets 401/403 before anything else.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, HTTPException, Request, status
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.monitoring.service import MonitorService
from towerwatch.storage.apikeys import authenticate, role_at_least
from towerwatch.storage.forward import database_unavailable
from towerwatch.storage.models import ROLES, ApiKey

if TYPE_CHECKING:
    from towerwatch.api.ratelimit import AuthFailureLimiter
    from towerwatch.api.readcache import KeyMemory, ReadCache

_bearer = HTTPBearer(
    auto_error=False, scheme_name="ApiKey", description="`Authorization: Bearer <api key>`"
)
_CHALLENGE = {"WWW-Authenticate": "Bearer"}
CHALLENGE = _CHALLENGE


def input_error(loc: tuple[str, ...], message: str, value: object = None) -> RequestValidationError:
    """A 422 naming the input at loc (e.g. ("query", "view")) and the reason."""
    return RequestValidationError(
        [{"type": "value_error", "loc": loc, "msg": message, "input": value}]
    )


def get_session(request: Request) -> Iterator[Session]:
    """One session per request: committed when the handler succeeds, else rolled back."""
    factory: sessionmaker[Session] = request.app.state.session_factory
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


async def get_cursor_key(request: Request) -> bytes:
    """The HMAC key that signs pagination cursors."""
    key: bytes = request.app.state.cursor_key
    return key


# The dependencies that only read app.state are `async def`: FastAPI runs a plain `def`
# dependency in a worker thread, a hop to another thread and back for every request.


async def get_monitor(request: Request) -> MonitorService | None:
    """The attached surveillance daemon, or None (API over a database only)."""
    monitor: MonitorService | None = request.app.state.monitor
    return monitor


async def require_monitor(request: Request) -> MonitorService:
    """The attached surveillance daemon; 503 when the API runs without one."""
    monitor: MonitorService | None = request.app.state.monitor
    if monitor is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "no surveillance daemon attached")
    return monitor


async def get_data_dir(request: Request) -> Path | None:
    """The tower's data directory (snapshots, reference frames), or None if not configured."""
    data_dir: Path | None = request.app.state.data_dir
    return data_dir


# scope="function": commit before the response is sent, so a failed commit is a 500, not a
# silently lost write behind a 200.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
CursorKeyDep = Annotated[bytes, Depends(get_cursor_key)]
MonitorDep = Annotated[MonitorService, Depends(require_monitor)]
OptionalMonitorDep = Annotated[MonitorService | None, Depends(get_monitor)]
DataDirDep = Annotated[Path | None, Depends(get_data_dir)]
_Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _lookup_key(factory: sessionmaker[Session], token: str) -> ApiKey | None:
    with factory.begin() as session:
        return authenticate(session, token)


def client_address(request: Request) -> str:
    """The caller's address as the server sees it (the proxy's, unless proxy headers are on)."""
    return request.client.host if request.client is not None else "unknown"


def auth_failed(request: Request) -> None:
    """Count a failed authentication against the caller's address."""
    limiter: AuthFailureLimiter | None = request.app.state.auth_limiter
    if limiter is not None:
        limiter.failed(client_address(request))


DATABASE_AWAY = "database unavailable; retry later"
TOO_MANY_FAILURES = "too many failed authentications from this address; retry later"


def auth_retry_after(request: Request) -> dict[str, str] | None:
    """The Retry-After header when the caller's address has used up its failed attempts."""
    limiter: AuthFailureLimiter | None = request.app.state.auth_limiter
    wait_s = None if limiter is None else limiter.retry_after_s(client_address(request))
    return None if wait_s is None else {"Retry-After": str(max(1, math.ceil(wait_s)))}


def _check_auth_budget(request: Request) -> None:
    """429 with Retry-After when the caller's address has used up its failed attempts."""
    headers = auth_retry_after(request)
    if headers is not None:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, TOO_MANY_FAILURES, headers)


async def current_key(request: Request, credentials: _Credentials) -> ApiKey:
    """The caller's live API key; 401 if the key is missing, unknown or revoked.

    429 first when the caller's address has failed too often (`api.ratelimit`). Served from
    the app's read cache (1 s) when it can; else checked in a short transaction of its own
    in a worker thread, so no pooled connection is held across threads.
    """
    _check_auth_budget(request)
    if credentials is None or credentials.scheme.lower() != "bearer":
        auth_failed(request)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing API key", _CHALLENGE)
    cache: ReadCache = request.app.state.read_cache
    token = credentials.credentials
    factory = request.app.state.session_factory
    memory: KeyMemory = request.app.state.key_memory
    try:
        found = await cache.fetch(
            ("key", token), lambda: run_in_threadpool(_lookup_key, factory, token)
        )
    except Exception as exc:
        if not database_unavailable(exc):
            raise
        found = memory.recall(token)  # a key confirmed lately still opens /status
        if found is None:
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE, DATABASE_AWAY, {"Retry-After": "30"}
            ) from None
    key = found if isinstance(found, ApiKey) else None
    if key is not None:
        memory.remember(token, key)
    if key is None:
        auth_failed(request)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "unknown or revoked API key", _CHALLENGE)
    return key


def key_from_header(
    session_factory: sessionmaker[Session], authorization: str | None
) -> ApiKey | None:
    """The live key an Authorization header names, checked outside the dependency flow."""
    scheme, token = get_authorization_scheme_param(authorization)
    if scheme.lower() != "bearer" or not token:
        return None
    with session_factory.begin() as session:
        return authenticate(session, token)


def require_role(min_role: str) -> Callable[[ApiKey], Coroutine[Any, Any, ApiKey]]:
    """A dependency answering the caller's key if its role is min_role or above, else 403."""
    if min_role not in ROLES:
        raise ValueError(f"unknown role {min_role!r}")

    async def dependency(key: Annotated[ApiKey, Depends(current_key)]) -> ApiKey:
        if not role_at_least(key.role, min_role):
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"role {min_role} or above required")
        return key

    dependency.__name__ = f"require_{min_role}"
    return dependency


ViewerKey = Annotated[ApiKey, Depends(require_role("viewer"))]
OperatorKey = Annotated[ApiKey, Depends(require_role("operator"))]
AdminKey = Annotated[ApiKey, Depends(require_role("admin"))]
