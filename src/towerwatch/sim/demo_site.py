"""The demo site around a simulated pair: its tower config, its pole survey, its crane drive.

`towerwatch demo` writes `demo_config(...)` as TOML for the user to read and reuse, surveys
the scene's calibration poles where the heads stand (as field staff would, from frames taken at
the calibration preset), and drives the parked crane into the corridor on a timer.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from towerwatch.formats.calibration_file import calibration_to_dict
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.survey import Survey, SurveyPoint
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.observe import pole_markers
from towerwatch.sim.optics import camera_at
from towerwatch.sim.scene import Scene

logger = logging.getLogger(__name__)

DEMO_VIEW = "span-ahead"
CRANE = "crane"
CRANE_TARGET_FOOT_GCS = (-24.0, 250.0, 0.0)  # its jib then reaches over phase A


def demo_config(
    scene: Scene, pair: SimulatedPair, data_dir: Path, api_port: int, interval_s: float = 15.0
) -> dict[str, Any]:
    """The tower config (TOML-shaped dict) of the demo: the pair's ports, the scene's line."""
    cams = {}
    for side, protocol in (("left", "onvif"), ("right", "isapi")):
        ends = pair.cameras[side].endpoints()
        onvif, isapi = urlsplit(ends["onvif"]), urlsplit(ends["isapi"])
        cams[side] = {
            "host": onvif.hostname,
            "onvif_port": onvif.port,
            "isapi_port": isapi.port,
            "rtsp_url": ends["rtsp"],
            "username": ends["username"],
            "password": ends["password"],  # the simulator's public default
            "ptz_protocol": protocol,  # one dome over each protocol
            # where the dome hangs, as staff would tape it: nominal cameras for proposals
            "mount": {
                "position_gcs": [float(v) for v in getattr(scene, side).position_gcs],
                "pan_zero_deg": float(getattr(scene, side).pan_zero_deg),
                "roll_deg": float(getattr(scene, side).roll_deg),
            },
        }
    return {
        "tower_id": "demo-220kV-T001",
        "line_voltage_kv": 220.0,
        "data_dir": str(data_dir),
        "log_level": "INFO",
        "cameras": {"max_skew_s": 0.1, **cams},
        "views": [
            {
                "name": DEMO_VIEW,
                "left_preset_id": "1",
                "right_preset_id": "1",
                "interval_s": interval_s,
                "corridor_near_m": 60.0,
                "corridor_far_m": 400.0,
            }
        ],
        "schedule": {"jitter_s": 1.0, "misfire_grace_s": 30.0, "health_interval_s": 15.0},
        "conductors": [
            {
                "name": c.name,
                "A_gcs": list(c.A_gcs),
                "B_gcs": list(c.B_gcs),
                "sag_m": c.sag_m,
            }
            for c in scene.conductors
        ],
        "thresholds": {"voltage_class_kv": 220},
        "storage": {"retention_days": 7, "snapshot_retention_days": 7},
        "api": {"host": "127.0.0.1", "port": api_port},
    }


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"TOML cannot hold {value}")
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def to_toml(data: Mapping[str, Any], _prefix: str = "") -> str:
    """TOML text of a dict of scalars, lists, tables and arrays of tables.

    >>> print(to_toml({"a": 1, "t": {"b": "x"}, "v": [{"n": 2.5}]}), end="")
    a = 1
    <BLANKLINE>
    [t]
    b = "x"
    <BLANKLINE>
    [[v]]
    n = 2.5
    """
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict | list) or _plain(v)}
    lines = [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    out = "\n".join(lines) + ("\n" if lines else "")
    for key, value in data.items():
        if key in scalars:
            continue
        name = f"{_prefix}{key}"
        if isinstance(value, dict):
            out += f"\n[{name}]\n" + to_toml(value, f"{name}.")
        else:
            for item in value:
                out += f"\n[[{name}]]\n" + to_toml(item, f"{name}.")
    return out


def _plain(value: Any) -> bool:
    """A list of scalars (an inline TOML array), not an array of tables."""
    return isinstance(value, list) and not any(isinstance(v, dict) for v in value)


def survey_where_heads_stand(
    pair: SimulatedPair, rng: np.random.Generator, sigma_px: float = 0.2
) -> Survey:
    """The scene's pole survey as seen from the heads' current poses, pixels with noise sigma_px.

    sigma_px 0.2 stands for subpixel marker centroids (the paper clicked at about 0.5-1 px).
    """
    cams = {side: camera_at(cam.spec, cam.ptz.position()) for side, cam in pair.cameras.items()}
    return survey_seen_by(pair.scene, cams["left"], cams["right"], rng, sigma_px)


def survey_request(pair: SimulatedPair) -> tuple[dict[str, Any], dict[str, Any]]:
    """What staff send to propose a survey: the surveyed markers (no pixels), and the nominal
    cameras (the PTZ reading with the focal length of its zoom) as a calibration document."""
    scene = pair.scene
    cams = {side: camera_at(cam.spec, cam.ptz.position()) for side, cam in pair.cameras.items()}
    markers = {
        "points": [
            {"id": marker_id, "pole": pole, "xyz": [float(v) for v in X]}
            for marker_id, pole, X in pole_markers(scene)
        ]
    }
    nominal = calibration_to_dict(StereoCalibration(scene.image_size, cams["left"], cams["right"]))
    return markers, nominal


def survey_seen_by(
    scene: Scene, left: Camera, right: Camera, rng: np.random.Generator, sigma_px: float = 0.2
) -> Survey:
    """The scene's pole survey projected by two cameras, pixels with noise sigma_px."""
    w, h = scene.image_size
    points = []
    for marker_id, pole, X in pole_markers(scene):
        uv: dict[str, tuple[float, float] | None] = {}
        for side, cam in (("left", left), ("right", right)):
            uv[side] = None
            if depth_m(cam, X)[0] > 0:
                p = project(cam, X)[0] + rng.normal(0.0, sigma_px, 2)
                if 0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1:
                    uv[side] = (float(p[0]), float(p[1]))
        xyz = (float(X[0]), float(X[1]), float(X[2]))
        points.append(SurveyPoint(marker_id, xyz, uv["left"], uv["right"], pole))
    return Survey(scene.image_size, tuple(points))


