"""`towerwatch match CAL.json LEFT_IMAGE RIGHT_IMAGE QUERIES.json`: right pixels of left ones.

QUERIES.json is `{"queries": [{"id": "q1", "left": [u, v]}], "depth_range_m": [near, far]}`;
the answer is `{"matches": [{"id": .., "right": [u, v] or null, "score": .., "sigma_px": ..,
"reason": ..}]}`, in the order of the queries. `null` means "no reliable match" and `reason`
says why (textureless window, ambiguous, outside the depth range, left-right check ...; null
when matched); a wrong match is worse than none. `score` is the ZNCC of the best peak (null
when there was none) and `sigma_px` the match's 1-sigma along the epipolar line: from the
image noise and the peak's sharpness, scaled by how much more the two windows differ than
that noise explains (`MatchParams.residual_sigma`; see
`towerwatch.vision.epipolar.match_along_epipolar`).

Each query is matched by `vision.epipolar.match_along_epipolar`, which follows the exact
epipolar curve of the left pixel in the right image, lens distortion included, and scores
windows read there. That is what "rectify with the calibration and search along the epipolar
line" does, without resampling both images into the rectified frames first: the row of a
rectified pair is the image of that same curve, and reading the original images directly
spares one interpolation (which blurs by an amount that depends on the sub-pixel position,
a source of pixel locking) and the cost of rectifying whole frames for a few queries. The
matching windows stay aligned with the original images' axes instead of the rectified ones;
for the rigs of this product (near-parallel optical axes) the two differ by a rotation of a
few degrees.

`depth_range_m` bounds the depth (z in the left camera frame, metres). Without it, the range
runs from the depth at which the disparity is half the image width, f B / (w / 2) with f the
mean focal length and B the baseline (nearer points hardly share a view), to the depth of a
disparity of a hundredth of a pixel, f B / 0.01 px, effectively infinity. This follows the
calibration's scale, so it suits a tower rig (about 11 m to 1000 km at f = 5390 px, B = 2 m)
as well as a bench pair; a narrower range, where known, refuses more look-alikes.

Unusable input is an InputError (exit 2, one line): a missing or unreadable image, a blank or
overexposed image, an image of another size than the calibration's or than its partner, a
malformed queries file, a query outside the image.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from towerwatch.fileio import read_json
from towerwatch.formats.calibration_file import calibration_from_dict
from towerwatch.formats.values import parse_vector
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.vision.epipolar import EpipolarMatch, MatchParams, match_along_epipolar

_DEFAULT_NEAR_DISPARITY = 0.5  # x image width: the default range starts where disparity is this
_DEFAULT_FAR_DISPARITY_PX = 0.01  # ... and ends here, effectively infinity
_BLANK_STD = 2.0  # a gray image with a std below this shows nothing to match
_CLIPPED_GRAY = 254  # a pixel at or above this grey level is saturated ...
_MAX_CLIPPED_SHARE = 0.5  # ... and more than this share of them makes an image overexposed


def register(sub: Any) -> None:
    """Add the `match` subcommand."""
    p = sub.add_parser("match", help="match left-image points into the right image")
    p.add_argument("calibration", help="calibration file (towerwatch.calibration/1)")
    p.add_argument("left_image", help="left image file (any format OpenCV reads)")
    p.add_argument("right_image", help="right image file, same size as the left")
    p.add_argument(
        "queries",
        help='{"queries": [{"id": .., "left": [u, v]}], "depth_range_m": [near, far]} '
        "(depth_range_m optional)",
    )
    p.set_defaults(run=run)


def read_gray(path: str | Path, what: str) -> NDArray[np.uint8]:
    """An image file as 8-bit gray (BGR converted as the product does); InputError if unusable."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} not found: {p}")
    image = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"cannot read {what} {p}: not an image OpenCV can decode")
    gray = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    std = float(gray.std())
    if std < _BLANK_STD:
        raise InputError(f"{what} {p} is blank (gray std {std:.2f}, all about {gray.mean():.0f})")
    clipped = float(np.mean(gray >= _CLIPPED_GRAY))
    if clipped > _MAX_CLIPPED_SHARE:
        raise InputError(f"{what} {p} is overexposed ({clipped:.0%} of pixels saturated)")
    return gray


