"""Sub-pixel silhouette top on seeded synthetic frames with a known sub-pixel outline.

The object is a box whose top edge is horizontal at v_top and whose sides run along the image
slope of the vertical (u = u_left + du_dv (v - v_top), the same for u_right), painted by the
exact share of each pixel it covers (columns exactly, 64 sub-rows per row) over a smooth
random texture. Both frames are then blurred like a lens (Gaussian, sigma 0.6 px) and get
sensor noise (1.5 grey levels) and 8-bit rounding; the reference is the same texture without
the box. Pixel k spans [k - 0.5, k + 0.5].

Tolerances (0.10 px on the top row, 0.08 px on the side boundaries): without noise the fits
are within 0.045 px of the truth (the model takes the background from the reference, already
blurred, and blurs it again); with 2 grey levels of noise, 18 seeded frames stayed within
0.10 px (top) and 0.06 px (sides). The truths sit 0.3-0.4 px from a pixel centre, so the
integer estimate (the first row or column that differs) is 3-4 tolerances off, and a truth
shifted by 0.25 px fails. Against a flat background the fit is known to fail (xfail below).
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter

from towerwatch.geometry.errors import InputError
from towerwatch.vision.change import ChangedRegion, changed_regions
from towerwatch.vision.silhouette import (
    SilhouetteRefused,
    SilhouetteTop,
    coverage,
    fit_boundary,
    silhouette_top,
)

Image = NDArray[np.uint8]
Array = NDArray[np.float64]

H, W = 120, 160
BLUR_PX = 0.6
NOISE = 1.5  # grey levels
TOP_TOL_PX = 0.10
SIDE_TOL_PX = 0.08
THRESHOLD = 15.0  # silhouette_top's default: grey levels that mark the rough object pixels
OBJECT_BGR = (60.0, 80.0, 200.0)


class Box:
    """The object's outline: top edge, sides at the top row, image slope of the sides."""

    def __init__(self, v_top: float, u_left: float, u_right: float, du_dv: float) -> None:
        self.v_top, self.u_left, self.u_right, self.du_dv = v_top, u_left, u_right, du_dv

    def coverage(self, n_sub: int = 64) -> Array:
        """Share of each pixel the box covers (H, W); it runs past the bottom of the image."""
        k = np.arange(H)
        v = (k[:, None] - 0.5 + (np.arange(n_sub)[None, :] + 0.5) / n_sub).ravel()
        in_v = np.clip(v + 0.5 / n_sub - np.maximum(v - 0.5 / n_sub, self.v_top), 0, None)
        a = self.u_left + self.du_dv * (v - self.v_top)
        b = self.u_right + self.du_dv * (v - self.v_top)
        u = np.arange(W)[None, :]
        in_u = np.minimum(u + 0.5, b[:, None]) - np.maximum(u - 0.5, a[:, None])
        share = in_v[:, None] * n_sub * np.clip(in_u, 0.0, 1.0)
        out: Array = share.reshape(H, n_sub, W).mean(axis=1)
        return out


def _shoot(sharp: Array, rng: np.random.Generator) -> Image:
    """A lens's blur, sensor noise and 8-bit rounding."""
    out = gaussian_filter(sharp, (BLUR_PX, BLUR_PX, 0)) + rng.normal(scale=NOISE, size=sharp.shape)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _background(rng: np.random.Generator, texture: float = 20.0) -> Array:
    tex = gaussian_filter(rng.normal(size=(H, W, 3)), (2.0, 2.0, 0))
    return 120.0 + tex / tex.std() * texture


def frames(box: Box, seed: int, texture: float = 20.0) -> tuple[Image, Image]:
    """(reference without the box, current with it), fresh noise in each."""
    rng = np.random.default_rng(seed)
    bg = _background(rng, texture)
    cov = box.coverage()[..., None]
    return _shoot(bg, rng), _shoot(bg * (1.0 - cov) + np.array(OBJECT_BGR) * cov, rng)


def region_of(box: Box) -> ChangedRegion:
    """The region as change detection reports it: the box's pixels, its highest point."""
    mask = np.where(box.coverage() > 0.5, 255, 0).astype(np.uint8)
    vs, us = np.nonzero(mask)
    top = int(vs.min())
    u_top = float(us[vs == top].mean())
    bbox = (int(us.min()), top, int(us.max()) + 1, int(vs.max()) + 1)
    return ChangedRegion(bbox, int(len(vs)), (u_top, float(top)), mask)


def naive_errors(reference: Image, current: Image, box: Box) -> Array:
    """Errors of the integer estimate: the first row that differs, and on the row 4 below it
    the first and last columns that differ (against the true edges on that row)."""
    diff = np.abs(current.astype(float) - reference.astype(float)).max(axis=2) > THRESHOLD
    v = int(np.flatnonzero(diff[:, round((box.u_left + box.u_right) / 2)])[0])
    on = np.flatnonzero(diff[v + 4])  # the top row is only partly covered at the corners
    shift = box.du_dv * (v + 4 - box.v_top)
    return np.array([v - box.v_top, on[0] - box.u_left - shift, on[-1] - box.u_right - shift])


