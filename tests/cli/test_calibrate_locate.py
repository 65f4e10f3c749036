"""`towerwatch calibrate` and `towerwatch locate` end to end, on files, against seeded truth.

Contract (CONTRACTS.md): JSON on stdout; exit 0 on success, 2 on unusable input with one stderr
line naming the problem (and point ids) and no output file written, 1 otherwise.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import run

from towerwatch.formats.calibration_file import CALIBRATION_FORMAT, calibration_from_dict
from towerwatch.formats.survey_file import survey_to_dict
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.survey import Survey
from towerwatch.sim.observe import (
    observe_points,
    obstacle_end_points,
    simulate_survey,
    true_cameras,
)
from towerwatch.sim.scene import Scene, load_scene


def write(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj))  # NaN and inf become the (non-standard) literals
    return path


def one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def scene() -> Scene:
    return load_scene("paper")


@pytest.fixture(scope="module")
def survey(scene: Scene) -> Survey:
    return simulate_survey(scene, np.random.default_rng(3), sigma_px=0.5)


@pytest.fixture(scope="module")
def survey_doc(survey: Survey) -> dict[str, Any]:
    return json.loads(json.dumps(survey_to_dict(survey)))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory, survey_doc: dict) -> tuple:
    """(exit status, summary printed, calibration file) of the default calibration."""
    d = tmp_path_factory.mktemp("cal")
    survey_path = write(d / "survey.json", survey_doc)
    code, out, err = run(["calibrate", str(survey_path), "-o", str(d / "cal.json")])
    assert code == 0, err
    return json.loads(out), d / "cal.json", err


@pytest.fixture(scope="module")
def tops(scene: Scene) -> list:
    """Obstacle tops clicked with 0.5 px noise in both images."""
    named = [(name, top) for name, _, top in obstacle_end_points(scene)]
    return observe_points(scene, named, np.random.default_rng(4), 0.5)


def points_doc(pairs: list) -> dict[str, Any]:
    return {
        "points": [
            {"id": p.id, "left": list(map(float, p.uv_left)), "right": list(map(float, p.uv_right))}
            for p in pairs
        ]
    }


# --------------------------------------------------------------------------- calibrate


def test_calibrate_prints_the_contract_summary(calibrated: tuple, scene: Scene) -> None:
    summary, cal_path, err = calibrated
    assert err == ""
    assert set(summary) >= {"rms_px", "focal_px", "baseline_m", "outliers"}
    left, right = true_cameras(scene)
    for side, true in (("left", left), ("right", right)):
        assert 0.4 < summary["rms_px"][side] < 1.0  # about sqrt(2) * 0.5 px
        assert summary["focal_px"][side] == pytest.approx(true.focal_px, abs=40.0)
    assert summary["baseline_m"] == pytest.approx(2.0, abs=0.05)
    assert isinstance(summary["outliers"], list)
    assert summary["output"] == str(cal_path)


def test_calibrate_writes_a_readable_calibration_file(calibrated: tuple, scene: Scene) -> None:
    summary, cal_path, _ = calibrated
    doc = json.loads(cal_path.read_text())
    assert doc["format"] == CALIBRATION_FORMAT
    assert doc["image_size"] == [1920, 1080]
    for side in ("left", "right"):
        assert {"K", "dist", "R", "t"} <= set(doc[side])
    cal = calibration_from_dict(doc)
    assert cal.frame == "gcs"
    assert cal.left.focal_px == pytest.approx(summary["focal_px"]["left"])
    assert cal.baseline_m == pytest.approx(summary["baseline_m"])
    left, _ = true_cameras(scene)
    np.testing.assert_allclose(cal.left.center_gcs, left.center_gcs, atol=0.3)
    assert cal.fits["left"].covariance is not None  # diagnostics survive the file
    assert not [p for p in cal_path.parent.iterdir() if p.name.startswith(".cal.json.")]


def test_calibrate_names_a_misclicked_marker(tmp_path: Path, survey_doc: dict) -> None:
    doc = json.loads(json.dumps(survey_doc))
    bad = next(p for p in doc["points"] if p["id"] == "P34.2")
    bad["right"][0] += 15.0
    code, out, err = run(
        ["calibrate", str(write(tmp_path / "s.json", doc)), "-o", str(tmp_path / "c.json")]
    )
    assert code == 0, err
    assert "P34.2" in json.loads(out)["outliers"]


def test_calibrate_names_the_surveys_images_as_its_survey_frames(
    tmp_path: Path, survey_doc: dict
) -> None:
    (tmp_path / "shots").mkdir()
    for side in ("left", "right"):
        (tmp_path / "shots" / f"{side}.png").write_bytes(b"png")
    doc = {**survey_doc, "images": {"left": "shots/left.png", "right": "shots/right.png"}}
    survey_path = write(tmp_path / "survey.json", doc)
    (tmp_path / "out").mkdir()
    cal_path = tmp_path / "out" / "cal.json"
    code, out, err = run(["calibrate", str(survey_path), "-o", str(cal_path)])
    assert code == 0, err
    expected = {"left": "../shots/left.png", "right": "../shots/right.png"}
    assert json.loads(cal_path.read_text())["survey_frames"] == expected
    assert json.loads(out)["survey_frames"] == expected
    # An image that is not there: calibrated all the same, and said so on stderr.
    (tmp_path / "shots" / "right.png").unlink()
    code, out, err = run(["calibrate", str(survey_path), "-o", str(cal_path)])
    assert code == 0 and json.loads(out)["survey_frames"] is None
    assert "survey_frames" not in json.loads(cal_path.read_text())
    assert "right image" in one_line(err) and "keeps the landing's error" in err


def test_calibrate_refuses_malformed_survey_images(tmp_path: Path, survey_doc: dict) -> None:
    survey_path = write(tmp_path / "survey.json", {**survey_doc, "images": {"left": "a.png"}})
    code, out, err = run(["calibrate", str(survey_path), "-o", str(tmp_path / "cal.json")])
    assert code == 2 and out == ""
    assert "survey.images: expected a left and a right image path" in one_line(err)
    assert not (tmp_path / "cal.json").exists()


def test_calibrate_with_regulation_records_the_trace(tmp_path: Path, survey_doc: dict) -> None:
    code, out, err = run(
        [
            "calibrate",
            str(write(tmp_path / "s.json", survey_doc)),
            "-o",
            str(tmp_path / "c.json"),
            "--regulate-focal",
        ]
    )
    assert code == 0, err
    summary = json.loads(out)
    trace = summary["regulation"]
    assert trace[0]["k"] == 1.0 and len(trace) >= 2
    assert abs(trace[-1]["fl_px"] - trace[-1]["fr_px"]) < 1.0
    saved = json.loads((tmp_path / "c.json").read_text())
    assert [s["k"] for s in saved["regulation"]] == [s["k"] for s in trace]


def test_calibrate_replaces_an_existing_output(tmp_path: Path, survey_doc: dict) -> None:
    out_path = tmp_path / "c.json"
    out_path.write_text("old")
    code, _, err = run(
        ["calibrate", str(write(tmp_path / "s.json", survey_doc)), "-o", str(out_path)]
    )
    assert code == 0, err
    assert json.loads(out_path.read_text())["format"] == CALIBRATION_FORMAT


@pytest.mark.parametrize("mode", ["fixed", "prior"])
def test_calibrate_a_coplanar_survey_with_lab_intrinsics(
    tmp_path: Path, survey_doc: dict, scene: Scene, mode: str
) -> None:
    """One pole row is coplanar; the survey's lab intrinsics make it usable."""
    doc = json.loads(json.dumps(survey_doc))
    _one_row(doc)
    left, right = true_cameras(scene)
    doc["intrinsics"] = {
        s: {"K": c.K.tolist(), "dist": c.dist.tolist()}
        for s, c in (("left", left), ("right", right))
    }
    out_path = tmp_path / "c.json"
    code, out, err = run(
        [
            "calibrate",
            str(write(tmp_path / "s.json", doc)),
            "-o",
            str(out_path),
            "--intrinsics",
            mode,
        ]
    )
    assert code == 0, err
    summary = json.loads(out)
    for side, true in (("left", left), ("right", right)):
        assert summary["focal_px"][side] == pytest.approx(true.focal_px, rel=0.01)
        if mode == "fixed":
            assert summary["focal_px"][side] == true.focal_px
    assert summary["baseline_m"] == pytest.approx(2.0, abs=0.3)


