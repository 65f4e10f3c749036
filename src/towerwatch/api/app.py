"""The FastAPI app factory: routers under /api/v1, /healthz open, /metrics, bodies size-limited."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from towerwatch.api.deps import (
    CHALLENGE,
    DATABASE_AWAY,
    TOO_MANY_FAILURES,
    auth_failed,
    auth_retry_after,
    key_from_header,
)
from towerwatch.api.metrics import build_registry
from towerwatch.api.ratelimit import AuthFailureLimit, AuthFailureLimiter
from towerwatch.api.readcache import KeyMemory, ReadCache
from towerwatch.api.routes import admin, alarms, calibrations, cycles, flags, metrics, status
from towerwatch.api.schemas import AUTH_RESPONSES, Health
from towerwatch.monitoring.service import MonitorService
from towerwatch.storage.models import utcnow

logger = logging.getLogger(__name__)

API_PREFIX = "/api/v1"
DEFAULT_MAX_BODY_BYTES = 64 * 1024


class BodySizeLimit:
    """ASGI middleware: answer 413 to request bodies over max_bytes, declared or streamed.

    The body is read (up to the limit) before the app runs and replayed to it, so an
    oversized chunked upload never reaches a handler half-read.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await self._too_large(send)
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break  # client went away; let the app see the disconnect
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _too_large(self, send: Send) -> None:
        body = b'{"detail":"request body larger than %d bytes"}' % self.max_bytes
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


MAX_ECHOED_INPUT_CHARS = 200


def _echoable(value: Any) -> Any:
    """The part of an invalid input worth echoing: short JSON scalars only."""
    if value is None or isinstance(value, bool | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return value[:MAX_ECHOED_INPUT_CHARS]
    return None


async def database_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """503 with Retry-After while the database cannot be reached (not a 500: nothing is
    wrong with the request, and cycle results wait in the spool meanwhile)."""
    logger.warning(
        "%s %s: database unavailable: %s",
        request.method,
        request.url.path,
        str(exc).splitlines()[0][:200],
    )
    return JSONResponse({"detail": DATABASE_AWAY}, status_code=503, headers={"Retry-After": "30"})


async def validation_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """422 naming each field and reason; never fails on inputs JSON cannot carry (inf, bytes).

    FastAPI's default handler echoes the raw input, so a body like ``{"comment": 1e999}``
    (parsed as inf) would crash the error response itself into a 500. FastAPI also parses
    a JSON body before it runs the key dependency, so malformed JSON is checked for a live
    key here: without one the answer is 401, as for every other request.
    """
    assert isinstance(exc, RequestValidationError)
    if any(error.get("type") == "json_invalid" for error in exc.errors()):
        retry = auth_retry_after(request)
        if retry is not None:
            return JSONResponse({"detail": TOO_MANY_FAILURES}, status_code=429, headers=retry)
        factory = request.app.state.session_factory
        header = request.headers.get("authorization")
        if await run_in_threadpool(key_from_header, factory, header) is None:
            auth_failed(request)
            return JSONResponse(
                {"detail": "missing, unknown or revoked API key"},
                status_code=401,
                headers=CHALLENGE,
            )
    detail = [
        {
            "type": error.get("type", "value_error"),
            "loc": list(error.get("loc", ())),
            "msg": error.get("msg", "invalid value"),
            "input": _echoable(error.get("input")),
        }
        for error in exc.errors()
    ]
    return JSONResponse({"detail": detail}, status_code=422)


_FASTAPI_BODY_ERROR = "There was an error parsing the body"


async def http_error_handler(request: Request, exc: Exception) -> Response:
    """FastAPI's own 400 for a body it cannot decode (not UTF-8, nested too deep) becomes the
    422 naming `body` that every other unusable body gets; other HTTP errors pass unchanged."""
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 400 and exc.detail == _FASTAPI_BODY_ERROR:
        error = {
            "type": "json_invalid",
            "loc": ("body",),
            "msg": "the body is not JSON in UTF-8 (or nests too deep)",
            "input": None,
        }
        return await validation_error_handler(request, RequestValidationError([error]))
    return await http_exception_handler(request, exc)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def create_app(
    session_factory: sessionmaker[Session],
    *,
    cursor_key: bytes,
    monitor: MonitorService | None = None,
    data_dir: Path | None = None,
    tower_id: str = "",
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    auth_failure_limit: AuthFailureLimit | None = AuthFailureLimit(),  # noqa: B008 (frozen)
) -> FastAPI:
    """Build the API app over a session factory; cursor_key signs pagination cursors.

    monitor is the running daemon (None: an API over the database only, whose daemon routes
    answer 503); data_dir holds snapshots and reference frames (paths in rows are relative
    to it). auth_failure_limit bounds failed authentications per client address (None: off).
    """
    if len(cursor_key) < 16:
        raise ValueError("cursor_key must have at least 16 bytes")
    if max_body_bytes < 1:
        raise ValueError(f"max_body_bytes must be positive, got {max_body_bytes}")
    app = FastAPI(
        title="towerwatch",
        summary="Clearance alarms of a transmission tower's stereo monitor",
        version="1",
    )
    app.state.session_factory = session_factory
    app.state.read_cache = ReadCache(session_factory)
    app.state.key_memory = KeyMemory()
    app.state.auth_limiter = (
        AuthFailureLimiter(auth_failure_limit) if auth_failure_limit is not None else None
    )
    app.state.cursor_key = cursor_key
    app.state.monitor = monitor
    app.state.data_dir = data_dir
    app.state.tower_id = tower_id
    app.state.started_at = utcnow()
    app.state.metrics_registry = build_registry(session_factory, monitor, app.state.read_cache)
    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(StarletteHTTPException, http_error_handler)
    app.add_exception_handler(OperationalError, database_error_handler)
    app.add_exception_handler(InterfaceError, database_error_handler)

    @app.get("/healthz", tags=["health"])
    def healthz() -> Health:
        """Liveness: the process answers (no authentication)."""
        return Health()

    for module in (alarms, status, cycles, flags, calibrations, admin):
        app.include_router(module.router, prefix=API_PREFIX, responses=AUTH_RESPONSES)
    app.include_router(metrics.router, responses=AUTH_RESPONSES)
    return app
