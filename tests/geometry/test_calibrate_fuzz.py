"""Hypothesis on the calibration inputs: a real survey, broken in the ways field data breaks.

Whatever a survey holds once it has parsed (dropped markers, markers on one line or one plane,
units in millimetres, swapped or shifted pixels, repeated positions, a tiny image), calibration
either refuses it with a GeometryError whose message is one line, or returns cameras whose
numbers are all finite and that survive the calibration file round trip. Never a cv2.error,
LinAlgError or bare ValueError, and never a NaN handed on to measurement.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from towerwatch.formats.calibration_file import calibration_from_dict, calibration_to_dict
from towerwatch.geometry.calibrate import CalibrateOptions, calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import GeometryError
from towerwatch.geometry.survey import Survey, SurveyPoint
from towerwatch.sim.observe import simulate_survey
from towerwatch.sim.scene import load_scene

SURVEY = simulate_survey(load_scene("paper"), np.random.default_rng(3), 0.5)
N = len(SURVEY.points)


def _move_xyz(p: SurveyPoint, xyz: Any) -> SurveyPoint:
    return replace(p, xyz_gcs=tuple(float(v) for v in xyz))


def _collinear(pts: list[SurveyPoint], idx: list[int], _: Any) -> None:
    # The chosen markers slide onto the line through the first two (one pole, no spread).
    a, b = (np.array(pts[i].xyz_gcs) for i in idx[:2])
    for k, i in enumerate(idx):
        pts[i] = _move_xyz(pts[i], a + (b - a) * (k / max(len(idx) - 1, 1)))


def _coplanar(pts: list[SurveyPoint], idx: list[int], _: Any) -> None:
    for i in idx:
        x, y, _z = pts[i].xyz_gcs
        pts[i] = _move_xyz(pts[i], (x, y, 0.0))


def _millimetres(pts: list[SurveyPoint], idx: list[int], _: Any) -> None:
    for i in idx:
        pts[i] = _move_xyz(pts[i], np.array(pts[i].xyz_gcs) * 1000.0)


def _swap_sides(pts: list[SurveyPoint], idx: list[int], _: Any) -> None:
    for i in idx:
        pts[i] = replace(pts[i], uv_left=pts[i].uv_right, uv_right=pts[i].uv_left)


def _shift_pixels(pts: list[SurveyPoint], idx: list[int], shift: Any) -> None:
    # A mis-click onto the wrong marker: tens to hundreds of pixels, kept inside the image.
    w, h = SURVEY.image_size
    for i in idx:
        if pts[i].uv_left is not None:
            u, v = pts[i].uv_left
            pts[i] = replace(
                pts[i],
                uv_left=(
                    float(np.clip(u + shift[0], 0, w - 1)),
                    float(np.clip(v + shift[1], 0, h - 1)),
                ),
            )


def _same_position(pts: list[SurveyPoint], idx: list[int], _: Any) -> None:
    for i in idx:
        pts[i] = _move_xyz(pts[i], pts[idx[0]].xyz_gcs)


def _unseen(pts: list[SurveyPoint], idx: list[int], _: Any) -> None:
    for i in idx:
        pts[i] = replace(pts[i], uv_right=None)


BREAKAGES = {
    "collinear": _collinear,
    "coplanar": _coplanar,
    "millimetres": _millimetres,
    "swap_sides": _swap_sides,
    "shift_pixels": _shift_pixels,
    "same_position": _same_position,
    "unseen": _unseen,
}


@st.composite
def broken_surveys(draw: st.DrawFn) -> Survey:
    pts = list(SURVEY.points)
    for name in draw(st.lists(st.sampled_from(sorted(BREAKAGES)), min_size=1, max_size=3)):
        idx = draw(st.lists(st.integers(0, N - 1), min_size=2, max_size=N, unique=True))
        shift = draw(st.tuples(st.floats(-400, 400), st.floats(-400, 400)))
        BREAKAGES[name](pts, idx, shift)
    keep = draw(st.integers(0, N))  # then maybe drop the tail: too few markers
    return replace(SURVEY, points=tuple(pts[: max(keep, 1)]))


def _assert_usable(cal: StereoCalibration) -> None:
    for cam in (cal.left, cal.right):
        for a in (cam.K, cam.R, cam.t, cam.dist):
            assert np.all(np.isfinite(np.asarray(a, dtype=np.float64))), cam
        assert cam.K[0, 0] > 0 and cam.K[1, 1] > 0
    for rms in cal.rms_px().values():
        assert rms is None or np.isfinite(rms)
    again = calibration_from_dict(calibration_to_dict(cal))
    np.testing.assert_allclose(again.left.K, cal.left.K)


@pytest.mark.parametrize(
    "options",
    [CalibrateOptions(), CalibrateOptions(regulate_focal=True), CalibrateOptions(method="planes")],
    ids=["resection", "regulated", "planes"],
)
@settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(survey=broken_surveys())
def test_a_broken_survey_is_refused_by_name_or_calibrates_to_finite_cameras(
    options: CalibrateOptions, survey: Survey
) -> None:
    try:
        cal = calibrate_survey(survey, options)
    except GeometryError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    _assert_usable(cal)


def test_the_unbroken_survey_calibrates() -> None:
    # The fuzz above starts from a survey that works: otherwise every case is a refusal.
    cal = calibrate_survey(SURVEY)
    _assert_usable(cal)
    assert max(v for v in cal.rms_px().values() if v is not None) < 1.0  # 0.5 px clicks
    _assert_usable(calibrate_survey(SURVEY, CalibrateOptions(method="planes")))
