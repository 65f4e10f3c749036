"""The relative orientation of a view's calibration, updated on its reference pair.

When a calibration is loaded for cycles, its two reference frames (the clear corridor,
captured at activation) give tie points, and the survey calibration is moved onto them
(`geometry.relative_orientation`): its epipolar curves then run where the scene puts them
across the whole frame, not only near the pole markers. Refused updates leave the survey
calibration in use, and the reason is logged and shown in /status.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.relative_orientation import (
    RelativeOrientation,
    RelativeOrientationParams,
    refine_relative_orientation,
)
from towerwatch.vision.tiepoints import TiePointParams, find_tie_points


@dataclass(frozen=True)
class ReferenceOrientationParams:
    """Tunables of the tie-point search and of the update."""

    tie_points: TiePointParams = field(default_factory=TiePointParams)
    update: RelativeOrientationParams = field(default_factory=RelativeOrientationParams)


def orient_on_references(
    cal: StereoCalibration,
    images: dict[str, NDArray[np.uint8]],
    params: ReferenceOrientationParams | None = None,
) -> RelativeOrientation:
    """The calibration's update on its reference pair (`images` by side); frames the
    tie-point search cannot use give a refused update with the reason, not an exception."""
    p = params if params is not None else ReferenceOrientationParams()
    try:
        ties = find_tie_points(images["left"], images["right"], cal.left, cal.right, p.tie_points)
    except ValueError as exc:
        none = refine_relative_orientation(cal, np.zeros((0, 2)), np.zeros((0, 2)), p.update)
        return dataclasses.replace(
            none, reason=f"the reference frames cannot be used for tie points: {exc}"
        )
    out = refine_relative_orientation(cal, ties.uv_left, ties.uv_right, p.update)
    if not out.accepted and len(ties) < p.update.min_inliers:
        why = ", ".join(f"{k}: {v}" for k, v in sorted(ties.refused.items())) or "none refused"
        out = dataclasses.replace(
            out, reason=f"{out.reason} ({ties.corners} corners in the left frame; {why})"
        )
    return out
