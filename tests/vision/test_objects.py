"""Clustering and measuring objects on exact synthetic disparity maps (ray casting)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.conductor import Catenary, nearest_clearance
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.scene import load_scene
from towerwatch.vision.dense import DenseCloud, Rectification, cloud_from_disparity, rectify
from towerwatch.vision.ground import GroundModel
from towerwatch.vision.objects import (
    DetectedObject,
    ObjectParams,
    conductor_band,
    find_objects,
    object_mask,
    top_row_by_consistency,
)

Array = NDArray[np.float64]
Box = tuple[float, float, float, float, float, float]  # x0, x1, y0, y1, z0, z1 (GCS, m)
RANGE_M = (60.0, 400.0)
SIGMA_D = 0.3
MAST: Box = (-4.0, -2.0, 199.0, 201.0, 0.0, 18.0)


@pytest.fixture(scope="module")
def rect() -> Rectification:
    demo = load_scene("demo")
    left, right = (camera_at(s, preset_position(s)) for s in (demo.left, demo.right))
    return rectify(left, right, (1920, 1080), 0.5)


@pytest.fixture(scope="module")
def conductors() -> list[Catenary]:
    demo = load_scene("demo")
    return [Catenary.from_sag(c.name, c.A_gcs, c.B_gcs, c.sag_m) for c in demo.conductors]


@pytest.fixture(scope="module")
def flat() -> GroundModel:
    n_y, n_x = 181, 41  # y 40..400, x -40..40, 2 m cells
    return GroundModel(
        -40.0, 40.0, 2.0, np.zeros((n_y, n_x)), np.ones((n_y, n_x), bool),
        np.zeros((n_y, n_x), bool), (0.0, 0.0, 0.0),
    )  # fmt: skip


def _rays(rect: Rectification) -> Array:
    """GCS direction of every canvas pixel, scaled so that X = C + Z * d at rectified depth Z."""
    w, h = rect.canvas_px
    u = np.arange(w) - rect.K_rect[0, 2]
    v = np.arange(h) - rect.K_rect[1, 2]
    grid = np.stack(np.meshgrid(u, v), axis=-1) / rect.f_px
    d = np.concatenate([grid, np.ones((h, w, 1))], axis=-1)
    out: Array = d @ rect.R_gcs_from_rect.T
    return out


def _cast(rect: Rectification, boxes: list[Box]) -> DenseCloud:
    """Exact disparities of the ground z = 0 and axis-aligned boxes; the sky is invalid."""
    d = _rays(rect)
    C = rect.left.center_gcs
    with np.errstate(divide="ignore", invalid="ignore"):
        z_hit = np.where(d[..., 2] < 0, -C[2] / d[..., 2], np.inf)
        for x0, x1, y0, y1, z0, z1 in boxes:
            t_lo = np.full(z_hit.shape, -np.inf)
            t_hi = np.full(z_hit.shape, np.inf)
            for k, (a, b) in enumerate(((x0, x1), (y0, y1), (z0, z1))):
                ta, tb = (a - C[k]) / d[..., k], (b - C[k]) / d[..., k]
                t_lo = np.maximum(t_lo, np.minimum(ta, tb))
                t_hi = np.minimum(t_hi, np.maximum(ta, tb))
            hit = (t_hi >= t_lo) & (t_lo > 0)
            z_hit = np.where(hit & (t_lo < z_hit), t_lo, z_hit)
        disp = (rect.fb_px_m / z_hit).astype(np.float32)
    valid = np.isfinite(z_hit)
    w, h = rect.canvas_px
    return cloud_from_disparity(rect, (0, 0, w, h), disp, valid)


def _objects(
    cloud: DenseCloud,
    flat: GroundModel,
    conductors: list[Catenary],
    params: ObjectParams | None = None,
) -> list[DetectedObject]:
    sel = object_mask(cloud, flat, conductors, RANGE_M, SIGMA_D, params)
    return find_objects(cloud, sel, flat, conductors, params)


def _box_surface(box: Box, step: float = 0.25) -> Array:
    x0, x1, y0, y1, z0, z1 = box
    g = np.stack(
        np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step),
                    np.arange(z0, z1 + 1e-9, step), indexing="ij"),
        axis=-1,
    ).reshape(-1, 3)  # fmt: skip
    return g


def test_ground_alone_gives_nothing(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    cloud = _cast(rect, [])
    sel = object_mask(cloud, flat, conductors, RANGE_M, SIGMA_D)
    assert sel.stats.kept == 0 and sel.stats.ground > 100000 and sel.stats.invalid > 0
    assert find_objects(cloud, sel, flat, conductors) == []


def test_a_mast_is_found_with_its_top_and_nearest_point(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    cloud = _cast(rect, [MAST])
    (obj,) = _objects(cloud, flat, conductors)
    true_min = min(nearest_clearance(conductors, p).distance_m for p in _box_surface(MAST)[::7])
    print(
        f"\ntop {obj.top.X_gcs.round(2)}, clearance {obj.clearance.distance_m:.2f} m "
        f"(true least {true_min:.2f} m), class {obj.object_class}"
    )
    assert abs(obj.top.X_gcs[2] - 18.0) < 0.15  # a half-size pixel is 8 cm at 200 m
    assert abs(obj.height_m - 18.0) < 0.15
    assert abs(obj.range_m - 199.0) < 2.0
    assert obj.clearance.distance_m == pytest.approx(true_min, abs=0.15)
    assert obj.object_class == "crane"  # tall and slender
    assert obj.top_in_view
    for pt in (obj.top, obj.nearest, *obj.top_alternates):
        assert np.allclose(pt.uv_left, project(rect.left, pt.X_gcs)[0], atol=1e-3)
    assert len(obj.top_alternates) == ObjectParams().alternates


def test_a_gap_through_an_object_does_not_split_it(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    """A conductor's band cutting a jib leaves two pieces of one object: they are joined."""
    cloud = _cast(rect, [MAST])
    uv, _ = rect.rect_from_gcs(np.array([[-3.0, 199.0, 9.0]]))
    row = int(round(uv[0, 1]))
    cloud.valid[row - 3 : row + 4, :] = False  # a 7-px stripe across the mast
    assert len(_objects(cloud, flat, conductors)) == 1


