"""A simulated PTZ head: finite speed, presets that land with a random pointing error.

Positions are the dome's own (devices.base.PTZPosition): pan 0..360 clockwise, tilt positive
down, zoom factor. Time comes from an injectable monotonic clock so tests can step it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from towerwatch.devices.base import PTZPosition
from towerwatch.sim.faults import Faults


@dataclass(frozen=True)
class SimPreset:
    """A preset stored in the simulated dome."""

    id: str
    name: str
    position: PTZPosition


def _wrap_delta(a: float, b: float) -> float:
    """Shortest signed pan difference b - a in degrees."""
    return (b - a + 180.0) % 360.0 - 180.0


class SimulatedPTZ:
    """Thread-safe PTZ state machine."""

    def __init__(
        self,
        home: PTZPosition,
        presets: list[SimPreset],
        faults: Faults,
        rng: np.random.Generator,
        speed_deg_s: float = 40.0,
        zoom_speed_per_s: float = 8.0,
        landing_sigma_deg: float = 0.03,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._lock = threading.Lock()
        self._presets = {p.id: p for p in presets}
        self._faults = faults
        self._rng = rng
        self._speed = speed_deg_s
        self._zoom_speed = zoom_speed_per_s
        self._sigma = landing_sigma_deg
        self._clock = clock
        self._start = home
        self._target = home
        self._t0 = clock()
        self._duration = 0.0

    def presets(self) -> list[SimPreset]:
        """Stored presets, in id order."""
        return [self._presets[k] for k in sorted(self._presets, key=lambda s: (len(s), s))]

    def _begin(self, target: PTZPosition) -> None:
        now = self._clock()
        start = self._position_at(now)
        dpan = abs(_wrap_delta(start.pan_deg, target.pan_deg))
        dtilt = abs(target.tilt_deg - start.tilt_deg)
        dzoom = abs(target.zoom - start.zoom)
        self._start, self._target, self._t0 = start, target, now
        self._duration = max(dpan / self._speed, dtilt / self._speed, dzoom / self._zoom_speed)

    def goto_preset(self, preset_id: str) -> None:
        """Move to a preset; it lands with pointing error sigma and any injected drift."""
        with self._lock:
            if preset_id not in self._presets:
                raise KeyError(preset_id)
            p = self._presets[preset_id].position
            dp, dt = self._faults.preset_drift_deg
            e = self._rng.normal(0.0, self._sigma, 2)
            target = PTZPosition((p.pan_deg + e[0] + dp) % 360.0, p.tilt_deg + e[1] + dt, p.zoom)
            self._begin(target)

    def absolute_move(self, position: PTZPosition) -> None:
        """Move to an absolute pose (exactly, as the dome's encoders read it)."""
        with self._lock:
            self._begin(PTZPosition(position.pan_deg % 360.0, position.tilt_deg, position.zoom))

    def _position_at(self, now: float) -> PTZPosition:
        if self._duration <= 0 or now >= self._t0 + self._duration:
            return self._target
        f = (now - self._t0) / self._duration
        pan = self._start.pan_deg + f * _wrap_delta(self._start.pan_deg, self._target.pan_deg)
        tilt = self._start.tilt_deg + f * (self._target.tilt_deg - self._start.tilt_deg)
        zoom = self._start.zoom + f * (self._target.zoom - self._start.zoom)
        return PTZPosition(pan % 360.0, tilt, zoom)

    def position(self) -> PTZPosition:
        """The true pose now."""
        with self._lock:
            return self._position_at(self._clock())

    def moving(self) -> bool:
        """Whether the head is really moving now."""
        with self._lock:
            return self._clock() < self._t0 + self._duration

    def reported_moving(self) -> bool:
        """MoveStatus as the dome reports it: stale (always idle) when that quirk is on."""
        if self._faults.stale_move_status:
            return False
        return self.moving()

    def settle_time_s(self) -> float:
        """Seconds until the current move ends (0 when still)."""
        with self._lock:
            return max(0.0, self._t0 + self._duration - self._clock())


def angular_distance_deg(a: PTZPosition, b: PTZPosition) -> float:
    """Largest of the pan (wrapped) and tilt differences, degrees.

    >>> angular_distance_deg(PTZPosition(359.9, 5.0), PTZPosition(0.1, 5.05))
    0.2
    """
    return round(max(abs(_wrap_delta(a.pan_deg, b.pan_deg)), abs(a.tilt_deg - b.tilt_deg)), 12)
