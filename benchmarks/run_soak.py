"""Fault-injection soak, long form; prints a Markdown section.

    .venv/bin/python benchmarks/run_soak.py [--cycles 1000] [--seed 2027] [--log soak.json]
        [--settle-s 0.3 --poll-s 0.1] [--p-fault 0.12] [--heap-diff 300,1400 --heap-frames 1]

The 10,000-cycle form: `MALLOC_ARENA_MAX=2` (as the systemd unit sets it), `--settle-s 0.1
--poll-s 0.05` (the simulated domes land exactly, so a shorter still-streak loses nothing)
and `--p-fault 0.06` (about 9 % of cycles faulted, over the 5 % the target asks) bring it
from about 3.8 h to about 2 h.

The code of tests/soak/test_soak.py, run for more cycles: the same plan generator, the same
daemon-side monitor (baseline detector, health check, store-and-forward) against the simulated
pair in a child process, the same checks and figures. Each check's verdict goes in the table;
the exit status is 1 when one fails. `--log` writes the plan and per-cycle log as JSON.
Progress on stderr.

`--heap-diff K1,K2` looks for what the Python heap keeps: tracemalloc (with `--heap-frames`
frames per allocation) snapshots the daemon's side after cycles K1 and K2, and the
allocation sites whose size changed most between them are printed on stderr (the decoded
frames in flight swing by 6 MB each way). One frame per site costs little; 12 made cycles
about ten times slower.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import statistics
import sys
import tempfile
import tracemalloc
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "soak"))
from machine import machine  # noqa: E402
from test_soak import (  # noqa: E402
    CAMERA_FAULTS,
    FD_GROWTH_MAX,
    GAP_CYCLES,
    GRAB_TIMEOUT_S,
    HEAP_CURVE_EVERY,
    KINDS,
    MAP_PREFIX,
    P_FAULT_START,
    PARAMS,
    PY_HEAP_GROWTH_MAX,
    RSS_GROWTH_MAX,
    RSS_TRIM_GROWTH_MAX,
    SoakResult,
    check_alarm_points,
    check_device_faults,
    check_fault_detection,
    check_incidents,
    check_intrusions,
    check_recovery,
    check_resources,
    check_store,
    figures,
    heap_snapshot,
    recoveries,
    resource_samples,
    run_soak,
    write_log,
)

CHECKS = (
    ("every cycle stored once, outcome as returned, spool empty, no alarm left open", check_store),
    ("every intrusion alarms; no alarm opened without an intrusion", check_intrusions),
    (
        "one intrusion, one incident: its alarms all open in its first alarming cycle, none "
        "carried over",
        check_incidents,
    ),
    ("alarm points lie on the crane within 3 sigma + 1 m", check_alarm_points),
    ("device_fault cycles write no measurement, no clearance alarm", check_device_faults),
    (
        "camera faults are device faults with their code and device alarm; slow answers, "
        "a locked database, a full disk do not stop a cycle or lose an alarm",
        check_fault_detection,
    ),
    ("back by the 2nd cycle after every fault window", check_recovery),
    (
        f"Python heap (tracemalloc) ≤ +{100 * PY_HEAP_GROWTH_MAX:.0f} %, RSS after malloc_trim "
        f"≤ +{100 * RSS_TRIM_GROWTH_MAX:.0f} %, raw RSS ≤ +{100 * RSS_GROWTH_MAX:.0f} %, "
        f"fds ≤ +{FD_GROWTH_MAX}, threads ≤ +2 "
        "(medians of 10 quiet cycles from cycle 50 against the last 10)",
        check_resources,
    ),
)


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def per_kind(result: SoakResult) -> list[str]:
    """Table rows: per fault kind, windows, cycles, outcomes under it, recoveries."""
    rec = recoveries(result)
    rows = []
    for kind in KINDS:
        windows = [w for w in result.plan.windows if w.kind == kind]
        cycles = [g for g in result.logs if g.fault == kind]
        outcomes = Counter(g.outcome for g in cycles)
        back = Counter(rec[w.index] for w in windows)
        expect = CAMERA_FAULTS.get(kind, "completes")
        rows.append(
            f"| {kind} | {expect} | {len(windows)} | {len(cycles)} | "
            + ", ".join(f"{n} {o}" for o, n in sorted(outcomes.items()))
            + f" | {back.get('first', 0)} / {back.get('second', 0)} / {back.get('late', 0)} |"
        )
    return rows


def raw_rss_blocks(result: SoakResult, block: int = 100) -> list[str]:
    """A paragraph: raw RSS (median of the quiet cycles) per block of cycles."""
    if len(result.logs) < 2 * block:
        return []
    meds = []
    for start in range(0, len(result.logs), block):
        quiet = [
            g.res["rss_kb"] / 1024
            for g in result.logs[start : start + block]
            if g.fault is None and g.intrusion is None
        ]
        if quiet:
            meds.append(f"{start}: {statistics.median(quiet):.0f}")
    return [
        f"Raw RSS, MB, median of the quiet cycles per {block} cycles (from cycle): "
        + ", ".join(meds)
        + ".",
        "",
    ]


def heap_course(result: SoakResult) -> list[str]:
    """A paragraph: the Python heap at one quiet cycle per HEAP_CURVE_EVERY."""
    points = [
        f"{k}: {result.logs[k].res['py_kb'] / 1024:.2f}"
        for k in resource_samples(result.plan)["curve"]
        if "py_kb" in result.logs[k].res
    ]
    if len(points) < 3:
        return []
    return [
        f"Python heap (tracemalloc, frames in flight left out), MB, at the first quiet cycle "
        f"of every {HEAP_CURVE_EVERY} (cycle: MB): " + ", ".join(points) + ".",
        "",
    ]


def mapping_growth(result: SoakResult, top: int = 6) -> list[str]:
    """A paragraph: resident memory by mapping class (after malloc_trim), base and end
    medians, the classes that changed most."""
    samples = resource_samples(result.plan)
    meds = {}
    for name in ("base", "end"):
        logs = [result.logs[k] for k in samples[name]]
        keys = {key for g in logs for key in g.res if key.startswith(MAP_PREFIX)}
        meds[name] = {key: statistics.median(g.res.get(key, 0) for g in logs) for key in keys}
    keys = set(meds["base"]) | set(meds["end"])
    if not keys:
        return []
    change = {key: meds["end"].get(key, 0) - meds["base"].get(key, 0) for key in keys}
    worst = sorted(keys, key=lambda key: -abs(change[key]))[:top]
    total = sum(change.values())
    return [
        "Resident memory by mapping (/proc/self/smaps after malloc_trim, median of the base "
        f"and end cycles; all mappings {total / 1024:+.1f} MB), changed most: "
        + ", ".join(
            f"{key.removeprefix(MAP_PREFIX)} {meds['base'].get(key, 0) / 1024:.1f} → "
            f"{meds['end'].get(key, 0) / 1024:.1f} MB"
            for key in worst
        )
        + ".",
        "",
    ]


def markdown(result: SoakResult, args: argparse.Namespace, loads: tuple[float, float]) -> str:
    """The section."""
    f = figures(result)
    res = f["resources"]
    verdicts = [(name, check(result)) for name, check in CHECKS]
    intr = f["alarms_per_intrusion"]
    out = [
        "## Fault-injection soak (issue 6)",
        "",
        f"Machine: {machine()}; 1-minute load average {loads[0]:.1f} before the run and "
        f"{loads[1]:.1f} after (other jobs shared the cores). `benchmarks/run_soak.py --cycles "
        f"{args.cycles} --seed {args.seed} --settle-s {args.settle_s:g} --poll-s {args.poll_s:g} "
        f"--p-fault {args.p_fault:g} --gap-cycles {args.gap_cycles[0]},{args.gap_cycles[1]}`, "
        "MALLOC_ARENA_MAX "
        f"{os.environ.get('MALLOC_ARENA_MAX', 'unset')}, MALLOC_MMAP_THRESHOLD_ "
        f"{os.environ.get('MALLOC_MMAP_THRESHOLD_', 'unset')}: {f['cycles']} cycles in "
        f"{f['runtime_s'] / 60:.1f} min. The daemon's `Monitor` (baseline detector, camera health check after every",
        "cycle, store-and-forward with a spool, drained after every cycle as the drain job",
        "would) on the production adapters (ONVIF left, ISAPI right), RTSP readers and SQLite",
        "(WAL), against the simulated demo pair in a child process (exact preset landings,",
        "10 fps 1920×1080 MJPEG); the code of `tests/soak/test_soak.py`. Faults come from a",
        "seeded plan, one window at a time, 1-3 cycles each, two fault-free cycles after each;",
        "intrusions drive the crane in (jib within the warning distance of phase A) for 4-8",
        f"cycles. Grab timeout {GRAB_TIMEOUT_S:g} s and SQLite busy timeout 0.3 s (the daemon:",
        "20 s, 5 s) keep a fault cycle to seconds.",
        "",
        "| Check | Result |",
        "|---|---|",
    ]
    for name, problems in verdicts:
        verdict = "pass" if not problems else f"**fail** ({len(problems)}): {problems[0][:300]}"
        out.append(f"| {name} | {verdict} |")
    out += [
        "",
        f"Faults: {f['fault_cycles']} of {f['cycles']} cycles "
        f"({100 * f['fault_cycles'] / f['cycles']:.0f} %) in {len(result.plan.windows)} windows.",
        "",
        "| Fault | Expected | Windows | Cycles | Outcomes under it | Back at 1st / 2nd / later |",
        "|---|---|---|---|---|---|",
        *per_kind(result),
        "",
        f"Intrusions: {f['intrusions']} ({f['intrusion_cycles']} cycles, "
        f"{f['intrusion_cycles_alarming']} of them alarming); clearance alarms per intrusion: "
        + ", ".join(f"{n} intrusions with {a}" for a, n in sorted(intr.items()))
        + ". "
        f"{f['clearance_alarms']} clearance alarms, refreshed to {f['clearance_observations']} "
        f"observations; device alarms by code {f['device_alarms_by_code']}. "
        f"{f['queued_cycles']} cycles queued on disk while the database was locked "
        f"({f['alarm_cycles_queued']} of them alarming; all applied when the lock went); "
        f"{f['alarm_cycles_disk_full']} alarm cycles with the disk full ({f['snapshots_refused']} "
        "snapshot writes refused, every alarm kept). Health checks that failed on the locked "
        f"database: {f['health_checks_failed']}.",
        "",
        f"| Resource (median of 10 quiet cycles) | from cycle {res['base']['first_cycle']:.0f} | "
        f"from cycle {res['end']['first_cycle']:.0f} | raw range after |",
        "|---|---|---|---|",
        f"| RSS, MB | {res['base']['rss_kb'] / 1024:.0f} | {res['end']['rss_kb'] / 1024:.0f} | "
        f"{res['range']['rss_kb_min'] / 1024:.0f}-{res['range']['rss_kb_max'] / 1024:.0f} |",
        f"| Python heap (tracemalloc), MB | {res['base']['py_kb'] / 1024:.1f} | "
        f"{res['end']['py_kb'] / 1024:.1f} | – |",
        f"| RSS after malloc_trim, MB | {res['base']['rss_trim_kb'] / 1024:.0f} | "
        f"{res['end']['rss_trim_kb'] / 1024:.0f} | – |",
        f"| open fds | {res['base']['fds']:.0f} | {res['end']['fds']:.0f} | "
        f"{res['range']['fds_min']:.0f}-{res['range']['fds_max']:.0f} |",
        f"| OS threads | {res['base']['threads']:.0f} | {res['end']['threads']:.0f} | "
        f"{res['range']['threads_min']:.0f}-{res['range']['threads_max']:.0f} |",
        "",
        *raw_rss_blocks(result),
        *heap_course(result),
        *mapping_growth(result),
        "Cycle wall time (`run_view_cycle`), median / max: "
        + "; ".join(
            f"{k} {v['median']:.2f} / {v['max']:.2f} s ({v['n']})" for k, v in f["wall_s"].items()
        )
        + ". Outcomes: "
        + ", ".join(f"{n} {o}" for o, n in sorted(f["outcomes"].items()))
        + ".",
        "",
        *stage_table(result),
    ]
    return "\n".join(out)


def stage_table(result: SoakResult) -> list[str]:
    """Median seconds per cycle stage, for fault-free quiet and intrusion cycles, and the
    health check plus spool drain the daemon runs after each cycle: where a cycle's time goes."""
    groups = {
        "quiet": [g for g in result.logs if not g.fault and g.intrusion is None and g.stages],
        "intrusion": [
            g for g in result.logs if not g.fault and g.intrusion is not None and g.stages
        ],
    }
    names = list(dict.fromkeys(k for logs in groups.values() for g in logs for k in g.stages))
    if not names:
        return []
    out = [
        "Median seconds per stage (fault-free cycles):",
        "",
        "| cycles | n | " + " | ".join(names) + " | cycle | health + drain |",
        "|---|---|" + "---|" * (len(names) + 2),
    ]
    for label, logs in groups.items():
        if not logs:
            continue
        cells = [
            f"{statistics.median(g.stages[k] for g in logs if k in g.stages):.3f}"
            if any(k in g.stages for g in logs)
            else "-"
            for k in names
        ]
        cells.append(f"{statistics.median(g.wall_s for g in logs):.3f}")
        cells.append(f"{statistics.median(g.after_s for g in logs):.3f}")
        out.append(f"| {label} | {len(logs)} | " + " | ".join(cells) + " |")
    return [*out, ""]


