"""Preset verification shared by the ONVIF and ISAPI adapters.

After a goto, the dome's reported position is polled until it stops changing and lies within
tolerance of the pose recorded with the calibration. MoveStatus is never consulted: Hikvision
does not always update it (ONVIF), and ISAPI does not report it at all.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Protocol

from towerwatch.devices.base import PTZPosition, PTZStatus
from towerwatch.devices.errors import PresetFault

logger = logging.getLogger(__name__)


class PoseReporter(Protocol):
    """The part of devices.base.PTZCamera that verification needs (every PTZCamera is one)."""

    name: str

    def status(self) -> PTZStatus:
        """Current pose and move state."""
        ...


class PresetNotReached(PresetFault):
    """A PresetFault with the last reported pose, its distance from the target and stillness."""

    def __init__(
        self,
        camera: str,
        message: str,
        last_position: PTZPosition,
        distance_deg: float,
        zoom_error: float,
        settled: bool,
    ) -> None:
        self.last_position = last_position
        self.distance_deg = distance_deg
        self.zoom_error = zoom_error
        self.settled = settled
        super().__init__(camera, message)


def pose_error_deg(a: PTZPosition, b: PTZPosition) -> float:
    """Largest of the pan (wrapped to ±180°) and tilt differences between two poses, degrees.

    >>> pose_error_deg(PTZPosition(359.9, 10.0), PTZPosition(0.1, 10.05))
    0.2
    """
    dpan = (b.pan_deg - a.pan_deg + 180.0) % 360.0 - 180.0
    return round(max(abs(dpan), abs(b.tilt_deg - a.tilt_deg)), 12)


def wait_for_preset(
    camera: PoseReporter,
    expected: PTZPosition,
    tolerance_deg: float = 0.2,
    settle_s: float = 0.5,
    timeout_s: float = 30.0,
    poll_s: float = 0.2,
    still_eps_deg: float = 0.1,
    still_eps_zoom: float = 0.1,
    zoom_tolerance: float = 0.15,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> PTZStatus:
    """Poll status until the pose is still for settle_s and within tolerance; else PresetFault.

    "Still": every poll since the streak began lies within still_eps_deg (pan/tilt) and
    still_eps_zoom of the streak's first poll, over at least settle_s and two polls. ISAPI
    reports 0.1° and 0.1x steps, so the epsilons should not be smaller. Device errors while
    polling propagate unchanged.
    """
    deadline = clock() + timeout_s
    anchor: PTZPosition | None = None
    anchor_t = 0.0
    polls_in_streak = 0
    while True:
        st = camera.status()
        now = clock()
        pos = st.position
        if anchor is None or not _same_pose(anchor, pos, still_eps_deg, still_eps_zoom):
            anchor, anchor_t, polls_in_streak = pos, now, 1
        else:
            polls_in_streak += 1
        settled = polls_in_streak >= 2 and now - anchor_t >= settle_s
        distance_deg = pose_error_deg(pos, expected)
        zoom_error = abs(pos.zoom - expected.zoom)
        on_target = distance_deg <= tolerance_deg and zoom_error <= zoom_tolerance
        if settled and on_target:
            logger.debug(
                "%s: preset reached, %.3f° from target after %.2f s",
                camera.name,
                distance_deg,
                timeout_s - (deadline - now),
            )
            return st
        if now >= deadline:
            state = "settled" if settled else "still moving"
            raise PresetNotReached(
                camera.name,
                f"preset not reached within {timeout_s:g} s: {state} at pan {pos.pan_deg:.2f}°, "
                f"tilt {pos.tilt_deg:.2f}°, zoom {pos.zoom:.2f}; {distance_deg:.3f}° from the "
                f"expected pose (tolerance {tolerance_deg:g}°), zoom off by {zoom_error:.2f}",
                last_position=pos,
                distance_deg=distance_deg,
                zoom_error=zoom_error,
                settled=settled,
            )
        sleep(max(0.0, min(poll_s, deadline - now)))


def _same_pose(a: PTZPosition, b: PTZPosition, eps_deg: float, eps_zoom: float) -> bool:
    """Whether two polls agree within the epsilons (pan/tilt in degrees, zoom factor)."""
    return pose_error_deg(a, b) <= eps_deg + 1e-9 and abs(a.zoom - b.zoom) <= eps_zoom + 1e-9