# --------------------------------------------------------------------------- locate


def test_locate_obstacle_tops_within_three_sigma(
    calibrated: tuple, tops: list, tmp_path: Path
) -> None:
    _, cal_path, _ = calibrated
    pts = write(tmp_path / "points.json", points_doc(tops))
    code, out, err = run(["locate", str(cal_path), str(pts)])
    assert code == 0, err
    assert err == ""
    result = json.loads(out)
    assert [p["id"] for p in result["points"]] == [p.id for p in tops]
    for got, pair in zip(result["points"], tops, strict=True):
        xyz, sigma = np.array(got["xyz"]), np.array(got["sigma_m"])
        assert sigma.shape == (3,) and np.all(sigma > 0)
        assert np.all(np.abs(xyz - pair.X_gcs) <= 3 * sigma), (got, pair.X_gcs)
        assert abs(xyz[2] - 1.72) < 0.25  # the height, about 7 cm sigma
    # depth (y) is the weak axis at 80-90 m: sigma_y far above sigma_x
    assert all(p["sigma_m"][1] > 3 * p["sigma_m"][0] for p in result["points"])


def test_locate_reports_a_larger_sigma_for_sloppier_clicks(
    calibrated: tuple, tops: list, tmp_path: Path
) -> None:
    _, cal_path, _ = calibrated
    pts = write(tmp_path / "points.json", points_doc(tops[:1]))
    a = json.loads(run(["locate", str(cal_path), str(pts), "--sigma-px", "0.3"])[1])
    b = json.loads(run(["locate", str(cal_path), str(pts), "--sigma-px", "3.0"])[1])
    assert b["points"][0]["sigma_m"][1] > 1.5 * a["points"][0]["sigma_m"][1]
    assert b["points"][0]["xyz"] == pytest.approx(a["points"][0]["xyz"], abs=1e-6)


