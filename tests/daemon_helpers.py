"""Helpers of the daemon tests: ports, a config file, the daemon subprocess, a notify socket."""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any

import numpy as np

from towerwatch.fileio import write_atomic, write_json_atomic
from towerwatch.formats.calibration_file import calibration_to_dict
from towerwatch.geometry.calibrate import calibrate_survey
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.demo_site import demo_config, survey_where_heads_stand, to_toml


def free_port() -> int:
    """A TCP port free on loopback now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def calibration_file(pair: SimulatedPair, path: Path, seed: int = 3) -> Path:
    """A calibration file of the simulated heads where they stand, from the pole survey."""
    survey = survey_where_heads_stand(pair, np.random.default_rng(seed))
    write_json_atomic(path, calibration_to_dict(calibrate_survey(survey)))
    return path


def config_dict(
    pair: SimulatedPair, data_dir: Path, api_port: int, interval_s: float = 10.0
) -> dict[str, Any]:
    """The demo config for this pair; camera passwords from $TW_TEST_CAMERA_PASSWORD."""
    data = demo_config(pair.scene, pair, data_dir, api_port, interval_s)
    for side in ("left", "right"):
        data["cameras"][side]["password"] = {"env": "TW_TEST_CAMERA_PASSWORD"}
    data["schedule"]["jitter_s"] = 0.0
    return data


def write_config(path: Path, data: dict[str, Any]) -> Path:
    """Write a config dict as TOML."""
    write_atomic(path, to_toml(data))
    return path


class NotifyListener:
    """A NOTIFY_SOCKET stand-in: an AF_UNIX datagram socket collecting sd_notify messages."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        address: str | bytes = b"\0" + path[1:].encode() if path.startswith("@") else path
        self.sock.bind(address)
        self.sock.settimeout(0.2)
        self.messages: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.extend(data.decode().splitlines())

    def seen(self, line: str) -> int:
        """How many times a line came."""
        with self._lock:
            return self.messages.count(line)

    def wait_for(self, line: str, timeout_s: float = 60.0, count: int = 1) -> bool:
        """Wait until `line` came `count` times."""
        deadline = time.monotonic() + timeout_s
        while self.seen(line) < count:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        """Stop listening."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()
        if not self.path.startswith("@"):
            Path(self.path).unlink(missing_ok=True)


class DaemonProcess:
    """`python -m towerwatch.cli run --config FILE` in a subprocess."""

    def __init__(self, config: Path, stderr_path: Path, env: dict[str, str]) -> None:
        self._stderr_file: IO[str] = stderr_path.open("w")
        self.stderr_path = stderr_path
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "towerwatch.cli", "run", "--config", str(config)],
            stdout=subprocess.PIPE,
            stderr=self._stderr_file,
            text=True,
            env={**os.environ, **env},
        )
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line)

    def ready_line(self, timeout_s: float = 120.0) -> str:
        """The first stdout line (the ready line); AssertionError with stderr if none."""
        try:
            return self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"no ready line; stderr:\n{self.stderr()}") from None

    def stderr(self) -> str:
        """Everything written to stderr so far."""
        if not self._stderr_file.closed:
            self._stderr_file.flush()
        return self.stderr_path.read_text()

    def terminate(self, timeout_s: float = 120.0) -> int:
        """SIGTERM, then wait for the exit status."""
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(timeout=timeout_s)

    def kill(self) -> None:
        """Kill it if it still runs (test cleanup)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._stderr_file.close()
