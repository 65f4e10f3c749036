"""Measurement-core benchmarks: accuracy over many seeds and calibration speed.

    .venv/bin/python benchmarks/run_geometry.py --seeds 100   # prints a Markdown section

Accuracy figures are medians over seeds on the simulated paper scene; speed is the median of
repeated runs, with a bare `cv2.calibrateCamera` call on the same markers timed in the same run,
so the ratio holds across machines.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
from machine import machine

from towerwatch.geometry.resection import calibrate_resection
from towerwatch.reproduce.experiments import rng_for, target_statistics
from towerwatch.sim.observe import simulate_survey
from towerwatch.sim.scene import load_scene


def _timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--out", default=None, help="also write the section to this file")
    args = ap.parse_args()
    scene = load_scene("paper")
    acc = target_statistics(scene, range(1000, 1000 + args.seeds))
    survey = simulate_survey(scene, rng_for(7, 0), 0.5)
    t_res = _timed(lambda: calibrate_resection(survey), args.repeats)
    ids, xyz, uv = survey.arrays("left")
    K0 = np.array([[5000.0, 0, 960], [0, 5000.0, 540], [0, 0, 1]])
    obj = [xyz.astype(np.float32).reshape(-1, 1, 3)]
    img = [uv.astype(np.float32).reshape(-1, 1, 2)]
    flags = (
        cv2.CALIB_USE_INTRINSIC_GUESS
        | cv2.CALIB_FIX_ASPECT_RATIO
        | cv2.CALIB_ZERO_TANGENT_DIST
        | cv2.CALIB_FIX_K1
        | cv2.CALIB_FIX_K2
        | cv2.CALIB_FIX_K3
    )
    t_cv = _timed(
        lambda: cv2.calibrateCamera(obj, img, survey.image_size, K0.copy(), None, flags=flags),
        args.repeats,
    )
    m, p90 = acc["median"], acc["p90"]
    text = f"""## Measurement core (issue 2)

Machine: {machine()}.
Command: `.venv/bin/python benchmarks/run_geometry.py --seeds {args.seeds}`.

### Measurement accuracy (paper scene, resection, {acc["seeds"]} seeds; median and 90th percentile)

Each seed draws a new 100-marker survey with 0.5 px click noise and new obstacle clicks.

| figure | median | p90 | target |
|---|---|---|---|
| one-point height, 0.5 px: mean abs. rel. error | {m["one_point_05"]:.2f} % | {p90["one_point_05"]:.2f} % | <= 3.5 % |
| two-point vertical difference, 0.5 px | {m["two_point_05"]:.2f} % | {p90["two_point_05"]:.2f} % | <= 5 % |
| two-point as one vertical line, 0.5 px | {m["vertical_line_05"]:.2f} % | {p90["vertical_line_05"]:.2f} % | |
| one-point height, 0.2 px obstacle points | {m["one_point_02"]:.2f} % | {p90["one_point_02"]:.2f} % | <= 1.5 % |
| two-point vertical difference, 0.2 px | {m["two_point_02"]:.2f} % | {p90["two_point_02"]:.2f} % | <= 2 % |
| 3 m pole height error (vertical line) | {m["pole_error_m"]:.4f} m | {p90["pole_error_m"]:.4f} m | <= 0.03 m |
| true value within +/- 1 sigma | {100 * acc["coverage_1sigma"]:.1f} % of {acc["coverage_points"]} | | 60-75 % |

### Calibration speed (median of {args.repeats} runs)

| call | median s | ratio |
|---|---|---|
| `calibrate_resection`, 100 markers x 2 cameras (DLT, robust LM, outlier rounds, covariance) | {t_res:.4f} | {t_res / t_cv:.1f} |
| bare `cv2.calibrateCamera`, 100 markers, 1 camera, intrinsic guess | {t_cv:.4f} | 1.0 |

Target: a 100-point calibration in <= 1 s.
"""
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
