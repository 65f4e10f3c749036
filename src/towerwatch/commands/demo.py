"""`towerwatch demo [--workdir DIR] [--port N]`: the whole product on the simulated pair.

It starts the simulated pair, writes the demo's tower config to DIR/towerwatch.toml, starts
the daemon on it (SQLite under DIR, the API on 127.0.0.1:N), makes one API key per role,
calibrates the view through the admin API as staff do (the daemon proposes the survey from
the pole markers it finds in the cameras' frames; upload; activate), prints the ready line
of CONTRACTS.md, and after a short delay drives the crane into the corridor. It runs until
SIGTERM or SIGINT. With --sim-process the pair runs in a child process (`towerwatch
sim-cameras`), as the domes are separate machines on a tower: its rendering then takes no
interpreter time from the daemon and the API.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import requests

from towerwatch.fileio import write_atomic
from towerwatch.geometry.errors import InputError

logger = logging.getLogger(__name__)

ROLES = ("viewer", "operator", "admin")
SETTLE_TIMEOUT_S = 30.0


def register(sub: Any) -> None:
    """Add the `demo` subcommand."""
    p = sub.add_parser("demo", help="run the whole product on the simulated camera pair")
    p.add_argument(
        "--workdir", type=Path, default=None, help="state directory (default: a new temp dir)"
    )
    p.add_argument("--port", type=int, default=8080, help="API port on 127.0.0.1")
    p.add_argument(
        "--sim-base-port", type=int, default=18000, help="first port of the simulated pair"
    )
    p.add_argument("--interval-s", type=float, default=15.0, help="time between cycles")
    p.add_argument(
        "--crane-delay-s", type=float, default=20.0, help="seconds before the crane drives in"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--sim-process",
        action="store_true",
        help="run the simulated pair in a child process (as separate machines are on a tower)",
    )
    p.set_defaults(run=run)


def _check_ports(args: argparse.Namespace) -> None:
    if not 1 <= args.port <= 65535:
        raise InputError(f"--port {args.port} is not a TCP port")
    if not 1 <= args.sim_base_port <= 65535 - 30:
        raise InputError(f"--sim-base-port {args.sim_base_port} leaves no room for 30 ports")
    if args.sim_base_port <= args.port < args.sim_base_port + 30:
        raise InputError(f"--port {args.port} collides with the simulated pair's ports")
    if not 10.0 <= args.interval_s <= 3600.0:
        raise InputError("--interval-s must be between 10 and 3600")


def _settle_heads(pair: Any) -> None:
    """Send both heads to the calibration preset and wait until they stand still."""
    for cam in pair.cameras.values():
        cam.ptz.goto_preset("1")
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    while any(cam.ptz.moving() for cam in pair.cameras.values()):
        if time.monotonic() > deadline:
            raise RuntimeError("the simulated heads did not settle")
        time.sleep(0.05)


def _propose_through_api(
    api: str, admin_key: str, view: str, markers: dict[str, Any], nominal: dict[str, Any]
) -> dict[str, Any]:
    """The survey the daemon proposes from the cameras' frames (markers found automatically)."""
    r = requests.post(
        f"{api}/api/v1/admin/calibrations/proposals",
        params={"view": view},
        json={**markers, "nominal": nominal},
        headers={"Authorization": f"Bearer {admin_key}"},
        timeout=120,
    )
    if r.status_code != 200:
        raise RuntimeError(f"survey proposal answered {r.status_code}: {r.text[:300]}")
    body: dict[str, Any] = r.json()
    logger.info("demo: markers found %s, %d unresolved", body["found"], len(body["unresolved"]))
    survey: dict[str, Any] = body["survey"]
    return survey


