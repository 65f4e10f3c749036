"""Recovery after one fault kind at a time (issue 6): cycles until the monitor is back.

    .venv/bin/python benchmarks/run_recovery.py [--kinds frozen_frame,preset_drift,slow_response]
        [--reps 3] [--seed 1]

The soak's rig and monitor (tests/soak/test_soak.py: the simulated pair in a child process
with exact preset landings, baseline detector, health check and spool drain after every
cycle, grab timeout 4 s): per repetition and kind, the fault on one camera for 1-3 cycles
(the soak's switches), then up to 4 cycles after it is switched off. One JSON line per cycle
on stdout (outcome, device fault codes and text, stage timings), then one summary line per
window: "back at" is the index of the first cycle after the fault that is not a device
fault (0: the next cycle), None if none of the 4 was. To see the soak's loaded box, run it
beside CPU burners (e.g. 8 `python3 -c 'while 1: pass'` at nice 10).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "soak"))
import test_soak as soak  # noqa: E402
from cycle_fixtures import VIEW, build_rig  # noqa: E402
from sqlalchemy import event  # noqa: E402

from towerwatch.monitoring.runtime import Monitor  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402
from towerwatch.storage.engine import make_engine, make_session_factory  # noqa: E402

AFTER_CYCLES = 4


def cycle(monitor: Monitor, tag: str) -> str:
    """One cycle with the daemon's health check and drain after it; its outcome."""
    t0 = time.perf_counter()
    out = monitor.run_view_cycle(VIEW)
    wall_s = time.perf_counter() - t0
    monitor.health_check()
    monitor.drain_spool()
    line = {
        "tag": tag,
        "outcome": out.outcome,
        "codes": [f"{f.code}:{f.camera}" for f in out.faults],
        "wall_s": round(wall_s, 2),
        "stages_s": {k: round(v, 2) for k, v in out.stage_timings_s.items()},
        "fault": (out.fault or "")[:300],
    }
    print(json.dumps(line), flush=True)
    return out.outcome


def main() -> None:
    """Run the windows; JSON lines on stdout."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", default="frozen_frame,preset_drift,slow_response")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    sim = soak.SimProcess()
    work = Path(tempfile.mkdtemp(prefix="tw-recovery-"))
    rig = build_rig(sim.ends, work / "state", load_scene("demo"))
    engine = make_engine(rig.database_url)
    event.listen(engine, "connect", soak._short_busy_timeout)
    try:
        rig.calibrate(seed=args.seed)
        monitor = soak._monitor(
            rig, sim.ends, work / "state", make_session_factory(engine), soak.PARAMS
        )
        for _ in range(2):
            cycle(monitor, "warm-up")
        for _ in range(args.reps):
            for kind in args.kinds.split(","):
                side = str(rng.choice(["left", "right"]))
                on, off = soak._switches(kind, rng)
                n = int(rng.integers(1, 4))
                sim.faults(side, on)
                for i in range(n):
                    cycle(monitor, f"{kind} {side} on {i} {on}")
                sim.faults(side, off)
                back = None
                for i in range(AFTER_CYCLES):
                    if cycle(monitor, f"{kind} {side} after {i}") != "device_fault":
                        back = i
                        break
                print(json.dumps({"window": kind, "side": side, "cycles": n, "back at": back}))
    finally:
        engine.dispose()
        rig.stop()
        sim.stop()


if __name__ == "__main__":
    main()
