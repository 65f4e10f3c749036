"""Pole-marker detection and association on rendered calibration frames, against the truth.

The nominal cameras are the true ones turned by 0.5 deg (or 0.3 deg) about a random axis, with
the focal length 3 % off, the principal point at the image centre and no distortion: what a
PTZ reading and the zoom's focal length give.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numpy.typing import NDArray

from towerwatch.geometry.calibrate import calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector
from towerwatch.geometry.camera import Camera, depth_m, project
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.ptz import angle_between_rotations_deg
from towerwatch.geometry.survey import SurveyPoint
from towerwatch.geometry.triangulation import triangulate
from towerwatch.sim.observe import pole_markers, simulate_survey, true_cameras
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import CheckPole, Obstacle, Scene, load_scene
from towerwatch.vision.markers import (
    Association,
    MarkerDetection,
    MarkerParams,
    ProposedSurvey,
    associate,
    gray_image,
    measure_marker,
    propose_survey,
)

Image = NDArray[np.uint8]


def nominal_of(
    cam: Camera,
    rng: np.random.Generator,
    size: tuple[int, int],
    angle_deg: float,
    focal_rel: float = 0.03,
) -> Camera:
    """The true camera turned by angle_deg about a random axis, focal off by focal_rel."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = rotation_from_vector(axis * math.radians(angle_deg)) @ cam.R
    f = cam.focal_px * (1.0 + focal_rel * rng.choice([-1.0, 1.0]))
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1]])
    return Camera(K, np.zeros(5), R, -R @ cam.center_gcs)


def survey_points(scene: Scene) -> list[SurveyPoint]:
    return [
        SurveyPoint(mid, (float(X[0]), float(X[1]), float(X[2])), None, None, pole)
        for mid, pole, X in pole_markers(scene)
    ]


def errors(a: Association, points: list[SurveyPoint], cam: Camera) -> dict[str, float]:
    """Distance (px) of every proposed pixel from the true projection of its marker."""
    xyz = {p.id: p.xyz_gcs for p in points}
    return {
        m.id: float(np.hypot(*(np.asarray(m.uv) - project(cam, [xyz[m.id]])[0])))
        for m in a.matches
        if m.uv is not None
    }


def nearest_other_px(a: Association, points: list[SurveyPoint], cam: Camera) -> float:
    """Smallest margin by which a proposed pixel is nearer its own marker than any other."""
    X = np.array([p.xyz_gcs for p in points])
    truth = project(cam, X)
    ids = [p.id for p in points]
    margin = math.inf
    for m in a.matches:
        if m.uv is None:
            continue
        d = np.linalg.norm(truth - np.asarray(m.uv), axis=1)
        own = d[ids.index(m.id)]
        d[ids.index(m.id)] = math.inf
        margin = min(margin, float(d.min() - own))
    return margin


class Frames:
    def __init__(self, scene: Scene, seed: int, angle_deg: float, distortion: bool = False):
        self.scene = scene
        self.left, self.right = true_cameras(scene, distortion)
        rng = np.random.default_rng(seed)
        renderer = Renderer(scene)
        self.images: tuple[Image, Image] = (
            renderer.render(self.left, rng),
            renderer.render(self.right, rng),
        )
        self.nominal = (
            nominal_of(self.left, rng, scene.image_size, angle_deg),
            nominal_of(self.right, rng, scene.image_size, angle_deg),
        )
        self.points = survey_points(scene)

    def propose(self, points: list[SurveyPoint] | None = None) -> ProposedSurvey:
        return propose_survey(
            *self.images, points or self.points, *self.nominal, self.scene.image_size
        )

    def camera(self, side: str) -> Camera:
        return self.left if side == "left" else self.right


@pytest.fixture(scope="module")
def demo() -> Frames:
    return Frames(load_scene("demo"), seed=11, angle_deg=0.5)


@pytest.fixture(scope="module")
def demo_proposal(demo: Frames) -> ProposedSurvey:
    return demo.propose()


@pytest.fixture(scope="module")
def paper() -> Frames:
    return Frames(load_scene("paper"), seed=12, angle_deg=0.5, distortion=True)


@pytest.fixture(scope="module")
def paper_proposal(paper: Frames) -> ProposedSurvey:
    return paper.propose()


def hidden_scene() -> Scene:
    """Demo with a box hiding P11's two lower markers and an unsurveyed pole X1 standing
    0.3 m behind P12 (its bands 1-3 px from P12's in both images)."""
    s = load_scene("demo")
    return dataclasses.replace(
        s,
        obstacles=(*s.obstacles, Obstacle("hide", (-8.8, 83.0, 0.0), 2.4, "box", 0.8)),
        check_poles=(*s.check_poles, CheckPole("X1", (-4.48, 85.3, 0.0), (1.0, 2.0, 3.0, 4.0))),
    )


X1 = [SurveyPoint(f"X1.{j}", (-4.48, 85.3, float(j)), None, None, "X1") for j in (1, 2, 3, 4)]
FAR = SurveyPoint("P99.1", (-40.0, 85.0, 1.0), None, None, "P99")  # far left of both views


