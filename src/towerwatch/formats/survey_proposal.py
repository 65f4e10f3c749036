"""Survey proposals: the surveyed markers to look for, and the proposed survey for review.

A proposal (`vision.markers.propose_survey`) fills a survey's pixels from a calibration pair;
its file is the contract's `towerwatch.survey/1` plus what staff need to review it: each
pixel's 1-sigma, the markers left `null` with the reason (`unresolved`), and how far the
nominal cameras had to be corrected (`proposed_by`). `survey_from_dict` ignores the extras.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from towerwatch.formats.survey_file import SURVEY_FORMAT, survey_from_dict, survey_to_dict
from towerwatch.formats.values import parse_vector
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.survey import Survey, SurveyPoint
from towerwatch.vision.markers import ProposedSurvey


def points_from_markers(doc: Any) -> tuple[list[SurveyPoint], Survey | None]:
    """The surveyed markers of MARKERS.json (and the survey, when it is a survey file)."""
    if isinstance(doc, dict) and doc.get("format") == SURVEY_FORMAT:
        survey = survey_from_dict(doc)
        pts = [replace(p, uv_left=None, uv_right=None) for p in survey.points]
        return pts, survey
    if not isinstance(doc, dict) or not isinstance(doc.get("points"), list) or not doc["points"]:
        raise InputError(
            'markers file: expected {"points": [{"id", "pole", "xyz"}, ...]} or a '
            f"{SURVEY_FORMAT} file"
        )
    pts = []
    for n, p in enumerate(doc["points"]):
        if not isinstance(p, dict) or not isinstance(p.get("id"), str) or not p["id"]:
            raise InputError(f"markers.points[{n}]: every point needs a string 'id'")
        pid = p["id"]
        xyz = parse_vector(p.get("xyz"), 3, f"point {pid} xyz")
        assert xyz is not None
        pole = p.get("pole")
        if pole is not None and not isinstance(pole, str):
            raise InputError(f"point {pid}: 'pole' must be a string")
        pts.append(SurveyPoint(pid, (xyz[0], xyz[1], xyz[2]), None, None, pole))
    return pts, None


def survey_document(
    result: ProposedSurvey, images: dict[str, str], proposed_by: str = "towerwatch propose-survey"
) -> dict[str, Any]:
    """The survey file of a proposal: the contract's fields plus what staff need to review."""
    doc = survey_to_dict(result.survey)
    sig = {side: {m.id: m.sigma_px for m in a.matches} for side, a in result.associations.items()}
    for point in doc["points"]:
        point["sigma_px"] = {side: sig[side].get(point["id"]) for side in ("left", "right")}
    doc["unresolved"] = [
        {"id": u.id, "side": u.side, "reason": u.reason} for u in result.unresolved
    ]
    doc["proposed_by"] = {
        "command": proposed_by,
        "images": images,
        "centroid_sigma_px": result.centroid_sigma_px,
        "nominal_correction": {
            side: {
                "rotation_deg": a.rotation_deg,
                "focal_scale": a.focal_scale,
                "residual_rms_px": a.residual_rms_px,
            }
            for side, a in result.associations.items()
        },
    }
    return doc
