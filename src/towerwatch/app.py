"""The composition root: `Daemon(config)` builds every component from the config and runs it.

`start()` brings the parts up in dependency order: the data directory, the database
(migrations applied, cycles a crash left running marked interrupted), the bootstrap admin key,
the cursor key, the camera adapters and stream readers, the monitor, the scheduler, the API
on its own thread (answering /healthz), then tells systemd READY=1 and keeps its watchdog fed
while the scheduler runs and the API thread lives. `stop()` takes them down in reverse: a
running cycle finishes its transaction or is finished "interrupted", never half-written.

Cameras connect lazily, so a camera unreachable at start does not stop the daemon: the health
job reports it (device alarm camera_offline) and every later call retries.
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import uvicorn
from apscheduler.schedulers.background import BackgroundScheduler
from sqlalchemy import Engine, select
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

from towerwatch.api.app import create_app
from towerwatch.api.ratelimit import AuthFailureLimit
from towerwatch.capture.pair import FrameReader
from towerwatch.capture.rtsp_reader import Frame, ReaderHealth, RtspReader, StreamState
from towerwatch.config.models import CameraConfig, TowerConfig
from towerwatch.devices.base import PTZCamera
from towerwatch.devices.errors import DeviceError
from towerwatch.devices.isapi import IsapiCamera
from towerwatch.devices.onvif import OnvifPTZCamera
from towerwatch.geometry.errors import InputError
from towerwatch.monitoring.baseline import BaselineDetector
from towerwatch.monitoring.runtime import (
    DetectorFactory,
    Monitor,
    config_conductors,
    read_calibration_file,
)
from towerwatch.monitoring.stereo_detector import StereoDetector
from towerwatch.scheduling.jobs import build_scheduler, next_runs, retention_job
from towerwatch.sdnotify import Notifier, watchdog_interval_s
from towerwatch.storage import migrate
from towerwatch.storage.apikeys import token_digest
from towerwatch.storage.audit import record_audit
from towerwatch.storage.cycles import mark_interrupted
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.forward import StoreAndForward
from towerwatch.storage.models import ApiKey, utcnow
from towerwatch.storage.spool import Spool

logger = logging.getLogger(__name__)

SPOOL_DIR = "spool"  # under data_dir: cycle reports queued while the database is away


def detector_factories(cfg: TowerConfig) -> tuple[DetectorFactory, ...]:
    """One factory per configured detector (`detectors` in the config)."""
    conductors = config_conductors(cfg)
    makers: dict[str, DetectorFactory] = {
        "stereo": lambda: StereoDetector(conductors),
        "baseline": BaselineDetector,
    }
    return tuple(makers[name] for name in cfg.detectors)


SIDES = ("left", "right")
CURSOR_KEY_FILE = "cursor.key"
CURSOR_KEY_BYTES = 32
MIN_BOOTSTRAP_KEY_CHARS = 16
BOOTSTRAP_KEY_NAME = "bootstrap-admin"
API_START_TIMEOUT_S = 15.0
API_STOP_TIMEOUT_S = 15.0
IDLE_TIMEOUT_S = 60.0  # stop(): how long a cycle started from the API may take to end
# Stream readers: generous timeouts, a dome paints its first frame at a new preset slowly.
READER_OPTIONS: dict[str, float] = {
    "open_timeout_s": 10.0,
    "read_timeout_s": 15.0,
    "stall_after_s": 10.0,
    "frozen_after_s": 30.0,
    "backoff_min_s": 0.5,
    "backoff_max_s": 10.0,
}
STREAM_URI_RETRY_S = (2.0, 30.0)  # backoff asking a camera for its stream URI


class DaemonError(RuntimeError):
    """The daemon cannot start or keep running (the message says which part and why)."""


# --- small pieces ---------------------------------------------------------------------------


def database_url(config: TowerConfig) -> URL:
    """The configured database URL with its secret password filled in (never log it)."""
    assert config.storage.database_url is not None  # the config model fills it in
    url = make_url(config.storage.database_url)
    if config.storage.database_password is not None:
        url = url.set(password=config.storage.database_password.get_secret_value())
    return url


def ensure_data_dir(path: Path) -> Path:
    """Create the state directory (mode 0750) if missing; InputError when it cannot be used."""
    try:
        if not path.exists():
            path.mkdir(mode=0o750, parents=True)
            path.chmod(0o750)  # whatever the umask
    except FileExistsError:
        pass  # another process made it meanwhile
    except OSError as exc:
        raise InputError(f"data_dir {path}: cannot create it: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"data_dir {path}: not writable by this user")
    return path


def load_cursor_key(data_dir: Path) -> bytes:
    """The pagination cursor key in data_dir/cursor.key: made once (0600), kept across
    restarts so clients' cursors stay valid."""
    path = data_dir / CURSOR_KEY_FILE
    if not path.exists():
        tmp = data_dir / f".{CURSOR_KEY_FILE}.{os.getpid()}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(secrets.token_bytes(CURSOR_KEY_BYTES))
                fh.flush()
                os.fsync(fh.fileno())
            try:
                os.link(tmp, path)  # atomic and never replaces a key another process made
            except FileExistsError:
                pass
        finally:
            tmp.unlink(missing_ok=True)
    key = path.read_bytes()
    if len(key) < CURSOR_KEY_BYTES:
        raise InputError(
            f"{path} holds {len(key)} bytes, expected {CURSOR_KEY_BYTES}: delete it to make "
            "a new key (clients' pagination cursors then restart)"
        )
    return key


