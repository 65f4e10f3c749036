"""The pluggable detector interface and `FlaggedPoints`, externally flagged candidates.

A detector looks at one registered pair of a view (`DetectionInput`) and returns candidate
encroachment points in the left image (pixels, u right, v down), optionally with the matching
right-image point; the cycle matches the others and triangulates them against the view's
drift-corrected calibration.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from towerwatch.capture.pair import FramePair
    from towerwatch.capture.registration import ReferenceFrame
    from towerwatch.geometry.calibration import StereoCalibration

logger = logging.getLogger(__name__)

DEFAULT_MAX_PENDING = 64


def _finite(values: tuple[float, ...], what: str) -> None:
    if not all(math.isfinite(float(v)) for v in values):
        raise ValueError(f"{what} must be finite, got {values}")


@dataclass(frozen=True)
class Candidate:
    """A candidate in the left image: a point `uv_left` or a box (u0, v0, u1, v1), pixels."""

    uv_left: tuple[float, float] | None = None
    box_left: tuple[float, float, float, float] | None = None
    uv_right: tuple[float, float] | None = None  # the matching point, when the source knows it
    object_class: str = "other"
    source: str = "detector"  # "operator", "ml:<name>", "baseline", ...
    score: float | None = None
    sigma_px: float | None = None  # 1-sigma of the pixel pair, when the source estimated it
    group: str | None = None  # candidates of one object share it (and then one alarm)
    region_left: tuple[float, float, float, float] | None = None  # the object's left box
    # Set when the source saw an object here but could not measure it (why): the cycle
    # records it as not measured, which holds the open alarms it may be looking at.
    unmeasured: str | None = None

    def __post_init__(self) -> None:
        if (self.uv_left is None) == (self.box_left is None):
            raise ValueError("give exactly one of uv_left and box_left")
        if self.uv_left is not None:
            _finite(self.uv_left, "uv_left")
        if self.box_left is not None:
            _finite(self.box_left, "box_left")
            u0, v0, u1, v1 = self.box_left
            if not (u0 < u1 and v0 < v1):
                raise ValueError(f"box_left must have u0 < u1 and v0 < v1, got {self.box_left}")
        if self.uv_right is not None:
            _finite(self.uv_right, "uv_right")
        if self.region_left is not None:
            _finite(self.region_left, "region_left")
            u0, v0, u1, v1 = self.region_left
            if not (u0 <= u1 and v0 <= v1):
                raise ValueError(
                    f"region_left must have u0 <= u1 and v0 <= v1, got {self.region_left}"
                )
        if self.sigma_px is not None and not (math.isfinite(self.sigma_px) and self.sigma_px > 0):
            raise ValueError(f"sigma_px must be a positive number, got {self.sigma_px}")
        if self.unmeasured is not None and (self.uv_right is not None or not self.unmeasured):
            raise ValueError("an unmeasured candidate needs a reason and no uv_right")

    @property
    def top_uv_left(self) -> tuple[float, float]:
        """The point to measure: the point itself, or the top centre of the box (pixels)."""
        if self.uv_left is not None:
            return self.uv_left
        assert self.box_left is not None
        u0, v0, u1, _ = self.box_left
        return (0.5 * (u0 + u1), v0)


@dataclass(frozen=True, eq=False)
class DetectionInput:
    """What a detector sees of one cycle: the pair, its corrected calibration, the references.

    `calibration` holds the cameras drift-corrected for this capture (GCS). `references` are
    the clear-corridor frames kept with the calibration ("left", "right"), and `R_delta`
    (3x3 per side) the registration rotation x_cam_now = R_delta @ x_cam_reference. The
    corridor distances bound the depth of anything worth reporting (metres from the tower).
    """

    view: str
    pair: FramePair
    calibration: StereoCalibration
    references: dict[str, ReferenceFrame]
    R_delta: dict[str, NDArray[np.float64]]
    corridor_near_m: float
    corridor_far_m: float


@runtime_checkable
class Detector(Protocol):
    """Finds candidate encroachment points in a registered pair of one view."""

    name: str

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        """Candidates in the left image of `inp.pair` (pixels)."""
        ...


class FlagQueueFull(RuntimeError):
    """The view's queue of flagged points is full; the flag was not taken."""


class FlaggedPoints:
    """Candidates flagged from outside (operator, external ML) for one view, bounded, thread-safe.

    `flag` is called from API threads; `detect` (the cycle) takes everything pending.

    >>> fp = FlaggedPoints("span12", max_pending=1)
    >>> fp.flag(Candidate(uv_left=(10.0, 20.0), source="operator"))
    >>> fp.pending
    1
    """

    name = "flagged"

    def __init__(self, view: str, max_pending: int = DEFAULT_MAX_PENDING) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending must be >= 1, got {max_pending}")
        self.view = view
        self.max_pending = max_pending
        self._lock = threading.Lock()
        self._queue: deque[Candidate] = deque()

    def flag(self, candidate: Candidate) -> None:
        """Queue a candidate for the next cycle; FlagQueueFull when max_pending are waiting."""
        with self._lock:
            if len(self._queue) >= self.max_pending:
                raise FlagQueueFull(
                    f"view {self.view}: {self.max_pending} flagged points already pending"
                )
            self._queue.append(candidate)
        logger.info("view %s: point flagged by %s", self.view, candidate.source)

    @property
    def pending(self) -> int:
        """How many flagged candidates wait for a cycle."""
        with self._lock:
            return len(self._queue)

    def detect(self, inp: DetectionInput | None = None) -> list[Candidate]:  # noqa: ARG002
        """All pending candidates, oldest first; the queue is emptied."""
        with self._lock:
            taken = list(self._queue)
            self._queue.clear()
        if taken:
            logger.info("view %s: %d flagged points taken", self.view, len(taken))
        return taken
