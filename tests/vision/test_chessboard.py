"""Checkerboard corner detection on rendered images with known corner pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from towerwatch.geometry.errors import InputError
from towerwatch.sim.board_images import (
    BoardImagePair,
    board_points,
    board_texture,
    lab_image_pairs,
    lab_rig,
    render_board,
    true_corners,
)
from towerwatch.vision import chessboard
from towerwatch.vision.chessboard import as_gray_u8, board_object_points, find_corners

PATTERN = (9, 6)
SQUARE_M = 0.1


def detector_answering(found: bool, corners: np.ndarray | None):
    """A stand-in for a cv2 chessboard detector that always gives the same answer."""

    def detect(*_args, **_kwargs):
        return found, corners

    return detect


def errors_px(found: np.ndarray | None, truth: np.ndarray) -> np.ndarray:
    """Per-corner distance (pixels) between detected and true corners."""
    assert found is not None, "board not found"
    assert found.shape == truth.shape
    return np.linalg.norm(found - truth, axis=1)


@pytest.fixture(scope="module")
def pairs() -> list[BoardImagePair]:
    """Rendered pairs at three zooms, one with lens distortion."""
    out = []
    for seed, (fl, fr, conv, dist) in enumerate(
        [
            (1500.0, 1530.0, 3.0, (0.0,) * 5),
            (2400.0, 2450.0, 4.0, (-0.15, 0.3, 0.0, 0.0, 0.0)),
            (5200.0, 5100.0, 5.0, (0.0,) * 5),
        ]
    ):
        rig = lab_rig(fl, fr, 0.5, conv, dist_left=dist, dist_right=dist)
        out += lab_image_pairs(rig, 2, np.random.default_rng(100 + seed), PATTERN, SQUARE_M)
    return out


def test_corners_match_truth_to_a_tenth_of_a_pixel(pairs: list[BoardImagePair]) -> None:
    # measured: RMS 0.02-0.03 px, worst corner 0.07 px (cornerSubPix's sub-pixel phase bias)
    for pair in pairs:
        for image, truth in ((pair.left, pair.pose.uv_left), (pair.right, pair.pose.uv_right)):
            e = errors_px(find_corners(image, PATTERN), truth)
            assert np.sqrt(np.mean(e**2)) < 0.1
            assert e.max() < 0.2


def test_left_and_right_orders_agree_with_the_object_points(pairs: list[BoardImagePair]) -> None:
    obj = board_object_points(PATTERN, SQUARE_M)
    assert np.allclose(obj, board_points(PATTERN, SQUARE_M))
    pair = pairs[0]
    left, right = find_corners(pair.left, PATTERN), find_corners(pair.right, PATTERN)
    assert left is not None and right is not None
    # corner k in both images is object point k: the first is top-left, rows run right
    assert np.all(np.linalg.norm(left - pair.pose.uv_left, axis=1) < 0.2)
    assert np.all(np.linalg.norm(right - pair.pose.uv_right, axis=1) < 0.2)
    assert left[1, 0] > left[0, 0] and left[PATTERN[0], 1] > left[0, 1]


def test_board_turned_upside_down_still_starts_top_left(pairs: list[BoardImagePair]) -> None:
    pair = pairs[1]
    h, w = pair.left.shape
    turned = np.ascontiguousarray(pair.left[::-1, ::-1])
    truth = np.column_stack([w - 1 - pair.pose.uv_left[:, 0], h - 1 - pair.pose.uv_left[:, 1]])
    e = errors_px(find_corners(turned, PATTERN), truth[::-1])
    assert e.max() < 0.2


def test_mirrored_detector_order_is_made_canonical(
    pairs: list[BoardImagePair], monkeypatch: pytest.MonkeyPatch
) -> None:
    original = cv2.findChessboardCorners

    def mirrored(image, size, *args, **kwargs):
        found, corners = original(image, size, *args, **kwargs)
        if found:
            cols, rows = size
            corners = np.ascontiguousarray(corners.reshape(rows, cols, 1, 2)[::-1])
            corners = corners.reshape(-1, 1, 2)
        return found, corners

    monkeypatch.setattr(chessboard.cv2, "findChessboardCorners", mirrored)
    pair = pairs[2]
    assert errors_px(find_corners(pair.right, PATTERN), pair.pose.uv_right).max() < 0.2


def test_sector_based_fallback_when_the_classic_detector_fails(
    pairs: list[BoardImagePair], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(chessboard.cv2, "findChessboardCorners", detector_answering(False, None))
    for pair in pairs[::2]:
        e = errors_px(find_corners(pair.left, PATTERN), pair.pose.uv_left)
        assert np.sqrt(np.mean(e**2)) < 0.1


def test_colour_and_16_bit_images(pairs: list[BoardImagePair]) -> None:
    pair = pairs[3]
    bgr = cv2.cvtColor(pair.left, cv2.COLOR_GRAY2BGR)
    assert errors_px(find_corners(bgr, PATTERN), pair.pose.uv_left).max() < 0.2
    wide = pair.left.astype(np.uint16) * 257
    assert errors_px(find_corners(wide, PATTERN), pair.pose.uv_left).max() < 0.2


@pytest.mark.parametrize(
    "image",
    [
        np.full((1080, 1920), 128, np.uint8),
        np.zeros((200, 300), np.float32),
        np.random.default_rng(0).integers(0, 256, (480, 640)).astype(np.uint8),
    ],
    ids=["blank", "black-float", "noise"],
)
def test_no_board_gives_none(image: np.ndarray) -> None:
    assert find_corners(image, PATTERN) is None


@pytest.mark.parametrize("wrong", [(10, 6), (9, 7), (8, 5)])
def test_a_pattern_the_board_does_not_have_gives_none(
    pairs: list[BoardImagePair], wrong: tuple[int, int]
) -> None:
    assert find_corners(pairs[0].left, wrong) is None


def test_a_grid_reaching_onto_the_white_border_is_refused(
    pairs: list[BoardImagePair], monkeypatch: pytest.MonkeyPatch
) -> None:
    # findChessboardCornersSB with CALIB_CB_EXHAUSTIVE returned such grids for (10, 6) and
    # (9, 7) on a 9 x 6 board: one row or column of "corners" extrapolated onto the border
    pair = pairs[0]
    grid = pair.pose.uv_left.reshape(6, 9, 2)
    extra = grid[:, -1:] + (grid[:, -1:] - grid[:, -2:-1])
    fake = np.concatenate([grid, extra], axis=1).reshape(-1, 1, 2).astype(np.float32)
    monkeypatch.setattr(chessboard.cv2, "findChessboardCorners", detector_answering(False, None))
    monkeypatch.setattr(chessboard.cv2, "findChessboardCornersSB", detector_answering(True, fake))
    assert find_corners(pair.left, (10, 6)) is None
    genuine = grid.reshape(-1, 1, 2).astype(np.float32)
    monkeypatch.setattr(
        chessboard.cv2, "findChessboardCornersSB", detector_answering(True, genuine)
    )
    assert errors_px(find_corners(pair.left, PATTERN), pair.pose.uv_left).max() < 0.2


def test_board_cut_by_the_image_edge_gives_none() -> None:
    rig = lab_rig()
    R = np.eye(3)
    t = np.array([0.25, -0.1, 2.5])  # the board's right part lies outside the image
    image = render_board(
        rig.left, rig.image_size, PATTERN, SQUARE_M, R, t, np.random.default_rng(1)
    )
    uv = true_corners(rig.left, PATTERN, SQUARE_M, R, t)
    assert uv[:, 0].max() > rig.image_size[0]
    assert find_corners(image, PATTERN) is None


def test_board_object_points() -> None:
    obj = board_object_points((4, 3), 0.025)
    assert obj.shape == (12, 3)
    assert np.allclose(obj[5], [0.025, 0.025, 0.0])
    assert np.allclose(obj[-1], [0.075, 0.05, 0.0])
    assert not np.any(obj[:, 2])


@pytest.mark.parametrize("pattern", [(2, 6), (9,), (9.5, 6)])
def test_bad_pattern_is_input_error(pattern) -> None:
    with pytest.raises(InputError, match="pattern"):
        board_object_points(pattern, 0.1)


@pytest.mark.parametrize("square", [0.0, -1.0, float("nan")])
def test_bad_square_size_is_input_error(square: float) -> None:
    with pytest.raises(InputError, match="square size"):
        board_object_points(PATTERN, square)


def test_not_an_image_is_input_error() -> None:
    with pytest.raises(InputError, match="shape"):
        as_gray_u8(np.zeros((4, 4, 2), np.uint8))


# --- the renderer the tests rely on ---------------------------------------------------------


def test_rendered_board_texture_has_a_white_border_and_black_first_square() -> None:
    tex = board_texture(PATTERN, 10, border_squares=1.0, black=25, white=230)
    assert tex.shape == ((PATTERN[1] + 3) * 10, (PATTERN[0] + 3) * 10)
    assert np.all(tex[:10] == 230) and np.all(tex[:, :10] == 230)
    assert tex[15, 15] == 25 and tex[15, 25] == 230


def test_render_is_seeded_and_places_corners_where_the_camera_projects_them() -> None:
    rig = lab_rig()
    R = cv2.Rodrigues(np.array([0.3, -0.25, 0.05]))[0]
    t = np.array([-0.4, -0.25, 3.0])
    a = render_board(rig.left, rig.image_size, PATTERN, SQUARE_M, R, t, np.random.default_rng(3))
    b = render_board(rig.left, rig.image_size, PATTERN, SQUARE_M, R, t, np.random.default_rng(3))
    assert a.dtype == np.uint8 and a.shape == (1080, 1920)
    assert np.array_equal(a, b)
    e = errors_px(find_corners(a, PATTERN), true_corners(rig.left, PATTERN, SQUARE_M, R, t))
    assert np.abs(np.mean(e)) < 0.06