def _calibrate_through_api(api: str, admin_key: str, view: str, survey: dict[str, Any]) -> int:
    """Upload the survey and activate the calibration, as staff do; the calibration id."""
    headers = {"Authorization": f"Bearer {admin_key}"}
    r = requests.post(
        f"{api}/api/v1/admin/calibrations",
        params={"view": view},
        json=survey,
        headers=headers,
        timeout=60,
    )
    if r.status_code != 201:
        raise RuntimeError(f"calibration upload answered {r.status_code}: {r.text[:300]}")
    cal_id = int(r.json()["id"])
    r = requests.post(
        f"{api}/api/v1/admin/calibrations/{cal_id}/activate", headers=headers, timeout=60
    )
    if r.status_code != 200:
        raise RuntimeError(f"activation answered {r.status_code}: {r.text[:300]}")
    return cal_id


def _make_keys(database_url: str) -> dict[str, str]:
    from towerwatch.storage.apikeys import create_api_key
    from towerwatch.storage.engine import make_engine, make_session_factory

    engine = make_engine(database_url)
    try:
        factory = make_session_factory(engine)
        with factory.begin() as session:
            return {role: create_api_key(session, f"demo-{role}", role)[0] for role in ROLES}
    finally:
        engine.dispose()


def run(args: argparse.Namespace) -> None:
    """Start everything, print the ready line, serve until SIGTERM or SIGINT."""
    from towerwatch.app import Daemon
    from towerwatch.commands.run import LOG_FORMAT
    from towerwatch.config.loader import load_config
    from towerwatch.sim.cameras import SimulatedPair
    from towerwatch.sim.demo_site import (
        DEMO_VIEW,
        CraneDrive,
        demo_config,
        survey_request,
        to_toml,
    )
    from towerwatch.sim.scene import load_scene

    _check_ports(args)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="towerwatch-demo-"))
    workdir = workdir.resolve()
    try:
        workdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--workdir {workdir}: {exc.strerror}") from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    scene = load_scene("demo")
    pair: Any
    if args.sim_process:
        from towerwatch.sim.remote_pair import RemotePair

        pair = RemotePair("demo", scene, base_port=args.sim_base_port, seed=args.seed)
    else:
        pair = SimulatedPair(scene, base_port=args.sim_base_port, seed=args.seed)
    try:
        pair.start()
    except OSError as exc:
        raise InputError(
            f"simulated pair: cannot listen from port {args.sim_base_port}: {exc.strerror or exc}"
        ) from None
    daemon = None
    crane = None
    try:
        config_path = workdir / "towerwatch.toml"
        text = to_toml(demo_config(scene, pair, workdir, args.port, args.interval_s))
        write_atomic(config_path, text.encode())
        config = load_config(config_path)
        daemon = Daemon(config)
        daemon.check_inputs()  # a busy --port: exit 2 with one line
        logging.basicConfig(level=config.log_level, format=LOG_FORMAT, stream=sys.stderr)
        logging.getLogger("apscheduler").setLevel(logging.WARNING)
        daemon.start()
        api = f"http://127.0.0.1:{args.port}"
        assert config.storage.database_url is not None
        keys = _make_keys(config.storage.database_url)
        _settle_heads(pair)
        # As staff do: the daemon finds the surveyed pole markers in the frames where the
        # heads stand (nominal cameras from the PTZ reading and the zoom's focal length),
        # the proposed survey is uploaded and calibrated, then activated.
        markers, nominal = survey_request(pair)
        survey = _propose_through_api(api, keys["admin"], DEMO_VIEW, markers, nominal)
        cal_id = _calibrate_through_api(api, keys["admin"], DEMO_VIEW, survey)
        logger.info("demo: view %s calibrated (calibration %d)", DEMO_VIEW, cal_id)
        sys.stdout.write(json.dumps({"api": api, "keys": keys}) + "\n")
        sys.stdout.flush()
        crane = CraneDrive(pair, delay_s=args.crane_delay_s, duration_s=20.0).start()
        stop.wait()
    finally:
        if crane is not None:
            crane.stop()
        if daemon is not None:
            daemon.stop()
        pair.stop()