class CraneDrive:
    """Drives the scene's crane from where it is parked to a target foot point, in steps."""

    def __init__(
        self,
        pair: SimulatedPair,
        delay_s: float,
        duration_s: float,
        target_foot_gcs: tuple[float, float, float] = CRANE_TARGET_FOOT_GCS,
        step_s: float = 1.0,
    ) -> None:
        crane = next((o for o in pair.scene.obstacles if o.name == CRANE), None)
        if crane is None:
            raise ValueError(f"the scene has no obstacle named {CRANE!r}")
        self._pair = pair
        self._start = np.asarray(crane.foot_gcs, dtype=np.float64)
        self._target = np.asarray(target_foot_gcs, dtype=np.float64)
        self._crane = crane
        self._delay_s, self._duration_s, self._step_s = delay_s, duration_s, step_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-crane", daemon=True)
        self.arrived = threading.Event()

    def start(self) -> CraneDrive:
        """Start the drive in the background."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop driving (the crane stays where it is)."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        if self._stop.wait(self._delay_s):
            return
        logger.info("demo: the crane drives into the corridor")
        steps = max(1, round(self._duration_s / self._step_s))
        for k in range(1, steps + 1):
            foot = self._start + (self._target - self._start) * (k / steps)
            moved = replace(self._crane, foot_gcs=(float(foot[0]), float(foot[1]), float(foot[2])))
            self._pair.put_obstacle(moved)
            if k < steps and self._stop.wait(self._step_s):
                return
        logger.info("demo: the crane stands at %s", tuple(self._target.tolist()))
        self.arrived.set()
