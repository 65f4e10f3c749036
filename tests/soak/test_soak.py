"""Fault-injection soak: many surveillance cycles of the daemon's monitor under random faults.

The daemon side runs in this process as `towerwatch run` builds it: `monitoring.runtime.Monitor`
with the baseline detector, its camera health check (after every cycle) and store-and-forward
(a spool, drained after every cycle as the drain job would), on the production adapters (ONVIF
left, ISAPI right), RTSP readers and SQLite (WAL) of `cycle_fixtures.build_rig`. The simulated
pair runs in a child process, so its renderer's caches, encoders and threads stay out of this
process's RSS, descriptors and GIL; its heads land exactly on their presets (frames from the
per-pose cache). Faults and the crane go through its control endpoint.

A seeded plan drives the run, switched between cycles:
- camera faults, on one camera: stream_drop, stream_stall, frozen_frame, auth_fail, ptz_fail,
  preset_drift (1.0-1.5 deg off the pose); every cycle they cover must be a device_fault with
  its code (camera_moved for the drift, else camera_offline) and device alarm;
- degraded, the cycle must still complete: slow_response (0.2-0.8 s per answer), db_locked
  (another connection holds BEGIN EXCLUSIVE on the SQLite file: results queue on disk and
  must all arrive), disk_full (the snapshot writer fails with ENOSPC: alarms kept without);
  these two are dealt only during intrusions, where they matter;
- one window at a time, 1-3 cycles, COOLDOWN_CYCLES fault-free cycles after each, kinds dealt
  round-robin, about 15 % of the cycles;
- intrusions: the crane drives in (its jib within the warning distance of phase A) for 4-8
  cycles, then back to its parking place, 6-10 cycles apart (its alarms resolve between).

Checks, on the store after a fault-free tail, against the plan (one function each, shared with
benchmarks/run_soak.py):
- every cycle left one finished row with the outcome the monitor returned; spool empty; no
  alarm left open;
- "one intrusion, one incident": every intrusion raised clearance alarms, all opened in its
  first alarming cycle (later cycles refresh them; the jib and the mast may be two changed
  regions, so two alarms, opened together) and none carried over from an earlier intrusion;
  no clearance alarm opened in a cycle with no intrusion present, whatever the fault; the
  worst point of every alarm an intrusion raised lies on the crane (ground plane) within three
  of its own sigmas plus 1 m;
- a device_fault cycle writes no measurement and no clearance alarm, only device alarms;
- recovery: the first cycle after a window is switched off is back (not a device_fault;
  db_locked: the spool empty at its end), else the second; later fails;
- resources: medians of CYCLES_FLAT quiet cycles (no fault, no intrusion) from cycle
  BASELINE_CYCLE against the last CYCLES_FLAT: the Python heap (tracemalloc, the leak
  criterion) within PY_HEAP_GROWTH_MAX; RSS after malloc_trim (taken in those cycles only)
  within RSS_TRIM_GROWTH_MAX; raw RSS, which also holds what glibc keeps free and levels off
  only after ~600 cycles, within RSS_GROWTH_MAX (a gross leak guard); open fds within
  FD_GROWTH_MAX (the adapters' keep-alive sockets and the SQLite pool come and go by one or
  two); threads within 2.

Bugs the soak found, each fixed and pinned with the numbers it measured:
- a far crane jib's depth scatter opened a second alarm (`monitoring.rules` snaps within
  the point's own sigmas):
  `test_rules.py::test_a_far_point_scattering_in_depth_keeps_its_open_alarm`;
- a crane measured at a different part each cycle (hook block, jib tip, mast) opened a
  second alarm 1-4 cycles after the first: the baseline detector groups a crane's changed
  regions (`test_baseline.py::test_regions_of_one_object_share_a_group_and_one_in_front_does_not`)
  and the rules keep each open alarm's footprint
  (`test_rules.py::test_an_alarm_keeps_its_object_where_it_measured_it_before`,
  `test_rules.py::test_a_part_never_measured_before_takes_the_alarm_its_box_overlaps`);
- a cycle after a locked database did not see the alarm the queued cycle had raised
  (`test_cycle.py::test_with_the_database_locked_the_results_wait_on_disk_and_arrive_once_it_is_back`).
- the crane at (-24, 250) was matched only at its counter-jib in some cycles (its jib's
  region dropped silently); once that clear-at-any-sigma point was trusted, those cycles
  counted as clear and the alarm resolved under the standing crane: a region both cameras
  may see that matches nowhere now goes out unmeasured and holds its object's alarm
  (`test_baseline.py::test_a_change_both_cameras_see_that_matches_nowhere_goes_out_unmeasured`,
  `test_measure_consistency.py::test_an_unmeasured_part_holds_the_alarm_of_its_object`).

TW_TEST_SOAK_CYCLES sets the number of cycles (default 300: 8-12 min on two shared cores),
TW_TEST_SOAK_SEED the seed, TW_TEST_SOAK_DUMP a path for the plan and per-cycle log as JSON.
Run as a script (`--serve-sim PORT`), this file is the child serving the simulated pair.
"""

from __future__ import annotations

import bisect
import ctypes
import dataclasses
import errno
import gc
import json
import logging
import mmap
import os
import re
import signal
import sqlite3
import statistics
import subprocess
import sys
import threading
import time
import tracemalloc
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import requests

sys.path.insert(0, str(Path(__file__).parents[1] / "monitoring"))
sys.path.insert(0, str(Path(__file__).parents[1]))
from cycle_fixtures import (  # noqa: E402
    PRESET,
    SIDES,
    VIEW,
    Rig,
    build_rig,
    crane_geometry,
)
from sqlalchemy import event, select  # noqa: E402
from sqlalchemy.exc import OperationalError  # noqa: E402

from net_support import free_base_port  # noqa: E402
from towerwatch.capture.rtsp_reader import POOL_FRAMES  # noqa: E402
from towerwatch.config.loader import config_from_dict  # noqa: E402
from towerwatch.monitoring import snapshot as snapshot_mod  # noqa: E402
from towerwatch.monitoring.baseline import BaselineDetector  # noqa: E402
from towerwatch.monitoring.cycle import CycleParams  # noqa: E402
from towerwatch.monitoring.runtime import Monitor  # noqa: E402
from towerwatch.sim.cameras import SimulatedPair  # noqa: E402
from towerwatch.sim.demo_site import demo_config  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.scene import Obstacle, build_dataclass, load_scene  # noqa: E402
from towerwatch.storage.engine import make_engine, make_session_factory  # noqa: E402
from towerwatch.storage.forward import StoreAndForward  # noqa: E402
from towerwatch.storage.models import Alarm, Cycle, Measurement  # noqa: E402
from towerwatch.storage.spool import Spool  # noqa: E402

