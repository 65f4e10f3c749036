"""What the API may ask of the running daemon: the `MonitorService` protocol and its answers.

The API never talks to devices (DESIGN.md layers); it calls these methods, which the daemon's
runtime (`monitoring.runtime.Monitor`) implements and tests replace with a fake. Everything
crossing this boundary is a small frozen dataclass of plain values.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from towerwatch.geometry.calibration import StereoCalibration
    from towerwatch.monitoring.detector import Candidate


class MonitorError(Exception):
    """A request the daemon cannot carry out; the message says why (no secrets)."""


class UnknownView(MonitorError, LookupError):
    """No view has this name."""


class CycleBusy(MonitorError):
    """The view is in a cycle (or a reference capture) right now."""


class UnknownConductor(MonitorError, LookupError):
    """Marks name a phase the tower's config does not list."""


class NotCalibrated(MonitorError):
    """The view has no usable active calibration; the message says why."""


class CaptureFailed(MonitorError):
    """Reference frames could not be captured (camera offline, not at its preset, ...)."""


class NotAtPresets(CaptureFailed):
    """A dome does not stand at the view's preset: frames taken now belong to another pose."""


@dataclass(frozen=True)
class CameraHealth:
    """One camera as the daemon last saw it."""

    name: str  # "left" / "right"
    online: bool
    stream_state: str  # capture.rtsp_reader.StreamState value: "live", "down", ...
    last_frame_age_s: float | None
    last_error: str | None  # never holds credentials
    checked_at: datetime | None
    pan_deg: float | None = None
    tilt_deg: float | None = None
    zoom: float | None = None


@dataclass(frozen=True)
class ViewRuntime:
    """One view's scheduling state."""

    name: str
    enabled: bool
    interval_s: float
    running: bool  # a cycle or a reference capture holds the view now
    next_run: datetime | None  # aware UTC; None when not scheduled
    pending_flags: int
    # The loaded calibration's update on its reference pair (RelativeOrientation.summary());
    # None while none is loaded or the update is switched off.
    relative_orientation: dict[str, Any] | None = None


@dataclass(frozen=True)
class MonitorStatus:
    """Live state of the daemon (the database part of /status is read from storage)."""

    tower_id: str
    started_at: datetime
    cameras: tuple[CameraHealth, ...]
    views: tuple[ViewRuntime, ...]
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class ReferenceCapture:
    """Frames and poses captured for a calibration's activation, per side ("left", "right")."""

    images: dict[str, NDArray[np.uint8]]  # BGR
    ptz_poses: dict[str, dict[str, float]]  # {"pan_deg", "tilt_deg", "zoom"} as reported
    captured_at: datetime


class MonitorService(Protocol):
    """The daemon, as the API sees it. Methods are blocking and thread-safe."""

    def view_names(self) -> list[str]:
        """Configured views, in config order."""
        ...

    def status(self) -> MonitorStatus:
        """Cameras and views as they are now."""
        ...

    def flag(self, view: str, candidate: Candidate) -> None:
        """Queue an externally flagged point for the view's next cycle (UnknownView,
        detector.FlagQueueFull)."""
        ...

    def run_cycle_now(self, view: str) -> int:
        """Run one cycle of the view now and wait for it; its cycle id (UnknownView, CycleBusy)."""
        ...

    def capture_reference(self, view: str) -> ReferenceCapture:
        """Frames and PTZ poses of both cameras where they stand now, without moving them
        (UnknownView, CycleBusy, CaptureFailed)."""
        ...

    def calibration_changed(self, view: str) -> None:
        """Drop what the daemon cached of the view's active calibration."""
        ...

    def nominal_cameras(self, capture: ReferenceCapture) -> StereoCalibration | None:
        """The cameras as the config's mounts and the capture's PTZ poses put them (GCS,
        nominal: for associating survey markers), or None when a camera has no mount."""
        ...

    def measure_conductors(
        self, view: str, marks: Mapping[str, Sequence[tuple[float, float]]] | None = None
    ) -> dict[str, Any]:
        """Each phase's sag measured at the view's presets (monitoring.conductor_check), or
        only the marked phases from staff marks (UnknownView, UnknownConductor, CycleBusy,
        NotCalibrated, CaptureFailed)."""
        ...
