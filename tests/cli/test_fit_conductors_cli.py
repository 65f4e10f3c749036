"""`towerwatch fit-conductors` on files: a rendered hot day (sag 11.5 m, config says 10 m)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from cli_helpers import run

from towerwatch.formats.calibration_file import calibration_to_dict
from towerwatch.geometry.camera import project
from towerwatch.geometry.conductor import Catenary

sys.path.insert(0, str(Path(__file__).parents[1] / "vision"))
from test_conductors import _pair, _scene  # noqa: E402

CONFIG = str(Path(__file__).parents[2] / "configs" / "demo.toml")
HOT_SAG_M = 11.5


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("fit-conductors")
    left, right, cal = _pair(_scene(HOT_SAG_M), seed=11)
    cv2.imwrite(str(d / "left.png"), left)
    cv2.imwrite(str(d / "right.png"), right)
    (d / "cal.json").write_text(json.dumps(calibration_to_dict(cal)))
    return {"dir": d, "cal": cal}


def _argv(d: Path, *extra: str) -> list[str]:
    return [
        "fit-conductors",
        "--config",
        CONFIG,
        str(d / "cal.json"),
        str(d / "left.png"),
        str(d / "right.png"),
        *extra,
    ]


def test_the_configured_phases_are_measured_or_refused_with_a_reason(files: dict) -> None:
    code, out, err = run(_argv(files["dir"]))
    assert code == 0, err
    doc = json.loads(out)
    by_name = {c["name"]: c for c in doc["conductors"]}
    assert set(by_name) == {"A", "B", "C"}
    for name in ("A", "C"):
        c = by_name[name]
        assert c["model_sag_m"] == 10.0 and c["error"] is None
        assert abs(c["sag_m"] - HOT_SAG_M) <= 0.1 and c["points_used"] >= 8
    b = by_name["B"]  # its far V: refused with a reason, or measured right
    assert (b["sag_m"] is None and b["error"]) or abs(b["sag_m"] - HOT_SAG_M) <= 0.2
    assert doc["measured"] == sum(c["sag_m"] is not None for c in doc["conductors"])


def test_staff_marks_fit_only_the_phases_they_name(files: dict) -> None:
    d, cal = files["dir"], files["cal"]
    truth = Catenary.from_sag("A", [-7.0, 0.0, 25.0], [-7.0, 380.0, 27.0], HOT_SAG_M)
    s_m = np.array([95.0, 105.0, 115.0, 122.0, 290.0, 305.0, 320.0, 335.0])
    uv = project(cal.left, truth.point_at(s_m)) + 1.5  # clicks a pixel and a half off
    (d / "marks.json").write_text(json.dumps({"marks": {"A": uv.tolist()}}))
    code, out, err = run(_argv(d, "--marks", str(d / "marks.json")))
    assert code == 0, err
    (a,) = json.loads(out)["conductors"]
    assert a["name"] == "A" and abs(a["sag_m"] - HOT_SAG_M) <= 0.15, a


@pytest.mark.parametrize(
    ("marks", "message"),
    [
        ({"marks": {"Z": [[1, 2]]}}, "no conductor 'Z'"),
        ({"marks": {"A": "x"}}, "expected a list"),
        ({"marks": {"A": [[1, "u"]]}}, "marks A[0]"),
        ({"points": []}, "expected"),
    ],
)
def test_a_bad_marks_file_exits_2_in_one_line(files: dict, marks: Any, message: str) -> None:
    d = files["dir"]
    (d / "bad.json").write_text(json.dumps(marks))
    code, out, err = run(_argv(d, "--marks", str(d / "bad.json")))
    assert code == 2 and out == "" and len(err.splitlines()) == 1 and message in err, err


def test_a_missing_image_exits_2(files: dict) -> None:
    d = files["dir"]
    argv = _argv(d)
    argv[-1] = str(d / "nope.png")
    code, _, err = run(argv)
    assert code == 2 and "right image not found" in err