CYCLES = int(os.environ.get("TW_TEST_SOAK_CYCLES", "300"))
SEED = int(os.environ.get("TW_TEST_SOAK_SEED", "2027"))

# Time constants scaled down from the daemon's (grab 20 s, busy timeout 5 s) so that a fault
# cycle costs seconds, not tens of seconds; the readers reconnect with 0.2-1 s backoff
# (cycle_fixtures.READER_OPTIONS), well inside the grab timeout, as 0.5-10 s is inside 20 s.
GRAB_TIMEOUT_S = 4.0
BUSY_TIMEOUT_MS = 300
PARAMS = CycleParams(settle_s=0.3, poll_s=0.1, move_timeout_s=5.0, grab_timeout_s=GRAB_TIMEOUT_S)

WARMUP_CYCLES = 3  # fault-free, no intrusion: the baseline starts clean
TAIL_CYCLES = 5  # fault-free, no intrusion: the last alarms resolve, the spool drains
P_FAULT_START = 0.12  # per eligible cycle: ~15 % of cycles under a fault
FAULT_CYCLES = (1, 3)
COOLDOWN_CYCLES = 2  # fault-free cycles after a window: where recovery is measured
INTRUSION_CYCLES = (4, 8)
GAP_CYCLES = (6, 10)  # > resolve_after_n (3) plus a fault window: alarms resolve between
BASELINE_CYCLE = 50  # resources are compared from here to the end
CYCLES_FLAT = 10  # cycles in each median of the resource comparison
HEAP_CURVE_EVERY = 250  # cycles between the heap's course samples (long runs)
# The leak criterion: what Python and numpy hold (tracemalloc; 30-55 MB, +0.6-1.4 % measured).
PY_HEAP_GROWTH_MAX = 0.05
# RSS after malloc_trim (memory in use, native buffers included): +3 % typical, up to +8 %
# between 10-cycle medians from sampling noise (a frame or two in flight).
RSS_TRIM_GROWTH_MAX = 0.10
# Raw RSS also holds what glibc keeps free for reuse (the per-cycle thread pools spread 6 MB
# frames over its arenas): +14-18 % until it levels off after ~600 cycles (1000-cycle run),
# so only a gross leak guard here.
RSS_GROWTH_MAX = 0.25
FD_GROWTH_MAX = 4
# Decoded frames alive at once: each reader's pool of reused decode targets (POOL_FRAMES,
# allocated as needed, kept) and any frame decoded outside it while the pool was busy; a
# leak of frames would pass this within a few cycles.
FRAMES_HELD_MAX = 2 * POOL_FRAMES + 4
FRAME_MIN_BYTES = 1 << 20  # a decoded frame: 6 MB at 1920x1080 BGR
READER_FILE = str(Path("towerwatch") / "capture" / "rtsp_reader.py")

# Kind -> the device fault code its cycles must record (camera faults).
CAMERA_FAULTS = {
    "stream_drop": "camera_offline",
    "stream_stall": "camera_offline",
    "auth_fail": "camera_offline",
    "ptz_fail": "camera_offline",
    "frozen_frame": "camera_offline",  # the reader marks repeated pictures; never paired
    "preset_drift": "camera_moved",
}
DEGRADED_FAULTS = ("slow_response", "db_locked", "disk_full")  # the cycle still completes
KINDS = (*CAMERA_FAULTS, *DEGRADED_FAULTS)
SIDE_FAULTS = (*CAMERA_FAULTS, "slow_response")  # switched on one camera
# Dealt only while an intrusion is present: they matter for cycles that alarm.
DURING_INTRUSIONS = ("db_locked", "disk_full")

CRANE_PARKED = {
    "kind": "crane",
    "foot_gcs": [-95.0, 250.0, 0.0],
    "height_m": 22.0,
    "width_m": 1.6,
    "jib_m": 22.0,
    "azimuth_deg": 60.0,
}
# Where intrusions put the crane: its jib within the warning distance of phase A.
CRANE_PLACES: dict[str, dict[str, Any]] = {
    "jib over A": {**CRANE_PARKED, "foot_gcs": [-24.0, 250.0, 0.0]},
    "jib over A, nearer": {**CRANE_PARKED, "foot_gcs": [-25.0, 220.0, 0.0]},
    "jib over A, farther": {**CRANE_PARKED, "foot_gcs": [-23.0, 280.0, 0.0]},
}

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------- the simulated pair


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


class SimProcess:
    """The simulated pair in a child process, driven through its control endpoint."""

    def __init__(self) -> None:
        self.child = subprocess.Popen(
            [sys.executable, __file__, "--serve-sim", str(free_base_port())],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.child.stdout is not None
        line = self.child.stdout.readline()
        if not line:
            raise RuntimeError(f"the simulated pair did not start (exit {self.child.wait(20)})")
        ready = json.loads(line)
        self.ends: dict[str, Any] = ready["cameras"]
        self.control: str = ready["control"]
        self.http = requests.Session()

    def faults(self, side: str, changes: dict[str, Any]) -> None:
        """Flip fault switches of one camera."""
        r = self.http.post(f"{self.control}/cameras/{side}/faults", json=changes, timeout=10)
        r.raise_for_status()

    def crane(self, body: dict[str, Any]) -> None:
        """Put the crane (kind, foot, sizes) where body says."""
        r = self.http.put(f"{self.control}/scene/obstacles/crane", json=body, timeout=30)
        r.raise_for_status()

    def stop(self) -> None:
        """SIGTERM, then SIGKILL if it lingers."""
        self.http.close()
        self.child.send_signal(signal.SIGTERM)
        try:
            self.child.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.child.kill()
            self.child.wait(timeout=10)


# ---------------------------------------------------------------- the plan


@dataclass(frozen=True)
class FaultWindow:
    """One fault switched on for cycles start..end (inclusive)."""

    index: int
    kind: str
    side: str | None  # the camera (side faults), None for the database and the disk
    start: int
    end: int
    on: dict[str, Any] = field(default_factory=dict)  # the sim switches (side faults)
    off: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Intrusion:
    """The crane at `place` for cycles start..end (inclusive)."""

    index: int
    place: str
    start: int
    end: int


@dataclass(frozen=True)
class Plan:
    """What each cycle runs under."""

    cycles: int
    windows: tuple[FaultWindow, ...]
    intrusions: tuple[Intrusion, ...]

    def window_at(self, k: int) -> FaultWindow | None:
        """The fault window covering cycle k."""
        return next((w for w in self.windows if w.start <= k <= w.end), None)

    def intrusion_at(self, k: int) -> Intrusion | None:
        """The intrusion present during cycle k."""
        return next((i for i in self.intrusions if i.start <= k <= i.end), None)


def _switches(kind: str, rng: np.random.Generator) -> tuple[dict[str, Any], dict[str, Any]]:
    if kind == "slow_response":
        return {"slow_response_s": round(float(rng.uniform(0.2, 0.8)), 2)}, {"slow_response_s": 0.0}
    if kind == "preset_drift":
        pan = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 1.5))
        tilt = float(rng.uniform(-0.3, 0.3))
        return {"preset_drift_deg": [round(pan, 2), round(tilt, 2)]}, {"preset_drift_deg": [0, 0]}
    if kind in SIDE_FAULTS:
        return {kind: True}, {kind: False}
    return {}, {}


