"""A tiny sd_notify(3): tell systemd we are ready, alive or stopping, over $NOTIFY_SOCKET.

No dependency: one datagram on an AF_UNIX socket per message. Outside systemd (no
$NOTIFY_SOCKET) every call does nothing and answers False. A socket name starting with '@' is
in the abstract namespace (its first byte becomes NUL), as sd_notify does.

>>> Notifier(socket_path=None).notify("READY=1")
False
"""

from __future__ import annotations

import logging
import os
import socket
import threading
from collections.abc import Mapping

logger = logging.getLogger(__name__)

NOTIFY_SOCKET_ENV = "NOTIFY_SOCKET"
WATCHDOG_USEC_ENV = "WATCHDOG_USEC"
WATCHDOG_PID_ENV = "WATCHDOG_PID"


def socket_address(path: str) -> str | bytes:
    """The address to send to: a path, or NUL + name for an abstract '@name' socket.

    >>> socket_address("@/org/freedesktop/systemd1/notify")
    b'\\x00/org/freedesktop/systemd1/notify'
    >>> socket_address("/run/systemd/notify")
    '/run/systemd/notify'
    """
    if path.startswith("@"):
        return b"\0" + path[1:].encode("utf-8")
    return path


def watchdog_interval_s(
    env: Mapping[str, str] = os.environ, pid: int | None = None
) -> float | None:
    """Half of $WATCHDOG_USEC in seconds when the watchdog is on for this process, else None.

    >>> watchdog_interval_s({"WATCHDOG_USEC": "20000000"})
    10.0
    >>> watchdog_interval_s({"WATCHDOG_USEC": "20000000", "WATCHDOG_PID": "1"}, pid=2) is None
    True
    """
    raw = env.get(WATCHDOG_USEC_ENV, "")
    try:
        usec = int(raw)
    except ValueError:
        return None
    if usec <= 0:
        return None
    owner = env.get(WATCHDOG_PID_ENV)
    if owner:
        try:
            if int(owner) != (os.getpid() if pid is None else pid):
                return None  # the watchdog belongs to another process (e.g. a parent)
        except ValueError:
            return None
    return usec / 2e6


class Notifier:
    """Sends sd_notify messages; a no-op without a socket. Thread-safe, never raises OSError."""

    def __init__(self, socket_path: str | None = None) -> None:
        self.socket_path = socket_path
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._warned = False

    @classmethod
    def from_environment(cls) -> Notifier:
        """A notifier on $NOTIFY_SOCKET (a no-op one when it is unset)."""
        return cls(os.environ.get(NOTIFY_SOCKET_ENV) or None)

    @property
    def enabled(self) -> bool:
        """Whether there is a socket to notify."""
        return self.socket_path is not None

    def notify(self, message: str) -> bool:
        """Send one message ("READY=1", "STATUS=...", ...); True when it was sent."""
        if self.socket_path is None:
            return False
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                    self._sock.setblocking(False)
                self._sock.sendto(message.encode("utf-8"), socket_address(self.socket_path))
            except OSError as exc:
                if not self._warned:  # a missing or full socket must not stop the daemon
                    logger.warning("sd_notify to %s failed: %s", self.socket_path, exc)
                    self._warned = True
                return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (with a STATUS= line when given)."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> bool:
        """STATUS=<text>: the one-line status `systemctl status` shows."""
        return self.notify(f"STATUS={text}")

    def watchdog(self) -> bool:
        """WATCHDOG=1: we are alive."""
        return self.notify("WATCHDOG=1")

    def stopping(self) -> bool:
        """STOPPING=1: shutdown has begun."""
        return self.notify("STOPPING=1")

    def close(self) -> None:
        """Close the socket (a later notify reopens it)."""
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
