"""`towerwatch match` end to end on files, against truth.

A converging synthetic pair looking at a textured plane (the right image is the left warped by
the plane's homography, so every pixel's match is known exactly), the Middlebury 2014
motorcycle pair that scikit-image ships (real images, ground-truth disparity), and refusals:
per query a null with a reason, for unusable input exit 2 with one line naming the problem.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from cli_helpers import run

SIZE = (640, 480)
F_PX = 800.0
PLANE_Z_M = 20.0


def one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


def write(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj))
    return path


def _rot(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _texture(shape: tuple[int, int], seed: int) -> np.ndarray:
    """Smooth random texture, grey 128 +- 40."""
    F = np.fft.fft2(np.random.default_rng(seed).normal(size=shape))
    fy, fx = np.fft.fftfreq(shape[0])[:, None], np.fft.fftfreq(shape[1])[None, :]
    img = np.real(np.fft.ifft2(F * np.exp(-(fx**2 + fy**2) / (2 * 0.08**2))))
    out: np.ndarray = 128.0 + 40.0 * img / img.std()
    return out


@pytest.fixture(scope="module")
def plane(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Files of a converging pair (toed in 2 deg, rolled 1 deg, 0.5 m apart) facing a plane."""
    d = tmp_path_factory.mktemp("plane")
    w, h = SIZE
    K = np.array([[F_PX, 0.0, (w - 1) / 2], [0.0, F_PX, (h - 1) / 2], [0.0, 0.0, 1.0]])
    R = _rot(2, 1.0) @ _rot(1, -2.0)
    t = -R @ np.array([0.5, 0.02, 0.0])
    # the plane z = PLANE_Z_M of the left camera frame maps left pixels to right ones by H
    H = K @ (R + np.outer(t, [0.0, 0.0, 1.0 / PLANE_Z_M])) @ np.linalg.inv(K)
    left = _texture((h, w), seed=1)
    left[200:260, 300:360] = 128.0  # a flat patch: textureless queries
    right = cv2.warpPerspective(left, H, (w, h), flags=cv2.INTER_CUBIC)
    rng = np.random.default_rng(2)
    for name, img in (("left.png", left), ("right.png", right)):
        noisy = np.clip(img + rng.normal(0.0, 1.0, img.shape), 0, 255).round().astype(np.uint8)
        cv2.imwrite(str(d / name), cv2.cvtColor(noisy, cv2.COLOR_GRAY2BGR))
    cam = {"K": K.tolist(), "dist": [0.0] * 5}
    cal = {
        "format": "towerwatch.calibration/1",
        "image_size": [w, h],
        "left": {**cam, "R": np.eye(3).tolist(), "t": [0.0, 0.0, 0.0]},
        "right": {**cam, "R": R.tolist(), "t": t.tolist()},
    }
    write(d / "cal.json", cal)
    return {"dir": d, "H": H, "cal": cal}


def _truth(H: np.ndarray, uv: tuple[float, float]) -> np.ndarray:
    x = H @ np.array([uv[0], uv[1], 1.0])
    out: np.ndarray = x[:2] / x[2]
    return out


def _plane_queries(plane: dict[str, Any], n: int, seed: int) -> list[dict[str, Any]]:
    """Queries on the textured plane whose match lies well inside the right image."""
    rng = np.random.default_rng(seed)
    out: list[dict[str, Any]] = []
    while len(out) < n:
        uv = (float(rng.uniform(20, 620)), float(rng.uniform(20, 460)))
        r = _truth(plane["H"], uv)
        flat = 285 <= uv[0] <= 375 and 185 <= uv[1] <= 275
        if not flat and 20 <= r[0] <= 620 and 20 <= r[1] <= 460:
            out.append({"id": f"q{len(out)}", "left": list(uv)})
    return out


def _argv(d: Path, queries: Path, left: str = "left.png", right: str = "right.png") -> list[str]:
    return ["match", str(d / "cal.json"), str(d / left), str(d / right), str(queries)]


def test_matches_land_on_the_true_pixels(plane: dict[str, Any]) -> None:
    d = plane["dir"]
    queries = _plane_queries(plane, 60, seed=3)
    path = write(d / "q.json", {"queries": queries, "depth_range_m": [10.0, 40.0]})
    code, out, err = run(_argv(d, path))
    assert code == 0, err
    doc = json.loads(out)
    assert [m["id"] for m in doc["matches"]] == [q["id"] for q in queries]
    errors = []
    for q, m in zip(queries, doc["matches"], strict=True):
        if m["right"] is None:
            assert isinstance(m["reason"], str) and m["reason"]
            continue
        assert m["reason"] is None and m["score"] >= 0.8 and 0 < m["sigma_px"] < 1
        errors.append(np.hypot(*(np.array(m["right"]) - _truth(plane["H"], tuple(q["left"])))))
    assert len(errors) >= 0.9 * len(queries)
    assert doc["matched"] == len(errors)
    assert max(errors) < 0.3 and float(np.sqrt(np.mean(np.square(errors)))) < 0.1