def make_plan(
    cycles: int,
    seed: int,
    p_fault: float = P_FAULT_START,
    gap_cycles: tuple[int, int] = GAP_CYCLES,
) -> Plan:
    """A seeded plan of fault windows and intrusions over `cycles` cycles; `p_fault`: the
    chance a window starts at an eligible cycle; `gap_cycles`: the clear cycles between
    intrusions (min, max; the defaults put about 42 % of cycles under an intrusion)."""
    if not GAP_CYCLES[0] <= gap_cycles[0] <= gap_cycles[1]:
        raise ValueError(f"gap_cycles must be ({GAP_CYCLES[0]} or more, >= min), got {gap_cycles}")
    if cycles < WARMUP_CYCLES + TAIL_CYCLES + 10:
        raise ValueError(f"a soak needs at least {WARMUP_CYCLES + TAIL_CYCLES + 10} cycles")
    rng = np.random.default_rng(seed)
    last = cycles - TAIL_CYCLES - 1  # the last cycle a fault or intrusion may cover
    intrusions: list[Intrusion] = []
    k = WARMUP_CYCLES
    while True:
        start = k + int(rng.integers(gap_cycles[0], gap_cycles[1] + 1))
        end = start + int(rng.integers(INTRUSION_CYCLES[0], INTRUSION_CYCLES[1] + 1)) - 1
        if end > last:
            break
        place = list(CRANE_PLACES)[len(intrusions) % len(CRANE_PLACES)]
        intrusions.append(Intrusion(len(intrusions), place, start, end))
        k = end + 1
    windows: list[FaultWindow] = []
    deck: list[str] = []
    k = WARMUP_CYCLES
    while k <= last - 1:
        if rng.random() >= p_fault:
            k += 1
            continue
        if not deck:
            deck = [str(x) for x in rng.permutation(KINDS)]
        kind = deck[-1]
        if kind in DURING_INTRUSIONS and not any(i.start <= k <= i.end for i in intrusions):
            k += 1  # kept on top of the deck for the next start inside an intrusion
            continue
        deck.pop()
        end = min(k + int(rng.integers(FAULT_CYCLES[0], FAULT_CYCLES[1] + 1)) - 1, last)
        side = str(rng.choice(SIDES)) if kind in SIDE_FAULTS else None
        on, off = _switches(kind, rng)
        windows.append(FaultWindow(len(windows), kind, side, k, end, on, off))
        k = end + 1 + COOLDOWN_CYCLES
    return Plan(cycles, tuple(windows), tuple(intrusions))


# ---------------------------------------------------------------- fault switches here


class DatabaseLock:
    """Another connection holding the SQLite file's write lock (BEGIN EXCLUSIVE)."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.conn: sqlite3.Connection | None = None

    def on(self) -> None:
        self.conn = sqlite3.connect(self.path, timeout=10, isolation_level=None)
        self.conn.execute("BEGIN EXCLUSIVE")

    def off(self) -> None:
        if self.conn is not None:
            self.conn.execute("ROLLBACK")
            self.conn.close()
            self.conn = None


class DiskFull:
    """The snapshot writer fails with ENOSPC while `on`; installed for the whole soak."""

    def __init__(self) -> None:
        self.on = False
        self.refused = 0
        self._real = snapshot_mod.write_atomic

    def _write(self, *args: Any, **kwargs: Any) -> Any:
        if self.on:
            self.refused += 1
            raise OSError(errno.ENOSPC, "No space left on device (soak)")
        return self._real(*args, **kwargs)

    def __enter__(self) -> DiskFull:
        snapshot_mod.write_atomic = self._write  # type: ignore[assignment]
        return self

    def __exit__(self, *exc: object) -> None:
        snapshot_mod.write_atomic = self._real


class LogTally(logging.Handler):
    """Counts WARNING+ records of towerwatch by logger, keeps the first ERROR lines."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.counts: Counter[str] = Counter()
        self.errors: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.counts[f"{record.levelname} {record.name}"] += 1
        if record.levelno >= logging.ERROR and len(self.errors) < 50:
            self.errors.append(f"{record.levelname} {record.name}: {record.getMessage()[:400]}")


# ---------------------------------------------------------------- running


def _status() -> dict[str, str]:
    lines = Path("/proc/self/status").read_text().splitlines()
    return dict(line.split(":", 1) for line in lines if ":" in line)


MAP_PREFIX = "map:"  # resources() keys of the resident memory by mapping class
_SO_SUFFIX = re.compile(r"(\.cpython-[^.]*|-[0-9a-f]{8}.*)$")  # "-1a2b3c4d", ".cpython-311-..."


def resident_by_mapping() -> dict[str, int]:
    """This process's resident memory (kB) by mapping class, from /proc/self/smaps:
    "[heap]" (glibc's main arena), "anon" (its other arenas, large mmap'd blocks, thread
    stacks), each shared library by name ("libavcodec", "cv2.abi3"), and "files" for the
    rest. Native growth shows where it lives: a library's own pages, or malloc's."""
    out: Counter[str] = Counter()
    name = "anon"
    try:
        lines = Path("/proc/self/smaps").read_text().splitlines()
    except OSError:
        return {}
    for line in lines:
        head = line.split(None, 5)
        if len(head) >= 5 and "-" in head[0] and ":" in head[3]:  # a mapping's header
            path = head[5].strip() if len(head) > 5 else ""
            if not path:
                name = "anon"
            elif path.startswith("["):
                name = path
            elif ".so" in path:
                name = _SO_SUFFIX.sub("", Path(path).name.split(".so")[0])
            else:
                name = "files"
        elif line.startswith("Rss:"):
            out[name] += int(line.split()[1])
    return {f"{MAP_PREFIX}{k}": v for k, v in out.items() if v}


def heap_snapshot() -> tracemalloc.Snapshot:
    """What tracemalloc traces of the daemon's side. Left out: the soak's own log, and the
    log records pytest's capture keeps for the fixture's whole setup (thousands of fault
    warnings; a daemon's go to journald). Neither is the daemon's memory."""
    ours = [
        tracemalloc.Filter(False, __file__),
        tracemalloc.Filter(False, "*tracemalloc*"),
        tracemalloc.Filter(False, logging.__file__),
        tracemalloc.Filter(False, "*/_pytest/*"),
    ]
    return tracemalloc.take_snapshot().filter_traces(ours)


