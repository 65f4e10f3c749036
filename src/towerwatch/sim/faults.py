"""Fault switches of one simulated camera, flipped by the control endpoint or by tests."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, fields
from typing import Any


@dataclass
class Faults:
    """What is wrong with a simulated camera right now (all off by default)."""

    stream_drop: bool = False  # RTSP: close sessions and refuse new ones
    stream_stall: bool = False  # RTSP: keep the session, send nothing
    frozen_frame: bool = False  # RTSP: keep sending the same picture
    auth_fail: bool = False  # ONVIF/ISAPI/RTSP: refuse every credential
    slow_response_s: float = 0.0  # ONVIF/ISAPI: delay each answer
    ptz_fail: bool = False  # ONVIF/ISAPI: PTZ calls answer with a device error
    preset_drift_deg: tuple[float, float] = (0.0, 0.0)  # added to every preset landing
    clock_offset_s: float = 0.0  # the camera's clock runs this far from UTC
    stale_move_status: bool = True  # like Hikvision: MoveStatus stays IDLE during a goto
    rain_drops: int = 0  # weather: streaks of rain over every frame (400 light, 2500 heavy)
    fog_density: float = 0.0  # weather: a fog veil over every frame (0 clear .. 1 opaque)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def update(self, changes: dict[str, Any]) -> None:
        """Apply {name: value}; ValueError names an unknown switch."""
        names = {f.name for f in fields(self) if not f.name.startswith("_")}
        unknown = set(changes) - names
        if unknown:
            raise ValueError(f"unknown fault switches {sorted(unknown)}; known: {sorted(names)}")
        with self._lock:
            for k, v in changes.items():
                if k == "preset_drift_deg":
                    v = (float(v[0]), float(v[1]))
                if k == "fog_density" and not 0.0 <= float(v) <= 1.0:
                    raise ValueError(f"fog_density must be in [0, 1], got {v}")
                setattr(self, k, v)

    def snapshot(self) -> dict[str, Any]:
        """The switches as plain data."""
        with self._lock:
            return {
                f.name: getattr(self, f.name) for f in fields(self) if not f.name.startswith("_")
            }
