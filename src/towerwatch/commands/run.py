"""`towerwatch run --config FILE [--check]`: the daemon for real cameras, until SIGTERM.

The config is loaded and validated before anything runs: a bad key exits 2 with one line on
stderr naming it. Once the API answers, one JSON line on stdout says where
(`{"api": URL, "tower_id": .., "views": [..]}`); SIGTERM or SIGINT stops cleanly with exit 0.
`--check` only validates the config (and the calibration files it names) and prints a JSON
summary without secrets.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import TYPE_CHECKING, Any

from towerwatch.geometry.errors import InputError

if TYPE_CHECKING:
    from towerwatch.app import Daemon
    from towerwatch.config.models import TowerConfig

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def register(sub: Any) -> None:
    """Add the `run` subcommand."""
    p = sub.add_parser("run", help="run the surveillance daemon until SIGTERM")
    p.add_argument("--config", required=True, help="tower config file (TOML)")
    p.add_argument(
        "--check",
        action="store_true",
        help="validate the config and print a summary (no secrets), then exit",
    )
    p.set_defaults(run=run)


def _secret_state(value: object) -> str:
    return "unset" if value is None else "set"


def summary(config: TowerConfig, path: str) -> dict[str, Any]:
    """What the config says, as plain JSON; secrets only as "set"/"unset"."""
    from towerwatch.app import database_url

    cams = {"left": config.cameras.left, "right": config.cameras.right}
    return {
        "config": path,
        "tower_id": config.tower_id,
        "line_voltage_kv": config.line_voltage_kv,
        "data_dir": str(config.data_dir),
        "database": database_url(config).render_as_string(hide_password=True),
        "cameras": {
            side: {
                "host": cam.host,
                "ptz_protocol": cam.ptz_protocol,
                "onvif_port": cam.onvif_port,
                "isapi_port": cam.isapi_port,
                "rtsp_url": cam.rtsp_url,
                "username": cam.username,
            }
            for side, cam in cams.items()
        },
        "views": [
            {
                "name": v.name,
                "enabled": v.enabled,
                "interval_s": v.interval_s,
                "left_preset_id": v.left_preset_id,
                "right_preset_id": v.right_preset_id,
                "calibration_file": str(v.calibration_file) if v.calibration_file else None,
            }
            for v in config.views
        ],
        "conductors": [c.name for c in config.conductors],
        "thresholds_voltage_class_kv": config.thresholds.voltage_class_kv,
        "schedule": config.schedule.model_dump(),
        "api": {"host": config.api.host, "port": config.api.port},
        "secrets": {
            "cameras.left.password": _secret_state(config.cameras.left.password),
            "cameras.right.password": _secret_state(config.cameras.right.password),
            "storage.database_password": _secret_state(config.storage.database_password),
            "api.bootstrap_admin_key": _secret_state(config.api.bootstrap_admin_key),
        },
    }


def _ready_line(daemon: Daemon) -> None:
    line = {
        "api": daemon.api_url,
        "tower_id": daemon.config.tower_id,
        "views": [v.name for v in daemon.config.views],
    }
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()


def run(args: argparse.Namespace) -> dict[str, Any] | None:
    """Validate the config; with --check print its summary, else run the daemon."""
    from towerwatch.config.loader import ConfigError, load_config

    try:
        config = load_config(args.config)
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    if args.check:
        from towerwatch.app import check_bootstrap_key
        from towerwatch.monitoring.runtime import read_calibration_file

        for view in config.views:
            if view.calibration_file is not None:
                read_calibration_file(view.calibration_file)
        if config.api.bootstrap_admin_key is not None:
            check_bootstrap_key(config.api.bootstrap_admin_key.get_secret_value())
        return summary(config, str(args.config))
    from towerwatch.app import Daemon, DaemonError

    daemon = Daemon(config)
    daemon.check_inputs()  # files, keys, the API port: exit 2 before anything runs or logs
    logging.basicConfig(level=config.log_level, format=LOG_FORMAT, stream=sys.stderr)
    if config.log_level != "DEBUG":  # one line per job run is noise in the journal
        logging.getLogger("apscheduler").setLevel(logging.WARNING)
    try:
        code = daemon.run_forever(on_ready=_ready_line)
    except DaemonError as exc:
        print(f"towerwatch run: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
    if code != 0:
        print("towerwatch run: stopped because a component failed", file=sys.stderr)
        raise SystemExit(code)
    return None