def test_objects_at_different_ranges_are_split(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    """A mast in front of a wall touches it in the image only."""
    wall: Box = (-12.0, 6.0, 280.0, 281.0, 0.0, 12.0)
    objs = _objects(_cast(rect, [MAST, wall]), flat, conductors)
    assert sorted(round(o.range_m, -1) for o in objs) == [200.0, 280.0]


@pytest.mark.parametrize(
    "y_m", [45.0, 450.0], ids=["the tower side, nearer than near", "beyond far"]
)
def test_objects_outside_the_range_are_excluded(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary], y_m: float
) -> None:
    box: Box = (-3.0, -1.0, y_m, y_m + 2.0, 0.0, 15.0)
    cloud = _cast(rect, [box])
    sel = object_mask(cloud, flat, conductors, RANGE_M, SIGMA_D)
    assert sel.stats.out_of_range > 0
    assert find_objects(cloud, sel, flat, conductors) == []


def test_conductor_points_are_masked_by_their_band(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    """Points on the conductors themselves, as SGBM gives them against the sky."""
    cloud = _cast(rect, [])
    w, h = rect.canvas_px
    line = conductor_band(rect, (0, 0, w, h), conductors, 1)  # a 3-pixel-wide line
    rows, cols = np.nonzero(line)
    d = _rays(rect)[rows, cols]
    # the depth where each pixel's ray passes nearest to a conductor sample
    S = np.vstack([c.sample(2000) for c in conductors])
    C = rect.left.center_gcs
    along = (S - C) @ (d / np.linalg.norm(d, axis=1, keepdims=True)).T  # (n_samples, n_px)
    perp = np.linalg.norm(S - C, axis=1)[:, None] ** 2 - along**2
    k = np.argmin(perp, axis=0)
    depth = along[k, np.arange(len(k))] / np.linalg.norm(d, axis=1)
    ok = (depth > 60) & (depth < 400)
    cloud.disparity_px[rows[ok], cols[ok]] = rect.fb_px_m / depth[ok]
    cloud.valid[rows[ok], cols[ok]] = True
    fixed = cloud_from_disparity(rect, cloud.roi_px, cloud.disparity_px, cloud.valid)
    assert _objects(fixed, flat, conductors) == []
    bare = ObjectParams(band_px=0, open_px=0, min_pixels=10)
    found = _objects(fixed, flat, conductors, bare)
    assert found and all(o.clearance.distance_m < 0.5 for o in found)


def test_top_row_by_consistency_finds_where_the_object_begins() -> None:
    """Object rows from 50 down match at disparity 20 px, the background above at 5 px."""
    rng = np.random.default_rng(4)
    f, B = 1000.0, 1.0
    K = np.array([[f, 0.0, 100.0], [0.0, f, 60.0], [0.0, 0.0, 1.0]])
    cam_l = Camera(K)
    cam_r = Camera(K, t=np.array([-B, 0.0, 0.0]))
    bg = rng.uniform(40, 220, (120, 260))
    obj = rng.uniform(40, 220, (120, 260))
    left = bg[:, 30:230].copy()
    left[50:, 60:140] = obj[50:, 60:140]
    right = bg[:, 35:235].copy()  # background disparity 5 px
    right[50:, 40:120] = obj[50:, 60:140]  # object disparity 20 px
    left8, right8 = left.astype(np.uint8), right.astype(np.uint8)
    row = top_row_by_consistency(left8, right8, cam_l, cam_r, (100.0, 46.0), f * B / 20.0)
    assert row == (100.0, 50.0)
    assert top_row_by_consistency(left8, right8, cam_l, cam_r, (100.0, 2.0), 50.0) is None


def test_an_object_hanging_in_front_of_farther_ground_is_floating(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    """A lattice matched at the wrong period shows as such a ghost; a hidden foot does not."""
    ghost: Box = (-4.0, -2.0, 150.0, 151.0, 8.0, 11.0)  # below the cameras: ground behind
    (obj,) = _objects(_cast(rect, [ghost]), flat, conductors)
    assert obj.floating
    # the same piece above a nearer wall that hides whatever holds it up
    wall: Box = (-8.0, 2.0, 120.0, 121.0, 0.0, 9.0)
    objs = _objects(_cast(rect, [ghost, wall]), flat, conductors)
    assert len(objs) == 2 and not any(o.floating for o in objs)
    (mast,) = _objects(_cast(rect, [MAST]), flat, conductors)
    assert not mast.floating


def test_an_object_in_the_sky_with_nothing_below_it_is_floating(
    rect: Rectification, flat: GroundModel, conductors: list[Catenary]
) -> None:
    """Above the horizon nothing is matched below a piece 16 m up: no support is seen."""
    high: Box = (-16.0, -13.0, 200.0, 203.0, 16.0, 19.0)  # the rays below it meet no ground
    cloud = _cast(rect, [high])
    (obj,) = _objects(cloud, flat, conductors)
    assert obj.floating
    # held up by a mast right under it, it stands
    (crane,) = _objects(
        _cast(rect, [high, (-15.5, -14.0, 200.5, 202.0, 0.0, 16.0)]), flat, conductors
    )
    assert not crane.floating
    # with no share of valid disparities required, the sky below cannot tell
    lax = ObjectParams(float_valid_fraction=0.0)
    (obj,) = _objects(cloud, flat, conductors, lax)
    assert not obj.floating
