"""Conductor sag from rendered pairs of the demo span; prints a Markdown section.

    .venv/bin/python benchmarks/run_conductor_refit.py [--seeds 2]

The demo scene's three phases are rendered with sags from 8.0 to 13.0 m (the config says
10.0 m: a cold night to a hot afternoon) and sensor noise, and `refit_conductor` measures each
from the configured 10 m model. Per phase: how often it answers, the error of the answers,
and the worst error in units of the answer's own sigma (an honest sigma keeps this under ~3).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "vision"))
from machine import machine  # noqa: E402
from test_conductors import _model, _pair, _scene  # noqa: E402

from towerwatch.vision.conductors import RefitRefused, refit_conductor  # noqa: E402

SAGS_M = tuple(float(s) for s in np.arange(8.0, 13.01, 0.5))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=2)
    args = ap.parse_args()
    errors: dict[str, list[float]] = {p: [] for p in "ABC"}
    z: dict[str, list[float]] = {p: [] for p in "ABC"}
    refused: dict[str, Counter[str]] = {p: Counter() for p in "ABC"}
    times: list[float] = []
    for sag in SAGS_M:
        for seed in range(args.seeds):
            left, right, cal = _pair(_scene(sag), seed=100 + seed)
            for phase in "ABC":
                t0 = time.perf_counter()
                try:
                    fit = refit_conductor(left, right, cal, _model(phase))
                except RefitRefused as exc:
                    reason = str(exc).split(": ", 1)[1]
                    key = "too few points" if "needed" in reason else reason.split(" ")[0]
                    key = "sigma over limit" if "sigma" in reason else key
                    key = "scatter over limit" if "RMS" in reason else key
                    refused[phase][key] += 1
                    continue
                finally:
                    times.append(time.perf_counter() - t0)
                errors[phase].append(fit.sag_m - sag)
                z[phase].append(abs(fit.sag_m - sag) / max(fit.sigma_sag_m, 1e-9))
    n = len(SAGS_M) * args.seeds
    out = [
        "## Conductor sag from images (issue 5, part 4)",
        "",
        f"Machine: {machine()}. `benchmarks/run_conductor_refit.py --seeds {args.seeds}`: the "
        f"demo span rendered with sags {SAGS_M[0]:g}-{SAGS_M[-1]:g} m in 0.5 m steps, "
        f"{args.seeds} noise seeds each ({n} pairs), each phase refitted from the configured "
        "10 m model (`vision.conductors.refit_conductor`, attachments kept). Median refit "
        f"time {statistics.median(times):.2f} s per phase.",
        "",
        "| Phase | Answered | Median abs. error, m | Max abs. error, m | Max error / own sigma "
        "| Refused (why) |",
        "|---|---|---|---|---|---|",
    ]
    for p in "ABC":
        e = np.abs(errors[p])
        why = ", ".join(f"{k} {v}" for k, v in refused[p].most_common()) or "–"
        if e.size:
            out.append(
                f"| {p} | {e.size}/{n} | {np.median(e):.3f} | {e.max():.3f} | "
                f"{max(z[p]):.1f} | {why} |"
            )
        else:
            out.append(f"| {p} | 0/{n} | – | – | – | {why} |")
    out += [
        "",
        "Phase B hangs straight ahead of the rig: its image is a narrow V whose two branches "
        "both cross the right frame's epipolar lines, so most of its points are ambiguous "
        "and it is refused rather than measured; where the sag lifts it out of the frame "
        "there is nothing to match.",
        "",
    ]
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