def check_bootstrap_key(token: str) -> None:
    """InputError unless the configured admin key is long enough to be a secret."""
    if len(token) < MIN_BOOTSTRAP_KEY_CHARS:
        raise InputError(
            f"api.bootstrap_admin_key: must have at least {MIN_BOOTSTRAP_KEY_CHARS} characters"
        )


def ensure_bootstrap_key(session_factory: sessionmaker[Session], token: str) -> bool:
    """Store the configured admin key (its digest) unless present; True when added."""
    check_bootstrap_key(token)
    digest = token_digest(token)
    with session_factory.begin() as session:
        key = session.scalars(select(ApiKey).where(ApiKey.digest == digest)).one_or_none()
        if key is not None:
            if key.revoked:
                logger.warning("the bootstrap admin key (id %d) is revoked; kept revoked", key.id)
            return False
        key = ApiKey(name=BOOTSTRAP_KEY_NAME, role="admin", digest=digest, revoked=False)
        session.add(key)
        session.flush()
        record_audit(session, "config", "apikey.create", f"apikey:{key.id}", {"role": "admin"})
    logger.info("bootstrap admin key stored (id %d)", key.id)
    return True


def _bracketed(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def build_camera(side: str, cfg: CameraConfig) -> PTZCamera:
    """The PTZ adapter of one camera (connects lazily; credentials never logged)."""
    if cfg.ptz_protocol == "onvif":
        return OnvifPTZCamera(
            side,
            cfg.host.strip("[]"),
            cfg.onvif_port,
            cfg.username,
            cfg.password.get_secret_value(),
            timeout_s=cfg.request_timeout_s,
            connect_timeout_s=cfg.connect_timeout_s + cfg.request_timeout_s,
        )
    scheme = "https" if cfg.isapi_https else "http"
    return IsapiCamera(
        side,
        f"{scheme}://{_bracketed(cfg.host)}:{cfg.isapi_port}",
        cfg.username,
        cfg.password,
        connect_timeout_s=cfg.connect_timeout_s,
        read_timeout_s=cfg.request_timeout_s,
    )


class DeferredReader:
    """A stream reader whose URL the camera gives (ONVIF/ISAPI stream URI) once it answers.

    Until then it has no frames and reports itself down; a thread asks the camera again with
    backoff, then starts the real RtspReader and delegates to it.
    """

    def __init__(self, name: str, camera: PTZCamera, cfg: CameraConfig) -> None:
        self.name = name
        self._camera = camera
        self._cfg = cfg
        self._inner: RtspReader | None = None
        self._error = "stream URI not asked yet"
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def start(self) -> DeferredReader:
        """Start asking for the stream URI in the background."""
        self._thread = threading.Thread(target=self._resolve, name=f"uri-{self.name}", daemon=True)
        self._thread.start()
        return self

    def _resolve(self) -> None:
        delay_s = STREAM_URI_RETRY_S[0]
        while not self._stop.is_set():
            try:
                url = self._camera.stream_uri()
            except DeviceError as exc:
                self._error = f"stream URI unknown: {exc}"
                logger.warning("%s: %s; retry in %.0f s", self.name, self._error, delay_s)
                self._stop.wait(delay_s)
                delay_s = min(STREAM_URI_RETRY_S[1], 2.0 * delay_s)
                continue
            with self._lock:
                if self._stop.is_set():
                    return
                self._inner = _reader(self.name, url, self._cfg).start()
            return

    def stop(self) -> None:
        """Stop asking and stop the reader."""
        self._stop.set()
        with self._lock:
            inner = self._inner
        if inner is not None:
            inner.stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def latest(self) -> Frame | None:
        """The latest frame (None until streaming)."""
        inner = self._inner
        return None if inner is None else inner.latest()

    def wait_frame(self, after_seq: int = 0, timeout_s: float = 1.0) -> Frame | None:
        """Wait for a newer frame (sleeps the timeout while the URI is unknown)."""
        inner = self._inner
        if inner is None:
            self._stop.wait(timeout_s)
            return None
        return inner.wait_frame(after_seq, timeout_s)

    def health(self) -> ReaderHealth:
        """The reader's health, or "down" with the reason while the URI is unknown."""
        inner = self._inner
        if inner is not None:
            return inner.health()
        return ReaderHealth(self.name, StreamState.DOWN, self._error, 0, 0, 0, None)


def _reader(side: str, url: str, cfg: CameraConfig) -> RtspReader:
    return RtspReader(
        side,
        url,
        username=cfg.username,
        password=cfg.password.get_secret_value(),
        **READER_OPTIONS,
    )


def build_reader(side: str, cfg: CameraConfig, camera: PTZCamera) -> RtspReader | DeferredReader:
    """The started stream reader of one camera: its rtsp_url, else the URI the camera gives."""
    if cfg.rtsp_url is not None:
        return _reader(side, cfg.rtsp_url, cfg).start()
    return DeferredReader(side, camera, cfg).start()


def bind_api_socket(host: str, port: int) -> socket.socket:
    """The API's listening socket, bound now (a busy port is an InputError naming api.port)."""
    bare = host.strip("[]")
    family = socket.AF_INET6 if ":" in bare else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((bare, port))
    except OSError as exc:
        sock.close()
        raise InputError(
            f"api.port: cannot listen on {_bracketed(bare)}:{port}: {exc.strerror or exc}"
        ) from None
    return sock


class ApiServer:
    """uvicorn on its own thread, serving on a socket bound beforehand."""

    def __init__(self, app: Any, sock: socket.socket) -> None:
        address = sock.getsockname()
        self.host, self.port = str(address[0]), int(address[1])
        self._sock = sock
        self.server = uvicorn.Server(
            uvicorn.Config(
                app,
                log_config=None,
                access_log=False,
                server_header=False,
                timeout_graceful_shutdown=int(API_STOP_TIMEOUT_S / 2),
            )
        )
        self.thread = threading.Thread(target=self._serve, name="api", daemon=True)
        self.error: str | None = None

    @property
    def url(self) -> str:
        """The base URL clients on this host use."""
        host = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(self.host, self.host)
        return f"http://{_bracketed(host)}:{self.port}"

    def _serve(self) -> None:
        try:
            self.server.run(sockets=[self._sock])
        except SystemExit as exc:  # uvicorn exits on a startup failure
            self.error = f"API server exited ({exc.code})"
        except Exception as exc:  # recorded for the watchdog and run_forever, then re-raised
            self.error = f"API server failed: {type(exc).__name__}: {exc}"
            raise
        finally:
            self._sock.close()

    def start(self, timeout_s: float = API_START_TIMEOUT_S) -> None:
        """Serve, and return once /healthz answers; DaemonError otherwise."""
        self.thread.start()
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.thread.is_alive():
                raise DaemonError(self.error or "the API server stopped at start")
            try:
                with opener.open(f"{self.url}/healthz", timeout=1.0) as answer:
                    if answer.status == 200:
                        return
            except (urllib.error.URLError, OSError):
                pass
            time.sleep(0.05)
        raise DaemonError(f"the API did not answer {self.url}/healthz within {timeout_s:g} s")

    def stop(self, timeout_s: float = API_STOP_TIMEOUT_S) -> None:
        """Ask uvicorn to exit and wait for its thread."""
        self.server.should_exit = True
        if self.thread.is_alive():
            self.thread.join(timeout_s)
            if self.thread.is_alive():
                logger.warning("the API thread did not stop within %g s", timeout_s)
        self._sock.close()

    @property
    def alive(self) -> bool:
        """Whether the API thread runs."""
        return self.thread.is_alive()


# --- the daemon -----------------------------------------------------------------------------


class Daemon:
    """Everything one tower runs, built from its config."""

    def __init__(self, config: TowerConfig, *, notifier: Notifier | None = None) -> None:
        self.config = config
        self.notifier = notifier if notifier is not None else Notifier.from_environment()
        self.shutdown = threading.Event()  # set first in stop(): cycles end at a stage border
        self.engine: Engine | None = None
        self.session_factory: sessionmaker[Session] | None = None
        self.cameras: dict[str, PTZCamera] = {}
        self.readers: dict[str, RtspReader | DeferredReader] = {}
        self.monitor: Monitor | None = None
        self.store: StoreAndForward | None = None
        self.scheduler: BackgroundScheduler | None = None
        self.api: ApiServer | None = None
        self._watchdog: threading.Thread | None = None
        self._state_lock = threading.Lock()
        self._stopped = threading.Event()
        self._stopping = False
        self._api_socket: socket.socket | None = None

    def __repr__(self) -> str:
        return f"Daemon(tower_id={self.config.tower_id!r})"

    @property
    def api_url(self) -> str | None:
        """The API's base URL once it serves."""
        return self.api.url if self.api is not None else None

    def check_inputs(self) -> None:
        """What the config names but pydantic cannot check, before anything runs: the
        calibration files, the bootstrap key, the API port (bound now and kept)."""
        cfg = self.config
        for view in cfg.views:
            if view.calibration_file is not None:
                read_calibration_file(view.calibration_file)
        if cfg.api.bootstrap_admin_key is not None:
            check_bootstrap_key(cfg.api.bootstrap_admin_key.get_secret_value())
        if self._api_socket is None:
            self._api_socket = bind_api_socket(cfg.api.host, cfg.api.port)

    def start(self) -> None:
        """Bring every component up (see the module doc); raises InputError or DaemonError."""
        cfg = self.config
        self.check_inputs()
        ensure_data_dir(cfg.data_dir)
        url = database_url(cfg)
        self.notifier.status("migrating the database")
        migrate.upgrade(url)
        self.engine = make_engine(url)
        self.session_factory = make_session_factory(self.engine)
        spool = Spool(
            Path(cfg.data_dir) / SPOOL_DIR,
            max_records=cfg.storage.spool_max_records,
            max_bytes=round(cfg.storage.spool_max_mb * 1024 * 1024),
        )
        self.store = StoreAndForward(self.session_factory, spool)
        # Queued reports first: a report may finish a row the last run left "running".
        drained = self.store.drain()
        if drained.remaining:  # the drain job retries; a late report still finishes its row
            logger.warning(
                "%d queued cycle report(s) not written yet: %s",
                drained.remaining,
                drained.stopped_by,
            )
        with self.session_factory.begin() as session:
            interrupted = mark_interrupted(session, utcnow())
        if interrupted:
            logger.warning("%d cycles left running by the last run marked interrupted", interrupted)
        if cfg.api.bootstrap_admin_key is not None:
            ensure_bootstrap_key(
                self.session_factory, cfg.api.bootstrap_admin_key.get_secret_value()
            )
        cursor_key = load_cursor_key(cfg.data_dir)
        camera_cfgs = {"left": cfg.cameras.left, "right": cfg.cameras.right}
        for side in SIDES:
            self.cameras[side] = build_camera(side, camera_cfgs[side])
        for side in SIDES:
            self.readers[side] = build_reader(side, camera_cfgs[side], self.cameras[side])
        readers: dict[str, FrameReader] = dict(self.readers)
        self.monitor = Monitor(
            cfg,
            self.session_factory,
            self.cameras,
            readers,
            detector_factories=detector_factories(cfg),
            shutdown=self.shutdown,
            store=self.store,
        )
        pending = self.monitor.load_calibration_files()
        if pending:
            self.notifier.status("importing calibration files")
            self.monitor.import_pending_calibrations()
        self.scheduler = build_scheduler(
            cfg,
            self.monitor,
            retention_job(cfg, self.session_factory),
            drain_job=self.monitor.drain_spool,
        )
        scheduler = self.scheduler
        self.monitor.set_next_runs(lambda: next_runs(scheduler))
        self.scheduler.start()
        app = create_app(
            self.session_factory,
            cursor_key=cursor_key,
            monitor=self.monitor,
            data_dir=cfg.data_dir,
            tower_id=cfg.tower_id,
            max_body_bytes=cfg.api.max_body_bytes,
            auth_failure_limit=AuthFailureLimit(
                cfg.api.auth_failures_burst, cfg.api.auth_failures_per_minute
            ),
        )
        assert self._api_socket is not None
        self.api, self._api_socket = ApiServer(app, self._api_socket), None
        self.api.start()
        views = ", ".join(v.name for v in cfg.views)
        self.notifier.ready(f"serving {self.api.url}; views {views}")
        logger.info("tower %s: API on %s, views %s", cfg.tower_id, self.api.url, views)
        interval_s = watchdog_interval_s()
        if interval_s is not None:
            self._watchdog = threading.Thread(
                target=self._feed_watchdog, args=(interval_s,), name="watchdog", daemon=True
            )
            self._watchdog.start()

    def healthy(self) -> bool:
        """Whether the scheduler runs and the API thread lives."""
        scheduler_ok = self.scheduler is not None and self.scheduler.running
        return scheduler_ok and self.api is not None and self.api.alive

    def _feed_watchdog(self, interval_s: float) -> None:
        while not self.shutdown.wait(interval_s):
            if self.healthy():
                self.notifier.watchdog()
            else:
                logger.error("watchdog not fed: the scheduler or the API thread has stopped")

    def stop(self) -> None:
        """Take everything down in reverse order; safe to call twice or after a failed start."""
        with self._state_lock:
            if self._stopping:
                self._stopped.wait()
                return
            self._stopping = True
        try:
            self.notifier.stopping()
            self.shutdown.set()
            if self.scheduler is not None and self.scheduler.running:
                self.scheduler.shutdown(wait=True)  # running cycles end at a stage border
            if self.api is not None:
                self.api.stop()
            if self._api_socket is not None:  # bound, but the start failed before serving
                self._api_socket.close()
            if self.monitor is not None and not self.monitor.wait_idle(IDLE_TIMEOUT_S):
                logger.warning("a cycle still runs after %g s; stopping anyway", IDLE_TIMEOUT_S)
            if self._watchdog is not None:
                self._watchdog.join(timeout=5.0)
            for reader in self.readers.values():
                reader.stop()
            for camera in self.cameras.values():
                close = getattr(camera, "close", None)
                if callable(close):
                    close()
            if self.engine is not None:
                self.engine.dispose()
            logger.info("tower %s: stopped", self.config.tower_id)
        finally:
            self._stopped.set()

    def run_forever(self, on_ready: Callable[[Daemon], None] | None = None) -> int:
        """Start, call on_ready, serve until SIGTERM or SIGINT, stop; 0 after a clean stop,
        1 when a part died on its own."""
        requested = threading.Event()

        def on_signal(signum: int, _frame: object) -> None:
            logger.info("%s received: stopping", signal.Signals(signum).name)
            requested.set()

        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
        failed = False
        try:
            self.start()
            if on_ready is not None:
                on_ready(self)
            while not requested.wait(1.0):
                if not self.healthy():
                    logger.error(
                        "stopping: %s",
                        (self.api.error if self.api else None) or "the scheduler or API stopped",
                    )
                    failed = True
                    break
        finally:
            self.stop()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return 1 if failed else 0
