"""Conductor sag measured by the daemon, for staff to review: a pair taken at the view's
presets, both cameras re-registered against the active calibration's references (as a cycle
does, so the tower's drift is taken out), each configured phase refitted from its configured
catenary, or fitted to staff marks (`vision.conductors.measure_conductors`).

Nothing is changed: the answer shows the configured and the measured sag of each phase (or why
it could not be measured), and staff update `sag_m` in the tower's config. A camera that moved
off its calibrated pose, or whose view is hidden (rain, fog, night), is a CaptureFailed: no sag
is measured against a calibration that no longer holds, or one the frame cannot confirm.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

from towerwatch.capture.registration import CameraMoved, ViewObscured, reregister
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.survey import SIDES
from towerwatch.monitoring.cycle import ActiveCalibration
from towerwatch.monitoring.service import CaptureFailed, ReferenceCapture
from towerwatch.vision.conductors import measure_conductors
from towerwatch.vision.registration import RegistrationParams


def measure_view_conductors(
    view: str,
    capture: ReferenceCapture,
    active: ActiveCalibration,
    models: Sequence[Catenary],
    marks: Mapping[str, Sequence[tuple[float, float]]] | None = None,
    registration: RegistrationParams | None = None,
) -> dict[str, Any]:
    """The JSON answer: view, calibration id, poses, and per phase its measurement or error."""
    cameras = {}
    for side in SIDES:
        try:
            reg = reregister(active.references[side], capture.images[side], registration)
        except CameraMoved as exc:
            raise CaptureFailed(
                f"view {view}: the {side} camera is off its calibrated pose ({exc}); "
                "no sag is measured against that calibration"
            ) from None
        except ViewObscured as exc:
            raise CaptureFailed(
                f"view {view}: the {side} camera's frame cannot be registered ({exc}); "
                "no sag is measured in it"
            ) from None
        cameras[side] = reg.camera
    cal = replace(active.calibration, left=cameras["left"], right=cameras["right"])
    results = measure_conductors(
        capture.images["left"], capture.images["right"], cal, models, marks
    )
    answers = [r.as_dict() for r in results]
    return {
        "view": view,
        "calibration_id": active.id,
        "captured_at": capture.captured_at.isoformat(),
        "ptz_poses": capture.ptz_poses,
        "measured": sum(a["sag_m"] is not None for a in answers),
        "conductors": answers,
    }
