"""End to end one-point height of the paper's 1.72 m obstacle from rendered frames (issue 5).

No clicked point: the calibration comes from markers found in the rendered pole array
(`propose_survey` from nominal cameras 0.3 deg and 2 % off, then `calibrate_survey`), and each
of Table 3's nine obstacle positions is measured from its rendered pair: the changed region
against the empty site, the sub-pixel top of its silhouette, the farther top corner
triangulated in GCS. The pipeline lives in benchmarks/run_height_e2e.py (its report gives the
figures over seeds); one seed here. Measured with seed 0: mean relative error 0.46 %, worst
position 0.78 %; over ten seeds 0.35-0.68 %, worst single position 1.81 %.
"""

from __future__ import annotations

import sys
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import run_height_e2e as e2e  # noqa: E402

from towerwatch.capture.pair import FramePair  # noqa: E402
from towerwatch.capture.registration import ReferenceFrame  # noqa: E402
from towerwatch.capture.rtsp_reader import Frame  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration  # noqa: E402
from towerwatch.geometry.camera import project  # noqa: E402
from towerwatch.geometry.triangulation import triangulate  # noqa: E402
from towerwatch.monitoring.box_top import box_top, pair_changes  # noqa: E402
from towerwatch.monitoring.detector import Candidate, DetectionInput  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402
from towerwatch.vision.change import ChangedRegion, changed_regions  # noqa: E402
from towerwatch.vision.silhouette import silhouette_top  # noqa: E402

TRUTH_M = e2e.TRUE_HEIGHT_M


@pytest.fixture(scope="module")
def frames() -> e2e.SiteFrames:
    """The paper site's static frames: pole array, empty site, nine obstacle positions."""
    return e2e.SiteFrames(load_scene("paper"))


@pytest.fixture(scope="module")
def run(frames: e2e.SiteFrames) -> dict:
    """Seed 0: calibration from rendered markers and all nine positions measured."""
    return e2e.run_seed(frames, seed=0, compare=False)


def test_calibration_from_rendered_markers(run: dict) -> None:
    calib = run["calibration"]
    assert calib.markers_found >= 120  # 159 of the 200 marker views (hidden ones included)
    assert calib.marker_rms_px < 0.1  # measured 0.043 px
    assert calib.reprojection_rms_px < 0.1  # measured 0.046 px
    # the calibration's own share: exact silhouette tops measured with it, not the truth
    assert e2e.summarize(run["exact_est_cal_m"])["mae_percent"] < 0.5  # measured 0.28 %


def test_one_point_height_of_the_nine_positions(run: dict) -> None:
    rows = run["rows"]
    assert [r["refused"] for r in rows] == [""] * 9
    heights = np.array([r["height_m"] for r in rows])
    errors_percent = np.abs(heights - TRUTH_M) / TRUTH_M * 100
    # issue 5: <= 1.5 % (paper 10.46 %); measured 0.46 % here, 0.35-0.68 % over ten seeds
    assert float(np.mean(errors_percent)) <= 1.0
    assert float(np.max(errors_percent)) <= 2.5  # worst of 90 over ten seeds: 1.81 %


def test_silhouette_features_against_true_projections(run: dict) -> None:
    errs = np.array([e for r in run["rows"] for e in r["feature_err_px"]])  # (18, 3)
    assert float(np.sqrt(np.mean(errs[:, 0] ** 2))) < 0.3  # top row, measured 0.14 px
    assert float(np.sqrt(np.mean(errs[:, 1:] ** 2))) < 0.25  # side boundaries, 0.10 px
    disparity = [
        r["feature_err_px"][0][k] - r["feature_err_px"][1][k]
        for r in run["rows"]
        for k in [1 if r["corner"] == "left" else 2]
    ]
    assert float(np.sqrt(np.mean(np.square(disparity)))) < 0.2  # measured 0.08 px


