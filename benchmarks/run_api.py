"""API throughput: `GET /api/v1/alarms?limit=50` over 100,000 alarms, wrk against uvicorn.

    .venv/bin/python benchmarks/run_api.py [--alarms 100000] [--duration 15] [--no-postgres]

For SQLite (a file in a temporary directory) and PostgreSQL (a fresh database created on the
server given by --postgres-url and dropped afterwards) this migrates an empty database with
`storage.migrate.upgrade`, bulk-inserts the alarms (SQLAlchemy core, a mix of kinds,
severities, views, active/resolved and acknowledged), creates a viewer key with
`storage.apikeys.create_api_key`, and serves `towerwatch.api.app.create_app` with uvicorn in a
subprocess. wrk (`-t2 -c50`, a warm-up, then --duration seconds with `--latency`) drives it
through a Lua script that sends the key and reports p50/p90/p99. In the same run and on the
same data it serves the plain baselines of `api_baseline_app.py` (bare driver + FastAPI's
default `jsonable_encoder` path; a constant), so the ratios hold across machines.

Needs wrk (Debian: `sudo apt-get install wrk`). Prints a Markdown section on stdout; progress
on stderr. The servers inherit the environment, so `PYTHONPATH=/path/to/other/src` measures a
modified copy of the package.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import re
import resource
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from sqlalchemy import insert
from sqlalchemy.engine import make_url

from towerwatch.storage.engine import make_engine, make_session_factory

HERE = Path(__file__).resolve().parent
URL_ENV = "TW_BENCH_URL"
CURSOR_KEY_ENV = "TW_BENCH_CURSOR_KEY"
POOL_SIZE_ENV = "TW_BENCH_POOL_SIZE"  # a bench-only engine option, to see past pool starvation
BIG_POOL = 90  # more connections than requests in flight (50 + those left by the warm-up)
ALARMS_PATH = "/api/v1/alarms?limit=50"
ACTIVE_PATH = "/api/v1/alarms?state=active&limit=50"
VIEWS = tuple(f"span{k:02d}" for k in range(1, 7))
DEVICE_CODES = (
    "camera_offline",
    "ptz_preset_fault",
    "registration_failed",
    "stream_stalled",
    "clock_skew",
)
CONDUCTORS = ("phase_a", "phase_b", "phase_c", "earth")
PLAIN_CASE = "plain: bare driver + `jsonable_encoder`, no auth"
TARGET_RPS = 1000.0
TARGET_P99_MS = 100.0


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def towerwatch_app() -> FastAPI:
    """uvicorn factory: the production app over the database named by TW_BENCH_URL."""
    from towerwatch.api.app import create_app

    pool_size = os.environ.get(POOL_SIZE_ENV)
    options = {} if not pool_size else {"pool_size": int(pool_size), "max_overflow": 0}
    engine = make_engine(os.environ[URL_ENV], **options)
    app: FastAPI = create_app(
        make_session_factory(engine), cursor_key=bytes.fromhex(os.environ[CURSOR_KEY_ENV])
    )
    return app


# --- data -------------------------------------------------------------------------------------


def alarm_rows(n: int, seed: int, now: datetime) -> list[dict[str, Any]]:
    """n alarm rows over two years, ids in first-seen order; ~2 % still active (seen today)."""
    rng = random.Random(seed)
    start = now - timedelta(days=730)
    span_s = (now - start).total_seconds()
    stamps = sorted(start + timedelta(seconds=rng.uniform(0, span_s)) for _ in range(n))
    open_fingerprints: set[str] = set()
    rows: list[dict[str, Any]] = []
    for first_seen in stamps:
        view = rng.choice(VIEWS)
        clearance = rng.random() < 0.8
        if clearance:
            cx, cy = rng.randrange(-60, 60), rng.randrange(-10, 10)
            fingerprint = f"{view}:clearance:{cx}:{cy}"
            severity = rng.choices(("notice", "warning", "critical"), (55, 35, 10))[0]
        else:
            fingerprint = f"{view}:device:{rng.choice(DEVICE_CODES)}"
            severity = rng.choices(("warning", "critical"), (70, 30))[0]
        active = rng.random() < 0.02 and fingerprint not in open_fingerprints
        if active:
            open_fingerprints.add(fingerprint)
            last_seen = now - timedelta(seconds=rng.uniform(0, 86400))
            first_seen = min(first_seen, last_seen)
            resolved_at = None
        else:
            last_seen = min(now, first_seen + timedelta(seconds=rng.expovariate(1 / 7200)))
            resolved_at = last_seen + timedelta(minutes=rng.uniform(5, 30))
        acknowledged = rng.random() < (0.3 if active else 0.6)
        acked_at = last_seen + timedelta(minutes=rng.uniform(1, 60)) if acknowledged else None
        row: dict[str, Any] = {
            "fingerprint": fingerprint,
            "kind": "clearance" if clearance else "device",
            "view": view,
            "severity": severity,
            "message": None if clearance else f"{fingerprint.rsplit(':', 1)[1]}: no answer",
            "active": active,
            "acknowledged": acknowledged,
            "acked_by": f"operator-{rng.randrange(1, 6)}" if acknowledged else None,
            "acked_at": acked_at,
            "ack_comment": "crew informed, vehicle moved on" if acknowledged else None,
            "first_seen": first_seen,
            "last_seen": last_seen,
            "resolved_at": resolved_at,
            "count": 1 + int(rng.expovariate(1 / 6)),
            "clear_cycles": 0,
            "min_clearance_m": rng.uniform(1.5, 9.0) if clearance else None,
            "x_gcs": rng.uniform(-120, 120) if clearance else None,
            "y_gcs": rng.uniform(-20, 20) if clearance else None,
            "z_gcs": rng.uniform(2.0, 12.0) if clearance else None,
            "conductor": rng.choice(CONDUCTORS) if clearance else None,
            "height_m": rng.uniform(2.0, 12.0) if clearance else None,
            "snapshot_path": f"snapshots/{view}/{first_seen:%Y%m%d%H%M%S}.jpg"
            if clearance
            else None,
        }
        rows.append(row)
    return rows


def seed_database(url: str, n: int, seed: int) -> tuple[str, float]:
    """Migrate url to head, insert n alarms and a viewer key; the token and seconds taken."""
    from towerwatch.storage.apikeys import create_api_key
    from towerwatch.storage.migrate import upgrade
    from towerwatch.storage.models import Alarm

    t0 = time.perf_counter()
    upgrade(url)
    rows = alarm_rows(n, seed, datetime.now(UTC))
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            for k in range(0, len(rows), 5000):
                conn.execute(insert(Alarm.__table__), rows[k : k + 5000])
        with make_session_factory(engine)() as session:
            token, _key = create_api_key(session, "bench-viewer", "viewer")
            session.commit()
        if engine.dialect.name == "postgresql":
            # VACUUM cannot run in a transaction: fresh visibility map and statistics.
            with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
                conn.exec_driver_sql("VACUUM ANALYZE alarms")
        else:
            with engine.begin() as conn:
                conn.exec_driver_sql("ANALYZE")
    finally:
        engine.dispose()
    return token, time.perf_counter() - t0


def cursor_paths(url: str, cursor_key: bytes, pages: int) -> list[str]:
    """Paths of the first `pages` pages after page one, walking next_cursor in-process."""
    from urllib.parse import quote

    from towerwatch.storage.alarms import AlarmFilters, list_alarms

    engine = make_engine(url)
    paths: list[str] = []
    try:
        with make_session_factory(engine)() as session:
            cursor = list_alarms(session, AlarmFilters(), 50, None, cursor_key).next_cursor
            while cursor is not None and len(paths) < pages:
                paths.append(f"{ALARMS_PATH}&cursor={quote(cursor)}")
                cursor = list_alarms(session, AlarmFilters(), 50, cursor, cursor_key).next_cursor
    finally:
        engine.dispose()
    return paths


@contextlib.contextmanager
def postgres_database(base_url: str) -> Iterator[str]:
    """A fresh database on base_url's server, dropped on exit; yields its SQLAlchemy URL."""
    import psycopg

    base = make_url(base_url)
    name = f"towerwatch_bench_{os.getpid()}"
    admin = base.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield base.set(drivername="postgresql+psycopg", database=name).render_as_string(
            hide_password=False
        )
    finally:
        with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def postgres_problem(base_url: str) -> str | None:
    """Why the PostgreSQL server at base_url cannot be used, or None if it can."""
    import psycopg

    admin = make_url(base_url).set(drivername="postgresql").render_as_string(hide_password=False)
    try:
        with psycopg.connect(admin, connect_timeout=5):
            return None
    except psycopg.OperationalError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return f"no server at {make_url(base_url).render_as_string()}: {first}"


