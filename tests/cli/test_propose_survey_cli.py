"""`towerwatch propose-survey` on files: rendered demo pair -> survey -> `calibrate`.

Contract: JSON summary; the survey written atomically; unusable input raises InputError
(exit 2 in the CLI, one line) and writes no output file.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from towerwatch import cli
from towerwatch.commands import calibrate, propose_survey
from towerwatch.formats.calibration_file import (
    SURVEY_FRAMES_KEY,
    calibration_from_dict,
    calibration_to_dict,
)
from towerwatch.formats.survey_file import SURVEY_IMAGES_KEY, survey_from_dict
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.errors import InputError
from towerwatch.monitoring.landing import read_survey_frames
from towerwatch.sim.observe import pole_markers, true_cameras
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import load_scene


def nominal_of(cam: Camera, axis: np.ndarray, angle_deg: float, focal_scale: float) -> Camera:
    R = rotation_from_vector(axis / np.linalg.norm(axis) * math.radians(angle_deg)) @ cam.R
    f = cam.focal_px * focal_scale
    K = np.array([[f, 0, 959.5], [0, f, 539.5], [0, 0, 1]])
    return Camera(K, np.zeros(5), R, -R @ cam.center_gcs)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Rendered demo pair (PNG), the markers list and an approximate calibration file."""
    d = tmp_path_factory.mktemp("propose")
    scene = load_scene("demo")
    left, right = true_cameras(scene)
    renderer = Renderer(scene)
    rng = np.random.default_rng(21)
    out = {"dir": d, "left": d / "left.png", "right": d / "right.png"}
    cv2.imwrite(str(out["left"]), renderer.render(left, rng))
    cv2.imwrite(str(out["right"]), renderer.render(right, rng))
    markers = {
        "points": [
            {"id": mid, "pole": pole, "xyz": [float(c) for c in X]}
            for mid, pole, X in pole_markers(scene)
        ]
    }
    out["markers"] = d / "markers.json"
    out["markers"].write_text(json.dumps(markers))
    nominal = StereoCalibration(
        scene.image_size,
        nominal_of(left, np.array([1.0, -2.0, 0.5]), 0.4, 1.03),
        nominal_of(right, np.array([-1.0, 1.0, 2.0]), 0.4, 0.97),
        method="ptz",
    )
    out["nominal"] = d / "nominal.json"
    out["nominal"].write_text(json.dumps(calibration_to_dict(nominal)))
    return out


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    propose_survey.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def argv(files: dict[str, Path], output: Path, **swap: Path) -> list[str]:
    f = {**files, **swap}
    return [
        "propose-survey",
        str(f["markers"]),
        str(f["left"]),
        str(f["right"]),
        "--nominal",
        str(f["nominal"]),
        "-o",
        str(output),
    ]


@pytest.fixture(scope="module")
def proposed(files: dict[str, Path]) -> tuple[dict[str, Any], Path]:
    output = files["dir"] / "survey.json"
    args = parse(argv(files, output))
    return args.run(args), output


def test_summary_and_survey_file(proposed: tuple[dict[str, Any], Path]):
    summary, output = proposed
    assert json.loads(json.dumps(summary)) == summary  # plain JSON
    assert summary["markers"] == 40
    assert summary["found"]["left"] >= 36 and summary["found"]["right"] >= 36
    assert 0.0 < summary["centroid_sigma_px"] < 0.2
    for u in summary["unresolved"]:
        assert set(u) == {"id", "side", "reason"} and u["reason"]
    doc = json.loads(output.read_text())
    assert doc["unresolved"] == summary["unresolved"]
    assert doc[SURVEY_IMAGES_KEY] == {"left": "left.png", "right": "right.png"}  # beside it
    survey = survey_from_dict(doc)
    assert len(survey.seen("left")) == summary["found"]["left"]
    assert not list(output.parent.glob(".survey.json.*"))  # no temporary file left behind


def test_pixels_match_the_truth(proposed: tuple[dict[str, Any], Path]):
    survey = survey_from_dict(json.loads(proposed[1].read_text()))
    for side, cam in zip(("left", "right"), true_cameras(load_scene("demo")), strict=True):
        ids, xyz, uv = survey.arrays(side)
        err = np.linalg.norm(project(cam, xyz) - uv, axis=1)
        assert math.sqrt(float(np.mean(err**2))) <= 0.2
        assert err.max() < 0.5