# The contract's hand-written calibration: only format, image_size and K, dist, R, t.
K = [[5390.0, 0, 960.0], [0, 5390.0, 540.0], [0, 0, 1]]
R0 = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
MINIMAL = {
    "format": "towerwatch.calibration/1",
    "image_size": [1920, 1080],
    "left": {"K": K, "dist": [0, 0, 0, 0, 0], "R": R0, "t": [1.0, 13.0, 0.0]},
    "right": {"K": K, "dist": [0, 0, 0, 0, 0], "R": R0, "t": [-1.0, 13.0, 0.0]},
}


def test_locate_accepts_a_minimal_hand_written_calibration(tmp_path: Path) -> None:
    left = Camera(np.array(K), np.zeros(5), np.array(R0, float), np.array([1.0, 13.0, 0.0]))
    right = Camera(np.array(K), np.zeros(5), np.array(R0, float), np.array([-1.0, 13.0, 0.0]))
    np.testing.assert_allclose(left.center_gcs, [-1, 0, 13])
    np.testing.assert_allclose(right.center_gcs, [1, 0, 13])
    X = np.array([[0.0, 80.0, 12.0], [-3.0, 60.0, 14.0], [5.0, 120.0, 13.5]])  # the view is level
    uv_l, uv_r = project(left, X), project(right, X)
    cal = write(tmp_path / "cal.json", MINIMAL)
    pts = write(
        tmp_path / "p.json",
        {
            "points": [
                {"id": f"T{i}", "left": uv_l[i].tolist(), "right": uv_r[i].tolist()}
                for i in range(3)
            ]
        },
    )
    code, out, err = run(["locate", str(cal), str(pts)])
    assert code == 0, err
    got = json.loads(out)["points"]
    np.testing.assert_allclose([p["xyz"] for p in got], X, atol=1e-6)
    for p in got:
        assert len(p["sigma_m"]) == 3 and all(s > 0 for s in p["sigma_m"])
    # pixel noise only (0.5 px default): depth sigma Z^2 / (f B) * sqrt(2) * 0.5
    assert got[0]["sigma_m"][1] == pytest.approx(80.0**2 / (5390 * 2) * math.sqrt(0.5), rel=0.05)


# --------------------------------------------------------------------------- unusable input


def _edit_point(pid: str, key: str, value: Any) -> Any:
    def edit(d: dict) -> None:
        next(p for p in d["points"] if p["id"] == pid)[key] = value

    return edit


def _rename(old: str, new: str) -> Any:
    return _edit_point(old, "id", new)


def _keep_right(n: int) -> Any:
    def edit(d: dict) -> None:
        for p in d["points"][n:]:
            p["right"] = None

    return edit


def _one_row(d: dict) -> None:
    d["points"] = [p for p in d["points"] if p["pole"] in {"P11", "P12", "P13", "P14", "P15"}]


def _behind(d: dict) -> None:
    p = next(p for p in d["points"] if p["id"] == "P13.3")
    p["xyz"][1] = -50.0