class HeapDiff:
    """Snapshots of the daemon's heap after two cycles; the sites that grew between them."""

    def __init__(self, at: tuple[int, int]) -> None:
        self.at = at
        self.snapshots: dict[int, tracemalloc.Snapshot] = {}

    def __call__(self, k: int) -> None:
        if k in self.at:
            gc.collect()
            self.snapshots[k] = heap_snapshot()
            log(f"heap snapshot after cycle {k}")

    def report(self, top: int = 25) -> list[str]:
        """The `top` sites (full tracebacks) by size change, as text."""
        first, last = (self.snapshots.get(k) for k in self.at)
        if first is None or last is None:
            return [f"heap diff: no snapshot at {self.at} (the run has fewer cycles)"]
        n = self.at[1] - self.at[0]
        diffs = last.compare_to(first, "traceback")
        grew = sum(d.size_diff for d in diffs)
        out = [
            f"heap: {grew / 1024:+.1f} KiB over cycles {self.at[0]}-{self.at[1]} "
            f"({grew / n:+.0f} B per cycle); the sites that changed most:"
        ]
        for d in diffs[:top]:
            out.append(
                f"{d.size_diff / 1024:+9.1f} KiB {d.count_diff:+7d} blocks "
                f"({d.size / 1024:.1f} KiB in {d.count} now)"
            )
            out.extend(f"      {line}" for line in d.traceback.format(most_recent_first=True))
        return out


