"""Short-lived in-process caches of the hot read path: API keys by digest, and the answers
of the read routes (alarm pages and details, cycle pages, calibrations, the database part of
/status and /metrics).

Entries live at most ``ttl_s`` (1 s): a key revoked or a row written by another process is
seen within that. Every write through this process's session factory (cycles, alarms, acks,
calibrations, key revocation; ORM flushes and bulk UPDATE/DELETE alike) bumps a generation
that drops every entry at once, so read-your-writes holds. The one write that does not is a
key's throttled ``last_used`` stamp, which no cached answer shows.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel
from sqlalchemy import event, inspect
from sqlalchemy.orm import ORMExecuteState, Session, sessionmaker

from towerwatch.storage.models import ApiKey

DEFAULT_TTL_S = 1.0
MAX_ENTRIES = 1024


class ReadCache:
    """A TTL cache dropped whole when this process commits a change to the database."""

    def __init__(
        self, session_factory: sessionmaker[Session], ttl_s: float = DEFAULT_TTL_S
    ) -> None:
        self.ttl_s = ttl_s
        self.generation = 0
        self._entries: dict[Any, tuple[int, float, Any]] = {}
        self._lock = threading.Lock()
        self._pending: dict[Any, asyncio.Future[Any]] = {}
        self.hits = 0
        self.misses = 0
        event.listen(session_factory, "after_flush", self._after_flush)
        event.listen(session_factory, "after_commit", self._after_commit)
        event.listen(session_factory, "do_orm_execute", self._on_execute)
        event.listen(session_factory, "after_bulk_update", self._after_bulk)
        event.listen(session_factory, "after_bulk_delete", self._after_bulk)

    @staticmethod
    def _after_flush(session: Session, _ctx: Any) -> None:
        for obj in (*session.new, *session.dirty, *session.deleted):
            if not (isinstance(obj, ApiKey) and _only_last_used(obj)):
                session.info["readcache_stale"] = True
                return

    @staticmethod
    def _on_execute(state: ORMExecuteState) -> None:
        """Bulk INSERT/UPDATE/DELETE statements (retention, alarm links) write too."""
        if state.is_insert or state.is_update or state.is_delete:
            state.session.info["readcache_stale"] = True

    @staticmethod
    def _after_bulk(context: Any) -> None:
        context.session.info["readcache_stale"] = True

    def _after_commit(self, session: Session) -> None:
        if session.info.pop("readcache_stale", False):
            with self._lock:
                self.generation += 1
                self._entries.clear()

    async def fetch(self, key: Any, compute: Callable[[], Awaitable[Any]]) -> Any:
        """The cached value of key, else compute() once for every concurrent caller (None is
        returned and not cached)."""
        value = self.get(key)
        if value is not None:
            self.hits += 1
            return value
        self.misses += 1
        pending = self._pending.get(key)
        if pending is not None:
            return await asyncio.shield(pending)
        generation = self.generation
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._pending[key] = future
        try:
            value = await compute()
        except BaseException as exc:
            future.set_exception(exc)
            future.exception()  # retrieved: no "never retrieved" warning without waiters
            raise
        else:
            future.set_result(value)
        finally:
            del self._pending[key]
        if value is not None:
            self.put(key, value, generation)
        return value

    def get(self, key: Any) -> Any | None:
        """The cached value of key, or None when absent, expired or from an older generation."""
        entry = self._entries.get(key)
        if entry is None:
            return None
        generation, expires, value = entry
        if generation != self.generation or time.monotonic() > expires:
            return None
        return value

    def put(self, key: Any, value: Any, generation: int) -> None:
        """Store value computed under `generation` (read before the database was asked)."""
        with self._lock:
            if generation != self.generation:
                return  # a write landed meanwhile: the value may be stale already
            if len(self._entries) >= MAX_ENTRIES:
                self._entries.clear()
            self._entries[key] = (generation, time.monotonic() + self.ttl_s, value)


def _only_last_used(key: ApiKey) -> bool:
    """Whether the key's pending change is only its (throttled) last-used time."""
    state = inspect(key)
    changed = {a.key for a in state.attrs if a.history.has_changes()}
    return changed <= {"last_used"}


class KeyMemory:
    """Keys verified lately, to keep answering while the database is away (stale-if-error).

    Only a key the database confirmed within `max_age_s` is honoured, and only when the
    database cannot be asked: no key can be revoked meanwhile, since revoking needs it.

    >>> now = [0.0]
    >>> mem = KeyMemory(max_age_s=60.0, clock=lambda: now[0])
    >>> mem.remember("token", "key-row"); mem.recall("token")
    'key-row'
    >>> now[0] = 61.0
    >>> mem.recall("token") is None
    True
    """

    def __init__(
        self,
        max_age_s: float = 900.0,
        max_keys: int = MAX_ENTRIES,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_age_s = max_age_s
        self._max = max_keys
        self._clock = clock
        self._seen: dict[str, tuple[float, Any]] = {}
        self._lock = threading.Lock()

    def remember(self, token: str, key: Any) -> None:
        """Note that the database confirmed `key` for `token` now."""
        with self._lock:
            self._seen.pop(token, None)
            self._seen[token] = (self._clock(), key)
            while len(self._seen) > self._max:
                self._seen.pop(next(iter(self._seen)))

    def recall(self, token: str) -> Any:
        """The key confirmed for `token` within max_age_s, else None."""
        with self._lock:
            seen = self._seen.get(token)
        if seen is None or self._clock() - seen[0] > self.max_age_s:
            return None
        return seen[1]


async def cached_json(
    cache: ReadCache,
    factory: sessionmaker[Session],
    key: Any,
    read: Callable[[Session], BaseModel | None],
) -> bytes | None:
    """The JSON of the model read(session) answers, from the cache or else read in one short
    transaction and encoded in one worker thread; None (not cached) when read answers None."""

    def compute() -> bytes | None:
        with factory.begin() as session:
            model = read(session)
            return None if model is None else model.__pydantic_serializer__.to_json(model)

    body: bytes | None = await cache.fetch(key, lambda: run_in_threadpool(compute))
    return body
