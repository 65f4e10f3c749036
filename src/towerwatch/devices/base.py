"""The one PTZ camera interface that the ONVIF and ISAPI adapters implement.

Poses use the dome's own reporting: `pan_deg` 0..360 clockwise (the dome's azimuth),
`tilt_deg` positive looking down (Hikvision elevation), `zoom` the optical zoom factor (1..20).
Conversion to GCS rotations lives in geometry/ptz.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Protocol


@dataclass(frozen=True)
class PTZPosition:
    """A dome pose: pan and tilt in degrees, zoom factor."""

    pan_deg: float
    tilt_deg: float
    zoom: float = 1.0


@dataclass(frozen=True)
class PTZStatus:
    """What the dome reports: position, whether it says it moves (None: unknown), its clock."""

    position: PTZPosition
    moving: bool | None = None
    utc: datetime | None = None


@dataclass(frozen=True)
class Preset:
    """A stored preset: id (as the device names it), name, position when reported."""

    id: str
    name: str
    position: PTZPosition | None = None


@dataclass(frozen=True)
class DeviceInfo:
    """Identity of a camera."""

    manufacturer: str
    model: str
    firmware: str
    serial: str
    hardware_id: str = ""


class PTZCamera(Protocol):
    """A PTZ dome as the rest of towerwatch sees it. Every call has a timeout."""

    name: str

    def device_info(self) -> DeviceInfo:
        """Manufacturer, model, firmware, serial."""
        ...

    def clock_utc(self) -> datetime:
        """The camera's clock (timezone-aware UTC)."""
        ...

    def presets(self) -> list[Preset]:
        """Stored presets."""
        ...

    def goto_preset(self, preset_id: str) -> None:
        """Start moving to a preset (returns before the move ends)."""
        ...

    def absolute_move(self, position: PTZPosition) -> None:
        """Start moving to an absolute pose."""
        ...

    def status(self) -> PTZStatus:
        """Current pose and move state."""
        ...

    def snapshot_jpeg(self) -> bytes:
        """One JPEG still from the camera's main stream."""
        ...

    def stream_uri(self) -> str:
        """RTSP URI of the main stream (without credentials)."""
        ...