@pytest.fixture(scope="module")
def hidden() -> Frames:
    return Frames(hidden_scene(), seed=5, angle_deg=0.3)


@pytest.fixture(scope="module")
def hidden_proposal(hidden: Frames) -> ProposedSurvey:
    return hidden.propose([*hidden.points, FAR])


# --- centre accuracy and association -----------------------------------------------------------


@pytest.mark.parametrize("side", ["left", "right"])
def test_demo_centroids_within_target(demo: Frames, demo_proposal: ProposedSurvey, side: str):
    err = errors(demo_proposal.associations[side], demo.points, demo.camera(side))
    assert len(err) >= 0.9 * len(demo.points)
    rms = math.sqrt(np.mean(np.square(list(err.values()))))
    assert rms <= 0.2  # the target (radial RMS); about 0.06 px is typical
    assert max(err.values()) <= 0.5


@pytest.mark.parametrize("side", ["left", "right"])
def test_paper_distorted_lens_centroids_within_target(
    paper: Frames, paper_proposal: ProposedSurvey, side: str
):
    err = errors(paper_proposal.associations[side], paper.points, paper.camera(side))
    assert len(err) >= 0.7 * len(paper.points)  # the middle column's poles overlap in view
    assert math.sqrt(np.mean(np.square(list(err.values())))) <= 0.2
    assert max(err.values()) <= 0.5


@pytest.mark.parametrize("frames", ["demo", "paper", "hidden"])
def test_no_wrong_association(frames: str, request: pytest.FixtureRequest):
    f: Frames = request.getfixturevalue(frames)
    proposal: ProposedSurvey = request.getfixturevalue(f"{frames}_proposal")
    for side in ("left", "right"):
        a = proposal.associations[side]
        assert max(errors(a, f.points + [FAR], f.camera(side)).values()) < 1.0
        assert nearest_other_px(a, f.points, f.camera(side)) > 3.0


def test_nominal_error_is_estimated_and_removed(demo: Frames, demo_proposal: ProposedSurvey):
    for side, nominal in zip(("left", "right"), demo.nominal, strict=True):
        a = demo_proposal.associations[side]
        truth = demo.camera(side)
        assert angle_between_rotations_deg(nominal.R, truth.R) == pytest.approx(0.5, abs=1e-6)
        # the nominal principal point (image centre) is 2 px off: it turns into ~0.02 deg
        assert angle_between_rotations_deg(a.camera.R, truth.R) < 0.05
        assert a.camera.focal_px == pytest.approx(truth.focal_px, rel=0.003)
        assert a.residual_rms_px < 0.5


def test_nominal_off_by_03_deg_associates(hidden_proposal: ProposedSurvey):
    for side in ("left", "right"):
        a = hidden_proposal.associations[side]
        assert a.rotation_deg == pytest.approx(0.3, abs=0.05)
        assert a.found() >= 28  # of 41; P11.1-2 hidden, P12 doubled by X1


def test_nominal_too_far_off_is_refused(demo: Frames):
    off = nominal_of(demo.left, np.random.default_rng(1), demo.scene.image_size, 3.0)
    with pytest.raises(InputError, match="left image: only .* line up"):
        propose_survey(*demo.images, demo.points, off, demo.nominal[1], demo.scene.image_size)


def test_pole_grid_aliasing_is_refused_not_matched(demo: Frames):
    """Focal 10 % off (beyond the 6 % limit): a pole row scaled by 0.9 looks like the row 10 m
    behind it; the half-matching alignment that gives must be refused, not proposed."""
    rng = np.random.default_rng(3)
    for _ in range(3):
        off = nominal_of(demo.left, rng, demo.scene.image_size, 0.3, focal_rel=0.10)
        with pytest.raises(InputError, match="left image: "):
            propose_survey(*demo.images, demo.points, off, demo.nominal[1], demo.scene.image_size)


def test_measure_marker_from_a_rough_click(demo: Frames):
    gray = gray_image(demo.images[0])
    rng = np.random.default_rng(0)
    errs = []
    for p in demo.points[:12]:
        q = project(demo.left, [p.xyz_gcs])[0]
        band_px = demo.left.focal_px * 0.12 / depth_m(demo.left, [p.xyz_gcs])[0]
        det = measure_marker(gray, tuple(q + rng.uniform(-2, 2, 2)), band_px, MarkerParams())
        if det.problem is None:
            errs.append(float(np.hypot(*(np.asarray(det.uv) - q))))
            assert det.band_length_px == pytest.approx(band_px, abs=0.6)
    assert len(errs) >= 10
    assert math.sqrt(np.mean(np.square(errs))) <= 0.2


# --- degenerate cases --------------------------------------------------------------------------


def reasons(proposal: ProposedSurvey) -> dict[tuple[str, str], str]:
    return {(u.id, u.side): u.reason for u in proposal.unresolved}


