"""Measured points outside the corridor, or far from their object's range, are not measured."""

from __future__ import annotations

import numpy as np
import pytest

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import project
from towerwatch.geometry.conductor import Catenary
from towerwatch.monitoring.detector import Candidate
from towerwatch.monitoring.measure import NotMeasured, held_by_unmeasured, measure_candidates
from towerwatch.monitoring.rules import Footprint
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


def test_a_pair_of_points_is_checked_against_each_other_not_their_midpoint(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    """The demo's stereo detector once grouped a crane's hook (253 m) with the tree 320 m
    behind it: each 34 m from their midpoint passed the 15 % tolerance, and the tree took
    the crane's alarm. A pair 68 m apart in range is refused; a crane's mast top and jib tip
    30 m apart in range at 90-120 m are one object."""
    hook = _candidate(cal, [-12.0, 253.0, 10.0], "stereo:2")
    tree = _candidate(cal, [-10.5, 321.0, 11.0], "stereo:2")
    measured, failed = measure_candidates(
        [hook, tree], BLANK, BLANK, cal, conductors, (54.0, 400.0), corridor_m=(60.0, 400.0)
    )
    assert measured == []
    assert [f.candidate for f in failed] == [hook, tree]
    assert all("two objects or a mismatch" in f.reason for f in failed), failed
    mast_top = _candidate(cal, [-8.0, 120.0, 30.0], "stereo:3")
    jib_tip = _candidate(cal, [-6.0, 91.0, 24.0], "stereo:3")
    measured, failed = measure_candidates(
        [mast_top, jib_tip], BLANK, BLANK, cal, conductors, (54.0, 400.0), corridor_m=(60.0, 400.0)
    )
    assert [m.candidate for m in measured] == [mast_top, jib_tip] and failed == []


def test_points_with_a_large_clearance_sigma_get_bounds_within_k_sigma(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    """A counter-jib 280 m out and 20 m beside the line: its range sigma is metres, so the
    measuring stage bounds its clearance within 3 sigma for the rules; a near point with a
    small sigma gets none (the bound costs a few ms per conductor)."""
    far = _candidate(cal, [-27.0, 280.0, 24.0], None)
    near = _candidate(cal, [-20.0, 100.0, 10.0], None)
    measured, _ = measure_candidates(
        [far, near], BLANK, BLANK, cal, conductors, (54.0, 400.0), bound=(0.2, 3.0)
    )
    m_far, m_near = (m.obj for m in measured)
    c = m_far.clearance
    assert max(c.sigma_distance_m, c.sigma_vertical_m, c.sigma_horizontal_m) > 0.2
    (b,) = m_far.clearance_bounds
    assert b.conductor == "A"
    assert c.distance_m - 3.0 * c.sigma_distance_m - 0.5 <= b.distance_m <= c.distance_m
    assert max(m_near.clearance.sigma_distance_m, m_near.clearance.sigma_horizontal_m) < 0.2
    assert b.horizontal_m <= c.horizontal_m - 3.0 * c.sigma_horizontal_m + 1e-9
    assert m_near.clearance_bounds == ()
    unbounded, _ = measure_candidates([far], BLANK, BLANK, cal, conductors, (54.0, 400.0))
    assert unbounded[0].obj.clearance_bounds == ()


def test_a_candidate_its_source_could_not_match_is_recorded_not_measured(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    """The cycle does not try again what the detector refused: it records why."""
    seen = Candidate(uv_left=(900.0, 300.0), source="baseline", unmeasured="low score 3")
    good = _candidate(cal, [-20.0, 250.0, 22.0], None)
    measured, failed = measure_candidates(
        [seen, good], BLANK, BLANK, cal, conductors, (54.0, 400.0)
    )
    assert [m.candidate for m in measured] == [good]
    assert [(f.candidate, f.stage, f.reason) for f in failed] == [(seen, "match", "low score 3")]
    with pytest.raises(ValueError, match="unmeasured"):
        Candidate(uv_left=(1.0, 2.0), uv_right=(1.0, 2.0), unmeasured="low score")
    with pytest.raises(ValueError, match="unmeasured"):
        Candidate(uv_left=(1.0, 2.0), unmeasured="")


def _unmeasured_at(cal: StereoCalibration, X: list[float], box_px: float | None) -> NotMeasured:
    u, v = (float(c) for c in project(cal.left, np.array(X))[0])
    box = None if box_px is None else (u - box_px, v - box_px, u + box_px, v + box_px)
    cand = Candidate(uv_left=(u, v), source="baseline", unmeasured="low score", region_left=box)
    return NotMeasured(cand, (u, v), "match", "low score")


def test_an_unmeasured_part_holds_the_alarm_of_its_object(
    cal: StereoCalibration, conductors: list[Catenary]
) -> None:
    """A crane's alarm at its hook (-12, 256); its jib tip 10 m away could not be measured.
    Far from the hook's vertical, the tip holds the alarm only by what the footprint knows:
    a point measured there before, or the box the jib's region had."""
    known = {"hook": (-12.0, 256.0)}
    tip = [-2.0, 262.0, 21.0]
    radius = 100.0
    hold = lambda nms, fps=None: held_by_unmeasured(nms, known, cal.left, radius, conductors, fps)  # noqa: E731
    alone = _unmeasured_at(cal, tip, None)
    assert hold([alone]) == frozenset()  # ~400 px from the hook's vertical
    assert hold([alone], {"hook": Footprint(points_xy=((-2.5, 261.0),))}) == {"hook"}
    boxed = _unmeasured_at(cal, tip, 40.0)
    u, v = boxed.uv_left
    jib_box = (u - 200.0, v - 30.0, u + 20.0, v + 30.0)
    assert hold([boxed], {"hook": Footprint(boxes_left=(jib_box,))}) == {"hook"}
    elsewhere = (u + 300.0, v - 30.0, u + 500.0, v + 30.0)
    assert hold([boxed], {"hook": Footprint(boxes_left=(elsewhere,))}) == frozenset()
    # a candidate on the hook's vertical holds it with no footprint at all
    assert hold([_unmeasured_at(cal, [-12.0, 256.0, 15.0], None)]) == {"hook"}
