"""Conductor sag measured from rendered pairs of the demo span (seeded, known truth).

The demo scene's three phases hang 10 m below their chords. Rendered with another sag (a hot
or a cold day), the refit from the configured 10 m model must find the rendered one, or refuse;
an accepted sag must lie within three of its own sigmas of the truth.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import project
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.errors import InputError
from towerwatch.sim.observe import true_cameras
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import Scene, load_scene
from towerwatch.vision.conductors import (
    AMBIGUOUS,
    LineParams,
    RefitRefused,
    fit_conductor_from_marks,
    refit_conductor,
)

MODEL_SAG_M = 10.0


def _scene(sag_m: float | None) -> Scene:
    base = load_scene("demo")
    if sag_m is None:  # no conductors at all: an empty sky
        return dataclasses.replace(base, conductors=())
    return dataclasses.replace(
        base, conductors=tuple(dataclasses.replace(c, sag_m=sag_m) for c in base.conductors)
    )


def _pair(scene: Scene, seed: int) -> tuple[np.ndarray, np.ndarray, StereoCalibration]:
    left, right = true_cameras(scene)
    r = Renderer(scene)
    rng = np.random.default_rng(seed)
    return (
        r.render(left, rng),
        r.render(right, rng),
        StereoCalibration(scene.image_size, left, right),
    )


def _model(name: str) -> Catenary:
    spec = next(c for c in load_scene("demo").conductors if c.name == name)
    return Catenary.from_sag(spec.name, spec.A_gcs, spec.B_gcs, MODEL_SAG_M)


@pytest.fixture(scope="module")
def hot() -> tuple[np.ndarray, np.ndarray, StereoCalibration]:
    return _pair(_scene(11.5), seed=1)


@pytest.mark.parametrize("phase", ["A", "C"])
def test_a_hot_span_sag_is_measured_from_the_configured_model(hot: tuple, phase: str) -> None:
    left, right, cal = hot
    fit = refit_conductor(left, right, cal, _model(phase))
    assert abs(fit.sag_m - 11.5) <= 0.1, (fit.sag_m, fit.sigma_sag_m)
    assert abs(fit.sag_m - 11.5) <= 3 * fit.sigma_sag_m + 0.02
    assert len(fit.points_gcs) >= 8 and fit.rms_m < 0.2
    # The used points lie on the rendered conductor.
    truth = Catenary.from_sag(phase, fit.catenary.A_gcs, fit.catenary.B_gcs, 11.5)
    dz = fit.points_gcs[:, 2] - truth.z_at(truth.s_from_gcs(fit.points_gcs))
    assert np.max(np.abs(dz)) < 0.5


@pytest.mark.parametrize(("sag_m", "seed"), [(8.5, 2), (10.0, 3), (12.5, 4)])
def test_every_accepted_sag_lies_within_its_sigma_and_the_rest_is_refused(
    sag_m: float, seed: int
) -> None:
    # B's image is a narrow V whose two branches both cross the right frame's epipolar line:
    # matched to the wrong branch it gave a confident sag 2.45 m off; it must be refused.
    left, right, cal = _pair(_scene(sag_m), seed)
    verdicts = {}
    for phase in ("A", "B", "C"):
        try:
            fit = refit_conductor(left, right, cal, _model(phase))
        except RefitRefused as exc:
            assert str(exc) and "\n" not in str(exc)
            verdicts[phase] = "refused"
            continue
        assert abs(fit.sag_m - sag_m) <= 3 * fit.sigma_sag_m + 0.05, (phase, fit.sag_m)
        assert fit.sigma_sag_m <= 0.5
        verdicts[phase] = "measured"
    assert verdicts["A"] == "measured", verdicts  # A is well seen in every one of these


def test_an_empty_sky_is_refused_not_fitted() -> None:
    left, right, cal = _pair(_scene(None), seed=5)
    with pytest.raises(RefitRefused, match="points matched in both frames"):
        refit_conductor(left, right, cal, _model("A"))


def test_a_rival_line_beside_the_search_is_ambiguous() -> None:
    # Two dark lines 8 px apart across the search: which one is the conductor is unknown.
    from towerwatch.vision.conductors import _line_peak

    t = np.arange(-40.0, 40.0, 0.25)
    profile = 200.0 - 60.0 * np.exp(-((t - 4.0) ** 2) / 2) - 55.0 * np.exp(-((t + 4.0) ** 2) / 2)
    assert _line_peak(profile, t, LineParams()).reason == AMBIGUOUS
    single = 200.0 - 60.0 * np.exp(-((t - 4.3) ** 2) / 2)
    peak = _line_peak(single, t, LineParams())
    assert peak.reason is None and abs(peak.t - 4.3) < 0.05


def _marks(truth: Catenary, cal: StereoCalibration, s_m: np.ndarray, seed: int) -> np.ndarray:
    uv = project(cal.left, truth.point_at(s_m))
    return uv + np.random.default_rng(seed).uniform(-2.0, 2.0, uv.shape)  # clicks, +-2 px


def test_staff_marks_fit_the_conductor_with_and_without_attachments(hot: tuple) -> None:
    left, right, cal = hot
    model = _model("A")
    truth = Catenary.from_sag("A", model.A_gcs, model.B_gcs, 11.5)
    # Where A crosses the sky steeply in the image (near and far thirds of the span).
    s_m = np.array([95.0, 102.0, 108.0, 115.0, 122.0, 290.0, 300.0, 310.0, 320.0, 330.0, 340.0])
    marks = _marks(truth, cal, s_m, seed=7)
    attached = fit_conductor_from_marks(
        left, right, cal, "A", marks, attachments=(model.A_gcs, model.B_gcs)
    )
    assert abs(attached.sag_m - 11.5) <= max(0.1, 3 * attached.sigma_sag_m)
    # Free (no attachments): the curve between the marks, its lowest point's height known.
    free = fit_conductor_from_marks(left, right, cal, "A", marks)
    s_low = free.catenary.s_from_gcs(free.catenary.lowest_gcs[None, :])[0]
    X_low = free.catenary.point_at(s_low)
    z_true = truth.z_at(truth.s_from_gcs(X_low[None, :])[0])
    assert abs(X_low[2] - z_true) <= max(0.1, 3 * free.sigma_sag_m), (X_low, z_true)


def test_marks_off_the_line_or_the_image_are_refused_by_reason(hot: tuple) -> None:
    left, right, cal = hot
    off_image = [(-50.0, 10.0), (5000.0, 10.0)]
    in_the_grass = [(300.0, 1000.0), (600.0, 1010.0), (900.0, 1020.0)]
    with pytest.raises(RefitRefused, match="0 points matched"):
        fit_conductor_from_marks(left, right, cal, "A", off_image + in_the_grass)
    with pytest.raises(InputError, match="marks must be finite"):
        fit_conductor_from_marks(left, right, cal, "A", [(1.0, float("nan"))])
    with pytest.raises(InputError, match="expected a gray or BGR image"):
        refit_conductor(np.zeros((4, 4)), right, cal, _model("A"))