def test_proposed_survey_calibrates(proposed: tuple[dict[str, Any], Path]):
    output = proposed[1]
    (output.parent / "cal").mkdir(exist_ok=True)
    cal_path = output.parent / "cal" / "cal.json"  # not beside the images: paths re-expressed
    args = argparse.Namespace(
        survey=str(output),
        output=str(cal_path),
        method="resection",
        regulate_focal=False,
        distortion=0,
        intrinsics="prior",
        camera_height_m=None,
    )
    summary = calibrate.run(args)
    assert max(summary["rms_px"].values()) < 0.2
    cal = calibration_from_dict(json.loads(cal_path.read_text()))
    for side, cam in zip(("left", "right"), true_cameras(load_scene("demo")), strict=True):
        assert abs(cal.camera(side).focal_px - cam.focal_px) < 5.0
        # the demo poles span only 10 m in depth: the centre is weakest along the view
        assert np.linalg.norm(cal.camera(side).center_gcs - cam.center_gcs) < 0.1
    # The images the markers were found in become the calibration's survey frames.
    document = json.loads(cal_path.read_text())
    assert (
        document[SURVEY_FRAMES_KEY]
        == summary[SURVEY_FRAMES_KEY]
        == {
            "left": "../left.png",
            "right": "../right.png",
        }
    )
    frames = read_survey_frames(cal_path, document, cal.image_size)
    assert frames is not None
    assert np.array_equal(frames["left"], cv2.imread(str(output.parent / "left.png")))


def test_survey_file_without_pixels_is_accepted(files: dict[str, Path], tmp_path: Path):
    doc = json.loads(files["markers"].read_text())
    survey = {
        "format": "towerwatch.survey/1",
        "image_size": [1920, 1080],
        "points": [{**p, "left": None, "right": None} for p in doc["points"]],
    }
    path = tmp_path / "survey_in.json"
    path.write_text(json.dumps(survey))
    args = parse(argv(files, tmp_path / "out.json", markers=path))
    summary = args.run(args)
    assert summary["found"]["left"] >= 36


def write_image(path: Path, img: np.ndarray) -> Path:
    cv2.imwrite(str(path), img)
    return path


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda d: d / "missing.png", "left image file not found"),
        (
            lambda d: (d / "junk.png").write_text("not an image") and d / "junk.png",
            "not a readable",
        ),
        (lambda d: write_image(d / "grey.png", np.full((1080, 1920), 90, np.uint8)), "blank"),
        (lambda d: write_image(d / "white.png", np.full((1080, 1920), 255, np.uint8)), "overex"),
        (lambda d: write_image(d / "small.png", np.zeros((540, 960), np.uint8)), "960x540"),
    ],
)
def test_unusable_left_image(files: dict[str, Path], tmp_path: Path, make: Any, message: str):
    output = tmp_path / "out.json"
    args = parse(argv(files, output, left=make(tmp_path)))
    with pytest.raises(InputError, match=message) as exc:
        args.run(args)
    assert "\n" not in str(exc.value)
    assert not output.exists()


def test_overexposed_image(files: dict[str, Path], tmp_path: Path):
    img = cv2.imread(str(files["right"]))
    img[:700] = 255
    output = tmp_path / "out.json"
    args = parse(argv(files, output, right=write_image(tmp_path / "over.png", img)))
    with pytest.raises(InputError, match="right image is overexposed"):
        args.run(args)
    assert not output.exists()


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"points": []}, "markers file: expected"),
        ({"points": [{"id": "A", "xyz": [0, 1]}]}, "point A xyz"),
        ({"points": [{"xyz": [0, 1, 2]}]}, "needs a string 'id'"),
    ],
)
def test_bad_markers_file(files: dict[str, Path], tmp_path: Path, doc: Any, message: str):
    path = tmp_path / "m.json"
    path.write_text(json.dumps(doc))
    output = tmp_path / "out.json"
    args = parse(argv(files, output, markers=path))
    with pytest.raises(InputError, match=message):
        args.run(args)
    assert not output.exists()


def test_nominal_in_wcs_is_refused(files: dict[str, Path], tmp_path: Path):
    doc = json.loads(files["nominal"].read_text())
    doc["frame"] = "wcs"
    path = tmp_path / "wcs.json"
    path.write_text(json.dumps(doc))
    args = parse(argv(files, tmp_path / "out.json", nominal=path))
    with pytest.raises(InputError, match="GCS"):
        args.run(args)


@pytest.mark.skipif(
    "propose-survey" not in cli.COMMANDS, reason="not yet in cli.COMMANDS (the lead adds it)"
)
def test_through_the_console_entry_point(files: dict[str, Path], tmp_path: Path, capsys: Any):
    assert cli.main(argv(files, tmp_path / "ok.json")) == 0
    assert "found" in json.loads(capsys.readouterr().out)
    bad = argv(files, tmp_path / "bad.json", left=tmp_path / "missing.png")
    assert cli.main(bad) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "left image file not found" in err
    assert not (tmp_path / "bad.json").exists()
