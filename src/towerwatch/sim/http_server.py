"""The simulators' HTTP server base: a client that hangs up mid-request is logged, not dumped."""

from __future__ import annotations

import logging
import sys
from http.server import ThreadingHTTPServer
from typing import Any

logger = logging.getLogger(__name__)


class QuietThreadingHTTPServer(ThreadingHTTPServer):
    """ThreadingHTTPServer whose connection resets (a client killed or timed out) are one
    debug line instead of a traceback on stderr; other handler errors are still logged."""

    def handle_error(self, request: Any, client_address: Any) -> None:  # noqa: ARG002
        exc = sys.exc_info()[1]
        if isinstance(exc, ConnectionError | TimeoutError):
            logger.debug("client %s went away: %s", client_address, exc)
            return
        logger.exception("request from %s failed", client_address)
