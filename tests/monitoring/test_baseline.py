"""BaselineDetector end to end on rendered demo frames: the crane drives in and is measured."""

from __future__ import annotations

import dataclasses
import math
from datetime import UTC, datetime

import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.capture.pair import FramePair
from towerwatch.capture.registration import ReferenceFrame
from towerwatch.capture.rtsp_reader import Frame
from towerwatch.devices.base import PTZPosition
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.relative_orientation import EXTRAS_KEY as ORIENTED_KEY
from towerwatch.geometry.triangulation import triangulate
from towerwatch.monitoring.baseline import BaselineDetector, BaselineParams, object_groups
from towerwatch.monitoring.detector import Candidate, DetectionInput, Detector
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import CameraSpec, Obstacle, Scene, build_dataclass, load_scene
from towerwatch.vision.epipolar import MatchParams

Array = NDArray[np.float64]
Image = NDArray[np.uint8]
CRANE_FOOT = (-24.0, 250.0, 0.0)  # where the demo drives the crane
DRIFT_DEG = {"left": (0.05, -0.03), "right": (-0.04, 0.02)}  # pan, tilt since the reference
SIDES = ("left", "right")
TOP_TOLERANCE_M = 0.5
ON_CRANE_TOLERANCE_M = 3.0


def _with_crane(scene: Scene) -> Scene:
    obstacles = tuple(
        dataclasses.replace(o, foot_gcs=CRANE_FOOT) if o.name == "crane" else o
        for o in scene.obstacles
    )
    return dataclasses.replace(scene, obstacles=obstacles)


def _crane(scene: Scene) -> Obstacle:
    return next(o for o in _with_crane(scene).obstacles if o.name == "crane")


