"""Rain over the demo corridor, through the daemon's cycle: what it raises (issue 5).

    .venv/bin/python benchmarks/run_rain.py [--cycles 300] [--drops 400] [--fog 0.0]

The rig of tests/monitoring/cycle_fixtures.py, the simulated demo pair in this process (ONVIF
left, ISAPI right, RTSP MJPEG 1920x1080 at 10 fps), calibrated at the presets in dry weather;
then rain (`sim.weather`: `--drops` streaks and their spray, drawn afresh in every frame of each
camera; 400 is light, 2500 heavy) and, optionally, a fog veil, over every frame. Each cycle runs
`run_cycle` with the daemon's default detectors (stereo and baseline) and the confirmation of
new alarms on a second pair. The demo corridor is not empty: trees stand under the phases, and
a measured point on one of them is a true measurement. Counted per cycle:

- outcome (clear, alarm, not_measured, device_fault) and device codes;
- a measured point that stands on nothing in the scene (`stands_in_scene`: 2.5 m plus three
  sigma of an obstacle or pole) is a phantom; a phantom the cycle stored linked to a
  clearance alarm (the alarm's evidence: it opened or refreshed it) makes the cycle a
  **false clearance alarm**;
- points the confirmation dropped ("transient") and cycles the registration found obscured.

Markdown on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.stats import chi2
from sqlalchemy import select

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "monitoring"))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from cycle_fixtures import Rig, stands_in_scene, start_rig  # noqa: E402
from machine import machine  # noqa: E402

from towerwatch.monitoring.baseline import BaselineDetector  # noqa: E402
from towerwatch.monitoring.cycle import load_active_calibration, run_cycle  # noqa: E402
from towerwatch.monitoring.stereo_detector import StereoDetector  # noqa: E402
from towerwatch.storage.models import Alarm, Measurement  # noqa: E402


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _alarmed_phantoms(rig: Rig, cycle_id: int | None) -> list[str]:
    """Stored measurements of the cycle that back a clearance alarm and stand on nothing,
    described (alarm id, whether the cycle opened it, point, sigma, clearance)."""
    if cycle_id is None:
        return []
    with rig.session_factory() as session:
        rows = session.scalars(
            select(Measurement).where(
                Measurement.cycle_id == cycle_id, Measurement.alarm_id.is_not(None)
            )
        ).all()
        out = []
        for r in rows:
            sigma = (r.sigma_x_m or 0.0, r.sigma_y_m or 0.0, r.sigma_z_m or 0.0)
            X = np.array([r.x_gcs, r.y_gcs, r.z_gcs])
            if stands_in_scene(rig.scene, X, sigma):
                continue
            alarm = session.get(Alarm, r.alarm_id)
            opened = alarm is not None and alarm.count == 1
            out.append(
                f"alarm {r.alarm_id} ({'opened' if opened else 'refreshed'}, "
                f"{alarm.severity if alarm else '?'}) by {r.source} at "
                f"({X[0]:.1f}, {X[1]:.1f}, {X[2]:.1f}) sigma {max(sigma):.2f} m, "
                f"clearance {r.clearance_m}"
            )
        return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--drops", type=int, default=400)
    ap.add_argument("--fog", type=float, default=0.0, help="fog veil density, 0..1")
    args = ap.parse_args()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="towerwatch-rain-") as tmp:
        rig = start_rig(Path(tmp))
        try:
            cal = rig.calibrate(seed=3)
            rig.set_landing_sigma(0.0)
            active = load_active_calibration(rig.session_factory, rig.view.name, rig.data_dir)
            assert active is not None and active.id == cal.id
            ctx = rig.context(detectors=[StereoDetector(rig.conductors), BaselineDetector()])
            for side in ("left", "right"):
                rig.sim.cameras[side].faults.update(
                    {"rain_drops": args.drops, "fog_density": args.fog}
                )
            rig.flush_frames()
            outcomes: Counter[str] = Counter()
            codes: Counter[str] = Counter()
            measured = phantoms = transient = obscured = false_alarms = alarming = 0
            phantom_cycles = 0
            for k in range(args.cycles):
                out = run_cycle(ctx, active)
                outcomes[out.outcome] += 1
                codes.update(f.code for f in out.faults)
                obscured += bool(out.obscured)
                transient += sum(nm.stage == "confirmation" for nm in out.not_measured)
                bad = [
                    m
                    for m in out.measured
                    if not stands_in_scene(rig.scene, np.array(m.obj.X_gcs), m.sigma_gcs_m)
                ]
                measured += len(out.measured)
                phantoms += len(bad)
                phantom_cycles += bool(bad)
                alarming += bool(out.alarms_raised)
                wrong = _alarmed_phantoms(rig, out.cycle_id)
                false_alarms += bool(wrong)
                for w in wrong:
                    _log(f"cycle {k}: phantom behind {w}")
                if (k + 1) % 25 == 0:
                    el = time.perf_counter() - t_start
                    _log(
                        f"{k + 1} cycles in {el:.0f} s: {dict(outcomes)}, codes {dict(codes)}, "
                        f"phantoms {phantoms} in {phantom_cycles} cycles, transient {transient}, "
                        f"obscured {obscured}, false alarm cycles {false_alarms}"
                    )
        finally:
            rig.stop()
    seconds = time.perf_counter() - t_start
    n = args.cycles
    bound = 1000.0 * chi2.ppf(0.95, 2 * (false_alarms + 1)) / 2.0 / n  # Poisson, one-sided
    print("## Rain over the demo corridor, through the cycle\n")
    print(
        f"Machine: {machine()}. `benchmarks/run_rain.py --cycles {n} --drops {args.drops} "
        f"--fog {args.fog:g}`: {n} cycles in {seconds / 60:.1f} min.\n"
    )
    print("| figure | value |\n|---|---|")
    print(f"| outcomes | {', '.join(f'{k} {v}' for k, v in sorted(outcomes.items()))} |")
    print(f"| device faults by code | {dict(codes) or 'none'} |")
    print(f"| cycles found obscured (not measured, no device alarm) | {obscured} |")
    print(
        f"| points measured / phantoms (on nothing in the scene) | {measured} / {phantoms} in {phantom_cycles} cycles |"
    )
    print(f"| points the confirmation dropped as transient | {transient} |")
    print(f"| cycles raising or refreshing an alarm (real trees included) | {alarming} |")
    print(
        f"| **cycles opening an alarm with a phantom point** | **{false_alarms}** of {n} "
        f"(one-sided 95 % upper bound {bound:.1f} per 1000) |"
    )
    return 1 if false_alarms else 0


if __name__ == "__main__":
    raise SystemExit(main())