def postgres_version(url: str) -> str:
    """'PostgreSQL 15.x' of the server behind url."""
    import psycopg

    with psycopg.connect(libpq_dsn(url)) as conn:
        row = conn.execute("SHOW server_version").fetchone()
    return f"PostgreSQL {row[0].split()[0] if row else '?'}"


def libpq_dsn(url: str) -> str:
    """The libpq conninfo URL of a SQLAlchemy PostgreSQL URL (for the psycopg baseline)."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


# --- server and load --------------------------------------------------------------------------


def free_port() -> int:
    """An unused TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class Server:
    """A running uvicorn: its base URL and process group (the supervisor's pid)."""

    base: str
    pgid: int
    log_path: Path  # the server's stderr

    def exceptions_logged(self) -> int:
        """How many unhandled exceptions the server has logged so far."""
        return self.log_path.read_text(errors="replace").count("Exception in ASGI application")


def _cpu_busy_s() -> tuple[float, float]:
    """(busy, all) CPU seconds of the whole machine since boot, from /proc/stat."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    tick = os.sysconf("SC_CLK_TCK")
    return (sum(fields[:8]) - idle) / tick, sum(fields[:8]) / tick


def _group_cpu_s(pgid: int) -> float:
    """CPU seconds (user + system) used so far by the live processes of a process group."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue  # exited meanwhile
        fields = text.rsplit(")", 1)[1].split()
        if int(fields[2]) == pgid:
            total += int(fields[11]) + int(fields[12])
    return total / tick