def resources(sample: bool = False) -> dict[str, int]:
    """This process's RSS (kB), open file descriptors and OS threads. With `sample`, also
    the live Python heap (kB traced by tracemalloc after a full collection, the soak's own
    log left out) and the RSS once glibc returned its free pages (malloc_trim).

    Decoded frames alive at that moment (the RTSP readers' pools of reused decode targets,
    6 MB each, and any frame decoded outside them) are counted apart, as `frames_held`, and
    left out of the heap and RSS figures: one frame more or less in flight moved a 10-cycle
    median of the heap by 19 % (a 300-cycle run "grew" 38 %). The count has its own bound,
    so a leak of frames still shows."""
    status = _status()
    out = {
        "rss_kb": int(status["VmRSS"].split()[0]),
        "fds": len(os.listdir("/proc/self/fd")),
        "threads": int(status["Threads"]),
    }
    if sample:
        gc.collect()  # garbage in reference cycles is not a leak (a frame pair may wait)
        frames_kb = 0
        if tracemalloc.is_tracing():
            traces = heap_snapshot()
            frames = [
                t
                for t in traces.traces
                if t.size >= FRAME_MIN_BYTES and t.traceback[-1].filename.endswith(READER_FILE)
            ]
            frames_kb = sum(t.size for t in frames) // 1024
            out["frames_held"] = len(frames)
            out["py_kb"] = sum(st.size for st in traces.statistics("filename")) // 1024 - frames_kb
        out["rss_kb"] -= frames_kb
        try:
            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except (OSError, AttributeError):  # not glibc: the raw figure stands
            pass
        out["rss_trim_kb"] = int(_status()["VmRSS"].split()[0]) - frames_kb
        out.update(resident_by_mapping())  # after the trim, frames in flight included
    return out


def fd_kinds() -> dict[str, int]:
    """This process's open file descriptors by what they point at."""
    kinds: Counter[str] = Counter()
    for name in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            continue  # the listing's own descriptor, closed meanwhile
        special = target.startswith(("socket:", "pipe:", "anon_inode:"))
        kinds[target.split(":", 1)[0] if special else Path(target).name] += 1
    return dict(sorted(kinds.items()))


@dataclass
class CycleLog:
    """What one cycle ran under and what the monitor said."""

    k: int
    fault: str | None
    window: int | None
    intrusion: int | None
    outcome: str  # the returned outcome, or "crashed"
    codes: tuple[str, ...] = ()  # device faults, "code:camera"
    fault_text: str | None = None  # the cycle row's fault text
    queued: bool = False
    snapshot: str | None = None
    alarms_returned: tuple[int, ...] = ()
    wall_s: float = 0.0
    spool_after: int = 0
    health_error: str | None = None
    error: str | None = None
    res: dict[str, int] = field(default_factory=dict)
    stages: dict[str, float] = field(default_factory=dict)  # the cycle's stage timings, s
    after_s: float = 0.0  # the health check and spool drain after it (the daemon's jobs)


@dataclass
class DbFacts:
    """The store after the soak."""

    rows: list[dict[str, Any]]  # the view's cycles in run order
    linked: dict[int, set[int]]  # cycle id -> alarm ids its measurements link to
    measurements: dict[int, int]  # cycle id -> measurement rows
    alarms: dict[int, dict[str, Any]]  # id -> kind, fingerprint, active, count, ...
    spool_left: int
    # cycle id -> (alarm id, x_gcs, y_gcs, sigma_x_m, sigma_y_m) of its measurements that
    # are an alarm's worst point
    points: dict[int, list[tuple[int, float, float, float, float]]] = field(default_factory=dict)


@dataclass
class SoakResult:
    """Plan, per-cycle log, store, figures."""

    plan: Plan
    logs: list[CycleLog]
    db: DbFacts
    seed: int
    runtime_s: float
    snapshot_refusals: int
    log_counts: dict[str, int]
    log_errors: list[str]
    fd_kinds: dict[str, dict[str, int]]  # "base", "end": open descriptors by target


def _monitor(
    rig: Rig, ends: dict[str, Any], data_dir: Path, session_factory: Any, params: CycleParams
) -> Monitor:
    """The daemon's monitor over the rig's adapters and readers, with a spool."""
    shim = SimpleNamespace(
        cameras={side: SimpleNamespace(endpoints=lambda s=side: ends[s]) for side in SIDES}
    )
    data = demo_config(rig.scene, shim, data_dir, api_port=1)  # type: ignore[arg-type]
    data["views"] = [
        {
            "name": VIEW,
            "left_preset_id": PRESET,
            "right_preset_id": PRESET,
            "corridor_near_m": rig.view.corridor_near_m,
            "corridor_far_m": rig.view.corridor_far_m,
        }
    ]
    config = config_from_dict(data, env={}, base_dir=data_dir)
    store = StoreAndForward(session_factory, Spool(data_dir / "spool"))
    return Monitor(
        config,
        session_factory,
        rig.cameras,
        rig.readers,
        detector_factories=(BaselineDetector,),
        params=params,
        grab_timeout_s=GRAB_TIMEOUT_S,
        store=store,
    )


def _short_busy_timeout(dbapi_connection: sqlite3.Connection, _record: Any) -> None:
    # After make_engine's own listener (5 s): a locked file costs the cycle 0.3 s per write.
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
    finally:
        cursor.close()


def run_soak(
    cycles: int,
    seed: int,
    work_dir: Path,
    progress: Callable[[str], None] | None = None,
    trace_memory: bool = True,
    params: CycleParams = PARAMS,
    p_fault: float = P_FAULT_START,
    after_cycle: Callable[[int], None] | None = None,
    gap_cycles: tuple[int, int] = GAP_CYCLES,
) -> SoakResult:
    """Run the plan of `cycles` cycles; the log and the store's facts afterwards.

    `trace_memory`: run tracemalloc for the Python-heap figure (it slows cycles down).
    `params`: the cycle's PTZ timing (the long form may settle faster than the CI soak).
    `p_fault`, `gap_cycles`: as make_plan's. `after_cycle(k)`: called once cycle k is logged
    (the long form's heap snapshots)."""
    plan = make_plan(cycles, seed, p_fault, gap_cycles)
    say = progress or (lambda _msg: None)
    tally = LogTally()
    ours = logging.getLogger("towerwatch")
    ours.addHandler(tally)
    # Not on to the root logger: pytest's capture would keep every record of the fixture's
    # setup, with the tracebacks of logged exceptions and the frames they reference (up to
    # 10 decoded frames held at a sample), which is the test's memory, not the daemon's.
    propagate, ours.propagate = ours.propagate, False
    sim = SimProcess()
    t_start = time.monotonic()
    try:
        data_dir = work_dir / "state"
        rig = build_rig(sim.ends, data_dir, load_scene("demo"))
        engine = make_engine(rig.database_url)
        event.listen(engine, "connect", _short_busy_timeout)
        try:
            say("calibrating ...")
            rig.calibrate(seed=seed)
            monitor = _monitor(rig, sim.ends, data_dir, make_session_factory(engine), params)
            lock = DatabaseLock(rig.database_url.removeprefix("sqlite:///"))
            fds: dict[str, dict[str, int]] = {}
            with DiskFull() as disk:
                logs = _drive(plan, sim, monitor, lock, disk, say, fds, trace_memory, after_cycle)
            db = _db_facts(monitor, data_dir)
        finally:
            engine.dispose()
            rig.stop()
    finally:
        ours.removeHandler(tally)
        ours.propagate = propagate
        sim.stop()
    return SoakResult(
        plan,
        logs,
        db,
        seed,
        time.monotonic() - t_start,
        disk.refused,
        dict(tally.counts),
        tally.errors,
        fds,
    )


