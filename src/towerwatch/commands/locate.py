"""`towerwatch locate CAL.json POINTS.json`: GCS coordinates of point pairs with 1-sigma."""

from __future__ import annotations

import argparse
import math
from typing import Any

import numpy as np

from towerwatch.fileio import read_json
from towerwatch.formats.calibration_file import calibration_from_dict
from towerwatch.formats.values import parse_vector
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.triangulation import triangulate

# A pair whose reprojection residual exceeds this many sigmas (and 2 px) is not one point.
_MAX_RESIDUAL_SIGMA = 6.0


def register(sub: Any) -> None:
    """Add the `locate` subcommand."""
    p = sub.add_parser("locate", help="reconstruct point pairs in GCS")
    p.add_argument("calibration", help="calibration file (towerwatch.calibration/1)")
    p.add_argument("points", help='{"points": [{"id": .., "left": [u, v], "right": [u, v]}]}')
    p.add_argument(
        "--sigma-px",
        type=float,
        default=None,
        help="pixel noise per axis (default: a point's own sigma_px, else the "
        "calibration's residual sigma, else 0.5)",
    )
    p.set_defaults(run=run)


def _default_sigma(cal: StereoCalibration, flag: float | None) -> float:
    if flag is not None:
        if not (math.isfinite(flag) and flag > 0):
            raise InputError(f"--sigma-px must be positive, got {flag}")
        return flag
    sig = [f.sigma_px for f in cal.fits.values() if f.sigma_px]
    return float(np.mean(sig)) if sig else 0.5


def parse_points(
    doc: Any, image_size: tuple[int, int], default_sigma: float
) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(ids, uv_left, uv_right, sigma_px) from a POINTS document; InputError names ids."""
    if not isinstance(doc, dict) or not isinstance(doc.get("points"), list):
        raise InputError('points file: expected {"points": [...]}')
    ids, L, R, S = [], [], [], []
    for n, p in enumerate(doc["points"]):
        if not isinstance(p, dict) or not isinstance(p.get("id"), str):
            raise InputError(f"points[{n}]: every point needs a string 'id'")
        pid = p["id"]
        if pid in ids:
            raise InputError("duplicate point ids", [pid])
        L.append(parse_vector(p.get("left"), 2, f"point {pid} left"))
        R.append(parse_vector(p.get("right"), 2, f"point {pid} right"))
        s = p.get("sigma_px", default_sigma)
        if (
            isinstance(s, bool)
            or not isinstance(s, int | float)
            or not (math.isfinite(s) and s > 0)
        ):
            raise InputError(f"point {pid}: sigma_px must be a positive number")
        ids.append(pid)
        S.append(float(s))
    if not ids:
        raise InputError("points file holds no points")
    w, h = image_size
    outside = [
        f"{pid}:{side}"
        for pid, uv_l, uv_r in zip(ids, L, R, strict=True)
        for side, uv in (("left", uv_l), ("right", uv_r))
        if uv is not None and not (-0.5 <= uv[0] <= w - 0.5 and -0.5 <= uv[1] <= h - 0.5)
    ]
    if outside:
        raise InputError(f"pixels outside the {w}x{h} image", outside)
    return ids, np.array(L, dtype=float), np.array(R, dtype=float), np.array(S)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Triangulate every pair; refuse pairs that are not views of one point."""
    cal = calibration_from_dict(read_json(args.calibration, "calibration"))
    ids, L, R, S = parse_points(
        read_json(args.points, "points"), cal.image_size, _default_sigma(cal, args.sigma_px)
    )
    rec = triangulate(cal, L, R, S, ids)
    norms = np.linalg.norm(rec.residuals_px.reshape(-1, 2, 2), axis=2).max(axis=1)
    bad = [
        f"{pid} ({e:.1f} px)"
        for pid, e, s in zip(ids, norms, S, strict=True)
        if e > max(_MAX_RESIDUAL_SIGMA * s, 2.0)
    ]
    if bad:
        raise InputError("left and right pixels do not correspond (reprojection residual)", bad)
    points = [
        {
            "id": pid,
            "xyz": rec.X[i].tolist(),
            "sigma_m": rec.sigma(i).tolist(),
            "reprojection_px": float(norms[i]),
        }
        for i, pid in enumerate(ids)
    ]
    return {"frame": cal.frame, "points": points}
