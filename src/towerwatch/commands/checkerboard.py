"""`towerwatch checkerboard LEFT_GLOB RIGHT_GLOB --pattern COLSxROWS --square-m S -o CAL.json`.

Calibrates a stereo pair from checkerboard image pairs: the paper's baseline method and the way
staff measure lab intrinsics at the working zoom. Images pair up by the sorted order of the two
globs. With no survey there is no GCS: R and t are in the left camera's frame (WCS).
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.fileio import write_json_atomic
from towerwatch.formats.calibration_file import calibration_to_dict
from towerwatch.geometry.boards import MIN_VIEWS, calibrate_boards
from towerwatch.geometry.errors import InputError
from towerwatch.vision.chessboard import board_object_points, find_corners


def parse_pattern(text: str) -> tuple[int, int]:
    """(cols, rows) of inner corners from "COLSxROWS", e.g. "9x6"."""
    parts = text.lower().split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"pattern must be COLSxROWS inner corners, e.g. 9x6, got {text!r}"
        ) from None
    if cols < 3 or rows < 3:
        raise argparse.ArgumentTypeError(f"pattern needs at least 3x3 inner corners, got {text!r}")
    return cols, rows


def _positive_float(text: str) -> float:
    """A finite number > 0 (argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def register(subparsers: Any) -> None:
    """Add the `checkerboard` subcommand."""
    p = subparsers.add_parser(
        "checkerboard",
        help="stereo calibration from checkerboard image pairs (lab intrinsics, WCS)",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("left_glob", metavar="LEFT_GLOB", help="left images, e.g. 'left/*.png'")
    p.add_argument("right_glob", metavar="RIGHT_GLOB", help="right images, paired by sorted name")
    p.add_argument(
        "--pattern", required=True, type=parse_pattern, help="inner corners COLSxROWS, e.g. 9x6"
    )
    p.add_argument(
        "--square-m", required=True, type=_positive_float, help="side of one square, metres"
    )
    p.add_argument("-o", "--output", required=True, help="calibration file to write (JSON)")
    p.add_argument(
        "--fix-distortion",
        action="store_true",
        help="assume no lens distortion instead of estimating k1, k2",
    )
    p.set_defaults(run=run)


def _expand(pattern: str, side: str) -> list[Path]:
    """Sorted files matching a glob; InputError when none do."""
    paths = sorted(Path(p) for p in glob.glob(pattern) if Path(p).is_file())
    if not paths:
        raise InputError(f"no {side} images match {pattern!r}")
    return paths


def _read_gray(path: Path) -> NDArray[np.uint8]:
    """An image file as 8-bit grayscale; InputError naming the file when it cannot be read."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(f"cannot read image {path}")
    return np.asarray(img, dtype=np.uint8)


def _pair_name(left: Path, right: Path) -> str:
    """The name of an image pair in reports and residual ids: "LEFT+RIGHT" file names."""
    return f"{left.name}+{right.name}"


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Detect the board in every pair, calibrate, write CAL.json; answer the summary JSON."""
    pattern: tuple[int, int] = args.pattern
    lefts = _expand(args.left_glob, "left")
    rights = _expand(args.right_glob, "right")
    if len(lefts) != len(rights):
        raise InputError(
            f"{len(lefts)} left images match {args.left_glob!r} but {len(rights)} right images "
            f"match {args.right_glob!r}; they pair by sorted order and must be as many"
        )
    image_size: tuple[int, int] | None = None
    names: list[str] = []
    uv_left: list[NDArray[np.float64]] = []
    uv_right: list[NDArray[np.float64]] = []
    reasons: dict[str, str] = {}
    all_names = [_pair_name(lp, rp) for lp, rp in zip(lefts, rights, strict=True)]
    for lp, rp, name in zip(lefts, rights, all_names, strict=True):
        corners = {}
        for side, path in (("left", lp), ("right", rp)):
            img = _read_gray(path)
            size = (int(img.shape[1]), int(img.shape[0]))
            if image_size is None:
                image_size = size
            elif size != image_size:
                raise InputError(
                    f"image {path} is {size[0]}x{size[1]}, the others "
                    f"{image_size[0]}x{image_size[1]}: all images must come from one zoom"
                )
            corners[side] = find_corners(img, pattern)
        missing = [side for side in ("left", "right") if corners[side] is None]
        if missing:
            reasons[name] = f"board not found in the {' and '.join(missing)} image"
            continue
        names.append(name)
        uv_left.append(np.asarray(corners["left"]))
        uv_right.append(np.asarray(corners["right"]))
    assert image_size is not None  # at least one pair was read
    if len(names) < MIN_VIEWS:
        raise InputError(
            f"a {pattern[0]}x{pattern[1]} board was found in both images of {len(names)} "
            f"pairs; need at least {MIN_VIEWS}",
            reasons,
        )
    obj = board_object_points(pattern, args.square_m)
    cal = calibrate_boards(
        [obj] * len(names),
        uv_left,
        uv_right,
        image_size,
        names=names,
        fix_distortion=args.fix_distortion,
    )
    for name in cal.outliers:
        rms = cal.extras["rejected_view_rms_px"][name]
        reasons[name] = f"reprojection outlier ({rms:.2f} px RMS)"
    write_json_atomic(args.output, calibration_to_dict(cal))
    rms_by_side = cal.rms_px()
    rejected = [name for name in all_names if name in reasons]
    return {
        "rms_px": cal.extras["stereo_rms_px"],
        "rms_px_by_camera": rms_by_side,
        "pairs_used": len(cal.extras["views_used"]),
        "pairs_rejected": rejected,
        "rejection_reasons": {name: reasons[name] for name in rejected},
        "focal_px": {"left": cal.left.focal_px, "right": cal.right.focal_px},
        "principal_point_px": {
            "left": cal.left.K[:2, 2].tolist(),
            "right": cal.right.K[:2, 2].tolist(),
        },
        "dist": {"left": cal.left.dist.tolist(), "right": cal.right.dist.tolist()},
        "baseline_m": cal.baseline_m,
        "image_size": list(image_size),
        "frame": cal.frame,
        "output": str(args.output),
    }