def _switch(w: FaultWindow, on: bool, sim: SimProcess, lock: DatabaseLock, disk: DiskFull) -> None:
    if w.kind == "db_locked":
        lock.on() if on else lock.off()
    elif w.kind == "disk_full":
        disk.on = on
    else:
        assert w.side is not None
        sim.faults(w.side, w.on if on else w.off)


def _drive(
    plan: Plan,
    sim: SimProcess,
    monitor: Monitor,
    lock: DatabaseLock,
    disk: DiskFull,
    say: Callable[[str], None],
    fds: dict[str, dict[str, int]],
    trace_memory: bool,
    after_cycle: Callable[[int], None] | None = None,
) -> list[CycleLog]:
    logs: list[CycleLog] = []
    samples = resource_samples(plan)
    sampled = set(samples["base"]) | set(samples["end"]) | set(samples["curve"])
    tracing = trace_memory and not tracemalloc.is_tracing()
    if tracing:
        tracemalloc.start()
    try:
        _cycles(plan, sim, monitor, lock, disk, say, fds, logs, sampled, samples, after_cycle)
    finally:
        if tracing:
            tracemalloc.stop()
    last = plan.window_at(plan.cycles - 1)
    if last is not None:
        _switch(last, False, sim, lock, disk)
    return logs


def _cycles(
    plan: Plan,
    sim: SimProcess,
    monitor: Monitor,
    lock: DatabaseLock,
    disk: DiskFull,
    say: Callable[[str], None],
    fds: dict[str, dict[str, int]],
    logs: list[CycleLog],
    sampled: set[int],
    samples: dict[str, list[int]],
    after_cycle: Callable[[int], None] | None = None,
) -> None:
    for k in range(plan.cycles):
        w, intr = plan.window_at(k), plan.intrusion_at(k)
        # Scene and faults change between cycles, as a scheduler tick would find them.
        for i in plan.intrusions:
            if i.start == k:
                sim.crane(CRANE_PLACES[i.place])
            elif i.end == k - 1:
                sim.crane(CRANE_PARKED)
        prev = plan.window_at(k - 1)
        if prev is not None and prev is not w:
            _switch(prev, False, sim, lock, disk)
        if w is not None and w.start == k:
            _switch(w, True, sim, lock, disk)
        log = CycleLog(
            k,
            w.kind if w else None,
            w.index if w else None,
            intr.index if intr else None,
            "crashed",
        )
        t0 = time.perf_counter()
        try:
            out = monitor.run_view_cycle(VIEW)
        except Exception as exc:  # recorded: the scheduler would log it and tick again
            log.error = f"{type(exc).__name__}: {exc}"[:500]
            logger.exception("soak cycle %d failed", k)
        else:
            # Copies made here: the heap figure leaves this file's allocations out, and the
            # log must not count as the daemon's memory (a 550-cycle diff: ~0.13 KB a cycle).
            log.outcome = _here(out.outcome)
            log.codes = tuple(f"{f.code}:{f.camera}" for f in out.faults)
            log.fault_text = _here(out.fault[:300]) if out.fault else None
            log.queued = out.queued
            log.snapshot = _here(out.snapshot_path) if out.snapshot_path else None
            log.alarms_returned = tuple(int(str(a)) for a in out.alarms_raised)
            log.stages = {_here(k): round(v, 4) for k, v in out.stage_timings_s.items()}
        log.wall_s = time.perf_counter() - t0
        try:  # the daemon's health job
            monitor.health_check()
        except OperationalError as exc:
            log.health_error = str(exc).splitlines()[0][:200]
        monitor.drain_spool()  # the daemon's drain job
        log.after_s = time.perf_counter() - t0 - log.wall_s
        stats = monitor.store.stats() if monitor.store is not None else None
        log.spool_after = stats.records if stats is not None else 0
        log.res = resources(sample=k in sampled)
        if k in (samples["base"][0], samples["end"][-1]):
            fds["base" if k == samples["base"][0] else "end"] = fd_kinds()
        logs.append(log)
        if after_cycle is not None:
            after_cycle(k)
        if k % 25 == 0 or k == plan.cycles - 1:
            say(
                f"cycle {k}/{plan.cycles}: {log.outcome} ({log.fault or 'no fault'}, "
                f"{'intrusion' if intr else 'clear'}) {log.wall_s:.1f} s, {log.res}"
            )


def _here(text: str) -> str:
    """A copy of text allocated in this file (str slicing and join may hand back the same
    object)."""
    return text.encode().decode()


def _db_facts(monitor: Monitor, data_dir: Path) -> DbFacts:
    with monitor.session_factory() as s:
        cycles = s.scalars(
            select(Cycle).where(Cycle.view == VIEW).order_by(Cycle.started, Cycle.id)
        ).all()
        rows = [
            {
                "id": c.id,
                "state": c.state,
                "outcome": c.outcome,
                "snapshot_path": c.snapshot_path,
                "capture_left_at": c.capture_left_at,
            }
            for c in cycles
        ]
        linked: dict[int, set[int]] = {}
        points: dict[int, list[tuple[int, float, float, float, float]]] = {}
        counts: dict[int, int] = {}
        for m in s.scalars(select(Measurement)):
            counts[m.cycle_id] = counts.get(m.cycle_id, 0) + 1
            if m.alarm_id is not None:
                linked.setdefault(m.cycle_id, set()).add(m.alarm_id)
                points.setdefault(m.cycle_id, []).append(
                    (m.alarm_id, m.x_gcs, m.y_gcs, m.sigma_x_m or 0.0, m.sigma_y_m or 0.0)
                )
        alarms = {
            a.id: {
                "kind": a.kind,
                "fingerprint": a.fingerprint,
                "active": a.active,
                "count": a.count,
                "first_seen": a.first_seen,
                "snapshot_path": a.snapshot_path,
                "min_clearance_m": a.min_clearance_m,
                "xy_gcs": (a.x_gcs, a.y_gcs),
            }
            for a in s.scalars(select(Alarm).where(Alarm.view == VIEW))
        }
    spool = Spool(data_dir / "spool")
    return DbFacts(rows, linked, counts, alarms, len(spool), points)