def errors(top: SilhouetteTop, box: Box) -> Array:
    return np.array(
        [top.v_top_px - box.v_top, top.u_left_px - box.u_left, top.u_right_px - box.u_right]
    )


# upright, leaning right, leaning left; edges 0.3-0.4 px from a pixel centre on the top row
# and on the row the integer estimate reads
BOXES = {
    "upright": Box(40.34, 70.37, 91.63, 0.0),
    "leaning right": Box(45.64, 66.31, 88.30, 0.08),
    "leaning left": Box(38.35, 72.62, 86.66, -0.05),
}


@pytest.mark.parametrize("name", list(BOXES))
def test_top_and_sides_within_hundredths(name: str) -> None:
    box = BOXES[name]
    ref, cur = frames(box, seed=len(name))
    top = silhouette_top(ref, cur, region_of(box), box.du_dv)
    err = errors(top, box)
    assert abs(err[0]) < TOP_TOL_PX, err
    assert np.all(np.abs(err[1:]) < SIDE_TOL_PX), err
    assert top.blur_px == pytest.approx((BLUR_PX,) * 3, abs=0.06)
    assert top.rows >= 40  # the window's rows below the top band (47 here)
    assert top.rms < 2 * NOISE
    # the tolerances can fail: the integer estimate is well outside them ...
    naive = naive_errors(ref, cur, box)
    assert abs(naive[0]) > 2.5 * TOP_TOL_PX, naive
    assert np.all(np.abs(naive[1:]) > 2.5 * SIDE_TOL_PX), naive
    # ... and so is a truth a quarter pixel away
    assert abs(err[0] - 0.25) > TOP_TOL_PX
    assert np.all(np.abs(err[1:] + 0.25) > SIDE_TOL_PX)


@pytest.mark.parametrize("name", sorted(BOXES))
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_flat_background(name: str, seed: int) -> None:
    """A box against an even grey background (sky, snow, asphalt): the easiest case by eye.

    Without texture behind it, a band of the background's colour or a band too thin to see
    with a colour running off could slide the boundary by up to the band's width (3.5 px on
    the sides, 1.8 px on the top before the colours were bounded and such a band dropped)."""
    box = BOXES[name]
    ref, cur = frames(box, seed=seed, texture=0.0)
    err = errors(silhouette_top(ref, cur, region_of(box), box.du_dv), box)
    assert abs(err[0]) < TOP_TOL_PX, err
    assert np.all(np.abs(err[1:]) < SIDE_TOL_PX), err


def test_corner_is_the_top_row_at_a_side() -> None:
    top = SilhouetteTop(40.3, 70.4, 91.6, 50, (0.6, 0.6, 0.6), 1.0)
    assert top.corner("left") == (70.4, 40.3)
    assert top.corner("right") == (91.6, 40.3)


def test_region_from_change_detection_and_a_fixed_blur() -> None:
    """The product's path: the region from `changed_regions`, one blur given for the pair."""
    box = BOXES["leaning right"]
    ref, cur = frames(box, seed=21)
    region = changed_regions(ref, cur, np.eye(3), np.eye(3))[0]
    top = silhouette_top(ref, cur, region, box.du_dv, blur_px=BLUR_PX)
    err = errors(top, box)
    assert abs(err[0]) < TOP_TOL_PX, err
    assert np.all(np.abs(err[1:]) < SIDE_TOL_PX), err
    assert top.blur_px == (BLUR_PX,) * 3


def test_gray_frames_give_the_colour_answer() -> None:
    box = BOXES["upright"]
    ref, cur = frames(box, seed=5)
    gray_ref, gray_cur = ref[..., 1].copy(), cur[..., 1].copy()
    gray = silhouette_top(gray_ref, gray_cur, region_of(box), box.du_dv)
    as_bgr = silhouette_top(
        np.repeat(gray_ref[..., None], 3, axis=2),
        np.repeat(gray_cur[..., None], 3, axis=2),
        region_of(box),
        box.du_dv,
    )
    assert errors(gray, box) == pytest.approx(errors(as_bgr, box), abs=1e-3)
    assert abs(errors(gray, box)[0]) < TOP_TOL_PX


def test_coverage_of_a_blurred_step_sums_to_the_covered_length() -> None:
    # pixels at -20..20 with the edge at 0.3: the object covers 20.5 - 0.3 px of them
    x = np.arange(-20.0, 21.0) - 0.3
    assert float(coverage(x, 0.6).sum()) == pytest.approx(20.2, abs=1e-9)
    assert np.all(np.diff(coverage(x, 0.6)) > -1e-12)  # rises, up to rounding near 1


# ---------------------------------------------------------------------------------------------
# Degenerate cases


def test_no_change_between_frames_is_refused() -> None:
    box = BOXES["upright"]
    rng = np.random.default_rng(11)
    bg = _background(rng)
    ref, again = _shoot(bg, rng), _shoot(bg, rng)  # fresh noise, nothing new
    with pytest.raises(SilhouetteRefused, match="no contrast"):
        silhouette_top(ref, again, region_of(box), 0.0)


