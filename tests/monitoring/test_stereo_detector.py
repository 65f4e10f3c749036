"""StereoDetector end to end on rendered demo frames with known truth.

References are rendered once from the clear corridor (no obstacles, no calibration poles);
current frames add one obstacle with `dataclasses.replace`. Heights and clearances are read
after the cycle's own measurement step (`monitoring.measure.measure_candidates`), i.e. after
triangulation of the refined pixel pairs.
"""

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
from towerwatch.geometry.camera import Camera
from towerwatch.geometry.conductor import Catenary, Clearance, nearest_clearance
from towerwatch.monitoring.detector import Candidate, DetectionInput, Detector
from towerwatch.monitoring.measure import Measured, depth_range_m, measure_candidates
from towerwatch.monitoring.stereo_detector import (
    DARK,
    FEW_DISPARITIES,
    LOW_TEXTURE,
    FrameRefused,
    StereoDetector,
    StereoParams,
    _attach,
)
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import CameraSpec, Obstacle, PoleGrid, Scene, load_scene
from towerwatch.vision.objects import DetectedObject, ObjectParams, ObjectPoint

Array = NDArray[np.float64]
Image = NDArray[np.uint8]
SIDES = ("left", "right")
NEAR_M, FAR_M = 60.0, 400.0
CRANE_FOOT = (-24.0, 250.0, 0.0)  # where the demo drives the crane: its jib reaches phase A
TREE = Obstacle("Tx", (3.0, 180.0, 0.0), 12.0, kind="tree", width_m=6.0)
DRIFT_DEG = {"left": (0.05, -0.03), "right": (-0.04, 0.02)}  # pan, tilt since the reference
TOP_TOLERANCE_M = 0.25  # crane apex at 250 m (1 px = 5 cm there)
ON_OBJECT_M = 1.5  # every measured point lies this close to the crane's members


def _clear(scene: Scene) -> Scene:
    return dataclasses.replace(scene, obstacles=(), check_poles=(), poles=PoleGrid((), ()))


def _crane(scene: Scene, foot: tuple[float, float, float] = CRANE_FOOT) -> Obstacle:
    crane = next(o for o in scene.obstacles if o.name == "crane")
    return dataclasses.replace(crane, foot_gcs=foot)