def test_default_depth_range_follows_the_rig(plane: dict[str, Any]) -> None:
    """Without depth_range_m: from disparity w / 2 (f B / 320 px, 1.25 m) to about infinity."""
    d = plane["dir"]
    queries = _plane_queries(plane, 20, seed=4)
    code, out, err = run(_argv(d, write(d / "q_default.json", {"queries": queries})))
    assert code == 0, err
    doc = json.loads(out)
    baseline_m = math.hypot(0.5, 0.02)
    assert doc["depth_range_default"] is True
    assert doc["depth_range_m"] == pytest.approx(
        [F_PX * baseline_m / 320, F_PX * baseline_m / 0.01]
    )
    answered = [(q, m["right"]) for q, m in zip(queries, doc["matches"], strict=True) if m["right"]]
    assert len(answered) >= 14
    for q, r in answered:
        assert np.hypot(*(np.array(r) - _truth(plane["H"], tuple(q["left"])))) < 0.3


def test_per_query_problems_answer_null_with_a_reason(plane: dict[str, Any]) -> None:
    d = plane["dir"]
    queries = [
        {"id": "flat", "left": [330.0, 230.0]},
        {"id": "border", "left": [3.0, 240.0]},
        {"id": "ok", "left": [450.0, 300.0]},
    ]
    path = write(d / "q_bad.json", {"queries": queries, "depth_range_m": [10, 40]})
    code, out, err = run(_argv(d, path))
    assert code == 0, err
    by_id = {m["id"]: m for m in json.loads(out)["matches"]}
    assert by_id["flat"]["right"] is None and by_id["flat"]["reason"].startswith("textureless")
    assert by_id["flat"]["score"] is None and by_id["flat"]["sigma_px"] is None
    assert by_id["border"]["right"] is None
    assert by_id["border"]["reason"].startswith("window crosses the border")
    assert by_id["ok"]["right"] is not None