def test_blank_frames_are_refused() -> None:
    blank = np.full((H, W, 3), 128, np.uint8)
    with pytest.raises(SilhouetteRefused, match="no contrast"):
        silhouette_top(blank, blank.copy(), region_of(BOXES["upright"]), 0.0)


def test_blank_current_against_a_textured_reference_is_refused() -> None:
    """Everything changed (a covered lens, a dropped frame): no object with sides to fit."""
    ref, _ = frames(BOXES["upright"], seed=12)
    blank = np.full((H, W, 3), 30, np.uint8)
    with pytest.raises(SilhouetteRefused, match="no object row below the top"):
        silhouette_top(ref, blank, region_of(BOXES["upright"]), 0.0)


@pytest.mark.parametrize(
    "box",
    [
        Box(3.4, 70.4, 91.6, 0.0),  # top at the image's top edge
        Box(40.3, -5.0, 16.6, 0.0),  # cut by the left edge
        Box(40.3, 140.4, 170.0, 0.0),  # cut by the right edge
        Box(H - 30.3, 70.4, 91.6, 0.0),  # top too near the bottom for its sides
    ],
    ids=["top", "left", "right", "bottom"],
)
def test_object_touching_the_image_border_is_refused(box: Box) -> None:
    ref, cur = frames(box, seed=13)
    with pytest.raises(SilhouetteRefused, match="too near the image edge"):
        silhouette_top(ref, cur, region_of(box), 0.0)


def test_object_wider_than_the_search_is_refused() -> None:
    box = Box(40.3, 20.4, 130.6, 0.0)  # its sides lie beyond 25 px of the top point
    ref, cur = frames(box, seed=14)
    with pytest.raises(SilhouetteRefused, match="no object row below the top"):
        silhouette_top(ref, cur, region_of(box), 0.0)


def test_too_narrow_a_top_is_refused() -> None:
    box = Box(40.3, 78.4, 82.6, 0.0)  # 4 px wide
    ref, cur = frames(box, seed=15)
    with pytest.raises(SilhouetteRefused, match="too narrow"):
        silhouette_top(ref, cur, region_of(box), 0.0)


def test_wrong_size_image_is_an_input_error() -> None:
    box = BOXES["upright"]
    ref, cur = frames(box, seed=16)
    with pytest.raises(InputError, match="differ"):
        silhouette_top(ref[:-1], cur, region_of(box), 0.0)
    with pytest.raises(InputError, match="differ"):
        silhouette_top(ref[..., 0].copy(), cur, region_of(box), 0.0)  # gray against BGR
    with pytest.raises(InputError, match="uint8"):
        silhouette_top(ref.astype(np.float32), cur, region_of(box), 0.0)
    with pytest.raises(InputError, match="gray or BGR"):
        silhouette_top(ref[..., :2].copy(), cur[..., :2].copy(), region_of(box), 0.0)
    with pytest.raises(InputError, match="uint8"):
        silhouette_top([[0]], cur, region_of(box), 0.0)  # type: ignore[arg-type]


def test_region_outside_the_image_is_an_input_error() -> None:
    box = BOXES["upright"]
    ref, cur = frames(box, seed=17)
    region = region_of(box)
    for uv in [(-3.0, 40.0), (W + 2.0, 40.0), (80.0, -1.0), (80.0, H), (float("nan"), 40.0)]:
        moved = ChangedRegion(region.bbox_px, region.area_px, uv, region.mask)
        with pytest.raises(InputError, match="outside the 160 x 120 image"):
            silhouette_top(ref, cur, moved, 0.0)
    other = ChangedRegion(region.bbox_px, region.area_px, region.top_uv, region.mask[:-8])
    with pytest.raises(InputError, match="mask"):
        silhouette_top(ref, cur, other, 0.0)


def test_bad_parameters_are_input_errors() -> None:
    box = BOXES["upright"]
    ref, cur = frames(box, seed=18)
    region = region_of(box)
    with pytest.raises(InputError, match="du_dv"):
        silhouette_top(ref, cur, region, float("nan"))
    with pytest.raises(InputError, match="blur_px"):
        silhouette_top(ref, cur, region, 0.0, blur_px=5.0)
    with pytest.raises(InputError, match="threshold"):
        silhouette_top(ref, cur, region, 0.0, threshold=0.0)


def test_fit_boundary_rejects_lines_that_do_not_match() -> None:
    lines = np.zeros((5, 40, 3))
    with pytest.raises(InputError, match="one shape"):
        fit_boundary(lines, lines[:4], np.zeros(5), +1, [20] * 5)
    with pytest.raises(InputError, match="as many shifts"):
        fit_boundary(lines, lines, np.zeros(4), +1, [20] * 5)
    with pytest.raises(InputError, match="side"):
        fit_boundary(lines, lines, np.zeros(5), 0, [20] * 5)
    with pytest.raises(InputError, match="too near the lines' ends"):
        fit_boundary(lines, lines, np.zeros(5), +1, [3] * 5)
    with pytest.raises(InputError, match="finite"):
        fit_boundary(lines * np.nan, lines, np.zeros(5), +1, [20] * 5)
