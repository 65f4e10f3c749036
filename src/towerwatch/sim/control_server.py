"""JSON control endpoint of the simulated pair: inspect state, move obstacles, flip faults.

    GET    /state                          cameras (pose, faults) and obstacles
    POST   /cameras/{left|right}/faults    {"stream_drop": true, ...}
    PUT    /scene/obstacles/{name}         {"foot_gcs": [x, y, z], "height_m": h, "kind": ..}
    DELETE /scene/obstacles/{name}

Loopback test tooling only: it has no authentication, so it binds where the cameras do.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import asdict
from http.server import BaseHTTPRequestHandler
from typing import TYPE_CHECKING, Any

from towerwatch.sim.http_server import QuietThreadingHTTPServer
from towerwatch.sim.scene import Obstacle, build_dataclass

if TYPE_CHECKING:
    from towerwatch.sim.cameras import SimulatedPair

logger = logging.getLogger(__name__)

_MAX_BODY = 64 * 1024


def _plain(value: Any) -> Any:
    """numpy scalars (the PTZ model's times and angles) as Python values for JSON."""
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


class _Handler(BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (stdlib signature)
        logger.debug("sim control: %s", format % args)

    def _answer(self, code: int, body: Any) -> None:
        raw = json.dumps(body, default=_plain).encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(raw)))
        self.end_headers()
        self.wfile.write(raw)

    def _body(self) -> Any:
        n = int(self.headers.get("Content-Length") or 0)
        if n > _MAX_BODY:
            raise ValueError(f"body over {_MAX_BODY} bytes")
        return json.loads(self.rfile.read(n) or b"{}")

    def _parts(self) -> list[str]:
        return [p for p in self.path.split("?")[0].split("/") if p]

    def do_GET(self) -> None:  # noqa: N802 (stdlib name)
        if self._parts() == ["state"]:
            self._answer(200, self.server.pair_state())
        else:
            self._answer(404, {"error": f"no route {self.path}"})

    def do_POST(self) -> None:  # noqa: N802
        parts = self._parts()
        pair = self.server.pair
        if len(parts) == 3 and parts[0] == "cameras" and parts[2] == "faults":
            cam = pair.cameras.get(parts[1])
            if cam is None:
                self._answer(404, {"error": f"no camera {parts[1]!r}"})
                return
            try:
                cam.faults.update(self._body())
            except (ValueError, TypeError) as exc:
                self._answer(422, {"error": str(exc)})
                return
            logger.info("sim %s: faults now %s", parts[1], cam.faults.snapshot())
            self._answer(200, cam.faults.snapshot())
        else:
            self._answer(404, {"error": f"no route {self.path}"})

    def do_PUT(self) -> None:  # noqa: N802
        parts = self._parts()
        if len(parts) == 3 and parts[:2] == ["scene", "obstacles"]:
            try:
                body = self._body()
                if not isinstance(body, dict):
                    raise ValueError("expected a JSON object")
                obstacle = build_dataclass(Obstacle, {**body, "name": parts[2]})
            except (ValueError, TypeError, KeyError) as exc:
                self._answer(422, {"error": str(exc)})
                return
            self.server.pair.put_obstacle(obstacle)
            self._answer(200, asdict(obstacle))
        else:
            self._answer(404, {"error": f"no route {self.path}"})

    def do_DELETE(self) -> None:  # noqa: N802
        parts = self._parts()
        if len(parts) == 3 and parts[:2] == ["scene", "obstacles"]:
            if self.server.pair.remove_obstacle(parts[2]):
                self._answer(200, {"removed": parts[2]})
            else:
                self._answer(404, {"error": f"no obstacle {parts[2]!r}"})
        else:
            self._answer(404, {"error": f"no route {self.path}"})


class _Server(QuietThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, addr: tuple[str, int], pair: SimulatedPair) -> None:
        super().__init__(addr, _Handler)
        self.pair = pair

    def pair_state(self) -> dict[str, Any]:
        cams = {}
        for side, cam in self.pair.cameras.items():
            pos = cam.ptz.position()
            cams[side] = {
                "position": asdict(pos),
                "moving": bool(cam.ptz.moving()),
                "faults": cam.faults.snapshot(),
            }
        return {"cameras": cams, "obstacles": [asdict(o) for o in self.pair.scene.obstacles]}


class ControlServer:
    """The control endpoint, served from a background thread."""

    def __init__(self, host: str, port: int, pair: SimulatedPair) -> None:
        self._httpd = _Server((host, port), pair)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        """Base URL of the endpoint."""
        host = str(self._httpd.server_address[0])
        return f"http://{host}:{self._httpd.server_address[1]}"

    def start(self) -> None:
        """Serve in a background thread."""
        self._thread = threading.Thread(
            target=self._httpd.serve_forever, name="sim-control", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the socket."""
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
