"""The survey file (`towerwatch.survey/1`, CONTRACTS.md) <-> geometry.survey.Survey."""

from __future__ import annotations

from typing import Any

import numpy as np

from towerwatch.formats.values import parse_camera_matrix, parse_positive, parse_vector
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.survey import Intrinsics, Survey, SurveyPoint

SURVEY_FORMAT = "towerwatch.survey/1"
# Optional: {"left": path, "right": path}, the images the pixels were found in, relative to
# the survey file (`calibrate` names them in the calibration file as its survey frames).
SURVEY_IMAGES_KEY = "images"
MAX_DISTORTION = 100.0


def intrinsics_from_dict(d: Any, where: str) -> Intrinsics:
    """Lab intrinsics {"K": 3x3, "dist": [5], optional "sigma_f_px", "sigma_c_px"}."""
    if not isinstance(d, dict) or "K" not in d:
        raise InputError(f"{where}: expected an object with K (and dist)")
    K = parse_camera_matrix(d["K"], f"{where}.K")
    dist = np.asarray(parse_vector(d.get("dist", [0, 0, 0, 0, 0]), 5, f"{where}.dist"))
    if np.max(np.abs(dist)) > MAX_DISTORTION:
        raise InputError(f"{where}.dist: coefficients beyond ±{MAX_DISTORTION:g} are implausible")
    sf, sc = d.get("sigma_f_px"), d.get("sigma_c_px")
    return Intrinsics(
        K,
        dist,
        None if sf is None else parse_positive(sf, f"{where}.sigma_f_px"),
        None if sc is None else parse_positive(sc, f"{where}.sigma_c_px"),
    )


def survey_from_dict(d: Any) -> Survey:
    """Parse a survey document; InputError names the field or point id at fault."""
    if not isinstance(d, dict):
        raise InputError("survey: expected a JSON object")
    fmt = d.get("format")
    if fmt != SURVEY_FORMAT:
        raise InputError(f"survey: format is {fmt!r}, expected {SURVEY_FORMAT!r}")
    size = parse_vector(d.get("image_size"), 2, "survey.image_size")
    assert size is not None
    if not all(float(s).is_integer() and s > 0 for s in size):
        raise InputError(f"survey.image_size must be two positive integers, got {list(size)}")
    raw_points = d.get("points")
    if not isinstance(raw_points, list) or not raw_points:
        raise InputError("survey: 'points' must be a non-empty list")
    points = []
    for n, p in enumerate(raw_points):
        if not isinstance(p, dict) or not isinstance(p.get("id"), str) or not p["id"]:
            raise InputError(f"survey.points[{n}]: every point needs a string 'id'")
        pid = p["id"]
        xyz = parse_vector(p.get("xyz"), 3, f"point {pid} xyz")
        left = parse_vector(p.get("left"), 2, f"point {pid} left", allow_null=True)
        right = parse_vector(p.get("right"), 2, f"point {pid} right", allow_null=True)
        pole = p.get("pole")
        if pole is not None and not isinstance(pole, str):
            raise InputError(f"point {pid}: 'pole' must be a string")
        assert xyz is not None
        points.append(SurveyPoint(pid, xyz, left, right, pole))  # type: ignore[arg-type]
    intrinsics = None
    if d.get("intrinsics") is not None:
        raw = d["intrinsics"]
        if not isinstance(raw, dict) or not set(raw) <= {"left", "right"}:
            raise InputError('survey.intrinsics: expected {"left": ..., "right": ...}')
        intrinsics = {s: intrinsics_from_dict(v, f"survey.intrinsics.{s}") for s, v in raw.items()}
    return Survey((int(size[0]), int(size[1])), tuple(points), intrinsics)


def survey_to_dict(survey: Survey) -> dict[str, Any]:
    """The survey document of a Survey."""
    out: dict[str, Any] = {
        "format": SURVEY_FORMAT,
        "image_size": list(survey.image_size),
        "points": [
            {
                "id": p.id,
                **({"pole": p.pole} if p.pole is not None else {}),
                "xyz": list(p.xyz_gcs),
                "left": None if p.uv_left is None else list(p.uv_left),
                "right": None if p.uv_right is None else list(p.uv_right),
            }
            for p in survey.points
        ],
    }
    if survey.intrinsics:
        out["intrinsics"] = {
            s: {
                "K": i.K.tolist(),
                "dist": i.dist.tolist(),
                **({"sigma_f_px": i.sigma_f_px} if i.sigma_f_px is not None else {}),
                **({"sigma_c_px": i.sigma_c_px} if i.sigma_c_px is not None else {}),
            }
            for s, i in survey.intrinsics.items()
        }
    return out
