"""Surveillance-cycle overhead per stage on the simulated pair; prints a Markdown section.

    .venv/bin/python benchmarks/run_cycle.py [--cycles 20]

Live: the rig of tests/monitoring/cycle_fixtures.py against the demo pair running in a child
process (real cameras are other machines: the simulator's rendering, encoding and HTTP
servers must not share this process's GIL) over loopback: ONVIF left, ISAPI right, RTSP/TCP
MJPEG 1920x1080 at 10 fps; production readers and grabber, SQLite (WAL) in a temporary
data_dir, the view calibrated at the presets. The heads land exactly on their preset (the
sim's landing scatter is off), so "capture" measures the grab, not the simulator painting a
new pose (1-3 s, a sim artefact). Alarm cycles take two candidates on tree T3 from an
external detector that knows their GCS points (one with its right pixel, one matched along
the epipolar line): triangulation, clearance, a notice alarm under phase C, a Fig. 17
snapshot written and an alarm upserted every cycle. Clear cycles find nothing.

Replay: the same `run_cycle` code in this process after the simulator and the readers have
stopped, on the last live pair (a grabber that hands it back at once, cameras that report
their preset at once): the product's own compute, without the streams' decoding and the
simulator competing for the two cores.

Overhead = capture + registration + measurement + rules + snapshot + storage; PTZ travel and
settling ("ptz") and the detector ("detection") are excluded, as the target says. Progress on
stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "monitoring"))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from cycle_fixtures import FAST, VIEW, Rig, build_rig  # noqa: E402
from machine import machine  # noqa: E402

from net_support import free_base_port  # noqa: E402
from towerwatch.capture.pair import FramePair  # noqa: E402
from towerwatch.devices.base import PTZPosition, PTZStatus  # noqa: E402
from towerwatch.geometry.camera import project  # noqa: E402
from towerwatch.monitoring.cycle import (  # noqa: E402
    ActiveCalibration,
    ViewContext,
    load_active_calibration,
    run_cycle,
)
from towerwatch.monitoring.detector import Candidate, DetectionInput, Detector  # noqa: E402
from towerwatch.sim.cameras import SimulatedPair  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402

OVERHEAD = ("capture", "registration", "measurement", "rules", "snapshot", "storage")
EXCLUDED = ("ptz", "detection")
TARGET_MS = 150.0
T3_UPPER = np.array([6.0, 230.0, 9.0])
T3_CENTRE = np.array([6.0, 230.0, 7.0])
Timings = dict[str, list[dict[str, float]]]  # "live alarm" etc. -> per-cycle stage ms


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


class KnownPoints:
    """A detector reporting known GCS points in this capture's (drift-corrected) pixels."""

    name = "known-points"

    def detect(self, inp: DetectionInput) -> list[Candidate]:
        """One candidate with its right pixel, one to be matched along the epipolar line."""
        cal = inp.calibration
        uv_l = project(cal.left, np.stack([T3_UPPER, T3_CENTRE]))
        uv_r = project(cal.right, T3_UPPER[None])[0]
        return [
            Candidate(
                uv_left=(float(uv_l[0, 0]), float(uv_l[0, 1])),
                uv_right=(float(uv_r[0]), float(uv_r[1])),
                object_class="tree",
                source="bench",
            ),
            Candidate(
                uv_left=(float(uv_l[1, 0]), float(uv_l[1, 1])), object_class="tree", source="bench"
            ),
        ]


class _Named:
    def __init__(self, name: str) -> None:
        self.name = name


class ReplayGrabber:
    """Hands back one recorded pair at once (duck-types capture.pair.PairGrabber)."""

    def __init__(self, pair: FramePair) -> None:
        self.pair, self.left, self.right = pair, _Named("left"), _Named("right")

    def grab_pair(self, after_mono: float | None = None, **_: Any) -> FramePair:  # noqa: ARG002
        """The recorded pair."""
        return self.pair