# ---------------------------------------------------------------- checks


def _row_of(result: SoakResult, k: int) -> dict[str, Any]:
    return result.db.rows[k]


def raised_in(result: SoakResult, k: int) -> set[int]:
    """Clearance alarms cycle k opened or refreshed (the alarms its measurements link to:
    each upsert links the worst measurement of its fingerprint)."""
    ids = result.db.linked.get(_row_of(result, k)["id"], set())
    return {a for a in ids if result.db.alarms[a]["kind"] == "clearance"}


def opened_in(result: SoakResult) -> dict[int, int]:
    """Clearance alarm id -> the cycle that opened it (the first to link to it)."""
    first: dict[int, int] = {}
    for k in range(len(result.logs)):
        for a in sorted(raised_in(result, k)):
            first.setdefault(a, k)
    return first


def check_store(result: SoakResult) -> list[str]:
    """One finished row per cycle, with the returned outcome; nothing queued or open after."""
    problems = [f"cycle {g.k} raised {g.error}" for g in result.logs if g.error]
    if len(result.db.rows) != len(result.logs):
        problems.append(f"{len(result.db.rows)} cycle rows for {len(result.logs)} cycles")
        return problems
    for g, row in zip(result.logs, result.db.rows, strict=True):
        if row["state"] != "done" or row["outcome"] != g.outcome:
            problems.append(
                f"cycle {g.k}: row {row['id']} {row['state']}/{row['outcome']}, "
                f"the monitor returned {g.outcome}"
            )
    if result.db.spool_left:
        problems.append(f"{result.db.spool_left} reports still in the spool")
    opened = opened_in(result)
    for a, v in sorted(result.db.alarms.items()):
        if v["kind"] == "clearance" and a not in opened:
            problems.append(f"clearance alarm {a} linked to no measurement: {v}")
        if v["active"]:
            problems.append(f"alarm {a} still open after the fault-free tail: {v}")
    return problems


def check_intrusions(result: SoakResult) -> list[str]:
    """Every intrusion raised clearance alarms; none opened while no intrusion is present."""
    problems = []
    for i in result.plan.intrusions:
        ks = range(i.start, i.end + 1)
        if not set().union(*(raised_in(result, k) for k in ks)):
            outcomes = [(k, result.logs[k].fault, result.logs[k].outcome) for k in ks]
            problems.append(
                f"intrusion {i.index} ({i.place}, cycles {i.start}-{i.end}) raised no "
                f"clearance alarm: {outcomes}"
            )
    for a, k in sorted(opened_in(result).items()):
        if result.logs[k].intrusion is None:
            g = result.logs[k]
            problems.append(
                f"alarm {a} opened in cycle {k} with no intrusion present "
                f"(fault {g.fault}, {result.db.alarms[a]})"
            )
    return problems


def check_incidents(result: SoakResult) -> list[str]:
    """One intrusion, one incident: its alarms all open in its first alarming cycle (later
    cycles refresh them) and none is carried over from an earlier intrusion."""
    problems = []
    opened = opened_in(result)
    for i in result.plan.intrusions:
        ks = range(i.start, i.end + 1)
        raised = set().union(*(raised_in(result, k) for k in ks))
        if not raised:
            continue  # check_intrusions reports it
        what = f"intrusion {i.index} ({i.place}, cycles {i.start}-{i.end})"
        carried = {a for a in raised if not i.start <= opened[a] <= i.end}
        if carried:
            problems.append(f"{what} refreshed alarms {sorted(carried)} opened before it")
        first = min(k for k in ks if raised_in(result, k))
        late = {a: opened[a] for a in sorted(raised - carried) if opened[a] != first}
        if late:
            fps = {a: result.db.alarms[a]["fingerprint"] for a in raised}
            problems.append(
                f"{what}: first alarmed in cycle {first} ({sorted(raised_in(result, first))}), "
                f"opened more later (alarm: cycle) {late}; fingerprints {fps}"
            )
    return problems


