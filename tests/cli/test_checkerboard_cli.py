"""`towerwatch checkerboard` end to end on rendered PNG pairs with a known stereo rig.

Contract (CONTRACTS.md): JSON on stdout with rms_px, pairs_used, pairs_rejected; exit 0 on
success, 2 on unusable input with one stderr line naming the problem and no output file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from cli_helpers import run

from towerwatch.formats.calibration_file import CALIBRATION_FORMAT, calibration_from_dict
from towerwatch.sim.board_images import LabRig, lab_image_pairs, lab_rig

N_PAIRS = 8


def one_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture(scope="module")
def rig() -> LabRig:
    return lab_rig(2400.0, 2450.0, 0.5, 4.0, dist_left=(-0.1, 0.15, 0, 0, 0))


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory: pytest.TempPathFactory, rig: LabRig) -> Path:
    """left/NN.png and right/NN.png: N_PAIRS rendered pairs (NN = 00 .. 07)."""
    root = tmp_path_factory.mktemp("boards")
    (root / "left").mkdir()
    (root / "right").mkdir()
    for i, pair in enumerate(lab_image_pairs(rig, N_PAIRS, np.random.default_rng(42))):
        assert cv2.imwrite(str(root / "left" / f"{i:02d}.png"), pair.left)
        assert cv2.imwrite(str(root / "right" / f"{i:02d}.png"), pair.right)
    return root


def copy_images(src: Path, dst: Path) -> Path:
    shutil.copytree(src / "left", dst / "left")
    shutil.copytree(src / "right", dst / "right")
    return dst


def argv(root: Path, out: Path, *extra: str) -> list[str]:
    return [
        "checkerboard",
        str(root / "left" / "*.png"),
        str(root / "right" / "*.png"),
        "--pattern",
        "9x6",
        "--square-m",
        "0.1",
        "-o",
        str(out),
        *extra,
    ]


def test_calibrates_the_rig_and_writes_a_loadable_file(
    image_dir: Path, rig: LabRig, tmp_path: Path
) -> None:
    out = tmp_path / "cal.json"
    code, stdout, stderr = run(argv(image_dir, out))
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["pairs_used"] == N_PAIRS
    assert summary["pairs_rejected"] == []
    assert 0 < summary["rms_px"] < 0.2
    assert summary["focal_px"]["left"] == pytest.approx(2400.0, rel=0.005)
    assert summary["focal_px"]["right"] == pytest.approx(2450.0, rel=0.005)
    assert summary["baseline_m"] == pytest.approx(0.5, rel=0.01)
    assert summary["frame"] == "wcs" and summary["image_size"] == [1920, 1080]

    doc = json.loads(out.read_text())
    assert doc["format"] == CALIBRATION_FORMAT
    cal = calibration_from_dict(doc)
    assert cal.frame == "wcs" and cal.method == "checkerboard"
    assert cal.image_size == (1920, 1080)
    assert np.allclose(cal.left.R, np.eye(3)) and np.allclose(cal.left.t, 0.0)
    assert np.allclose(cal.right.K[:2, 2], rig.right.K[:2, 2], atol=3.0)
    assert cal.left.dist[0] == pytest.approx(-0.1, abs=0.02)
    assert cal.baseline_m == pytest.approx(summary["baseline_m"])
    assert "00.png+00.png:53" in cal.fits["left"].residuals_px


def test_pairs_without_the_board_and_stereo_outliers_are_rejected(
    image_dir: Path, tmp_path: Path
) -> None:
    root = copy_images(image_dir, tmp_path / "imgs")
    blank = np.full((1080, 1920), 128, np.uint8)
    assert cv2.imwrite(str(root / "left" / "08.png"), blank)  # no board on the left
    shutil.copy(root / "right" / "00.png", root / "right" / "08.png")
    # pair 03: the right image shows the board where it stood for pair 04
    shutil.copy(root / "right" / "04.png", root / "right" / "03.png")
    out = tmp_path / "cal.json"
    code, stdout, stderr = run(argv(root, out))
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["pairs_rejected"] == ["03.png+03.png", "08.png+08.png"]
    assert "outlier" in summary["rejection_reasons"]["03.png+03.png"]
    assert "left image" in summary["rejection_reasons"]["08.png+08.png"]
    assert summary["pairs_used"] == N_PAIRS - 1
    assert summary["focal_px"]["left"] == pytest.approx(2400.0, rel=0.005)
    assert calibration_from_dict(json.loads(out.read_text())).outliers == ("03.png+03.png",)


def test_no_images_matching(image_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    args = argv(image_dir, out)
    args[1] = str(image_dir / "left" / "*.jpg")
    code, stdout, stderr = run(args)
    assert code == 2 and stdout == ""
    assert "no left images match" in one_line(stderr) and "*.jpg" in stderr
    assert not out.exists()


def test_mismatched_counts(image_dir: Path, tmp_path: Path) -> None:
    root = copy_images(image_dir, tmp_path / "imgs")
    (root / "right" / "07.png").unlink()
    out = tmp_path / "cal.json"
    code, _, stderr = run(argv(root, out))
    assert code == 2
    line = one_line(stderr)
    assert "8 left images" in line and "7 right images" in line
    assert str(root / "left" / "*.png") in line and str(root / "right" / "*.png") in line
    assert not out.exists()


def test_unreadable_image(image_dir: Path, tmp_path: Path) -> None:
    root = copy_images(image_dir, tmp_path / "imgs")
    bad = root / "right" / "05.png"
    bad.write_bytes(b"this is not a PNG")
    out = tmp_path / "cal.json"
    code, _, stderr = run(argv(root, out))
    assert code == 2
    assert f"cannot read image {bad}" in one_line(stderr)
    assert not out.exists()


def test_too_few_pairs_with_the_board(image_dir: Path, tmp_path: Path) -> None:
    root = tmp_path / "imgs"
    for side in ("left", "right"):
        (root / side).mkdir(parents=True)
        for i in range(2):
            shutil.copy(image_dir / side / f"{i:02d}.png", root / side / f"{i:02d}.png")
    blank = np.full((1080, 1920), 128, np.uint8)
    cv2.imwrite(str(root / "left" / "02.png"), blank)
    cv2.imwrite(str(root / "right" / "02.png"), blank)
    out = tmp_path / "cal.json"
    code, _, stderr = run(argv(root, out))
    assert code == 2
    line = one_line(stderr)
    assert "found in both images of 2 pairs; need at least 3" in line and "02.png+02.png" in line
    assert not out.exists()


def test_images_of_different_sizes(image_dir: Path, tmp_path: Path) -> None:
    root = copy_images(image_dir, tmp_path / "imgs")
    small = cv2.imread(str(root / "right" / "02.png"), cv2.IMREAD_GRAYSCALE)[:720, :1280]
    cv2.imwrite(str(root / "right" / "02.png"), small)
    out = tmp_path / "cal.json"
    code, _, stderr = run(argv(root, out))
    assert code == 2 and "1280x720" in one_line(stderr)
    assert not out.exists()


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--pattern", "9by6", "COLSxROWS"),
        ("--pattern", "2x6", "3x3"),
        ("--square-m", "-0.1", "positive"),
        ("--square-m", "abc", "number"),
    ],
)
def test_bad_options(
    image_dir: Path, tmp_path: Path, option: str, value: str, message: str
) -> None:
    out = tmp_path / "cal.json"
    args = argv(image_dir, out)
    args[args.index(option) + 1] = value
    code, _, stderr = run(args)
    assert code == 2 and message in one_line(stderr)
    assert not out.exists()
