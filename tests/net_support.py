"""Loopback ports for tests that start the simulated pair (and a daemon) on real sockets."""

from __future__ import annotations

import socket

import numpy as np

# The simulated pair from its base port: ONVIF +0, ISAPI +1, RTSP +2 per camera (right +10),
# control +20; +40 is free for an API beside it.
SIM_OFFSETS = (0, 1, 2, 10, 11, 12, 20)


def free_base_port(offsets: tuple[int, ...] = SIM_OFFSETS) -> int:
    """A base port whose offsets are all free on 127.0.0.1 now."""
    rng = np.random.default_rng()
    for _ in range(50):
        base = int(rng.integers(20000, 60000))
        socks: list[socket.socket] = []
        try:
            for off in offsets:
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", base + off))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")