def crane_members_xy(place: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The crane's members at `place` as ground-plane (x, y) segments, exactly as rendered."""
    crane = build_dataclass(Obstacle, {**CRANE_PLACES[place], "name": "crane"})
    spec = load_scene("demo").left
    rec = crane_geometry(crane, camera_at(spec, preset_position(spec)))
    return [(A[:2], B[:2]) for A, B, _ in rec.segments]


def _to_segment_m(p: np.ndarray, A: np.ndarray, B: np.ndarray) -> float:
    u = B - A
    s = 0.0 if float(u @ u) < 1e-12 else float(np.clip((p - A) @ u / (u @ u), 0.0, 1.0))
    return float(np.linalg.norm(p - (A + s * u)))


def check_alarm_points(result: SoakResult) -> list[str]:
    """Every alarm's worst point of an intrusion cycle lies on the crane (ground plane) within
    three of its own sigmas plus 1 m: the alarms are about the intrusion, where it is."""
    problems = []
    for i in result.plan.intrusions:
        members = crane_members_xy(i.place)
        for k in range(i.start, i.end + 1):
            for alarm, x, y, sx, sy in result.db.points.get(_row_of(result, k)["id"], []):
                p = np.array([x, y])
                miss_m = min(_to_segment_m(p, A, B) for A, B in members)
                if miss_m > 3.0 * max(sx, sy) + 1.0:
                    problems.append(
                        f"cycle {k} ({i.place}): alarm {alarm} point ({x:.1f}, {y:.1f}) is "
                        f"{miss_m:.1f} m off the crane (sigmas {sx:.2f}, {sy:.2f} m)"
                    )
    return problems


def check_device_faults(result: SoakResult) -> list[str]:
    """device_fault cycles wrote no measurement and no clearance alarm, only device alarms."""
    problems = []
    for g in result.logs:
        if g.outcome != "device_fault":
            continue
        row = _row_of(result, g.k)
        if result.db.measurements.get(row["id"]) or raised_in(result, g.k):
            problems.append(f"device_fault cycle {g.k} wrote measurements or clearance alarms")
        kinds = {result.db.alarms[a]["kind"] for a in g.alarms_returned}
        if kinds != {"device"}:
            problems.append(f"device_fault cycle {g.k} returned alarms of kinds {kinds}")
    return problems


def check_fault_detection(result: SoakResult) -> list[str]:
    """Camera faults make device faults with their code and device alarm; cycles under a
    degraded fault complete, their alarms reach the store (queued ones too)."""
    problems = []
    for g in result.logs:
        if g.fault is None:
            continue
        w = result.plan.windows[g.window]  # type: ignore[index]
        what = f"cycle {g.k} under {g.fault} ({w.side or 'store'})"
        if g.fault in CAMERA_FAULTS:
            code = CAMERA_FAULTS[g.fault]
            fingerprints = {result.db.alarms[a]["fingerprint"] for a in g.alarms_returned}
            if g.outcome != "device_fault" or f"{code}:{w.side}" not in g.codes:
                problems.append(f"{what}: {g.outcome} {g.codes}")
            elif f"{VIEW}:device:{code}" not in fingerprints:
                problems.append(f"{what}: no {code} device alarm among {sorted(fingerprints)}")
            continue
        if g.outcome in ("device_fault", "crashed"):
            problems.append(f"{what}: {g.outcome} {g.codes} {g.error or ''}")
        if g.outcome == "alarm" and not raised_in(result, g.k):
            problems.append(f"{what}: alarm cycle with no clearance alarm in the store")
        if g.fault == "db_locked" and not g.queued:
            problems.append(f"{what}: not queued")
        if g.fault != "db_locked" and g.queued:
            problems.append(f"{what}: queued")
        if g.fault == "disk_full" and (g.snapshot or _row_of(result, g.k)["snapshot_path"]):
            problems.append(f"{what}: snapshot {g.snapshot} written")
    return problems


def recoveries(result: SoakResult) -> dict[int, str]:
    """Fault window -> "first" or "second": the cycle after it that is back (not a device
    fault; for db_locked: the spool drained by that cycle's end), else "late"."""
    out: dict[int, str] = {}
    for w in result.plan.windows:
        after = result.logs[w.end + 1 : w.end + 3]
        if w.kind == "db_locked":
            ok = [g.spool_after == 0 and g.error is None for g in after]
        else:
            ok = [g.outcome not in ("device_fault", "crashed") for g in after]
        out[w.index] = "first" if ok[:1] == [True] else "second" if ok[1:2] == [True] else "late"
    return out


def check_recovery(result: SoakResult) -> list[str]:
    """Back by the second cycle after every fault window."""
    problems = []
    for index, when in recoveries(result).items():
        if when == "late":
            w = result.plan.windows[index]
            after = [(g.k, g.outcome, g.codes) for g in result.logs[w.end + 1 : w.end + 4]]
            problems.append(
                f"window {index} {w.kind} ({w.side}) cycles {w.start}-{w.end}: "
                f"not back by 2 cycles after: {after}"
            )
    return problems


def resource_samples(plan: Plan) -> dict[str, list[int]]:
    """The cycles compared: the first CYCLES_FLAT quiet cycles (no fault, no intrusion) from
    BASELINE_CYCLE on ("base") and the last CYCLES_FLAT ("end"). Like is compared with like:
    the raw RSS swings by 30-45 MB between cycles with and without the crane in view, as glibc
    keeps or returns the 6 MB frame buffers the detector's work freed."""
    start = min(BASELINE_CYCLE, plan.cycles // 3)
    ks = [
        k
        for k in range(start, plan.cycles)
        if plan.window_at(k) is None and plan.intrusion_at(k) is None
    ]
    # one more per block of HEAP_CURVE_EVERY cycles: the heap's course (a bounded cache
    # levels off, a leak keeps climbing)
    steps = range(0, ks[-1] + 1, HEAP_CURVE_EVERY) if ks else range(0)
    curve = sorted({ks[bisect.bisect_left(ks, b)] for b in steps})
    return {"base": ks[:CYCLES_FLAT], "end": ks[-CYCLES_FLAT:], "curve": curve}


RESOURCE_KEYS = ("py_kb", "rss_kb", "rss_trim_kb", "fds", "threads")


def resource_figures(result: SoakResult) -> dict[str, dict[str, float]]:
    """Medians over the `resource_samples` cycles ("base", "end"); the raw range from the
    base on. rss_trim_kb is the RSS after malloc_trim, sampled in those cycles only."""
    samples = resource_samples(result.plan)
    out: dict[str, dict[str, float]] = {}
    for name in ("base", "end"):
        ks = samples[name]
        logs = [result.logs[k] for k in ks]
        out[name] = {
            key: float(statistics.median(g.res.get(key, 0) for g in logs)) for key in RESOURCE_KEYS
        }
        out[name]["first_cycle"] = float(ks[0])
    later = result.logs[samples["base"][0] :]
    out["range"] = {
        f"{key}_{fn.__name__}": float(fn(g.res[key] for g in later))
        for key in ("rss_kb", "fds", "threads")
        for fn in (min, max)
    }
    return out


def check_resources(result: SoakResult) -> list[str]:
    """The Python heap within PY_HEAP_GROWTH_MAX, RSS after malloc_trim within
    RSS_TRIM_GROWTH_MAX, raw RSS within RSS_GROWTH_MAX, fds within FD_GROWTH_MAX, threads
    within 2."""
    f = resource_figures(result)
    problems = []
    limits = {
        "py_kb": PY_HEAP_GROWTH_MAX,
        "rss_trim_kb": RSS_TRIM_GROWTH_MAX,
        "rss_kb": RSS_GROWTH_MAX,
    }
    for key, limit in limits.items():
        if not f["base"][key]:
            problems.append(f"{key} not measured")
            continue
        growth = f["end"][key] / f["base"][key] - 1.0
        if growth > limit:
            problems.append(f"{key} grew {100 * growth:.1f} % (limit {100 * limit:.0f} %): {f}")
    if f["end"]["fds"] - f["base"]["fds"] > FD_GROWTH_MAX:
        problems.append(f"open fds grew: {f}; at the end {result.fd_kinds}")
    if f["end"]["threads"] - f["base"]["threads"] > 2:
        problems.append(f"threads grew: {f}")
    held = [g.res["frames_held"] for g in result.logs if "frames_held" in g.res]
    if held and max(held) > FRAMES_HELD_MAX:
        problems.append(f"decoded frames held: up to {max(held)} (limit {FRAMES_HELD_MAX})")
    return problems


def figures(result: SoakResult) -> dict[str, Any]:
    """The numbers a report quotes."""
    logs = result.logs
    fault_cycles = Counter(g.fault for g in logs if g.fault)
    windows = Counter(w.kind for w in result.plan.windows)
    opened = opened_in(result)
    per_intrusion = []
    for i in result.plan.intrusions:
        ks = range(i.start, i.end + 1)
        per_intrusion.append(
            {
                "cycles": len(ks),
                "alarm_cycles": sum(1 for k in ks if raised_in(result, k)),
                "alarms": len(set().union(*(raised_in(result, k) for k in ks))),
                "opened": sum(1 for k in opened.values() if i.start <= k <= i.end),
            }
        )
    clearance = {a: v for a, v in result.db.alarms.items() if v["kind"] == "clearance"}
    device = Counter(
        v["fingerprint"].rsplit(":", 1)[1]
        for v in result.db.alarms.values()
        if v["kind"] == "device"
    )
    walls = {
        "fault-free": [g.wall_s for g in logs if not g.fault],
        "fault-free, intrusion": [
            g.wall_s for g in logs if not g.fault and g.intrusion is not None
        ],
        "under a fault": [g.wall_s for g in logs if g.fault],
    }
    return {
        "cycles": len(logs),
        "seed": result.seed,
        "runtime_s": round(result.runtime_s, 1),
        "outcomes": dict(Counter(g.outcome for g in logs)),
        "fault_cycles": sum(fault_cycles.values()),
        "fault_cycles_by_kind": dict(sorted(fault_cycles.items())),
        "fault_windows_by_kind": dict(sorted(windows.items())),
        "intrusions": len(result.plan.intrusions),
        "intrusion_cycles": sum(1 for g in logs if g.intrusion is not None),
        "alarms_per_intrusion": dict(Counter(p["alarms"] for p in per_intrusion)),
        "intrusion_cycles_alarming": sum(p["alarm_cycles"] for p in per_intrusion),
        "clearance_alarms": len(clearance),
        "clearance_observations": sum(v["count"] for v in clearance.values()),
        "device_alarms_by_code": dict(device),
        "recoveries": dict(Counter(recoveries(result).values())),
        "queued_cycles": sum(1 for g in logs if g.queued),
        "alarm_cycles_queued": sum(1 for g in logs if g.queued and g.outcome == "alarm"),
        "alarm_cycles_disk_full": sum(
            1 for g in logs if g.fault == "disk_full" and g.outcome == "alarm"
        ),
        "snapshots_refused": result.snapshot_refusals,
        "health_checks_failed": sum(1 for g in logs if g.health_error),
        "resources": resource_figures(result),
        "start_resources": result.logs[0].res if logs else {},
        "fd_kinds": result.fd_kinds,
        "wall_s": {
            k: {"median": round(statistics.median(v), 2), "max": round(max(v), 2), "n": len(v)}
            for k, v in walls.items()
            if v
        },
        "log_warnings": result.log_counts,
    }


def write_log(result: SoakResult, path: Path) -> None:
    """The plan and per-cycle log as JSON (for a look at a failed soak)."""
    body = {
        "plan": dataclasses.asdict(result.plan),
        "logs": [dataclasses.asdict(g) for g in result.logs],
        "rows": result.db.rows,
        "linked": {str(k): sorted(v) for k, v in result.db.linked.items()},
        "alarms": result.db.alarms,
        "points": {str(k): v for k, v in result.db.points.items()},
        "errors": result.log_errors,
    }
    path.write_text(json.dumps(body, default=str, indent=1))


# ---------------------------------------------------------------- the tests


@pytest.fixture(scope="module")
def soak(tmp_path_factory: pytest.TempPathFactory) -> SoakResult:
    def say(msg: str) -> None:
        print(f"[soak] {msg}", file=sys.stderr, flush=True)

    result = run_soak(CYCLES, SEED, tmp_path_factory.mktemp("soak"), say)
    print(json.dumps(figures(result), default=str))  # the figures (pytest -s)
    dump = os.environ.get("TW_TEST_SOAK_DUMP")
    if dump:
        write_log(result, Path(dump))
    return result


@pytest.mark.slow
def test_every_cycle_is_stored_once_and_nothing_is_lost(soak: SoakResult) -> None:
    assert check_store(soak) == []


@pytest.mark.slow
def test_intrusions_alarm_and_nothing_else_does(soak: SoakResult) -> None:
    assert check_intrusions(soak) == []


@pytest.mark.slow
def test_one_intrusion_opens_its_alarms_once(soak: SoakResult) -> None:
    assert check_incidents(soak) == []


@pytest.mark.slow
def test_intrusion_alarms_are_about_the_crane_where_it_stands(soak: SoakResult) -> None:
    assert check_alarm_points(soak) == []


@pytest.mark.slow
def test_device_faults_write_no_clearance_alarm(soak: SoakResult) -> None:
    assert check_device_faults(soak) == []


@pytest.mark.slow
def test_camera_faults_are_device_faults_and_degraded_cycles_complete(soak: SoakResult) -> None:
    assert check_fault_detection(soak) == []


@pytest.mark.slow
def test_the_monitor_is_back_within_two_cycles_of_every_fault(soak: SoakResult) -> None:
    assert check_recovery(soak) == []


@pytest.mark.slow
def test_memory_and_descriptors_stay_flat(soak: SoakResult) -> None:
    assert check_resources(soak) == []


@pytest.mark.slow
def test_the_soak_covered_what_it_claims(soak: SoakResult) -> None:
    f = figures(soak)
    assert f["fault_cycles"] >= 0.05 * f["cycles"], f
    assert set(f["fault_windows_by_kind"]) == set(KINDS), f
    assert f["intrusions"] >= 3 and f["clearance_alarms"] >= 1, f


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--serve-sim":
        serve_sim(int(sys.argv[2]))
    else:
        sys.exit("usage: test_soak.py --serve-sim BASE_PORT (the soak's child process)")


def test_resident_memory_by_mapping_adds_up_and_sees_an_anonymous_block() -> None:
    """The classes sum to the process's RSS, and 64 MB of touched private anonymous pages
    (what malloc maps for a large block) show under "anon". The block is mapped here, not
    malloc'd: malloc may serve it from free pages its arena already holds resident, and then
    nothing grows (a run saw 49.8 of 64 MB)."""
    before = resident_by_mapping()
    rss_kb = int(_status()["VmRSS"].split()[0])
    assert abs(sum(before.values()) - rss_kb) < 0.05 * rss_kb, (sum(before.values()), rss_kb)
    size = 64 * 1024 * 1024
    region = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE)  # fresh pages, none resident yet
    block = np.frombuffer(region, dtype=np.uint8)
    block[:] = 1  # touched: resident
    after = resident_by_mapping()
    grown = {k: after.get(k, 0) - before.get(k, 0) for k in after.keys() | before.keys()}
    assert grown.get(f"{MAP_PREFIX}anon", 0) > 60 * 1024, grown
    malloc_classes = {f"{MAP_PREFIX}anon", f"{MAP_PREFIX}[heap]"}  # [heap]: smaps' own text
    libraries = {k: v for k, v in grown.items() if k not in malloc_classes}
    assert all(v < 4 * 1024 for v in libraries.values()), libraries
    del block
    region.close()
