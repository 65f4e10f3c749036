"""Measured points outside the corridor, or far from their object's range, are not measured."""

from __future__ import annotations

import numpy as np
import pytest

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import project
from towerwatch.geometry.conductor import Catenary
from towerwatch.monitoring.detector import Candidate
from towerwatch.monitoring.measure import measure_candidates
from towerwatch.sim.observe import true_cameras
from towerwatch.sim.scene import load_scene

BLANK = np.zeros((1080, 1920, 3), np.uint8)  # never read: every candidate brings uv_right


@pytest.fixture(scope="module")
def cal() -> StereoCalibration:
    scene = load_scene("demo")
    left, right = true_cameras(scene)
    return StereoCalibration(scene.image_size, left, right)


@pytest.fixture(scope="module")
def conductors() -> list[Catenary]:
    return [Catenary.from_sag("A", [-7.0, 0.0, 25.0], [-7.0, 380.0, 27.0], 10.0)]


def _candidate(cal: StereoCalibration, X: list[float], group: str | None, du_right: float = 0.0):
    uv_l = project(cal.left, np.array(X))[0]
    uv_r = project(cal.right, np.array(X))[0] + [du_right, 0.0]
    return Candidate(
        uv_left=(float(uv_l[0]), float(uv_l[1])),
        uv_right=(float(uv_r[0]), float(uv_r[1])),
        source="baseline",
        sigma_px=0.2,
        group=group,
    )


def test_a_mismatched_point_of_an_object_is_not_measured(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    crane = [[-20.0, 250.0, 22.0], [-14.0, 252.0, 21.0], [-12.0, 258.0, 9.0]]
    good = [_candidate(cal, X, "baseline:0") for X in crane]
    # The same left pixel matched 130 px off along the epipolar line: a ghost near the tower.
    ghost = _candidate(cal, [-9.0, 251.0, 20.0], "baseline:0", du_right=-130.0)
    measured, failed = measure_candidates(
        [*good, ghost], BLANK, BLANK, cal, conductors, (54.0, 400.0), corridor_m=(60.0, 400.0)
    )
    assert len(measured) == 3
    for m, X in zip(measured, crane, strict=True):
        np.testing.assert_allclose(m.obj.X_gcs, X, atol=0.05)
    assert [(f.stage, f.candidate) for f in failed] == [("consistency", ghost)]
    assert "a mismatch" in failed[0].reason
    # Without the corridor check the ghost is measured, tens of metres from the crane.
    unchecked, _ = measure_candidates([*good, ghost], BLANK, BLANK, cal, conductors, (54.0, 400.0))
    assert len(unchecked) == 4 and unchecked[3].obj.X_gcs[1] < 200.0


def test_points_outside_the_watched_corridor_are_not_measured(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    near = _candidate(cal, [-3.0, 40.0, 5.0], None)
    inside = _candidate(cal, [-3.0, 120.0, 5.0], None)
    measured, failed = measure_candidates(
        [near, inside], BLANK, BLANK, cal, conductors, (54.0, 400.0), corridor_m=(60.0, 400.0)
    )
    assert [m.candidate for m in measured] == [inside]
    assert failed[0].candidate == near and "outside the watched corridor" in failed[0].reason


def test_two_points_of_one_object_that_disagree_are_both_refused(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    a = _candidate(cal, [-20.0, 250.0, 22.0], "g")
    b = _candidate(cal, [-20.0, 120.0, 22.0], "g")
    measured, failed = measure_candidates(
        [a, b], BLANK, BLANK, cal, conductors, (54.0, 400.0), corridor_m=(60.0, 400.0)
    )
    assert measured == [] and {f.stage for f in failed} == {"consistency"}