def read_pair(
    left_path: str | Path, right_path: str | Path, image_size: tuple[int, int]
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Both images as gray, checked against each other and the calibration's size."""
    left = read_gray(left_path, "left image")
    right = read_gray(right_path, "right image")
    if left.shape != right.shape:
        raise InputError(
            f"left image is {left.shape[1]}x{left.shape[0]} but right image is "
            f"{right.shape[1]}x{right.shape[0]}"
        )
    w, h = image_size
    for what, img in (("left image", left), ("right image", right)):
        if img.shape != (h, w):
            raise InputError(
                f"{what} is {img.shape[1]}x{img.shape[0]}, the calibration is for {w}x{h}"
            )
    return left, right


def default_depth_range(cal: StereoCalibration) -> tuple[float, float]:
    """(near, far) metres from the rig's scale: disparity half the image width down to 0.01 px."""
    if not cal.baseline_m > 0.0:
        raise InputError("calibration: both cameras have one centre (baseline 0): no depth")
    f_px = 0.5 * (cal.left.focal_px + cal.right.focal_px)
    fb = f_px * cal.baseline_m
    near = fb / (_DEFAULT_NEAR_DISPARITY * cal.image_size[0])
    return near, fb / _DEFAULT_FAR_DISPARITY_PX


def parse_queries(
    doc: Any, image_size: tuple[int, int]
) -> tuple[list[str], list[tuple[float, float]], tuple[float, float] | None]:
    """(ids, left pixels, depth range or None) of a QUERIES document; InputError names ids."""
    if not isinstance(doc, dict) or not isinstance(doc.get("queries"), list):
        raise InputError('queries file: expected {"queries": [...]}')
    ids: list[str] = []
    uvs: list[tuple[float, float]] = []
    for n, q in enumerate(doc["queries"]):
        if not isinstance(q, dict) or not isinstance(q.get("id"), str):
            raise InputError(f"queries[{n}]: every query needs a string 'id'")
        qid = q["id"]
        if qid in ids:
            raise InputError("duplicate query ids", [qid])
        uv = parse_vector(q.get("left"), 2, f"query {qid} left")
        assert uv is not None  # parse_vector returns None only when null is allowed
        ids.append(qid)
        uvs.append((uv[0], uv[1]))
    if not ids:
        raise InputError("queries file holds no queries")
    w, h = image_size
    outside = [
        qid
        for qid, (u, v) in zip(ids, uvs, strict=True)
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5)
    ]
    if outside:
        raise InputError(f"query pixels outside the {w}x{h} image", outside)
    depths = None
    if doc.get("depth_range_m") is not None:
        rng = parse_vector(doc["depth_range_m"], 2, "queries file depth_range_m")
        assert rng is not None
        if not 0.0 < rng[0] < rng[1]:
            raise InputError(
                f"queries file depth_range_m: expected 0 < near < far, got {list(rng)}"
            )
        depths = (rng[0], rng[1])
    return ids, uvs, depths


def _number(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _answer(qid: str, m: EpipolarMatch) -> dict[str, Any]:
    return {
        "id": qid,
        "right": None if m.uv_right is None else [m.uv_right[0], m.uv_right[1]],
        "score": _number(m.score),
        "sigma_px": _number(m.sigma_px),
        "reason": m.reason or None,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Match every query along its epipolar curve; null (with a reason) where unreliable."""
    cal = calibration_from_dict(read_json(args.calibration, "calibration"))
    ids, uvs, depths = parse_queries(read_json(args.queries, "queries"), cal.image_size)
    left, right = read_pair(args.left_image, args.right_image, cal.image_size)
    near_far = depths if depths is not None else default_depth_range(cal)
    params = MatchParams(residual_sigma=True)  # images from anywhere: noise is not all
    matches = [
        _answer(qid, match_along_epipolar(left, right, uv, cal.left, cal.right, near_far, params))
        for qid, uv in zip(ids, uvs, strict=True)
    ]
    return {
        "depth_range_m": list(near_far),
        "depth_range_default": depths is None,
        "matched": sum(m["right"] is not None for m in matches),
        "matches": matches,
    }
