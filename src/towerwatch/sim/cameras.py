"""The simulated camera pair: per camera a PTZ head, a renderer-fed RTSP stream, ISAPI and ONVIF.

`SimulatedPair.start()` brings every endpoint up on loopback ports from `base_port` and returns
once all of them answer; `ready_line()` is the JSON line of CONTRACTS.md. A small JSON control
endpoint changes the scene (obstacles) and flips fault switches while it runs.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.devices.base import DeviceInfo
from towerwatch.geometry.camera import Camera
from towerwatch.sim.control_server import ControlServer
from towerwatch.sim.faults import Faults
from towerwatch.sim.isapi_server import IsapiDeviceInfo, IsapiServer
from towerwatch.sim.onvif_server import OnvifServer
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.ptz_model import SimPreset, SimulatedPTZ
from towerwatch.sim.render import Renderer, camera_key
from towerwatch.sim.rtsp_server import RtspServer
from towerwatch.sim.scene import CameraSpec, Obstacle, Scene
from towerwatch.sim.weather import fog, rain

logger = logging.getLogger(__name__)

STREAM_PATH = "/Streaming/Channels/101"
# Port layout from base_port: per camera ONVIF +0, ISAPI +1, RTSP +2 (right camera +10);
# the control endpoint is base_port + 20.
PORT_STEP = 10
# While a new pose is painted, how often the stream looks where the head points now.
_REPOSE_POLL_S = 0.05


@dataclass
class _SceneBox:
    """The current scene and its renderer, swapped atomically when the scene changes."""

    scene: Scene
    renderer: Renderer
    lock: threading.Lock = field(default_factory=threading.Lock)

    def set_scene(self, scene: Scene) -> None:
        renderer = self.renderer.with_scene(scene)  # reuses the painted ground
        with self.lock:
            self.scene, self.renderer = scene, renderer


class SimulatedCamera:
    """One simulated dome: PTZ head, faults, and its three servers."""

    def __init__(
        self,
        side: str,
        spec: CameraSpec,
        box: _SceneBox,
        host: str,
        base_port: int,
        username: str,
        password: str,
        seed: int,
        fps: float,
        jpeg_quality: int = 85,
    ) -> None:
        self.side = side
        self.spec = spec
        self.faults = Faults()
        self._box = box
        self._paint_lock = threading.Lock()
        self._paints: dict[tuple[int, bytes], threading.Event] = {}
        self._rng = np.random.default_rng([seed, 0 if side == "left" else 1])
        home = preset_position(spec)
        self.ptz = SimulatedPTZ(
            home,
            [SimPreset("1", "calibrated view", home)],
            self.faults,
            np.random.default_rng([seed, 10 if side == "left" else 11]),
        )
        self.username, self.password = username, password
        self.rtsp = RtspServer(
            host,
            base_port + 2,
            self.frame,
            self.faults,
            fps=fps,
            jpeg_quality=jpeg_quality,
            credentials=(username, password),
            path=STREAM_PATH,
            name=f"sim-{side}",
        )
        serial = f"DS-2DE4220IW-D20190101SIM{side.upper()}"
        info = DeviceInfo(
            "HIKVISION", "DS-2DE4220IW-D", "V5.5.0 build 170725", serial, f"sim-{side}"
        )
        self.isapi = IsapiServer(
            host,
            base_port + 1,
            self.ptz,
            self.faults,
            self.snapshot_jpeg,
            username,
            password,
            device_info=IsapiDeviceInfo(serial_number=serial),
            name=f"sim-{side}",
            rtsp_port=base_port + 2,
        )
        self.onvif = OnvifServer(
            host,
            base_port,
            self.ptz,
            self.faults,
            username,
            password,
            stream_uri=f"rtsp://{host}:{base_port + 2}{STREAM_PATH}"
            "?transportmode=unicast&profile=Profile_1",
            snapshot_uri=f"{self.isapi.base_url}/ISAPI/Streaming/channels/101/picture",
            device_info=info,
            name=f"sim-{side}",
            snapshot_jpeg=self.snapshot_jpeg,
        )

    def frame(self) -> NDArray[np.uint8]:
        """The picture the dome sees now (BGR), in fog and rain when their switches are on."""
        image = self._scene_frame()
        density, drops = self.faults.fog_density, self.faults.rain_drops
        if density > 0.0:
            image = fog(image, self._rng, density)
        return rain(image, self._rng, drops) if drops > 0 else image

    def _scene_frame(self) -> NDArray[np.uint8]:
        """The rendered picture of the scene at the head's pose (BGR).

        A rest pose's first full frame is painted on a worker thread (about 1 s, 8-25 s on two
        loaded cores) and the stream waits for it, as a dome's first frame after a move is
        late; but when the head moves on meanwhile, the picture follows the head (a draft
        while it moves, the cached frame where it rests). Painting on this thread sent the
        pose the head had left seconds after it left: after a preset drift ended, the daemon
        saw the drifted view, or no frame at all, for cycles (issue 6).
        """
        while True:
            cam = camera_at(self.spec, self.ptz.position())
            with self._box.lock:
                renderer = self._box.renderer
            # While the head moves every frame is a new pose: a cheap draft, not a full render.
            moving = self.ptz.moving()
            if moving or renderer.has_frame(cam):
                return renderer.render(cam, rng=self._rng, draft=moving)
            if self._painting(renderer, cam).wait(_REPOSE_POLL_S) and not renderer.has_frame(cam):
                # The paint failed: paint here, so that the stream counts and logs the error.
                return renderer.render(cam, rng=self._rng)

    def _painting(self, renderer: Renderer, cam: Camera) -> threading.Event:
        """The paint of cam's full frame in flight (started here if none is); set when done."""
        key = (id(renderer), camera_key(cam))
        with self._paint_lock:
            done = self._paints.get(key)
            if done is not None:
                return done
            done = self._paints[key] = threading.Event()

        def paint() -> None:
            try:
                renderer.static_frame(cam)
            finally:
                with self._paint_lock:
                    self._paints.pop(key, None)
                done.set()

        threading.Thread(target=paint, name=f"paint-{self.side}", daemon=True).start()
        return done

    def snapshot_jpeg(self) -> bytes:
        """One JPEG of the current view."""
        ok, buf = cv2.imencode(".jpg", self.frame(), [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return bytes(buf.tobytes())

    def start(self) -> None:
        """Start the three servers."""
        self.rtsp.start()
        self.isapi.start()
        self.onvif.start()

    def stop(self) -> None:
        """Stop the three servers."""
        for server in (self.onvif, self.isapi, self.rtsp):
            server.stop()

    def endpoints(self) -> dict[str, Any]:
        """The camera's part of the ready line."""
        return {
            "onvif": self.onvif.device_service_url,
            "isapi": self.isapi.base_url,
            "rtsp": self.rtsp.url,
            "username": self.username,
            "password": self.password,
        }


class SimulatedPair:
    """Both simulated domes of a scene, plus the control endpoint."""

    def __init__(
        self,
        scene: Scene,
        host: str = "127.0.0.1",
        base_port: int = 18000,
        username: str = "admin",
        password: str = "sim-Passw0rd",
        seed: int = 0,
        fps: float = 10.0,
        jpeg_quality: int = 85,  # the RTSP stream's (a camera's main stream: 85-95)
    ) -> None:
        self._box = _SceneBox(scene, Renderer(scene))
        self.cameras = {
            side: SimulatedCamera(
                side,
                spec,
                self._box,
                host,
                base_port + k * PORT_STEP,
                username,
                password,
                seed,
                fps,
                jpeg_quality,
            )
            for k, (side, spec) in enumerate((("left", scene.left), ("right", scene.right)))
        }
        self.control = ControlServer(host, base_port + 2 * PORT_STEP, self)

    @property
    def scene(self) -> Scene:
        """The scene as it is now."""
        return self._box.scene

    def set_scene(self, scene: Scene) -> None:
        """Replace the whole scene (same cameras): poles taken away after a calibration."""
        if (scene.left, scene.right) != (self.scene.left, self.scene.right):
            raise ValueError("set_scene keeps the cameras: the new scene has other ones")
        self._box.set_scene(scene)

    def put_obstacle(self, obstacle: Obstacle) -> None:
        """Add an obstacle, or replace the one with its name."""
        others = tuple(o for o in self.scene.obstacles if o.name != obstacle.name)
        self._box.set_scene(replace(self.scene, obstacles=(*others, obstacle)))
        logger.info("sim scene: obstacle %s at %s", obstacle.name, obstacle.foot_gcs)

    def remove_obstacle(self, name: str) -> bool:
        """Remove an obstacle by name; False when there was none."""
        kept = tuple(o for o in self.scene.obstacles if o.name != name)
        if len(kept) == len(self.scene.obstacles):
            return False
        self._box.set_scene(replace(self.scene, obstacles=kept))
        return True

    def start(self) -> None:
        """Start every endpoint; stops what started if one fails."""
        started: list[Any] = []
        try:
            for cam in self.cameras.values():
                cam.start()
                started.append(cam)
            self.control.start()
        except BaseException:
            for cam in started:
                cam.stop()
            raise

    def stop(self) -> None:
        """Stop every endpoint."""
        self.control.stop()
        for cam in self.cameras.values():
            cam.stop()

    def ready_line(self) -> dict[str, Any]:
        """The JSON object `towerwatch sim-cameras` prints once everything answers."""
        return {
            "cameras": {side: cam.endpoints() for side, cam in self.cameras.items()},
            "control": self.control.url,
        }
