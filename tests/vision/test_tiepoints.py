"""Tie points of a rendered clear corridor, found across a survey calibration's curves."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "monitoring"))
from cycle_fixtures import survey_from  # noqa: E402

from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration  # noqa: E402
from towerwatch.geometry.camera import Camera  # noqa: E402
from towerwatch.geometry.relative_orientation import epipolar_distance_px  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import PoleGrid, load_scene  # noqa: E402
from towerwatch.vision.tiepoints import TiePointParams, find_tie_points  # noqa: E402


@dataclasses.dataclass
class Corridor:
    true: dict[str, Camera]
    survey: StereoCalibration
    frames: dict[str, np.ndarray]


@pytest.fixture(scope="module")
def corridor() -> Corridor:
    scene = load_scene("demo")
    true = {
        s: camera_at(getattr(scene, s), preset_position(getattr(scene, s)))
        for s in ("left", "right")
    }
    survey = calibrate_survey(survey_from(scene, true, np.random.default_rng(2027), 0.3))
    clear = dataclasses.replace(scene, obstacles=(), check_poles=(), poles=PoleGrid((), ()))
    renderer = Renderer(clear)
    frames = {
        s: renderer.render(true[s], np.random.default_rng([11, k]))
        for k, s in enumerate(("left", "right"))
    }
    return Corridor(true, survey, frames)


def test_tie_points_land_where_the_scene_puts_them_not_on_the_surveyed_curves(
    corridor: Corridor,
) -> None:
    c = corridor
    ties = find_tie_points(c.frames["left"], c.frames["right"], c.survey.left, c.survey.right)
    assert len(ties) >= 300, ties.refused
    assert ties.uv_left[:, 1].min() < 300 and ties.uv_left[:, 1].max() > 800  # frame-wide
    true_d = np.abs(
        epipolar_distance_px(c.true["left"], c.true["right"], ties.uv_left, ties.uv_right)
    )
    assert np.percentile(true_d, 95) < 0.15 and true_d.max() < 0.6
    # The survey's curves are off by more than a pixel for many of them: the band found them.
    survey_d = np.abs(
        epipolar_distance_px(c.survey.left, c.survey.right, ties.uv_left, ties.uv_right)
    )
    assert np.sum(survey_d > 1.0) >= 20
    assert np.all(ties.score >= TiePointParams().min_score)


def test_a_band_too_narrow_for_the_offset_loses_the_tie_points_beyond_it(
    corridor: Corridor,
) -> None:
    c = corridor
    narrow = find_tie_points(
        c.frames["left"],
        c.frames["right"],
        c.survey.left,
        c.survey.right,
        TiePointParams(band_px=0.5),
    )
    survey_d = np.abs(
        epipolar_distance_px(c.survey.left, c.survey.right, narrow.uv_left, narrow.uv_right)
    )
    # The band (rasterized to whole pixels) plus what the subpixel step may move, no more:
    p = TiePointParams(band_px=0.5)
    assert survey_d.max() <= p.band_px + 1.0 + p.max_refine_px
    wide = find_tie_points(c.frames["left"], c.frames["right"], c.survey.left, c.survey.right)
    assert len(narrow) < len(wide) - 20


def test_blank_and_overexposed_frames_give_no_tie_points_and_no_error(corridor: Corridor) -> None:
    c = corridor
    for value in (0, 255):
        blank = np.full_like(c.frames["left"], value)
        ties = find_tie_points(blank, blank, c.survey.left, c.survey.right)
        assert len(ties) == 0 and ties.corners == 0


def test_repetitive_texture_is_refused_as_ambiguous_not_matched(corridor: Corridor) -> None:
    c = corridor
    # A checkerboard of 12 px squares: corners everywhere, each one like the next.
    yy, xx = np.mgrid[0:1080, 0:1920]
    board = (((xx // 12) + (yy // 12)) % 2 * 200 + 30).astype(np.uint8)
    board = cv2.GaussianBlur(board, (0, 0), 1.0)
    ties = find_tie_points(board, board, c.survey.left, c.survey.right)
    assert ties.corners > 100
    assert len(ties) <= 0.02 * ties.corners
    assert ties.refused.get("ambiguous: a second peak as high", 0) > 0.5 * ties.corners


def test_frames_of_different_sizes_are_a_clear_error(corridor: Corridor) -> None:
    c = corridor
    with pytest.raises(ValueError, match="differ in size"):
        find_tie_points(c.frames["left"], c.frames["right"][:540], c.survey.left, c.survey.right)
    with pytest.raises(ValueError, match="8-bit"):
        find_tie_points(
            c.frames["left"].astype(np.float32), c.frames["right"], c.survey.left, c.survey.right
        )
