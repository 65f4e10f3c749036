"""The simulated pair in a child process (`towerwatch sim-cameras`), as `towerwatch demo
--sim-process` drives it: over ISAPI (preset recall) and the control endpoint (pose, crane).

On a tower the domes are separate machines; in one process the simulator's rendering and
RTP packetization would share the daemon's interpreter lock and its cores' time with the
daemon and the API. This stand-in offers what the demo uses of `SimulatedPair`: per camera
`endpoints()`, `spec` and a `ptz` with `goto_preset`, `moving` and `position`; the `scene`,
`put_obstacle`, `start` and `stop`.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from dataclasses import asdict, replace
from typing import Any

import requests
from requests.auth import HTTPDigestAuth

from towerwatch.devices.base import PTZPosition
from towerwatch.sim.scene import CameraSpec, Obstacle, Scene

TIMEOUT_S = 10.0


class _RemotePtz:
    def __init__(self, pair: RemotePair, side: str) -> None:
        self._pair, self._side = pair, side

    def goto_preset(self, preset_id: str) -> None:
        ends = self._pair.endpoints(self._side)
        r = self._pair.http.put(
            f"{ends['isapi']}/ISAPI/PTZCtrl/channels/1/presets/{preset_id}/goto",
            auth=HTTPDigestAuth(ends["username"], ends["password"]),
            timeout=TIMEOUT_S,
        )
        r.raise_for_status()

    def _state(self) -> dict[str, Any]:
        state: dict[str, Any] = self._pair.state()["cameras"][self._side]
        return state

    def moving(self) -> bool:
        return bool(self._state()["moving"])

    def position(self) -> PTZPosition:
        return PTZPosition(**self._state()["position"])


class _RemoteCamera:
    def __init__(self, pair: RemotePair, side: str, spec: CameraSpec) -> None:
        self._pair, self._side, self.spec = pair, side, spec
        self.ptz = _RemotePtz(pair, side)

    def endpoints(self) -> dict[str, Any]:
        return self._pair.endpoints(self._side)


class RemotePair:
    """`towerwatch sim-cameras` in a child process, with the parts of SimulatedPair the demo
    uses. `scene_name` must be a built-in scene or a scene file the child can read."""

    def __init__(self, scene_name: str, scene: Scene, base_port: int, seed: int = 0) -> None:
        self._argv = [
            sys.executable,
            "-m",
            "towerwatch.cli",
            "sim-cameras",
            "--scene",
            scene_name,
            "--base-port",
            str(base_port),
            "--seed",
            str(seed),
        ]
        self._scene = scene
        self._ready: dict[str, Any] | None = None
        self._child: subprocess.Popen[str] | None = None
        self.http = requests.Session()
        self.http.trust_env = False  # loopback: never through a proxy
        self.cameras = {
            side: _RemoteCamera(self, side, spec)
            for side, spec in (("left", scene.left), ("right", scene.right))
        }

    @property
    def scene(self) -> Scene:
        """The scene as this process last set it."""
        return self._scene

    def endpoints(self, side: str) -> dict[str, Any]:
        """One camera's part of the child's ready line."""
        if self._ready is None:
            raise RuntimeError("the simulated pair has not started")
        ends: dict[str, Any] = self._ready["cameras"][side]
        return ends

    def state(self) -> dict[str, Any]:
        """The child's GET /state (poses, faults, obstacles)."""
        assert self._ready is not None
        r = self.http.get(f"{self._ready['control']}/state", timeout=TIMEOUT_S)
        r.raise_for_status()
        state: dict[str, Any] = r.json()
        return state

    def put_obstacle(self, obstacle: Obstacle) -> None:
        """Add an obstacle, or replace the one with its name."""
        assert self._ready is not None
        body = {k: v for k, v in asdict(obstacle).items() if k != "name"}
        r = self.http.put(
            f"{self._ready['control']}/scene/obstacles/{obstacle.name}",
            data=json.dumps(body),
            timeout=TIMEOUT_S,
        )
        r.raise_for_status()
        others = tuple(o for o in self._scene.obstacles if o.name != obstacle.name)
        self._scene = replace(self._scene, obstacles=(*others, obstacle))

    def start(self) -> None:
        """Start the child and wait for its ready line; OSError if it does not start."""
        self._child = subprocess.Popen(self._argv, stdout=subprocess.PIPE, text=True)
        assert self._child.stdout is not None
        line = self._child.stdout.readline()
        if not line:
            code = self._child.wait(timeout=30)
            raise OSError(f"the simulated pair exited ({code}) before its ready line")
        self._ready = json.loads(line)

    def stop(self) -> None:
        """SIGTERM the child, SIGKILL if it lingers."""
        self.http.close()
        if self._child is None or self._child.poll() is not None:
            return
        self._child.send_signal(signal.SIGTERM)
        try:
            self._child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self._child.kill()
            self._child.wait(timeout=10)