def _crane_segments(ob: Obstacle) -> list[tuple[Array, Array]]:
    """Axis segments (GCS) of the crane as sim/render_objects.py draws it."""
    foot = np.asarray(ob.foot_gcs, dtype=np.float64)
    w = max(ob.width_m, 0.3)
    top = ob.height_m - w
    jib = ob.jib_m if ob.jib_m > 0 else 0.9 * ob.height_m
    az = math.radians(ob.azimuth_deg)
    fwd = np.array([math.sin(az), math.cos(az), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    head, apex = foot + top * z, foot + ob.height_m * z
    chord = head + 0.8 * w * z
    trolley = head + 0.6 * jib * fwd
    return [
        (foot, apex),
        (head, head + jib * fwd),
        (chord, chord + jib * fwd),
        (head, head - 0.3 * jib * fwd),
        (apex, chord + 0.7 * jib * fwd),
        (apex, chord - 0.3 * jib * fwd),
        (trolley, trolley - (max(0.55 * top, 1.0) + 0.75) * z),
    ]


def _distance_to(X: Array, segments: list[tuple[Array, Array]]) -> float:
    best = math.inf
    for a, b in segments:
        ab = b - a
        s = float(np.clip((X - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(X - (a + s * ab))))
    return best


def _turned(spec: CameraSpec, side: str) -> Camera:
    home = preset_position(spec)
    dpan, dtilt = DRIFT_DEG[side]
    return camera_at(spec, PTZPosition(home.pan_deg + dpan, home.tilt_deg + dtilt, home.zoom))


@pytest.fixture(scope="module")
def demo() -> Scene:
    return load_scene("demo")


@pytest.fixture(scope="module")
def conductors(demo: Scene) -> list[Catenary]:
    return [Catenary.from_sag(c.name, c.A_gcs, c.B_gcs, c.sag_m) for c in demo.conductors]


@pytest.fixture(scope="module")
def renderer(demo: Scene) -> Renderer:
    return Renderer(_clear(demo))


@pytest.fixture(scope="module")
def home_cams(demo: Scene) -> dict[str, Camera]:
    return {s: camera_at(getattr(demo, s), preset_position(getattr(demo, s))) for s in SIDES}


@pytest.fixture(scope="module")
def references(renderer: Renderer, home_cams: dict[str, Camera]) -> dict[str, ReferenceFrame]:
    return {
        s: ReferenceFrame(s, home_cams[s], renderer.render(home_cams[s], np.random.default_rng(k)))
        for k, s in enumerate(SIDES)
    }


@pytest.fixture(scope="module")
def detector(conductors: list[Catenary]) -> StereoDetector:
    """One detector for the module: it learns the ground of the references once."""
    return StereoDetector(conductors)


def _render(renderer: Renderer, cams: dict[str, Camera], seed: int) -> dict[str, Image]:
    return {
        s: renderer.render(cams[s], np.random.default_rng([seed, k])) for k, s in enumerate(SIDES)
    }


def _input(
    references: dict[str, ReferenceFrame], images: dict[str, Image], cams: dict[str, Camera]
) -> DetectionInput:
    now = datetime.now(UTC)
    frames = {s: Frame(images[s], 1.0, now, 1, s) for s in SIDES}
    pair = FramePair(frames["left"], frames["right"], 0.0)
    cal = StereoCalibration((1920, 1080), cams["left"], cams["right"])
    R_delta = {s: cams[s].R @ references[s].camera.R.T for s in SIDES}
    return DetectionInput("span1", pair, cal, references, R_delta, NEAR_M, FAR_M)


def _measure(
    inp: DetectionInput, cands: list[Candidate], conductors: list[Catenary]
) -> list[Measured]:
    measured, _ = measure_candidates(
        cands,
        inp.pair.left.image,
        inp.pair.right.image,
        inp.calibration,
        conductors,
        depth_range_m(NEAR_M, FAR_M),
        corridor_m=(NEAR_M, FAR_M),
    )
    return measured


def test_is_a_detector(conductors: list[Catenary]) -> None:
    det = StereoDetector(conductors)
    assert isinstance(det, Detector) and det.name == "stereo"
    with pytest.raises(ValueError, match="conductors"):
        StereoDetector([])
    with pytest.raises(ValueError, match="max_clearance_m"):
        StereoParams(max_clearance_m=0.0)


@pytest.mark.parametrize("seed", [1, 2])
def test_clear_corridor_gives_nothing(
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
    seed: int,
) -> None:
    """No false alarm: nothing stands in the clear corridor, conductors included."""
    inp = _input(references, _render(renderer, home_cams, seed), home_cams)
    assert detector.detect(inp) == []
    assert detector.last_refusal is None and detector.last_objects == ()


@pytest.mark.parametrize("drifted", [False, True])
def test_crane_found_and_its_top_measured(
    demo: Scene,
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
    conductors: list[Catenary],
    drifted: bool,
) -> None:
    crane = _crane(demo)
    cams = {s: _turned(getattr(demo, s), s) for s in SIDES} if drifted else home_cams
    scene = dataclasses.replace(_clear(demo), obstacles=(crane,))
    inp = _input(references, _render(renderer.with_scene(scene), cams, 7), cams)
    cands = detector.detect(inp)
    assert cands, "the crane was not detected"
    assert all(c.source == "stereo" and c.group and c.group.startswith("stereo:") for c in cands)
    main = detector.last_objects[0]  # nearest to a conductor first: the crane's jib
    assert main.object_class == "crane"
    measured = _measure(inp, cands, conductors)
    segments = _crane_segments(crane)
    X = np.array([m.obj.X_gcs for m in measured])
    off = [_distance_to(x, segments) for x in X]
    top = X[int(np.argmax(X[:, 2]))]
    true_min = min(nearest_clearance(conductors, p).distance_m for p in _samples(segments))
    got_min = min(m.obj.clearance.distance_m for m in measured)
    print(
        f"\n{len(cands)} candidates, {len(measured)} measured (drifted={drifted}); top z = "
        f"{top[2]:.3f} m (apex {crane.height_m} m); off the crane max {max(off):.2f} m; "
        f"least clearance {got_min:.2f} m (true {true_min:.2f} m)"
    )
    assert max(off) < ON_OBJECT_M
    assert abs(top[2] - crane.height_m) < TOP_TOLERANCE_M
    # the top over the mast is its apex (a jib piece the dense match cut off floats beside
    # it and may measure as high)
    mast = X[np.hypot(X[:, 0] - CRANE_FOOT[0], X[:, 1] - CRANE_FOOT[1]) < 2.0]
    assert len(mast), "nothing was measured over the mast"
    assert abs(mast[:, 2].max() - crane.height_m) < TOP_TOLERANCE_M
    assert {o.object_class for o in detector.last_objects} == {"crane"}
    # one crane, one group: a held piece's candidates carry its holder's group
    assert len({c.group for c in cands}) == 1, {c.group for c in cands}
    assert abs(got_min - true_min) < 0.5


def _samples(segments: list[tuple[Array, Array]], step_m: float = 0.5) -> list[Array]:
    out = []
    for a, b in segments:
        n = max(int(np.linalg.norm(b - a) / step_m), 1) + 1
        out += [a + t * (b - a) for t in np.linspace(0.0, 1.0, n)]
    return out


def test_tree_found_with_its_height(
    demo: Scene,
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
    conductors: list[Catenary],
) -> None:
    scene = dataclasses.replace(_clear(demo), obstacles=(TREE,))
    inp = _input(references, _render(renderer.with_scene(scene), home_cams, 8), home_cams)
    cands = detector.detect(inp)
    assert len(detector.last_objects) == 1
    obj = detector.last_objects[0]
    assert obj.object_class == "tree"
    assert abs(obj.range_m - TREE.foot_gcs[1]) < 6.0
    measured = _measure(inp, cands, conductors)
    assert measured, "no candidate of the tree could be measured"
    z_top = max(m.obj.X_gcs[2] for m in measured)
    print(f"\ntree top z = {z_top:.3f} m (true {TREE.height_m} m)")
    assert abs(z_top - TREE.height_m) < 0.3


# A ghost's stand-in: a box truly in the air 15 m up, 100 m in front of the crane's jib and
# in line with it in the image, the way a jib lattice matched a period off showed in a demo run
# (a critical alarm 18 m up at 148 m). Tree T2's crown (x -20, y 170) is within `attach_m`
# of it in GCS (range noise) but its top is 3 m below the box. A load hung 6 m under the
# jib (nothing renders its rope) floats against the sky too, but its crane holds it.
GHOST = Obstacle("ghost", (-12.0, 150.0, 15.0), 2.0, kind="box", width_m=3.0, length_m=3.0)
T2 = Obstacle("T2", (-20.0, 170.0, 0.0), 12.0, kind="tree", width_m=7.0)
LOAD = Obstacle("load", (-15.0, 255.0, 14.0), 1.5, kind="box", width_m=2.0, length_m=2.0)


def _near(measured: list[Measured], ob: Obstacle, within_m: float) -> list[Measured]:
    centre = np.asarray(ob.foot_gcs) + [0.0, 0.0, ob.height_m / 2]
    return [m for m in measured if np.linalg.norm(m.obj.X_gcs - centre) < within_m]


def test_an_object_in_the_air_held_by_nothing_is_dropped_and_a_hung_load_kept(
    demo: Scene,
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
    conductors: list[Catenary],
) -> None:
    crane = _crane(demo)
    scene = dataclasses.replace(_clear(demo), obstacles=(crane, T2, GHOST, LOAD))
    inp = _input(references, _render(renderer.with_scene(scene), home_cams, 12), home_cams)
    measured = _measure(inp, detector.detect(inp), conductors)
    assert _near(measured, GHOST, 6.0) == [], "the box in the air was reported"
    assert not _objects_near(detector, GHOST, 6.0)
    assert _near(measured, LOAD, 4.0), "the load under the jib was dropped"
    assert min(m.obj.clearance.distance_m for m in measured) < 4.0  # the jib over phase A
    assert _near(measured, T2, 8.0), "the tree was dropped"
    # Attached by GCS distance alone (held at any height), T2 would hold the box.
    loose = StereoDetector(conductors, StereoParams(attach_above_m=math.inf))
    loose.detect(inp)
    assert _objects_near(loose, GHOST, 6.0)


def _blob(
    k: int, cls: str, floating: bool, points_gcs: list[tuple[float, float, float]]
) -> DetectedObject:
    """A detected object made of the given GCS points (only what `_attach` reads is real)."""
    X = np.array(points_gcs, dtype=np.float64)
    top = ObjectPoint(X[int(np.argmax(X[:, 2]))], (0.0, 0.0), (0.0, 0.0), 10.0)
    clr = Clearance("A", 20.0, 0.0, 20.0, np.zeros(3))
    return DetectedObject(
        k, len(X), top, top, clr, (), (), 100.0, 100.0, float(X[:, 2].max()), 5.0, 0.5,
        (0.0, 0.0, 1.0, 1.0), cls, floating, X, True,
    )  # fmt: skip


def test_a_held_piece_takes_its_holders_class_and_an_unheld_one_is_dropped() -> None:
    """A jib piece cut off its mast (shaped like a tree) is the crane's; a box in the air above
    a tree's top, within reach of it, holds on to nothing."""
    mast = _blob(0, "crane", False, [(0.0, 100.0, z) for z in np.linspace(0.0, 20.0, 21)])
    tree = _blob(1, "tree", False, [(30.0, 100.0, z) for z in np.linspace(0.0, 9.0, 10)])
    jib = _blob(2, "tree", True, [(x, 100.0, 19.0) for x in np.linspace(3.0, 12.0, 10)])
    box = _blob(3, "other", True, [(33.0, 100.0, z) for z in (14.0, 15.0)])
    kept, dropped = _attach([mast, tree, jib, box], attach_m=12.0, above_m=1.5)
    assert [o.index for o in kept] == [0, 1, 2] and [o.index for o in dropped] == [3]
    assert kept[2].object_class == "crane" and jib.object_class == "tree"
    assert [o.held_by for o in kept] == [None, None, 0]
    # held at any height, the tree holds the box, and the box becomes a tree's
    kept, dropped = _attach([mast, tree, jib, box], attach_m=12.0, above_m=math.inf)
    assert dropped == [] and kept[3].object_class == "tree" and kept[3].held_by == 1


def _objects_near(det: StereoDetector, ob: Obstacle, within_m: float) -> bool:
    """Whether the detector reported an object with points within_m of ob's centre."""
    centre = np.asarray(ob.foot_gcs) + [0.0, 0.0, ob.height_m / 2]
    return any(
        float(np.min(np.linalg.norm(o.sample_gcs - centre, axis=1))) < within_m
        for o in det.last_objects
    )


@pytest.mark.parametrize(
    "obstacle",
    [
        Obstacle("wide", (48.0, 200.0, 0.0), 12.0, kind="tree", width_m=6.0),  # 41 m off phase C
        Obstacle("far", (-5.0, 470.0, 0.0), 22.0, kind="crane", width_m=1.6, jib_m=22.0),
    ],
    ids=["beside the corridor", "beyond its far end"],
)
def test_object_outside_the_corridor_is_not_reported(
    demo: Scene,
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
    obstacle: Obstacle,
) -> None:
    scene = dataclasses.replace(_clear(demo), obstacles=(obstacle,))
    inp = _input(references, _render(renderer.with_scene(scene), home_cams, 9), home_cams)
    assert detector.detect(inp) == []


def test_conductors_are_not_objects_because_of_their_band(
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    conductors: list[Catenary],
) -> None:
    """Without the band and the opening, the conductors' own points become 'objects'.

    Against the sky they also float with nothing below them, so the floating-object filter
    drops them as well: it is switched off here (no share of valid disparities below
    required) to see the band's own effect, and then on without the band.
    """
    inp = _input(references, _render(renderer, home_cams, 3), home_cams)
    no_band = ObjectParams(band_px=0, open_px=0, float_valid_fraction=0.0)
    bare = StereoDetector(conductors, StereoParams(objects=no_band))
    bare.detect(inp)
    assert any(o.clearance.distance_m < 0.5 for o in bare.last_objects)
    assert StereoDetector(conductors).detect(inp) == []
    floats = StereoDetector(conductors, StereoParams(objects=ObjectParams(band_px=0, open_px=0)))
    floats.detect(inp)
    assert not any(o.clearance.distance_m < 0.5 for o in floats.last_objects)


def _refused(det: StereoDetector, inp: DetectionInput) -> FrameRefused:
    with pytest.raises(FrameRefused) as info:
        det.detect(inp)
    assert det.last_refusal is info.value
    return info.value


def test_unusable_frames_are_refused_by_name(
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
) -> None:
    images = _render(renderer, home_cams, 4)
    rng = np.random.default_rng(5)
    blank = {s: np.clip(128 + rng.normal(0, 2, images[s].shape), 0, 255).astype(np.uint8)
             for s in SIDES}  # fmt: skip
    night = {s: (images[s] * 0.08).astype(np.uint8) for s in SIDES}
    fog = {s: (0.06 * images[s] + 0.94 * 190.0).astype(np.uint8) for s in SIDES}
    assert _refused(detector, _input(references, blank, home_cams)).reason == LOW_TEXTURE
    assert _refused(detector, _input(references, night, home_cams)).reason == DARK
    exc = _refused(detector, _input(references, fog, home_cams))
    assert exc.reason in (LOW_TEXTURE, FEW_DISPARITIES) and isinstance(exc, ValueError)
    assert "span1" in str(exc)
    # a good frame clears the refusal
    assert detector.detect(_input(references, images, home_cams)) == []
    assert detector.last_refusal is None


def test_ground_model_is_learned_once_per_reference_pair(
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    detector: StereoDetector,
) -> None:
    inp = _input(references, _render(renderer, home_cams, 6), home_cams)
    first = detector.ground_for(inp)
    assert detector.ground_for(inp) is first
    assert abs(first.ground.plane_abc[2]) < 0.3 and first.ground.coverage > 0.3
    copies = {s: dataclasses.replace(r) for s, r in references.items()}
    assert detector.ground_for(dataclasses.replace(inp, references=copies)) is not first


def test_missing_reference_is_named(
    renderer: Renderer,
    home_cams: dict[str, Camera],
    references: dict[str, ReferenceFrame],
    conductors: list[Catenary],
) -> None:
    inp = _input(references, _render(renderer, home_cams, 6), home_cams)
    inp = dataclasses.replace(inp, references={"left": references["left"]})
    with pytest.raises(ValueError, match="span1: the stereo detector needs both"):
        StereoDetector(conductors).detect(inp)
