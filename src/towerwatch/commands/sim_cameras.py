"""`towerwatch sim-cameras --scene NAME|FILE [--host] [--base-port]`: the simulated pair."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from towerwatch.geometry.errors import InputError
from towerwatch.sim.scene import load_scene


def register(sub: Any) -> None:
    """Add the `sim-cameras` subcommand."""
    p = sub.add_parser("sim-cameras", help="run the simulated camera pair until SIGTERM")
    p.add_argument("--scene", default="demo", help="built-in scene name or scene JSON file")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument(
        "--base-port",
        type=int,
        default=18000,
        help="first port: per camera ONVIF +0, ISAPI +1, RTSP +2 (right +10), control +20",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--username", default="admin")
    p.add_argument("--password", default="sim-Passw0rd")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    """Start the pair, print the ready line, serve until SIGTERM or SIGINT."""
    from towerwatch.sim.cameras import SimulatedPair

    try:
        scene = load_scene(args.scene)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(f"scene: {exc}") from None
    if not 1 <= args.base_port <= 65535 - 30:
        raise InputError(f"--base-port {args.base_port} leaves no room for 30 ports")
    pair = SimulatedPair(
        scene, args.host, args.base_port, args.username, args.password, args.seed, args.fps
    )
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        pair.start()
    except OSError as exc:
        raise InputError(
            f"cannot listen on {args.host}:{args.base_port}..: {exc.strerror}"
        ) from None
    try:
        sys.stdout.write(json.dumps(pair.ready_line()) + "\n")
        sys.stdout.flush()
        stop.wait()
    finally:
        pair.stop()