def _crane_segments(ob: Obstacle) -> list[tuple[Array, Array]]:
    """Axis segments (GCS) of the crane as sim/render_objects.py draws it."""
    foot = np.asarray(ob.foot_gcs, dtype=np.float64)
    w = max(ob.width_m, 0.3)
    top = ob.height_m - w
    jib = ob.jib_m if ob.jib_m > 0 else 0.9 * ob.height_m
    az = math.radians(ob.azimuth_deg)
    fwd = np.array([math.sin(az), math.cos(az), 0.0])
    side = np.array([math.cos(az), -math.sin(az), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    head, apex = foot + top * z, foot + ob.height_m * z
    chord = head + 0.8 * w * z
    trolley = head + 0.6 * jib * fwd
    ballast = head - 0.3 * jib * 0.85 * fwd - 0.8 * z  # centres of the two cuboids
    cab = head + (w / 2 + 0.6) * side - z
    return [
        (foot, apex),  # mast
        (head, head + jib * fwd),  # jib
        (chord, chord + jib * fwd),
        (head, head - 0.3 * jib * fwd),  # counter-jib
        (apex, chord + 0.7 * jib * fwd),  # ties
        (apex, chord - 0.3 * jib * fwd),
        (ballast - w * side, ballast + w * side),
        (cab - 0.8 * fwd, cab + 0.8 * fwd),
        (trolley, trolley - (max(0.55 * top, 1.0) + 0.75) * z),  # hook line and block
    ]


def _distance_to_crane(X: Array, segments: list[tuple[Array, Array]]) -> float:
    best = math.inf
    for a, b in segments:
        ab = b - a
        s = float(np.clip((X - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(X - (a + s * ab))))
    return best


def _px_to_crane(cam: Camera, uv: tuple[float, float] | None) -> float:
    """Pixels from uv to the crane's members as `cam` sees them (sampled every ~5 cm)."""
    assert uv is not None
    pts = np.vstack(
        [np.linspace(a, b, 400) for a, b in _crane_segments(_crane(load_scene("demo")))]
    )
    return float(np.min(np.linalg.norm(project(cam, pts) - np.asarray(uv), axis=1)))


def _turned(spec: CameraSpec, side: str) -> Camera:
    home = preset_position(spec)
    dpan, dtilt = DRIFT_DEG[side]
    return camera_at(spec, PTZPosition(home.pan_deg + dpan, home.tilt_deg + dtilt, home.zoom))


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def renderers(demo: Scene) -> tuple[Renderer, Renderer]:
    """(clear corridor, crane driven in), sharing the painted ground."""
    clear = Renderer(demo)
    return clear, clear.with_scene(_with_crane(demo))


@pytest.fixture(scope="module")
def home_cams(demo: Scene) -> dict[str, Camera]:
    return {s: camera_at(getattr(demo, s), preset_position(getattr(demo, s))) for s in SIDES}


@pytest.fixture(scope="module")
def references(
    renderers: tuple[Renderer, Renderer], home_cams: dict[str, Camera]
) -> dict[str, ReferenceFrame]:
    return {
        s: ReferenceFrame(
            s, home_cams[s], renderers[0].render(home_cams[s], np.random.default_rng(k))
        )
        for k, s in enumerate(SIDES)
    }


def _input(
    references: dict[str, ReferenceFrame],
    images: dict[str, Image],
    cams_now: dict[str, Camera],
) -> DetectionInput:
    now = datetime.now(UTC)
    frames = {s: Frame(images[s], 1.0, now, 1, s) for s in SIDES}
    pair = FramePair(frames["left"], frames["right"], 0.0)
    cal = StereoCalibration((1920, 1080), cams_now["left"], cams_now["right"])
    R_delta = {s: cams_now[s].R @ references[s].camera.R.T for s in SIDES}
    return DetectionInput("span1", pair, cal, references, R_delta, 60.0, 400.0)


def _render(renderer: Renderer, cams: dict[str, Camera], seed: int) -> dict[str, Image]:
    return {
        s: renderer.render(cams[s], np.random.default_rng([seed, k])) for k, s in enumerate(SIDES)
    }


def _reconstruct(inp: DetectionInput, cands: list[Candidate]) -> Array:
    uv_l = np.array([c.uv_left for c in cands])
    uv_r = np.array([c.uv_right for c in cands])
    X: Array = triangulate(inp.calibration, uv_l, uv_r, 0.3).X
    return X


def test_is_a_detector() -> None:
    det = BaselineDetector()
    assert isinstance(det, Detector) and det.name == "baseline"
    with pytest.raises(ValueError, match="upper_fraction"):
        BaselineParams(upper_fraction=0.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_unchanged_scene_gives_no_candidates(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    seed: int,
) -> None:
    inp = _input(references, _render(renderers[0], home_cams, seed), home_cams)
    assert BaselineDetector().detect(inp) == []


@pytest.mark.parametrize("drifted", [False, True])
def test_crane_is_found_and_its_top_measured(
    demo: Scene,
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    drifted: bool,
) -> None:
    cams_now = {s: _turned(getattr(demo, s), s) for s in SIDES} if drifted else home_cams
    inp = _input(references, _render(renderers[1], cams_now, 7), cams_now)
    found = BaselineDetector().detect(inp)
    cands = [c for c in found if c.unmeasured is None]
    assert cands, "the crane was not detected"
    assert all(c.source == "baseline" and c.object_class == "other" for c in found)
    assert all(c.uv_right is not None and c.score is not None and c.score > 0.8 for c in cands)
    # a part none of whose points matched goes out unmeasured, at its top on the crane
    unmatched = [c for c in found if c.unmeasured is not None]
    assert all(c.uv_right is None for c in unmatched)
    assert all(_px_to_crane(inp.calibration.left, c.uv_left) < 3.0 for c in unmatched)
    X = _reconstruct(inp, cands)
    crane = _crane(demo)
    segments = _crane_segments(crane)
    off_m = [_distance_to_crane(x, segments) for x in X]
    top = X[int(np.argmax(X[:, 2]))]
    print(
        f"\n{len(cands)} candidates (drifted={drifted}); highest at z = {top[2]:.2f} m "
        f"(crane top {crane.height_m} m); distance to the crane's members: max "
        f"{max(off_m):.2f} m, median {np.median(off_m):.2f} m"
    )
    assert max(off_m) < ON_CRANE_TOLERANCE_M, X  # every candidate lies on the crane
    # its hook block is a changed region of its own (the rope is too thin to change): one
    # object all the same, so one group (one alarm)
    assert len({c.group for c in cands}) == 1, {c.group for c in cands}
    assert abs(top[2] - crane.height_m) < TOP_TOLERANCE_M
    assert np.hypot(top[0] - CRANE_FOOT[0], top[1] - CRANE_FOOT[1]) < ON_CRANE_TOLERANCE_M


def test_change_seen_by_one_camera_only_gives_nothing(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    """The crane in the left frame only (the right one unchanged): no match, so no guess."""
    crane_now = _render(renderers[1], home_cams, 8)
    clear_now = _render(renderers[0], home_cams, 8)
    inp = _input(references, {"left": crane_now["left"], "right": clear_now["right"]}, home_cams)
    assert BaselineDetector().detect(inp) == []


def test_a_change_both_cameras_see_that_matches_nowhere_goes_out_unmeasured(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    """Every match refused (a ZNCC of 0.999 asked): each changed region of the crane goes
    out as one candidate at its top, unmeasured, its refusals the reason; nothing guessed."""
    inp = _input(references, _render(renderers[1], home_cams, 7), home_cams)
    strict = BaselineParams(match=MatchParams(min_score=0.999))
    cands = BaselineDetector(strict).detect(inp)
    assert cands
    for c in cands:
        assert c.uv_right is None and c.unmeasured is not None
        assert "no reliable match for any of the changed region's" in c.unmeasured
        assert "low score" in c.unmeasured, c.unmeasured
        assert c.region_left is not None and _px_to_crane(home_cams["left"], c.uv_left) < 3.0
    assert len(cands) == len({c.uv_left for c in cands})  # one per region


def test_a_left_change_whose_epipolar_curve_misses_every_right_change_gives_nothing(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    """The crane in the left frame; in the right one only a patch far below its epipolar
    curves (a smear on the lens): no camera pair sees one object, so not even unmeasured."""
    crane_now = _render(renderers[1], home_cams, 8)
    right = _render(renderers[0], home_cams, 8)["right"].copy()
    right[950:1010, 100:220] = 255
    inp = _input(references, {"left": crane_now["left"], "right": right}, home_cams)
    assert BaselineDetector().detect(inp) == []


def test_missing_reference_is_named(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    inp = _input(references, _render(renderers[1], home_cams, 8), home_cams)
    inp = dataclasses.replace(inp, references={"left": references["left"]})
    with pytest.raises(ValueError, match="span1: no right reference"):
        BaselineDetector().detect(inp)


def test_one_point_per_region_gives_only_top_points(
    demo: Scene,
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    inp = _input(references, _render(renderers[1], home_cams, 9), home_cams)
    found = BaselineDetector(BaselineParams(points_per_region=1)).detect(inp)
    assert 1 <= len(found) <= BaselineParams().max_regions
    X = _reconstruct(inp, [c for c in found if c.unmeasured is None])
    assert abs(float(X[:, 2].max()) - _crane(demo).height_m) < TOP_TOLERANCE_M


def test_regions_of_one_object_share_a_group_and_one_in_front_does_not() -> None:
    """A jib and its hook block (near boxes, one range) are one object; a tree 40 m in front
    of the crane, overlapping it in the image, is another; a chain of near regions is one."""
    jib, hook, tree = (300, 30, 850, 500), (675, 295, 691, 312), (600, 250, 700, 560)
    assert object_groups([jib, hook, tree], [250.0, 256.0, 210.0], 20, 0.06) == [0, 0, 2]
    assert object_groups([hook, jib], [256.0, 250.0], 20, 0.06) == [0, 0]
    far_box = (900, 30, 950, 80)  # 50 px right of the jib's box
    assert object_groups([jib, far_box], [250.0, 250.0], 20, 0.06) == [0, 1]
    chain = [(0, 0, 10, 10), (25, 0, 35, 10), (50, 0, 60, 10)]
    assert object_groups(chain, [100.0, 100.0, 100.0], 20, 0.06) == [0, 0, 0]
    with pytest.raises(ValueError, match="merge_range_fraction"):
        BaselineParams(merge_range_fraction=1.0)


def _off_across(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> DetectionInput:
    """The crane's frames with the right principal point 3 px off across the lines."""
    K = home_cams["right"].K.copy()
    K[1, 2] += 3.0
    right_off = Camera(K, home_cams["right"].dist, home_cams["right"].R, home_cams["right"].t)
    inp = _input(references, _render(renderers[1], home_cams, 7), home_cams)
    cal = StereoCalibration((1920, 1080), home_cams["left"], right_off)
    return dataclasses.replace(inp, calibration=cal)


def test_a_calibration_off_across_its_epipolar_lines_is_matched_across_the_band(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    """The calibration's right principal point 3 px off across its (near-horizontal) epipolar
    lines, as a survey calibration can be high in the image and far away: on the calibrated
    curves the hook block no longer matches and goes unmeasured; with the curves moved
    across the band it is measured, and every measured point lies on the crane."""
    inp = _off_across(renderers, home_cams, references)
    on_line = BaselineDetector(BaselineParams(across_steps_px=())).detect(inp)
    banded = BaselineDetector().detect(inp)
    n_unmeasured = [sum(c.unmeasured is not None for c in cs) for cs in (on_line, banded)]
    print(f"\nunmeasured regions on the line / across the band: {n_unmeasured}")
    assert n_unmeasured[1] < n_unmeasured[0], n_unmeasured
    # the regions matched across the band: their points lie on the crane (the points matched
    # on the line stay as they were, biased along slanted members by the 3 px)
    before = {c.uv_left for c in on_line if c.unmeasured is None}
    recovered = [c for c in banded if c.unmeasured is None and c.uv_left not in before]
    assert recovered
    assert before == {c.uv_left for c in banded if c.unmeasured is None} - {
        c.uv_left for c in recovered
    }
    segments = _crane_segments(_crane(load_scene("demo")))
    off_m = [_distance_to_crane(x, segments) for x in _reconstruct(inp, recovered)]
    assert max(off_m) < ON_CRANE_TOLERANCE_M, off_m


@pytest.mark.parametrize("steps", [(0.5, 40.0), (1.5, 0.75), (0.0, 1.0), (1.0, 1.0)])
def test_band_steps_must_rise_within_ten_pixels(steps: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="across_steps_px"):
        BaselineParams(across_steps_px=steps)
    assert BaselineParams(across_steps_px=(0.5, 2.0)).across_steps_px == (0.5, 2.0)


# The soak's crane (tests/soak/test_soak.py), parked out of view for the references and driven
# to its nearer place, where a tree 50 m in front hides the middle of its mast.
SOAK_CRANE = {"kind": "crane", "height_m": 22.0, "width_m": 1.6, "jib_m": 22.0, "azimuth_deg": 60.0}
SOAK_PARKED, SOAK_NEARER = (-95.0, 250.0, 0.0), (-25.0, 220.0, 0.0)


def _soak_scene(demo: Scene, foot: tuple[float, float, float]) -> Scene:
    crane = build_dataclass(Obstacle, {**SOAK_CRANE, "foot_gcs": list(foot), "name": "crane"})
    others = tuple(o for o in demo.obstacles if o.kind != "crane")
    return dataclasses.replace(demo, obstacles=(*others, crane))


@pytest.fixture(scope="module")
def nearer_crane(
    demo: Scene, home_cams: dict[str, Camera]
) -> tuple[dict[str, ReferenceFrame], dict[str, Image], list[tuple[Array, Array]]]:
    parked = Renderer(_soak_scene(demo, SOAK_PARKED))
    driven = parked.with_scene(_soak_scene(demo, SOAK_NEARER))
    refs = {
        s: ReferenceFrame(s, home_cams[s], parked.render(home_cams[s], np.random.default_rng(k)))
        for k, s in enumerate(SIDES)
    }
    crane = next(o for o in _soak_scene(demo, SOAK_NEARER).obstacles if o.name == "crane")
    return refs, _render(driven, home_cams, 0), _crane_segments(crane)


def _oriented(inp: DetectionInput) -> DetectionInput:
    """The input with its calibration marked as moved onto its reference pair."""
    cal = dataclasses.replace(inp.calibration, extras={ORIENTED_KEY: {"accepted": True}})
    return dataclasses.replace(inp, calibration=cal)


def test_a_region_top_beside_a_nearer_static_edge_is_not_matched_to_that_edge(
    nearer_crane: tuple[dict[str, ReferenceFrame], dict[str, Image], list[tuple[Array, Array]]],
    home_cams: dict[str, Camera],
) -> None:
    """Where the mast comes out below the tree, the region's top window holds the tree's edge
    and matches at the tree's range, 50 m in front of the crane; the reference pair matches
    that window as well (better), so the match is of the static scene and is refused."""
    refs, images, segments = nearer_crane
    inp = _oriented(_input(refs, images, home_cams))
    unchecked = BaselineDetector(BaselineParams(static_check=False)).detect(inp)
    checked = BaselineDetector().detect(inp)
    off = {
        name: [
            _distance_to_crane(x, segments)
            for x in _reconstruct(inp, [c for c in cands if c.uv_right is not None])
        ]
        for name, cands in (("unchecked", unchecked), ("checked", checked))
    }
    assert max(off["unchecked"]) > 30.0, off  # the tree's edge, measured as an object
    assert max(off["checked"]) < ON_CRANE_TOLERANCE_M, off
    assert len(off["checked"]) >= len(off["unchecked"]) - 2  # only the edge's points went


def test_an_oriented_calibration_is_not_searched_across_the_band(
    renderers: tuple[Renderer, Renderer],
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
) -> None:
    """The band makes up for a survey's curves off across the lines; on a calibration moved
    onto its reference pair it is not tried: the hook block 3 px off stays unmeasured."""
    inp = _off_across(renderers, home_cams, references)
    on_line = BaselineDetector(BaselineParams(across_steps_px=())).detect(inp)
    oriented = BaselineDetector().detect(_oriented(inp))
    assert {c.uv_left for c in oriented} == {c.uv_left for c in on_line}
    assert sum(c.unmeasured is not None for c in oriented) >= 1
