"""Loopback RTSP fixtures: simulated servers with a frame-counter pattern, and readers on them."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import pytest
from rtsp_helpers import CounterSource

from towerwatch.capture.rtsp_reader import RtspReader
from towerwatch.sim.faults import Faults
from towerwatch.sim.rtsp_server import RtspServer


@pytest.fixture
def serve() -> Iterator[Callable[..., RtspServer]]:
    """Start simulated RTSP servers on free loopback ports; all are stopped afterwards."""
    servers: list[RtspServer] = []

    def start(source: Callable[[], np.ndarray] | None = None, **kw: object) -> RtspServer:
        kw.setdefault("faults", Faults())
        src = source if source is not None else CounterSource(640, 360)
        server = RtspServer("127.0.0.1", 0, src, **kw)  # type: ignore[arg-type]
        servers.append(server.start())
        return server

    yield start
    for s in servers:
        s.stop()


@pytest.fixture
def read() -> Iterator[Callable[..., RtspReader]]:
    """Start readers with short test timeouts; all are stopped afterwards."""
    readers: list[RtspReader] = []

    def start(name: str, url: str, **kw: object) -> RtspReader:
        opts: dict[str, object] = {
            "open_timeout_s": 2.0,
            "read_timeout_s": 1.5,
            "stall_after_s": 0.6,
            "frozen_after_s": 0.8,
            "backoff_min_s": 0.2,
            "backoff_max_s": 1.0,
        }
        opts.update(kw)
        reader = RtspReader(name, url, **opts)  # type: ignore[arg-type]
        readers.append(reader.start())
        return reader

    yield start
    for r in readers:
        r.stop()
