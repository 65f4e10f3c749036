"""Failed-authentication rate limit: a token bucket of failures per client address.

Every 401 (missing, unknown or revoked key) spends one token of the caller's address; tokens
come back at `per_minute`. An address with no token left gets 429 with Retry-After on every
route that needs a key, before its key is looked up, until a token has come back: guessing
keys costs time, and a flood of bad keys costs no database work. Keys are 128-bit random
tokens, so this is about load and log noise, not about making guessing feasible.

Behind a reverse proxy every caller has the proxy's address, so the limit applies to all of
them at once: limit failed requests at the proxy as well.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class AuthFailureLimit:
    """How many failed authentications an address may make at once, and how fast it earns more."""

    burst: int = 30
    per_minute: float = 30.0

    def __post_init__(self) -> None:
        if self.burst < 1:
            raise ValueError(f"burst must be at least 1, got {self.burst}")
        if not (math.isfinite(self.per_minute) and self.per_minute > 0):
            raise ValueError(f"per_minute must be a positive number, got {self.per_minute}")


class AuthFailureLimiter:
    """Token buckets of failed authentications per address, bounded in the addresses kept.

    >>> now = [0.0]
    >>> lim = AuthFailureLimiter(AuthFailureLimit(burst=2, per_minute=60), clock=lambda: now[0])
    >>> lim.failed("a"); lim.failed("a")
    >>> lim.retry_after_s("a"), lim.retry_after_s("b")
    (1.0, None)
    >>> now[0] = 1.0
    >>> lim.retry_after_s("a") is None
    True
    """

    def __init__(
        self,
        limit: AuthFailureLimit | None = None,
        clock: Callable[[], float] = time.monotonic,
        max_addresses: int = 10_000,
    ) -> None:
        self.limit = limit if limit is not None else AuthFailureLimit()
        self._clock = clock
        self._max = max_addresses
        self._rate_per_s = self.limit.per_minute / 60.0
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # tokens, at
        self._lock = threading.Lock()

    def _tokens(self, address: str, now: float) -> float:
        tokens, at = self._buckets.get(address, (float(self.limit.burst), now))
        return min(float(self.limit.burst), tokens + (now - at) * self._rate_per_s)

    def retry_after_s(self, address: str) -> float | None:
        """Seconds until `address` may try again, or None when it may try now."""
        with self._lock:
            if address not in self._buckets:
                return None
            tokens = self._tokens(address, self._clock())
        return None if tokens >= 1.0 else (1.0 - tokens) / self._rate_per_s

    def failed(self, address: str) -> None:
        """Spend one token of `address` for a failed authentication."""
        with self._lock:
            now = self._clock()
            tokens = self._tokens(address, now)
            self._buckets[address] = (max(tokens - 1.0, 0.0), now)
            self._buckets.move_to_end(address)
            while len(self._buckets) > self._max:  # forget the longest-quiet address
                self._buckets.popitem(last=False)