class StillCamera:
    """A dome that is already at its preset and reports it at once."""

    def __init__(self, name: str, pose: PTZPosition) -> None:
        self.name, self.pose = name, pose

    def goto_preset(self, preset_id: str) -> None:  # noqa: ARG002
        """Nothing to do."""

    def status(self) -> PTZStatus:
        """The preset pose."""
        return PTZStatus(self.pose, moving=False)


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100), nearest rank."""
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q / 100 * len(s) + 0.5)) - 1))]


def serve_sim(base_port: int) -> None:
    """Child process: the demo pair with exact preset landings until SIGTERM; ready line."""
    pair = SimulatedPair(load_scene("demo"), base_port=base_port)
    for cam in pair.cameras.values():
        cam.ptz._sigma = 0.0  # exact landings: frames from the per-pose cache
    pair.start()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps(pair.ready_line()), flush=True)
    stop.wait()
    pair.stop()


def cycles_of(
    label: str,
    ctx: ViewContext,
    active: ActiveCalibration,
    cycles: int,
    warmup: int,
    timings: Timings,
    outcomes: dict[str, dict[str, int]],
) -> None:
    """Run warmup + cycles cycles; record the stage timings (ms) and wall time of the last."""
    rows, seen = timings.setdefault(label, []), outcomes.setdefault(label, {})
    for k in range(warmup + cycles):
        t0 = time.perf_counter()
        out = run_cycle(ctx, active)
        wall_ms = 1000 * (time.perf_counter() - t0)
        if k < warmup:
            continue
        seen[out.outcome] = seen.get(out.outcome, 0) + 1
        rows.append({**{s: 1000 * v for s, v in out.stage_timings_s.items()}, "wall": wall_ms})
    log(f"  {label}: {cycles} cycles, {seen}")


def measure(rig: Rig, cycles: int, warmup: int) -> tuple[Timings, dict[str, dict[str, int]]]:
    """Calibrate, time live cycles, stop the streams, time replayed cycles."""
    timings: Timings = {}
    outcomes: dict[str, dict[str, int]] = {}
    kinds: tuple[tuple[str, list[Detector]], ...] = (("alarm", [KnownPoints()]), ("clear", []))
    try:
        log("calibrating ...")
        rig.calibrate(seed=1)
        active = load_active_calibration(rig.session_factory, VIEW, rig.data_dir)
        assert active is not None
        for kind, detectors in kinds:
            ctx = rig.context(detectors=detectors, params=FAST)
            cycles_of(f"live {kind}", ctx, active, cycles, warmup, timings, outcomes)
        last = rig.grabber.grab_pair(rig.goto_and_settle())
        poses = {side: cam.status().position for side, cam in rig.cameras.items()}
    finally:
        for reader in rig.readers.values():
            reader.stop()
    try:
        for kind, detectors in kinds:
            ctx = rig.context(detectors=detectors, params=FAST)
            ctx.grabber = ReplayGrabber(last)  # type: ignore[assignment]
            ctx.cameras = {s: StillCamera(s, p) for s, p in poses.items()}  # type: ignore[misc]
            cycles_of(f"replay {kind}", ctx, active, cycles, warmup, timings, outcomes)
    finally:
        rig.stop()
    return timings, outcomes


def run(cycles: int, warmup: int) -> tuple[Timings, dict[str, dict[str, int]]]:
    """The measurements, with the simulated pair in a child process."""
    base = free_base_port()
    child = subprocess.Popen(
        [sys.executable, __file__, "--serve-sim", str(base)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        ends = json.loads(child.stdout.readline())["cameras"]
        with tempfile.TemporaryDirectory(prefix="towerwatch-bench-cycle-") as tmp:
            return measure(build_rig(ends, Path(tmp), load_scene("demo")), cycles, warmup)
    finally:
        child.send_signal(signal.SIGTERM)
        try:
            child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            child.kill()


def overhead_ms(rows: list[dict[str, float]]) -> list[float]:
    """Per-cycle overhead: the sum of the counted stages."""
    return [sum(r.get(s, 0.0) for s in OVERHEAD) for r in rows]


def cell(rows: list[dict[str, float]], key: str) -> str:
    """'median / p90' of one stage, or a dash when the stage did not run."""
    vals = [r[key] for r in rows if key in r]
    if not vals:
        return "–"
    return f"{statistics.median(vals):.1f} / {percentile(vals, 90):.1f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--serve-sim", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_sim:
        serve_sim(args.serve_sim)
        return
    load_before = os.getloadavg()[0]
    timings, outcomes = run(args.cycles, args.warmup)
    load_after = os.getloadavg()[0]
    labels = ("live alarm", "live clear", "replay alarm", "replay clear")
    oh = {label: overhead_ms(timings[label]) for label in labels}
    med = {label: statistics.median(v) for label, v in oh.items()}

    def measured(label: str) -> str:
        return f"{med[label]:.0f} ms (p90 {percentile(oh[label], 90):.0f} ms)"

    met = "yes" if med["live alarm"] <= TARGET_MS else "no"
    out = [
        "## Surveillance cycle: overhead per stage (issue 4)",
        "",
        f"Machine: {machine()}; 1-minute load average {load_before:.1f} before the run and "
        f"{load_after:.1f} after. `benchmarks/run_cycle.py --cycles {args.cycles}` (medians and "
        "p90 over that many cycles each, after warm-up). **Live**: the demo pair in a child",
        "process over loopback (ONVIF left, ISAPI right, RTSP/TCP MJPEG 1920×1080 at 10 fps)",
        "with the production readers, grabber and registration, SQLite (WAL); the simulator's",
        "rendering and encoding and the readers' decoding share the two cores with the cycle.",
        "The heads land exactly on their presets, so frames come from the simulator's per-pose",
        "cache. **Replay**: the same `run_cycle` after the simulator and readers stopped, on the",
        "last live pair handed back at once: the product's own compute. Alarm cycles measure two",
        "candidates on tree T3 (one given with its right pixel, one matched along the epipolar",
        "line), raise a notice under phase C, draw and write the Fig. 17 snapshot and upsert the",
        "alarm; clear cycles find nothing. Overhead = capture + registration + measurement +",
        "rules + snapshot + storage; PTZ travel, settling and the detector are excluded.",
        "",
        "| Target | Measured | Met |",
        "|---|---|---|",
        f"| Cycle overhead ≤ {TARGET_MS:.0f} ms (excl. PTZ, settling, detector) | live: "
        f"{measured('live alarm')} with an alarm and a snapshot, {measured('live clear')} "
        f"clear; replay: {measured('replay alarm')} and {measured('replay clear')} | {met} |",
        "",
        "| Stage, ms (median / p90) | live alarm | live clear | replay alarm | replay clear |",
        "|---|---|---|---|---|",
    ]
    for stage in (*OVERHEAD, *EXCLUDED, "wall"):
        label = {"wall": "whole `run_cycle` (wall)"}.get(stage, stage)
        if stage in EXCLUDED:
            label += " (excluded)"
        out.append(f"| {label} | " + " | ".join(cell(timings[lb], stage) for lb in labels) + " |")
    out.append(
        "| **overhead** | "
        + " | ".join(f"{med[lb]:.1f} / {percentile(oh[lb], 90):.1f}" for lb in labels)
        + " |"
    )
    seen = "; ".join(
        f"{lb}: " + ", ".join(f"{n} {o}" for o, n in sorted(outcomes[lb].items())) for lb in labels
    )
    out += [
        "",
        f'Outcomes: {seen}. Live "capture" waits for a pair of frames that arrived after both',
        "presets were verified: up to one frame interval (100 ms at the sim's 10 fps, 40 ms at",
        "25 fps) plus transport and decoding. The two registrations run in parallel threads;",
        'the reference frames\' corners are computed once and cached. "storage" is',
        "the one final transaction (measurements, alarm upsert, clear counts, device alarms, the",
        'cycle row and its commit); the stored row\'s own "storage" figure stops before the row.',
        "",
    ]
    print("\n".join(out))


if __name__ == "__main__":
    main()