def test_occluded_markers_are_null_and_listed(hidden_proposal: ProposedSurvey):
    why = reasons(hidden_proposal)
    pts = {p.id: p for p in hidden_proposal.survey.points}
    for mid in ("P11.1", "P11.2"):
        assert pts[mid].uv_left is None and pts[mid].uv_right is None
        for side in ("left", "right"):
            assert why[(mid, side)].startswith("no marker found")
    assert pts["P11.3"].uv_left is not None and pts["P11.3"].uv_right is not None


def test_marker_outside_the_image_is_null_and_listed(hidden_proposal: ProposedSurvey):
    why = reasons(hidden_proposal)
    for side in ("left", "right"):
        assert why[("P99.1", side)].startswith("outside the image")


def test_two_surveyed_markers_too_close_to_tell_are_null(hidden: Frames):
    proposal = hidden.propose([*hidden.points, *X1])
    why = reasons(proposal)
    for j in (1, 2, 3, 4):
        for mid in (f"P12.{j}", f"X1.{j}"):
            for side in ("left", "right"):
                assert why[(mid, side)].startswith("too close to tell apart"), why.get((mid, side))


def test_unsurveyed_pole_behind_a_marker_gives_no_biased_pixel(
    hidden: Frames, hidden_proposal: ProposedSurvey
):
    for side in ("left", "right"):
        a = hidden_proposal.associations[side]
        err = errors(a, hidden.points, hidden.camera(side))
        for j in (1, 2, 3, 4):
            assert err.get(f"P12.{j}", 0.0) < 0.3  # null, or unharmed


def test_wrong_surveyed_height_is_named_not_matched(demo: Frames):
    """Detections from the truth; P13.2 surveyed 0.4 m too high: null, with a hint."""
    cam = demo.left
    dets = []
    for p in demo.points:
        z = depth_m(cam, [p.xyz_gcs])[0]
        uv = project(cam, [p.xyz_gcs])[0]
        f = cam.focal_px
        dets.append(
            MarkerDetection((float(uv[0]), float(uv[1])), 0.04, f * 0.12 / z, f * 0.06 / z, 200.0)
        )
    wrong = [
        dataclasses.replace(p, xyz_gcs=(p.xyz_gcs[0], p.xyz_gcs[1], p.xyz_gcs[2] + 0.4))
        if p.id == "P13.2"
        else p
        for p in demo.points
    ]
    a = associate(dets, wrong, demo.nominal[0], demo.scene.image_size)
    m = {x.id: x for x in a.matches}
    assert m["P13.2"].uv is None
    assert "check its surveyed height" in (m["P13.2"].reason or "")
    assert sum(x.uv is not None for x in a.matches) == len(demo.points) - 1


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.full((1080, 1920, 3), 128, np.uint8), "left image is blank"),
        (np.full((1080, 1920, 3), 255, np.uint8), "left image is overexposed"),
        (np.zeros((1080, 1920, 3), np.uint8), "left image is underexposed"),
        (np.zeros((720, 1280, 3), np.uint8), "left image is 1280x720, expected 1920x1080"),
    ],
)
def test_unusable_image_is_a_clear_error(demo: Frames, image: Image, message: str):
    with pytest.raises(InputError, match=message):
        propose_survey(image, demo.images[1], demo.points, *demo.nominal, demo.scene.image_size)


def test_overexposed_image_is_a_clear_error(demo: Frames):
    img = demo.images[0].copy()
    img[:800] = 255
    with pytest.raises(InputError, match="left image is overexposed"):
        propose_survey(img, demo.images[1], demo.points, *demo.nominal, demo.scene.image_size)


# --- end to end: detected markers -> calibration ------------------------------------------------


def check_pole_error_m(cal: StereoCalibration, scene: Scene) -> float:
    """RMS 3-D error (m) of the check poles' markers triangulated from their true pixels."""
    L, R = true_cameras(scene)
    X = np.array(
        [
            np.add(cp.foot_gcs, (0.0, 0.0, h))
            for cp in scene.check_poles
            for h in cp.marker_heights_m
        ]
    )
    rec = triangulate(
        cal, project(L, X), project(R, X), np.full(len(X), 0.2), [str(i) for i in range(len(X))]
    )
    return float(np.sqrt(np.mean(np.sum((rec.X - X) ** 2, axis=1))))


def test_calibration_from_detected_markers_beats_half_pixel_clicks(
    demo: Frames, demo_proposal: ProposedSurvey
):
    detected = calibrate_survey(demo_proposal.survey)
    clicked = calibrate_survey(simulate_survey(demo.scene, np.random.default_rng(11), 0.5))
    for side in ("left", "right"):
        truth = demo.camera(side)
        assert abs(detected.camera(side).focal_px - truth.focal_px) < 5.0
        assert detected.rms_px()[side] < 0.2
    assert not detected.outliers
    e_det = check_pole_error_m(detected, demo.scene)
    e_click = check_pole_error_m(clicked, demo.scene)
    assert e_det < 0.1
    assert e_det <= e_click
