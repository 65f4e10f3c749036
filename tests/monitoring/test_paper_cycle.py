"""The paper's one-point height through the daemon's cycle, with no clicked point (issue 5).

The seed paper's site (scene "paper") on the simulated pair, over ONVIF, ISAPI and RTSP:

1. Calibration from the pole array as the admin flow makes it: a pair grabbed at the preset,
   the markers proposed from nominal cameras 0.3 deg and 2 % off (`vision.markers`), then
   `calibrate_survey` (resection, GCS). The poles are taken away and the empty site's pair
   becomes the calibration's references, and it is activated.
2. Each of Table 3's nine positions in turn: the 1.72 m person stands there, an operator's box
   around it is flagged, and `run_cycle` runs every stage (presets, pair, drift registration,
   `monitoring.box_top`, matching and triangulation, rules, storage).

The measured top's GCS height against 1.72 m. On the rendered frames themselves
(benchmarks/run_height_e2e.py) the mean relative error is about 0.5 %; through the stream the
codec counts: a 13 px head whose edges pass JPEG with 4:2:0 chroma, in the markers too. Three
settings: JPEG 95 (a camera's main stream at a generous bit rate), the simulator's default
JPEG 85, and JPEG 85 with the cycle averaging 4 registered frames (`[views.preprocess]`). A
refused position must be refused by the silhouette fit, with its reason; figures in SETTINGS.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import run_height_e2e as e2e  # noqa: E402
from cycle_fixtures import FAST, VIEW, Rig, start_rig  # noqa: E402

from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.camera import project  # noqa: E402
from towerwatch.monitoring.cycle import (  # noqa: E402
    ActiveCalibration,
    Preprocessing,
    load_active_calibration,
    run_cycle,
)
from towerwatch.monitoring.detector import Candidate  # noqa: E402
from towerwatch.sim.observe import true_cameras  # noqa: E402
from towerwatch.sim.scene import Scene, load_scene  # noqa: E402
from towerwatch.vision.markers import propose_survey  # noqa: E402

TRUTH_M = e2e.TRUE_HEIGHT_M


@dataclasses.dataclass(frozen=True)
class Setting:
    """How the stream and the cycle are set, and what the nine positions must give."""

    jpeg_quality: int
    frames: int  # the cycle's pre-processing burst (registered averaging); 1: off
    mean_bound: float  # mean relative error
    each_bound: float
    refusals: int  # positions that may be refused (by name, with the reason)


# Measured in two runs each (2026-12-15): JPEG 95 mean 1.27 and 1.33 %, worst 3.5-4.3 %, none
# refused; JPEG 85 1.77 and 1.97 %, 1 and 3 refused; JPEG 85 with 4 frames averaged 1.40 and
# 1.47 %, 0 and 1 refused. The bounds leave room for a run's sensor noise.
SETTINGS = {
    "jpeg95": Setting(95, 1, 0.02, 0.06, 1),
    "jpeg85": Setting(85, 1, 0.035, 0.10, 4),  # a CI run: O3 at 1.611 m (6.3 %)
    "jpeg85-avg4": Setting(85, 4, 0.02, 0.06, 2),
}


@pytest.fixture(scope="module")
def paper() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module", params=list(SETTINGS))
def setting(request: pytest.FixtureRequest) -> Setting:
    return SETTINGS[str(request.param)]


@pytest.fixture(scope="module")
def rig(paper: Scene, setting: Setting, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    calib, _, _ = e2e.site_scenes(paper)
    r = start_rig(
        tmp_path_factory.mktemp("paper-cycle"), scene=calib, jpeg_quality=setting.jpeg_quality
    )
    r.set_landing_sigma(0.0)  # every goto lands on the preset: survey and cycles share a pose
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture(scope="module")
def active(rig: Rig, paper: Scene) -> ActiveCalibration:
    calib, empty, _ = e2e.site_scenes(paper)
    rig.wait_streaming()
    first = rig.grabber.grab_pair(rig.goto_and_settle())
    pair = rig.grabber.grab_pair(max(first.left.t_mono, first.right.t_mono) + 1e-3)
    cams = true_cameras(calib)
    rng = np.random.default_rng(2027)
    nominal = [e2e.nominal_camera(c, rng, paper.image_size, 0.3, 0.02) for c in cams]
    proposal = propose_survey(
        pair.left.image,
        pair.right.image,
        e2e.survey_points(paper),
        nominal[0],
        nominal[1],
        paper.image_size,
    )
    cal = calibrate_survey(proposal.survey)
    assert max(v for v in cal.rms_px().values() if v is not None) < 0.5
    rig.sim.set_scene(empty)  # the poles are taken away
    rig.flush_frames()
    references = rig.grabber.grab_pair(rig.goto_and_settle())
    calibrated = rig.activate(cal, references, {"left": cams[0], "right": cams[1]})
    act = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
    assert act is not None and act.id == calibrated.id
    return act


def _box(active: ActiveCalibration, foot: tuple[float, float, float]) -> tuple:
    """An operator's box around a person standing at `foot` (GCS), 5 px of margin."""
    x, y, _ = foot
    corners = np.array(
        [[x + a, y + b, z] for a in (-0.5, 0.5) for b in (-0.5, 0.5) for z in (0.0, 2.0)]
    )
    uv = project(active.calibration.left, corners)
    return (*(uv.min(axis=0) - 5.0), *(uv.max(axis=0) + 5.0))


def test_the_nine_positions_through_the_cycle(
    rig: Rig, active: ActiveCalibration, paper: Scene, setting: Setting
) -> None:
    _, empty, _ = e2e.site_scenes(paper)
    params = replace(FAST, preprocess=Preprocessing(frames=setting.frames))
    heights: dict[str, float] = {}
    refused: dict[str, str] = {}
    for ob in paper.obstacles:
        rig.sim.set_scene(dataclasses.replace(empty, obstacles=(ob,)))
        rig.flush_frames()
        box = _box(active, ob.foot_gcs)
        rig.flagged.flag(Candidate(box_left=box, object_class="person", source="operator"))
        out = run_cycle(rig.context(params=params), active)
        assert out.faults == (), out.fault
        if not out.measured:  # refused, never guessed: the silhouette fit says why
            (nm,) = out.not_measured
            assert nm.reason.startswith("flagged box: no trustworthy silhouette top"), nm.reason
            refused[ob.name] = nm.reason
            continue
        (m,) = out.measured
        X = np.asarray(m.obj.X_gcs)
        off_m = math.hypot(X[0] - ob.foot_gcs[0], X[1] - ob.foot_gcs[1])
        assert off_m < 0.5 + 3.0 * max(m.sigma_gcs_m[:2]), (ob.name, X, m.sigma_gcs_m)
        heights[ob.name] = float(X[2])
    errors = {name: abs(h - TRUTH_M) / TRUTH_M for name, h in heights.items()}
    mean = float(np.mean(list(errors.values())))
    report = {name: f"{h:.3f} m ({100 * errors[name]:.2f} %)" for name, h in heights.items()}
    print(f"paper site through run_cycle, {setting}: mean {100 * mean:.2f} %: {report} {refused}")
    assert len(refused) <= setting.refusals, refused
    assert mean <= setting.mean_bound, report
    assert max(errors.values()) <= setting.each_bound, report