def wait_until_quiet(max_wait_s: float, threshold: float) -> float:
    """Wait (up to max_wait_s) until the machine's CPU is busy below threshold; the last share."""
    deadline = time.monotonic() + max_wait_s
    while True:
        busy0, all0 = _cpu_busy_s()
        time.sleep(2.0)
        busy1, all1 = _cpu_busy_s()
        share = (busy1 - busy0) / max(all1 - all0, 1e-9)
        if share <= threshold or time.monotonic() > deadline:
            return share
        log(f"  machine busy ({100 * share:.0f} % CPU by other processes), waiting ...")


@contextlib.contextmanager
def uvicorn_server(
    factory: str, env: dict[str, str], workers: int, access_log: bool
) -> Iterator[Server]:
    """Serve `module:factory` with uvicorn in a subprocess (its own process group)."""
    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        "--factory",
        factory,
        "--app-dir",
        str(HERE),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        str(workers),
        "--log-level",
        "warning",
        "--no-server-header",  # as `towerwatch run` serves
    ]
    if not access_log:
        cmd.append("--no-access-log")
    log_path = Path(tempfile.mkstemp(prefix="tw-bench-uvicorn-", suffix=".log")[1])
    stderr = log_path.open("wb")
    proc = subprocess.Popen(
        cmd,
        env={**os.environ, **env},
        stdout=subprocess.DEVNULL,
        stderr=stderr,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                tail = log_path.read_text(errors="replace")[-2000:]
                raise RuntimeError(
                    f"uvicorn exited with {proc.returncode}: {' '.join(cmd)}\n{tail}"
                )
            try:
                with urllib.request.urlopen(base + "/healthz", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError):
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not answer /healthz within 60 s")
            time.sleep(0.2)
        yield Server(base, proc.pid, log_path)
    finally:
        # Our own process group (start_new_session): the supervisor and its workers.
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        stderr.close()
        log_path.unlink(missing_ok=True)


def fetch_json(url: str, token: str | None) -> Any:
    """GET url (with the bearer token) and decode its JSON; raises on a non-200 answer."""
    import json

    req = urllib.request.Request(url)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=10) as resp:
        if resp.status != 200:
            raise RuntimeError(f"{url}: HTTP {resp.status}")
        return json.loads(resp.read())