def _pair(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN,MAX (two integers), got {text!r}") from None
    return a, b


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=2027)
    ap.add_argument("--log", type=Path, default=None, help="write the per-cycle log as JSON")
    ap.add_argument("--settle-s", type=float, default=PARAMS.settle_s)
    ap.add_argument("--poll-s", type=float, default=PARAMS.poll_s)
    ap.add_argument("--p-fault", type=float, default=P_FAULT_START)
    ap.add_argument(
        "--heap-diff",
        default=None,
        metavar="K1,K2",
        help="print what the heap grew by between cycles K1 and K2, by site",
    )
    ap.add_argument("--heap-frames", type=int, default=1)
    ap.add_argument(
        "--gap-cycles",
        type=_pair,
        default=GAP_CYCLES,
        metavar="MIN,MAX",
        help=f"clear cycles between intrusions (default {GAP_CYCLES[0]},{GAP_CYCLES[1]}: "
        "about 42 %% of cycles under an intrusion, which take 2.5x a quiet cycle)",
    )
    args = ap.parse_args()
    heap = None
    if args.heap_diff is not None:
        try:
            k1, k2 = (int(x) for x in args.heap_diff.split(","))
        except ValueError:
            ap.error(f"--heap-diff needs two cycle numbers K1,K2, got {args.heap_diff!r}")
        if not 0 <= k1 < k2 < args.cycles:
            ap.error(f"--heap-diff needs 0 <= K1 < K2 < {args.cycles}")
        heap = HeapDiff((k1, k2))
        tracemalloc.start(args.heap_frames)  # before the soak's own start, which defers to it
    params = dataclasses.replace(PARAMS, settle_s=args.settle_s, poll_s=args.poll_s)
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="towerwatch-soak-") as tmp:
        result = run_soak(
            args.cycles,
            args.seed,
            Path(tmp),
            log,
            params=params,
            p_fault=args.p_fault,
            after_cycle=heap,
            gap_cycles=args.gap_cycles,
        )
    load_after = os.getloadavg()[0]
    if args.log is not None:
        write_log(result, args.log)
    print(markdown(result, args, (load_before, load_after)))
    if heap is not None:
        for line in heap.report():
            log(line)
    failed = [name for name, check in CHECKS if check(result)]
    for name in failed:
        log(f"FAILED: {name}")
    log(f"cycle wall median {statistics.median(g.wall_s for g in result.logs):.2f} s")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
