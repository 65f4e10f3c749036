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

The simulated pair runs in a process of its own (`towerwatch demo --sim-process`), as the
domes are separate machines on a tower: in the daemon's process its rendering (two 1080p
streams at 10 fps) would hold the interpreter lock for about half of the process's time
and the benchmark would measure the simulator, not the product. `--sim-in-process` runs it
inside the demo's process, as the first measurements did.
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
from urllib.parse import urlsplit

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


def start_demo(
    workdir: Path, interval_s: float, sim_process: bool = True
) -> tuple[subprocess.Popen[str], dict[str, Any]]:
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
        *(["--sim-process"] if sim_process else []),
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


CONNECTIONS = 64
TIMEOUT_S = 30.0


class _Connection:
    """One keep-alive HTTP/1.1 connection of the load generator: a request line out, a status
    line, headers and a Content-Length (or chunked) body in. Far cheaper per request than a
    general client, and it shares the cores with the server it measures."""

    def __init__(self, host: str, port: int, auth: str) -> None:
        self.host, self.port = host, port
        self._head = f"Host: {host}:{port}\r\nAuthorization: {auth}\r\n\r\n".encode()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def get(self, path: str) -> int:
        """The status code of GET path (the body is read and dropped); OSError on failure."""
        if self._writer is None or self._writer.is_closing():
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        assert self._reader is not None and self._writer is not None
        try:
            self._writer.write(f"GET {path} HTTP/1.1\r\n".encode() + self._head)
            return await self._response(self._reader)
        except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
            self.close()
            raise OSError(f"GET {path}: {exc!r}") from exc

    async def _response(self, reader: asyncio.StreamReader) -> int:
        head = await reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        code = int(lines[0].split(" ", 2)[1])
        fields = {
            name.strip().lower(): value.strip()
            for name, _, value in (line.partition(":") for line in lines[1:] if line)
        }
        if "content-length" in fields:
            await reader.readexactly(int(fields["content-length"]))
        elif fields.get("transfer-encoding", "").lower() == "chunked":
            while True:
                size = int((await reader.readuntil(b"\r\n")).split(b";")[0], 16)
                await reader.readexactly(size + 2)
                if size == 0:
                    break
        else:
            raise ValueError("response without Content-Length or chunked body")
        if fields.get("connection", "").lower() == "close":
            self.close()
        return code

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None


async def load(
    api: str, key: str, alarm_ids: list[int], rate: float, duration_s: float, seed: int
) -> tuple[dict[str, list[float]], dict[int, int], int, float]:
    """Latencies (ms) per kind, status-code counts, requests that failed outright, and the
    seconds from the first request's scheduled time to the last answer.

    Open loop: a dispatcher queues request i at its scheduled time t0 + i / rate, whatever
    the server does; CONNECTIONS workers take requests from the queue, so a request waiting
    for a free connection counts its wait. (An httpx pool with thousands of requests queued
    spends quadratic time assigning them to connections: the client, not the server, would
    set the pace once the server fell behind.)
    """
    rng = np.random.default_rng(seed)
    kinds = [k for k, _ in MIX]
    weights = np.array([w for _, w in MIX])
    n = int(rate * duration_s)
    plan = rng.choice(len(kinds), size=n, p=weights / weights.sum())
    latencies: dict[str, list[float]] = {k: [] for k in kinds}
    codes: dict[int, int] = {}
    failures = 0
    address = urlsplit(api)
    assert address.hostname is not None and address.port is not None
    queue: asyncio.Queue[tuple[int, float] | None] = asyncio.Queue()
    t0 = time.perf_counter() + 0.1

    def path_of(i: int, kind: str) -> str:
        return {
            "alarms": "/api/v1/alarms?limit=50",
            "alarm": f"/api/v1/alarms/{alarm_ids[i % len(alarm_ids)]}",
            "status": "/api/v1/status",
            "cycles": "/api/v1/cycles?limit=20",
            "calibrations": "/api/v1/calibrations",
            "metrics": "/metrics",
        }[kind]

    async def dispatch() -> None:
        for i in range(n):
            due = t0 + i / rate
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            queue.put_nowait((i, due))
        for _ in range(CONNECTIONS):
            queue.put_nowait(None)

    async def work() -> None:
        nonlocal failures
        conn = _Connection(address.hostname or "", address.port or 0, f"Bearer {key}")
        while (item := await queue.get()) is not None:
            i, due = item
            kind = kinds[plan[i]]
            try:
                code = await asyncio.wait_for(conn.get(path_of(i, kind)), TIMEOUT_S)
            except (OSError, TimeoutError):
                conn.close()
                failures += 1
                continue
            codes[code] = codes.get(code, 0) + 1
            latencies[kind].append((time.perf_counter() - due) * 1000.0)
        conn.close()

    await asyncio.gather(dispatch(), *(work() for _ in range(CONNECTIONS)))
    return latencies, codes, failures, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rate", type=float, default=200.0, help="requests per second")
    ap.add_argument("--duration", type=float, default=300.0, help="seconds of load")
    ap.add_argument("--interval-s", type=float, default=10.0, help="demo cycle interval")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--sim-in-process",
        action="store_true",
        help="run the simulated pair inside the demo's process (default: a child of its own)",
    )
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="tw-mixed-") as tmp:
        proc, ready = start_demo(Path(tmp), args.interval_s, not args.sim_in_process)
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
            latencies, codes, failures, elapsed = asyncio.run(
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
        f"--duration {args.duration:g}{' --sim-in-process' if args.sim_in_process else ''}`: "
        f"`towerwatch demo` (SQLite, cycles every {args.interval_s:g} s, the crane alarm "
        "open) in a child process, the simulated pair "
        f"{'inside it' if args.sim_in_process else 'in a process of its own'}; an open-loop "
        f"client ({CONNECTIONS} keep-alive connections) in this one; latency from each "
        "request's scheduled time.\n"
    )
    print("| Target | Measured | Met |")
    print("|---|---|---|")
    ok = p99 <= 100.0 and not failures and set(codes) == {200}
    print(
        f"| {args.rate:g} req/s mixed reads for {args.duration:g} s, p99 ≤ 100 ms, while "
        f"cycles run | {len(every)} of {sent} answered ({len(every) / elapsed:.0f} req/s "
        f"served), p99 {p99:.1f} ms, "
        f"{cycles_run} cycles ran meanwhile | {'yes' if ok else 'no'} |\n"
    )
    print("| Request | share | n | p50 ms | p95 ms | p99 ms | max ms |")
    print("|---|---|---|---|---|---|---|")
    for kind, weight in MIX:
        vs = latencies[kind]
        print(
            f"| {kind} | {weight:.0%} | {len(vs)} | {percentile(vs, 50):.1f} | "
            f"{percentile(vs, 95):.1f} | {percentile(vs, 99):.1f} | "
            f"{max(vs) if vs else float('nan'):.1f} |"
        )
    print(
        f"| **all** | | {len(every)} | {statistics.median(every) if every else float('nan'):.1f}"
        f" | {percentile(every, 95):.1f} | {p99:.1f} | {max(every) if every else 0:.1f} |\n"
    )
    print(f"Status codes: {dict(sorted(codes.items()))}; transport failures: {failures}.")


if __name__ == "__main__":
    main()