def lua_script(path: Path, token: str | None, paths: list[str] | None) -> Path:
    """Write the wrk script: Authorization header, optional path rotation, a RESULT line."""
    lines = []
    if token:
        lines.append(f'wrk.headers["Authorization"] = "Bearer {token}"')
    if paths:
        lines.append("local paths = {")
        lines += [f'  "{p}",' for p in paths]
        lines += [
            "}",
            "local counter = 1",
            "local threads_seen = 0",
            "function setup(thread)",
            "  threads_seen = threads_seen + 1",
            "  thread:set('start', threads_seen * 7919)",
            "end",
            "function init(args)",
            "  counter = (start or 1) % #paths",
            "end",
            "function request()",
            "  counter = counter % #paths + 1",
            '  return wrk.format("GET", paths[counter])',
            "end",
        ]
    lines += [
        "function done(summary, latency, requests)",
        "  local e = summary.errors",
        '  io.write(string.format("RESULT requests=%d duration_us=%d p50=%d p90=%d p99=%d '
        'max=%d connect=%d read=%d write=%d status=%d timeout=%d\\n",',
        "    summary.requests, summary.duration, latency:percentile(50), latency:percentile(90),",
        "    latency:percentile(99), latency.max, e.connect, e.read, e.write, e.status, e.timeout))",
        "end",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass(frozen=True)
class Load:
    """One wrk measurement."""

    rps: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    requests: int
    errors: dict[str, int]
    server_cpu: float  # cores the server used on average
    wrk_cpu: float
    other_cpu: float  # cores used by everything else on the machine meanwhile


def run_wrk(
    server: Server, path: str, script: Path, duration_s: int, warmup_s: int, connections: int
) -> Load:
    """Warm up, then measure with wrk -t2 -c<connections> --latency; parse the RESULT line.

    Also accounts the CPU of the server, of wrk and of everything else during the measurement.
    """
    url = server.base + path
    common = ["wrk", "-t2", f"-c{connections}", "--timeout", "5s", "-s", str(script)]
    if warmup_s > 0:
        subprocess.run([*common, f"-d{warmup_s}s", url], check=True, capture_output=True)
    exceptions0 = server.exceptions_logged()
    busy0, _ = _cpu_busy_s()
    server0 = _group_cpu_s(server.pgid)
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    self0 = time.process_time()
    wall0 = time.monotonic()
    out = subprocess.run(
        [*common, "--latency", f"-d{duration_s}s", url],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    wall = time.monotonic() - wall0
    children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    server_s = _group_cpu_s(server.pgid) - server0
    wrk_s = (children1.ru_utime + children1.ru_stime) - (children0.ru_utime + children0.ru_stime)
    busy_s = _cpu_busy_s()[0] - busy0
    other_s = max(0.0, busy_s - server_s - wrk_s - (time.process_time() - self0))
    match = re.search(r"^RESULT (.*)$", out, re.MULTILINE)
    if match is None:
        raise RuntimeError(f"wrk printed no RESULT line:\n{out}")
    v = {k: int(x) for k, x in (item.split("=") for item in match.group(1).split())}
    names = {"connect": "connect", "read": "read", "write": "write", "status": "non-2xx"}
    errors = {names.get(k, k): v[k] for k in (*names, "timeout") if v[k]}
    if raised := server.exceptions_logged() - exceptions0:
        errors["server exceptions"] = raised
    load = Load(
        rps=v["requests"] / (v["duration_us"] / 1e6),
        p50_ms=v["p50"] / 1000,
        p90_ms=v["p90"] / 1000,
        p99_ms=v["p99"] / 1000,
        max_ms=v["max"] / 1000,
        requests=v["requests"],
        errors=errors,
        server_cpu=server_s / wall,
        wrk_cpu=wrk_s / wall,
        other_cpu=other_s / wall,
    )
    log(
        f"  {url.split('/', 3)[-1][:60]}: {load.rps:,.0f} req/s, p50 {load.p50_ms:.1f} ms, "
        f"p99 {load.p99_ms:.1f} ms, errors {errors or 0}; CPU cores: server "
        f"{load.server_cpu:.2f}, wrk {load.wrk_cpu:.2f}, others {load.other_cpu:.2f}"
    )
    return load


# --- cases ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    """One line of the results table."""

    case: str
    backend: str
    workers: int
    load: Load


def measure_backend(
    backend: str, url: str, args: argparse.Namespace, work: Path, plain_dsn: str
) -> tuple[list[Row], float, int]:
    """Seed one database and measure towerwatch and the plain baseline on it."""
    log(f"{backend}: seeding {args.alarms} alarms ...")
    token, seed_s = seed_database(url, args.alarms, args.seed)
    cursor_key = os.urandom(32)
    pages = cursor_paths(url, cursor_key, args.cursor_pages)
    env = {URL_ENV: url, CURSOR_KEY_ENV: cursor_key.hex()}
    tw = "run_api:towerwatch_app"
    scripts = {
        "auth": lua_script(work / f"{backend}-auth.lua", token, None),
        "pages": lua_script(work / f"{backend}-pages.lua", token, pages),
        "plain": lua_script(work / f"{backend}-plain.lua", None, None),
    }
    wrk_args = (args.duration, args.warmup, args.connections)
    rows: list[Row] = []
    with uvicorn_server(tw, env, 1, args.access_log) as base:
        page = fetch_json(base.base + ALARMS_PATH, token)
        if len(page["items"]) != 50 or page["next_cursor"] is None:
            raise RuntimeError(f"{backend}: first page has {len(page['items'])} items")
        log(f"{backend}: towerwatch, 1 process ...")
        rows.append(
            Row(
                "towerwatch `?limit=50`",
                backend,
                1,
                run_wrk(base, ALARMS_PATH, scripts["auth"], *wrk_args),
            )
        )
        rows.append(
            Row(
                "towerwatch `?state=active&limit=50`",
                backend,
                1,
                run_wrk(base, ACTIVE_PATH, scripts["auth"], *wrk_args),
            )
        )
        rows.append(
            Row(
                f"towerwatch, {len(pages)} successive `cursor` pages",
                backend,
                1,
                run_wrk(base, ALARMS_PATH, scripts["pages"], *wrk_args),
            )
        )
    log(f"{backend}: towerwatch, 1 process, engine pool_size={BIG_POOL} ...")
    with uvicorn_server(tw, {**env, POOL_SIZE_ENV: str(BIG_POOL)}, 1, args.access_log) as base:
        rows.append(
            Row(
                f"towerwatch `?limit=50`, bench engine `pool_size={BIG_POOL}`",
                backend,
                1,
                run_wrk(base, ALARMS_PATH, scripts["auth"], *wrk_args),
            )
        )
    if args.two_workers:
        log(f"{backend}: towerwatch, 2 worker processes ...")
        with uvicorn_server(tw, env, 2, args.access_log) as base:
            rows.append(
                Row(
                    "towerwatch `?limit=50`",
                    backend,
                    2,
                    run_wrk(base, ALARMS_PATH, scripts["auth"], *wrk_args),
                )
            )
    log(f"{backend}: plain baseline ...")
    plain_env = {"TW_BENCH_PLAIN_BACKEND": backend, "TW_BENCH_PLAIN_DSN": plain_dsn}
    with uvicorn_server("api_baseline_app:plain_app", plain_env, 1, args.access_log) as base:
        if len(fetch_json(base.base + "/plain/alarms", None)["items"]) != 50:
            raise RuntimeError(f"{backend}: the plain baseline does not answer 50 rows")
        rows.append(
            Row(
                PLAIN_CASE,
                backend,
                1,
                run_wrk(base, "/plain/alarms", scripts["plain"], *wrk_args),
            )
        )
    return rows, seed_s, len(pages)


def versions() -> str:
    """Versions of the serving stack, and whether uvicorn has its fast parsers/loop."""
    from importlib.metadata import PackageNotFoundError, version

    def v(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:
            return "not installed"

    return (
        f"FastAPI {v('fastapi')}, Starlette {v('starlette')}, pydantic {v('pydantic')}, "
        f"SQLAlchemy {v('sqlalchemy')}, psycopg {v('psycopg')}, uvicorn {v('uvicorn')} "
        f"(httptools {v('httptools')}, uvloop {v('uvloop')}), SQLite {sqlite3.sqlite_version}"
    )


def fmt_load(load: Load) -> str:
    """req/s, latency, error and CPU cells of a table row."""
    errors = ", ".join(f"{k} {n}" for k, n in load.errors.items()) or "0"
    if load.requests == 0:
        return f"0 (stalled) | - | - | - | - | 0 | {errors} | {load.server_cpu:.2f} | {load.other_cpu:.2f}"
    return (
        f"{load.rps:,.0f} | {load.p50_ms:.1f} | {load.p90_ms:.1f} | {load.p99_ms:.1f} "
        f"| {load.max_ms:.0f} | {load.requests:,} | {errors} | {load.server_cpu:.2f} "
        f"| {load.other_cpu:.2f}"
    )


def report(
    args: argparse.Namespace,
    rows: list[Row],
    trivial: Load,
    seeds: dict[str, float],
    skipped: dict[str, str],
    pg_version: str,
    n_pages: int,
) -> str:
    """The Markdown section."""
    from machine import machine

    def find(backend: str, case: str, workers: int = 1) -> Load | None:
        for r in rows:
            if r.backend == backend and r.case == case and r.workers == workers:
                return r.load
        return None

    backends = ("sqlite", "postgresql")
    head = {"sqlite": "SQLite", "postgresql": "PostgreSQL"}
    target_cells, met = [], []
    for b in backends:
        load = find(b, "towerwatch `?limit=50`")
        if load is None:
            target_cells.append(f"not measured ({skipped.get(b, 'skipped')})")
            met.append("not measured")
            continue
        ok = load.rps >= TARGET_RPS and load.p99_ms <= TARGET_P99_MS and not load.errors
        if load.requests == 0:
            target_cells.append(f"stalled: no answer in {args.duration} s")
        else:
            target_cells.append(f"{load.rps:,.0f} req/s, p99 {load.p99_ms:.0f} ms")
        met.append("yes" if ok else "no")
    out = [
        "## API throughput: `GET /api/v1/alarms?limit=50` (issue 4)",
        "",
        f"Machine: {machine()}. {versions()}" + (f", {pg_version}" if pg_version else "") + ".",
        "Command: `.venv/bin/python benchmarks/run_api.py"
        + "".join(f" {a}" for a in sys.argv[1:])
        + "`.",
        "",
        f"{args.alarms:,} alarms over two years (80 % clearance / 20 % device, 6 views, ~2 % "
        "active, ~60 % acknowledged), migrated with `storage.migrate.upgrade` and bulk-inserted "
        "(seeding: "
        + ", ".join(f"{head[b]} {s:.0f} s" for b, s in seeds.items())
        + " including migration); one viewer key. Each case is one `uvicorn` subprocess "
        "(h11/asyncio as installed, `--no-access-log --no-server-header` as `towerwatch run` "
        "configures its in-process uvicorn"
        + (", but access log ON" if args.access_log else "")
        + "; no surveillance cycles compete for the GIL here), the app built by `create_app` "
        "over `make_engine` defaults, driven by "
        f"`wrk -t2 -c{args.connections} --timeout 5s --latency` on the same 2 cores: "
        f"{args.warmup} s warm-up, then {args.duration} s measured. Latencies in ms (wrk: "
        "closed loop, send to last byte). Server CPU: cores the uvicorn process group used; "
        "other CPU: cores used meanwhile by everything but the server and wrk (other jobs on "
        "the machine); a row with other CPU well above 0.1 was disturbed. `0 (stalled)`: no "
        "request answered within the run. Errors: wrk's socket errors, timeouts (> 5 s) and non-2xx "
        "answers, and the unhandled exceptions the server logged meanwhile.",
        "",
        "| Target (one process, as `towerwatch run` serves) | "
        + " | ".join(head[b] for b in backends)
        + " |",
        "|---|---|---|",
        "| ≥ 1,000 req/s with p99 ≤ 100 ms | " + " | ".join(target_cells) + " |",
        "| met | " + " | ".join(met) + " |",
        "",
        "| Case | DB | processes | req/s | p50 | p90 | p99 | max | requests | errors "
        "| server CPU (cores) | other CPU (cores) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(f"| {r.case} | {head[r.backend]} | {r.workers} | {fmt_load(r.load)} |")
    out.append(
        f"| trivial: FastAPI `def` route returning a constant | - | 1 | {fmt_load(trivial)} |"
    )
    out += ["", "| Ratio (one process, req/s) | " + " | ".join(head[b] for b in backends) + " |"]
    out.append("|---|---|---|")
    ratio_lines: dict[str, list[str]] = {
        "towerwatch / plain baseline": [],
        f"towerwatch, bench `pool_size={BIG_POOL}` / plain baseline": [],
        "towerwatch / trivial route": [],
        "plain baseline / trivial route": [],
        "towerwatch, 2 processes / 1 process": [],
    }
    for b in backends:
        tw, plain = find(b, "towerwatch `?limit=50`"), find(b, PLAIN_CASE)
        tw2 = find(b, "towerwatch `?limit=50`", 2)
        big = find(b, f"towerwatch `?limit=50`, bench engine `pool_size={BIG_POOL}`")
        ratio_lines[f"towerwatch, bench `pool_size={BIG_POOL}` / plain baseline"].append(
            f"{big.rps / plain.rps:.2f}" if big and plain and plain.rps > 0 else "-"
        )
        ratio_lines["towerwatch / plain baseline"].append(
            f"{tw.rps / plain.rps:.2f}" if tw and plain and plain.rps > 0 else "-"
        )
        ratio_lines["towerwatch / trivial route"].append(
            f"{tw.rps / trivial.rps:.2f}" if tw else "-"
        )
        ratio_lines["plain baseline / trivial route"].append(
            f"{plain.rps / trivial.rps:.2f}" if plain else "-"
        )
        ratio_lines["towerwatch, 2 processes / 1 process"].append(
            f"{tw2.rps / tw.rps:.2f}" if tw and tw2 and tw.rps > 0 else "-"
        )
    for label, cells in ratio_lines.items():
        if label.startswith("towerwatch, 2") and not args.two_workers:
            continue
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    out += [
        "",
        "The towerwatch cases authenticate every request (`Authorization: Bearer`, key looked "
        "up by SHA-256 digest), open and commit a session, and answer the `AlarmList` model. "
        "The plain baseline reads the same 50 rows with the bare driver (one connection per "
        "worker thread) and returns dicts, so FastAPI encodes them with `jsonable_encoder`; "
        f"it does no authentication. The cursor case cycles through {n_pages} successive "
        "pages (pages 2 and on, cursors made in-process with the same key), i.e. deep keyset "
        "pages as a client walking the whole history makes them.",
        "",
    ]
    return "\n".join(out)


def main() -> None:
    """Run every case and print the Markdown section."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--alarms", type=int, default=100_000)
    ap.add_argument("--duration", type=int, default=15, help="measured seconds per case")
    ap.add_argument("--warmup", type=int, default=3, help="warm-up seconds per case")
    ap.add_argument("--connections", type=int, default=50)
    ap.add_argument("--cursor-pages", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument(
        "--postgres-url",
        default=os.environ.get(
            "TOWERWATCH_BENCH_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test"
        ),
        help="server to create the scratch database on (needs CREATEDB)",
    )
    ap.add_argument("--no-postgres", action="store_true")
    ap.add_argument("--require-postgres", action="store_true", help="fail if PG is unreachable")
    ap.add_argument("--no-two-workers", dest="two_workers", action="store_false")
    ap.add_argument("--access-log", action="store_true", help="keep uvicorn's access log on")
    ap.add_argument("--out", default=None, help="also write the section to this file")
    args = ap.parse_args()
    if shutil.which("wrk") is None:
        sys.exit("wrk not found: install it (Debian/Ubuntu: `sudo apt-get install wrk`)")
    if args.alarms < 1000:
        sys.exit("--alarms must be at least 1000 (the cases need full pages)")

    rows: list[Row] = []
    seeds: dict[str, float] = {}
    skipped: dict[str, str] = {}
    pg_version = ""
    n_pages = 0
    with tempfile.TemporaryDirectory(prefix="tw-bench-api-") as tmp:
        work = Path(tmp)
        log("trivial route ...")
        with uvicorn_server("api_baseline_app:trivial_app", {}, 1, args.access_log) as base:
            trivial = run_wrk(
                base,
                "/trivial",
                lua_script(work / "trivial.lua", None, None),
                args.duration,
                args.warmup,
                args.connections,
            )
        db_path = work / "alarms.db"
        sqlite_rows, seeds["sqlite"], n_pages = measure_backend(
            "sqlite", f"sqlite:///{db_path}", args, work, str(db_path)
        )
        rows += sqlite_rows
        if args.no_postgres:
            skipped["postgresql"] = "--no-postgres"
        elif (problem := postgres_problem(args.postgres_url)) is not None:
            if args.require_postgres:
                sys.exit(f"PostgreSQL required but unreachable: {problem}")
            skipped["postgresql"] = problem
            log(problem)
        else:
            with postgres_database(args.postgres_url) as url:
                pg_version = postgres_version(url)
                pg_rows, seeds["postgresql"], _ = measure_backend(
                    "postgresql", url, args, work, libpq_dsn(url)
                )
                rows += pg_rows
    text = report(args, rows, trivial, seeds, skipped, pg_version, n_pages)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