def _unusable_cases(d: Path) -> dict[str, tuple[list[str], str]]:
    """name -> (argv, a fragment the one stderr line must hold)."""
    w, h = SIZE
    good = [{"id": "a", "left": [100.0, 100.0]}]
    gray = cv2.imread(str(d / "left.png"))
    cv2.imwrite(str(d / "blank.png"), np.full((h, w), 128, np.uint8))
    over = gray.copy()
    over[: h * 3 // 4] = 255
    cv2.imwrite(str(d / "over.png"), over)
    cv2.imwrite(str(d / "small.png"), cv2.resize(gray, (w // 2, h // 2)))
    (d / "garbage.png").write_bytes(b"not an image at all")
    q = write(d / "q_good.json", {"queries": good})
    (d / "q_notjson.json").write_text("{queries: ")
    cases = {
        "missing image": (_argv(d, q, left="nope.png"), "left image not found"),
        "unreadable image": (_argv(d, q, right="garbage.png"), "cannot read right image"),
        "blank image": (_argv(d, q, left="blank.png"), "is blank"),
        "overexposed image": (_argv(d, q, right="over.png"), "overexposed (75% of pixels"),
        "left/right sizes differ": (_argv(d, q, right="small.png"), "but right image is 320x240"),
        "size vs calibration": (
            _argv(d, q, left="small.png", right="small.png"),
            "left image is 320x240, the calibration is for 640x480",
        ),
        "queries not JSON": (_argv(d, d / "q_notjson.json"), "is not valid JSON"),
    }
    bad_docs: dict[str, tuple[Any, str]] = {
        "no queries list": ({"points": good}, 'expected {"queries": [...]}'),
        "empty queries": ({"queries": []}, "holds no queries"),
        "query without id": ({"queries": [{"left": [1, 2]}]}, "queries[0]: every query needs"),
        "bad pixel": ({"queries": [{"id": "b", "left": [1, "x"]}]}, "query b left: 'x'"),
        "NaN pixel": ({"queries": [{"id": "n", "left": [math.nan, 2]}]}, "query n left: NaN"),
        "duplicate id": ({"queries": good + good}, "duplicate query ids (ids: a)"),
        "query outside": (
            {"queries": [{"id": "far", "left": [700.0, 10.0]}]},
            "outside the 640x480 image (ids: far)",
        ),
        "depth range reversed": (
            {"queries": good, "depth_range_m": [40, 10]},
            "expected 0 < near < far",
        ),
        "depth range shape": ({"queries": good, "depth_range_m": [1, 2, 3]}, "list of 2 numbers"),
    }
    for name, (doc, fragment) in bad_docs.items():
        cases[name] = (_argv(d, write(d / f"q_{len(cases)}.json", doc)), fragment)
    bad_cal = write(d / "bad_cal.json", {"format": "towerwatch.calibration/1"})
    cases["bad calibration"] = (
        ["match", str(bad_cal), str(d / "left.png"), str(d / "right.png"), str(q)],
        "calibration.image_size",
    )
    return cases


CASES = (
    "missing image",
    "unreadable image",
    "blank image",
    "overexposed image",
    "left/right sizes differ",
    "size vs calibration",
    "queries not JSON",
    "no queries list",
    "empty queries",
    "query without id",
    "bad pixel",
    "NaN pixel",
    "duplicate id",
    "query outside",
    "depth range reversed",
    "depth range shape",
    "bad calibration",
)


@pytest.mark.parametrize("case", CASES)
def test_unusable_input_exits_2_with_one_line(plane: dict[str, Any], case: str) -> None:
    argv, fragment = _unusable_cases(plane["dir"])[case]
    code, out, err = run(argv)
    assert code == 2 and out == ""
    line = one_line(err)
    assert line.startswith("towerwatch match: ") and fragment in line, line


def test_zero_baseline_is_unusable(plane: dict[str, Any]) -> None:
    d = plane["dir"]
    cal = json.loads(json.dumps(plane["cal"]))
    cal["right"] = cal["left"]
    write(d / "cal0.json", cal)
    q = write(d / "q0.json", {"queries": [{"id": "a", "left": [100.0, 100.0]}]})
    code, _, err = run(
        ["match", str(d / "cal0.json"), str(d / "left.png"), str(d / "right.png"), str(q)]
    )
    assert code == 2 and "baseline 0" in one_line(err)


# Middlebury 2014 "motorcycle", quarter size, as skimage.data ships it (in the wheel: no
# download); calibration from its docstring: f, principal point, doffs (the right camera's
# principal point lies doffs further right), baseline. Disparity d = f B / Z - doffs.
MB_F_PX, MB_CX, MB_CY, MB_DOFFS_PX, MB_BASELINE_M = 994.978, 311.193, 254.877, 31.086, 0.193001


def test_real_pair_motorcycle(tmp_path: Path) -> None:
    """Real images: most textured queries answered, nearly all answers within a pixel."""
    from skimage import data  # a test extra: a missing install fails here, never skips

    left, right, disp = data.stereo_motorcycle()
    h, w = disp.shape
    K = np.array([[MB_F_PX, 0, MB_CX], [0, MB_F_PX, MB_CY], [0, 0, 1.0]])
    K_right = K.copy()
    K_right[0, 2] += MB_DOFFS_PX
    cal = {
        "format": "towerwatch.calibration/1",
        "image_size": [w, h],
        "left": {"K": K.tolist(), "dist": [0] * 5, "R": np.eye(3).tolist(), "t": [0, 0, 0]},
        "right": {
            "K": K_right.tolist(),
            "dist": [0] * 5,
            "R": np.eye(3).tolist(),
            "t": [-MB_BASELINE_M, 0, 0],
        },
    }
    write(tmp_path / "cal.json", cal)
    for name, img in (("left.png", left), ("right.png", right)):
        cv2.imwrite(str(tmp_path / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    valid = np.isfinite(disp)
    gray = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.boxFilter(gray, -1, (15, 15))
    std = np.sqrt(np.maximum(cv2.boxFilter(gray * gray, -1, (15, 15)) - mean**2, 0))
    ok = valid & (std > 5.0)
    ok[:12], ok[-12:], ok[:, :12], ok[:, -12:] = False, False, False, False
    ok &= np.arange(w)[None, :] - np.where(valid, disp, 0) > 12  # match inside the right image
    rows = np.argwhere(ok)
    pick = rows[np.random.default_rng(7).choice(len(rows), 300, replace=False)]
    queries = [{"id": f"p{i}", "left": [float(u), float(v)]} for i, (v, u) in enumerate(pick)]
    fb = MB_F_PX * MB_BASELINE_M
    near, far = (
        fb / (float(disp[valid].max()) + MB_DOFFS_PX),
        fb / (float(disp[valid].min()) + MB_DOFFS_PX),
    )
    path = write(
        tmp_path / "q.json", {"queries": queries, "depth_range_m": [near / 1.05, far * 1.05]}
    )
    code, out, err = run(
        [
            "match",
            str(tmp_path / "cal.json"),
            str(tmp_path / "left.png"),
            str(tmp_path / "right.png"),
            str(path),
        ]
    )
    assert code == 0, err
    errors = np.array(
        [
            m["right"][0] - (u - disp[v, u])
            for (v, u), m in zip(pick, json.loads(out)["matches"], strict=True)
            if m["right"] is not None
        ]
    )
    answered = len(errors) / len(pick)
    within_1px = float(np.mean(np.abs(errors) <= 1.0))
    print(f"\nmotorcycle: answered {answered:.0%}, within 1 px {within_1px:.1%} of them")
    assert answered >= 0.5
    assert within_1px >= 0.85  # measured 0.90 over 2000 queries (benchmarks/run_match.py)
    assert float(np.mean(np.abs(errors) > 2.0)) <= 0.1
