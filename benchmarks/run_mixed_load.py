"""Mixed API reads at a fixed rate while surveillance cycles run; prints a Markdown section.

    .venv/bin/python benchmarks/run_mixed_load.py [--rate 200] [--duration 300]

Runs `towerwatch demo` (the simulated pair, the daemon with SQLite and its API; cycles every
--interval-s while the crane drives in) in a child process, waits for its first clearance
alarm, then sends an open-loop stream of GET requests at --rate per second for --duration
seconds from this process: alarm list pages (40 %), alarm details (20 %), /status (15 %),
cycle history (15 %), calibrations (5 %), /metrics (5 %), each with a viewer key. Latency is
taken from each request's scheduled time, so queueing behind a slow answer counts
(no coordinated omission). Everything shares the machine's cores: the simulator's rendering,
the daemon's cycles, its API and this load generator.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from machine import machine  # noqa: E402

from net_support import SIM_OFFSETS, free_base_port  # noqa: E402

MIX = (
    ("alarms", 0.40),
    ("alarm", 0.20),
    ("status", 0.15),
    ("cycles", 0.15),
    ("calibrations", 0.05),
    ("metrics", 0.05),
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def start_demo(workdir: Path, interval_s: float) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    base = free_base_port((*SIM_OFFSETS, 40))
    argv = [
        sys.executable,
        "-m",
        "towerwatch.cli",
        "demo",
        "--workdir",
        str(workdir),
        "--port",
        str(base + 40),
        "--sim-base-port",
        str(base),
        "--interval-s",
        str(interval_s),
        "--crane-delay-s",
        "5",
    ]
    err = (workdir / "demo.log").open("w")
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, text=True)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"demo did not start: {(workdir / 'demo.log').read_text()[-2000:]}")
    return proc, json.loads(line)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


async def load(
    api: str, key: str, alarm_ids: list[int], rate: float, duration_s: float, seed: int
) -> tuple[dict[str, list[float]], dict[int, int], int]:
    """Latencies (ms) per kind, status-code counts, requests that failed outright."""
    rng = np.random.default_rng(seed)
    kinds = [k for k, _ in MIX]
    weights = np.array([w for _, w in MIX])
    n = int(rate * duration_s)
    plan = rng.choice(len(kinds), size=n, p=weights / weights.sum())
    latencies: dict[str, list[float]] = {k: [] for k in kinds}
    codes: dict[int, int] = {}
    failures = 0
    headers = {"Authorization": f"Bearer {key}"}
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=api, headers=headers, limits=limits, timeout=30) as c:
        t0 = time.perf_counter()

        async def one(i: int) -> None:
            nonlocal failures
            kind = kinds[plan[i]]
            path = {
                "alarms": "/api/v1/alarms?limit=50",
                "alarm": f"/api/v1/alarms/{alarm_ids[i % len(alarm_ids)]}",
                "status": "/api/v1/status",
                "cycles": "/api/v1/cycles?limit=20",
                "calibrations": "/api/v1/calibrations",
                "metrics": "/metrics",
            }[kind]
            due = t0 + i / rate
            await asyncio.sleep(max(0.0, due - time.perf_counter()))
            try:
                r = await c.get(path)
                codes[r.status_code] = codes.get(r.status_code, 0) + 1
            except httpx.HTTPError:
                failures += 1
                return
            latencies[kind].append((time.perf_counter() - due) * 1000.0)

        tasks = [asyncio.create_task(one(i)) for i in range(n)]
        await asyncio.gather(*tasks)
    return latencies, codes, failures


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rate", type=float, default=200.0, help="requests per second")
    ap.add_argument("--duration", type=float, default=300.0, help="seconds of load")
    ap.add_argument("--interval-s", type=float, default=10.0, help="demo cycle interval")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="tw-mixed-") as tmp:
        proc, ready = start_demo(Path(tmp), args.interval_s)
        api, key = ready["api"], ready["keys"]["viewer"]
        headers = {"Authorization": f"Bearer {key}"}
        try:
            log("waiting for the crane alarm ...")
            deadline = time.monotonic() + 180
            alarm_ids: list[int] = []
            while time.monotonic() < deadline and not alarm_ids:
                items = httpx.get(f"{api}/api/v1/alarms", headers=headers).json()["items"]
                alarm_ids = [a["id"] for a in items]
                time.sleep(1.0)
            if not alarm_ids:
                raise SystemExit("no alarm within 180 s")
            before = httpx.get(f"{api}/api/v1/cycles?limit=1", headers=headers).json()
            first_id = before["items"][0]["id"] if before["items"] else 0
            log(f"load: {args.rate:g} req/s for {args.duration:g} s ...")
            latencies, codes, failures = asyncio.run(
                load(api, key, alarm_ids, args.rate, args.duration, args.seed)
            )
            after = httpx.get(f"{api}/api/v1/cycles?limit=1", headers=headers).json()
            cycles_run = after["items"][0]["id"] - first_id if after["items"] else 0
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
    load_after = os.getloadavg()[0]
    every = [v for vs in latencies.values() for v in vs]
    sent = int(args.rate * args.duration)
    p99 = percentile(every, 99)
    print("## API under mixed reads while cycles run (issue 6)\n")
    print(
        f"Machine: {machine()}; 1-minute load average {load_before:.1f} before and "
        f"{load_after:.1f} after. `benchmarks/run_mixed_load.py --rate {args.rate:g} "
        f"--duration {args.duration:g}`: `towerwatch demo` (simulated pair, SQLite, cycles "
        f"every {args.interval_s:g} s, the crane alarm open) in a child process; an open-loop "
        "httpx client in this one; latency from each request's scheduled time.\n"
    )
    print("| Target | Measured | Met |")
    print("|---|---|---|")
    ok = p99 <= 100.0 and not failures and set(codes) == {200}
    print(
        f"| {args.rate:g} req/s mixed reads for {args.duration:g} s, p99 ≤ 100 ms, while "
        f"cycles run | {len(every)} of {sent} answered, p99 {p99:.1f} ms, "
        f"{cycles_run} cycles ran meanwhile | {'yes' if ok else 'no'} |\n"
    )
    print("| Request | share | n | p50 ms | p90 ms | p99 ms | max ms |")
    print("|---|---|---|---|---|---|---|")
    for kind, weight in MIX:
        vs = latencies[kind]
        print(
            f"| {kind} | {weight:.0%} | {len(vs)} | {percentile(vs, 50):.1f} | "
            f"{percentile(vs, 90):.1f} | {percentile(vs, 99):.1f} | "
            f"{max(vs) if vs else float('nan'):.1f} |"
        )
    print(
        f"| **all** | | {len(every)} | {statistics.median(every) if every else float('nan'):.1f}"
        f" | {percentile(every, 90):.1f} | {p99:.1f} | {max(every) if every else 0:.1f} |\n"
    )
    print(f"Status codes: {dict(sorted(codes.items()))}; transport failures: {failures}.")


if __name__ == "__main__":
    main()