def _format(d: dict) -> None:
    d["format"] = "towerwatch.survey/0"


def _huge(d: dict) -> None:
    d["points"][0]["xyz"][0] = 10**400


BAD_SURVEYS = [
    # (case, edit of the survey document, regex the stderr line must match, ids named)
    pytest.param(_format, r"format.*survey/0", [], id="wrong_format"),
    pytest.param(_rename("P44.1", "P21.2"), "duplicate", ["P21.2"], id="duplicate_ids"),
    pytest.param(_edit_point("P32.3", "xyz", [0.0, math.nan, 3.0]), "NaN", ["P32.3"], id="nan"),
    pytest.param(_edit_point("P32.3", "left", [700.0, math.inf]), "infinite", ["P32.3"], id="inf"),
    pytest.param(
        _edit_point("P51.2", "left", [2000.0, 500.0]),
        "outside",
        ["P51.2"],
        id="pixels_outside_image",
    ),
    pytest.param(
        _keep_right(5), "right camera has 5 usable points", ["P11.1", "P12.1"], id="too_few_points"
    ),
    pytest.param(_one_row, "coplanar", ["P11.1"], id="coplanar"),
    pytest.param(
        _edit_point("P22.2", "xyz", [0.0, "eighty", 2.0]),
        "not a number",
        ["P22.2"],
        id="non_numeric",
    ),
    pytest.param(
        _behind,
        "behind",
        ["P13.3"],
        id="behind_camera",
    ),
    pytest.param(
        _huge,
        "P11.1",
        ["P11.1"],
        id="huge_integer",
    ),
]


@pytest.mark.parametrize("existing", [False, True], ids=["no_output", "existing_output"])
@pytest.mark.parametrize(("edit", "words", "ids"), BAD_SURVEYS)
def test_calibrate_refuses_unusable_survey(
    tmp_path: Path, survey_doc: dict, edit: Any, words: str, ids: list, existing: bool
) -> None:
    doc = json.loads(json.dumps(survey_doc))
    edit(doc)
    out_path = tmp_path / "cal.json"
    if existing:
        out_path.write_text("previous calibration\n")
    code, out, err = run(["calibrate", str(write(tmp_path / "s.json", doc)), "-o", str(out_path)])
    assert code == 2, (code, err)
    line = one_line(err)
    assert out == ""
    assert line.startswith("towerwatch calibrate: ")
    assert re.search(words, line), line
    for pid in ids:
        assert pid in line
    if existing:
        assert out_path.read_text() == "previous calibration\n"
    else:
        assert not out_path.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["s.json"] + (["cal.json"] if existing else [])
    )


@pytest.mark.parametrize("existing", [False, True], ids=["no_output", "existing_output"])
@pytest.mark.parametrize(
    ("content", "words"),
    [
        (None, "not found"),
        ('{"format": "towerwatch.survey/1", ', "not valid JSON"),
        ("", "not valid JSON"),
        ("[1, 2, 3]", "JSON object"),
    ],
    ids=["missing_file", "truncated_json", "empty_file", "json_array"],
)
def test_calibrate_refuses_unreadable_file(
    tmp_path: Path, content: str | None, words: str, existing: bool
) -> None:
    survey_path = tmp_path / "survey.json"
    if content is not None:
        survey_path.write_text(content)
    out_path = tmp_path / "cal.json"
    if existing:
        out_path.write_text("keep me")
    code, out, err = run(["calibrate", str(survey_path), "-o", str(out_path)])
    line = one_line(err)
    assert code == 2 and out == ""
    assert words in line
    if words != "JSON object":
        assert "survey" in line and str(survey_path) in line  # names the file
    if existing:
        assert out_path.read_text() == "keep me"
    else:
        assert not out_path.exists()


def test_calibrate_without_output_option_is_a_usage_error(tmp_path: Path) -> None:
    code, out, err = run(["calibrate", str(tmp_path / "s.json")])
    assert code == 2 and out == ""
    assert "-o" in one_line(err)


# --------------------------------------------------------------------------- locate refusals


def test_locate_refuses_non_corresponding_pixels(
    calibrated: tuple, tops: list, tmp_path: Path
) -> None:
    _, cal_path, _ = calibrated
    doc = points_doc(tops[:3])
    doc["points"][1]["right"][1] += 40.0  # O2's right click 40 px off its epipolar line
    code, out, err = run(["locate", str(cal_path), str(write(tmp_path / "p.json", doc))])
    line = one_line(err)
    assert code == 2 and out == ""
    assert "do not correspond" in line and "O2" in line
    assert "O1" not in line and "O3" not in line