def test_the_farther_corner_is_on_the_top(frames: e2e.SiteFrames) -> None:
    """From exact silhouettes the farther corner gives the true top where a far edge bounds it.

    Off-centre positions (x = +-7.5 m) see one far vertical edge in both images: exact. At
    x = 0 each camera sees a different far edge, and the height comes out 0.8-0.9 % high:
    the geometry's share of the error, not the measurement's.
    """
    scene = frames.scene
    cal = StereoCalibration(scene.image_size, *frames.cameras, frame="gcs", method="truth")
    for ob in scene.obstacles:
        h = e2e.exact_silhouette_height(cal, frames.cameras, ob)
        if abs(ob.foot_gcs[0]) > 5.0:
            assert h == pytest.approx(TRUTH_M, abs=0.001), ob.name
        else:
            assert TRUTH_M < h < TRUTH_M * 1.012, ob.name


def test_empty_site_is_refused(frames: e2e.SiteFrames, run: dict) -> None:
    rng = np.random.default_rng(7)
    refs = frames.noisy(frames.empty, rng)
    again = frames.noisy(frames.empty, rng)  # fresh noise, nothing new
    with pytest.raises(ValueError, match="nothing changed"):
        e2e.measure_top(run["calibration"].cal, refs, again)


def test_top_at_the_image_edge_is_refused(frames: e2e.SiteFrames) -> None:
    rng = np.random.default_rng(8)
    ref = frames.noisy(frames.empty, rng)[0]
    cur = frames.noisy(frames.positions[0], rng)[0]
    region = changed_regions(ref, cur, frames.cameras[0].K, np.eye(3))[0]
    moved = ChangedRegion(region.bbox_px, region.area_px, (10.0, 5.0), region.mask)
    with pytest.raises(ValueError, match="too near the image edge"):
        silhouette_top(ref, cur, moved, 0.0)


def test_a_box_around_the_obstacle_is_measured_at_its_silhouette_top(
    frames: e2e.SiteFrames, run: dict
) -> None:
    """The daemon's flagged-box path (`monitoring.box_top`) on the paper site: a box around
    each of three obstacle positions gives the height the benchmark measures; a box beside
    it is not measured."""
    cal = run["calibration"].cal
    rng = np.random.default_rng(11)
    refs = frames.noisy(frames.empty, rng)
    references = {
        s: ReferenceFrame(s, cal.camera(s), refs[k]) for k, s in enumerate(("left", "right"))
    }
    for k in (0, 4, 8):
        ob = frames.scene.obstacles[k]
        cur = frames.noisy(frames.positions[k], rng)
        now = datetime.now(UTC)
        pair = FramePair(
            Frame(cur[0], 1.0, now, 1, "left"), Frame(cur[1], 1.0, now, 1, "right"), 0.0
        )
        inp = DetectionInput("paper", pair, cal, references, {}, 20.0, 200.0)
        x, y, _ = ob.foot_gcs
        corners = np.array(
            [[x + a, y + b, z] for a in (-0.5, 0.5) for b in (-0.5, 0.5) for z in (0.0, 2.0)]
        )
        uv = project(cal.left, corners)
        box = (*(uv.min(axis=0) - 5.0), *(uv.max(axis=0) + 5.0))
        changes = pair_changes(inp)
        got = box_top(Candidate(box_left=box, source="operator"), inp, (15.0, 200.0), changes)
        assert got.unmeasured is None and got.uv_right is not None, got.unmeasured
        X = triangulate(cal, [got.uv_left], [got.uv_right], 0.1).X[0]
        assert abs(X[2] - TRUTH_M) / TRUTH_M < 0.025, (ob.name, X)
        beside = (box[0] - 400.0, box[1], box[2] - 400.0, box[3])
        miss = box_top(Candidate(box_left=beside, source="operator"), inp, (15.0, 200.0), changes)
        assert miss.unmeasured == "flagged box: nothing in it differs from the reference frame"
