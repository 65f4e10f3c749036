"""How far across its epipolar lines a survey calibration is off, over the image and depth.

    .venv/bin/python benchmarks/run_epipolar_error.py [--seeds 2027,1,4] [--sigma-px 0.3]

The demo scene's pole survey is clicked with `sigma_px` of noise in the true cameras
(`tests/monitoring/cycle_fixtures.survey_from`, as the soak calibrates) and calibrated by
the default method. For left pixels on a grid, the scene point at each depth (left camera z)
is projected by the true right camera. Its signed distance across the calibrated epipolar
curve of that pixel is printed in px. The matcher searches that curve, so a thin member
farther off than about a pixel is not found on it (issue 6's soak, `BaselineParams.across_steps_px`).
Prints a Markdown section.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "monitoring"))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from cycle_fixtures import survey_from  # noqa: E402
from machine import machine  # noqa: E402

from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.camera import Camera, normalized_from_pixels, project  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402
from towerwatch.vision.epipolar import epipolar_segment_px  # noqa: E402

GRID_U = (200.0, 960.0, 1700.0)
GRID_V = (100.0, 300.0, 500.0, 900.0)
DEPTHS_M = (30.0, 60.0, 120.0, 250.0, 400.0)


def across_px(
    true: dict[str, Camera], cal_left: Camera, cal_right: Camera, uv: tuple[float, float], z: float
) -> float:
    """Signed distance (px) of the true right pixel of (uv, depth z) across the calibrated
    curve of uv (positive along the curve's left normal)."""
    left = true["left"]
    xn = np.append(normalized_from_pixels(left, np.array([uv]))[0], 1.0)
    X = left.R.T @ (z * xn - left.t)
    uv_right = project(true["right"], X[None])[0]
    curve = epipolar_segment_px(cal_left, cal_right, uv, (5.0, 5000.0), step_px=0.1)
    k = int(np.argmin(np.linalg.norm(curve - uv_right, axis=1)))
    tangent = curve[min(k + 1, len(curve) - 1)] - curve[max(k - 1, 0)]
    tangent /= np.linalg.norm(tangent)
    return float((uv_right - curve[k]) @ np.array([-tangent[1], tangent[0]]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="2027,1,4", help="survey click-noise seeds")
    ap.add_argument("--sigma-px", type=float, default=0.3, help="click noise, px (1-sigma)")
    args = ap.parse_args()
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds takes integers separated by commas, got {args.seeds!r}")
    scene = load_scene("demo")
    true = {
        s: camera_at(getattr(scene, s), preset_position(getattr(scene, s)))
        for s in ("left", "right")
    }
    out = [
        "## Survey calibration: epipolar offset across the lines (issue 6)",
        "",
        f"Machine: {machine()}. `benchmarks/run_epipolar_error.py --seeds {args.seeds} "
        f"--sigma-px {args.sigma_px:g}`: the demo survey clicked with {args.sigma_px:g} px "
        "noise, calibrated by resection; px across the calibrated curve of each left pixel, "
        "per depth (left camera z).",
        "",
    ]
    for seed in seeds:
        cal = calibrate_survey(survey_from(scene, true, np.random.default_rng(seed), args.sigma_px))
        rms = max(v for v in cal.rms_px().values() if v is not None)
        out += [
            f"Seed {seed} (calibration RMS {rms:.2f} px):",
            "",
            "| left pixel | " + " | ".join(f"{z:.0f} m" for z in DEPTHS_M) + " |",
            "|---|" + "---|" * len(DEPTHS_M),
        ]
        worst = 0.0
        for v in GRID_V:
            for u in GRID_U:
                row = [across_px(true, cal.left, cal.right, (u, v), z) for z in DEPTHS_M]
                worst = max(worst, *(abs(x) for x in row[2:]))  # the corridor's 120-400 m
                out.append(f"| ({u:.0f}, {v:.0f}) | " + " | ".join(f"{x:+.2f}" for x in row) + " |")
        out += ["", f"Largest at 120-400 m: {worst:.2f} px.", ""]
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