def _locate_case(name: str, tops: list) -> tuple[Any, str, list[str]]:
    doc = points_doc(tops[:2])
    if name == "nan_pixel":
        doc["points"][0]["left"][0] = math.nan
        return doc, "NaN", ["O1"]
    if name == "outside_image":
        doc["points"][1]["right"] = [1921.0, 10.0]
        return doc, "outside", ["O2"]
    if name == "duplicate_ids":
        doc["points"][1]["id"] = "O1"
        return doc, "duplicate", ["O1"]
    if name == "missing_right":
        del doc["points"][1]["right"]
        return doc, "right", ["O2"]
    if name == "no_points":
        return {"points": []}, "no points", []
    if name == "not_points":
        return {"queries": []}, "points", []
    if name == "behind_camera":
        doc["points"][1]["left"][0] -= 400.0  # rays diverge: they meet behind the tower
        return doc, "behind", ["O2"]
    raise AssertionError(name)


@pytest.mark.parametrize(
    "name",
    [
        "nan_pixel",
        "outside_image",
        "duplicate_ids",
        "missing_right",
        "no_points",
        "not_points",
        "behind_camera",
    ],
)
def test_locate_refuses_unusable_points(
    calibrated: tuple, tops: list, tmp_path: Path, name: str
) -> None:
    _, cal_path, _ = calibrated
    doc, words, ids = _locate_case(name, tops)
    code, out, err = run(["locate", str(cal_path), str(write(tmp_path / "p.json", doc))])
    line = one_line(err)
    assert code == 2 and out == "", err
    assert line.startswith("towerwatch locate: ") and words in line
    for pid in ids:
        assert pid in line


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        (lambda d: d.update(format="towerwatch.survey/1"), "format"),
        (lambda d: d["left"].pop("R"), "missing 'R'"),
        (lambda d: d["right"].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "rotation"),
        (lambda d: d["left"].update(K=[[5390.0, 0], [0, 5390.0]]), "calibration.left.K"),
        (lambda d: d["left"].update(t=[1.0, math.nan, 0.0]), "calibration.left.t"),
    ],
    ids=["wrong_format", "missing_R", "not_a_rotation", "bad_K_shape", "nan_t"],
)
def test_locate_refuses_an_unusable_calibration(tmp_path: Path, edit: Any, words: str) -> None:
    doc = json.loads(json.dumps(MINIMAL))
    edit(doc)
    pts = write(
        tmp_path / "p.json", {"points": [{"id": "A", "left": [960, 500], "right": [900, 500]}]}
    )
    code, out, err = run(["locate", str(write(tmp_path / "cal.json", doc)), str(pts)])
    assert code == 2 and out == ""
    assert words in one_line(err)


def test_locate_missing_calibration_file(tmp_path: Path) -> None:
    pts = write(tmp_path / "p.json", {"points": []})
    code, _, err = run(["locate", str(tmp_path / "nope.json"), str(pts)])
    assert code == 2 and "calibration file not found" in one_line(err)


# --------------------------------------------------------------------------- planes method


def test_planes_method_round_trip(tmp_path: Path, survey_doc: dict, tops: list) -> None:
    pytest.importorskip("towerwatch.geometry.planes")
    pytest.importorskip("towerwatch.geometry.gcs_align")
    cal_path = tmp_path / "cal.json"
    code, out, err = run(
        [
            "calibrate",
            str(write(tmp_path / "s.json", survey_doc)),
            "-o",
            str(cal_path),
            "--method",
            "planes",
        ]
    )
    assert code == 0, err
    summary = json.loads(out)
    assert summary["method"] == "planes" and summary["frame"] == "gcs"
    assert set(summary) >= {"rms_px", "focal_px", "baseline_m", "outliers"}
    assert calibration_from_dict(json.loads(cal_path.read_text())).frame == "gcs"
    code, out, err = run(
        ["locate", str(cal_path), str(write(tmp_path / "p.json", points_doc(tops)))]
    )
    assert code == 0, err
    for got, pair in zip(json.loads(out)["points"], tops, strict=True):
        assert abs(got["xyz"][2] - pair.X_gcs[2]) < 0.3  # heights in GCS, z up
        assert np.linalg.norm(np.array(got["xyz"]) - pair.X_gcs) < 2.0
