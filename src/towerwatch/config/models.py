"""The config tree of one tower: pydantic models, bounds and a description on every field.

Every model refuses unknown keys. Secrets (`SecretStr`) are written in TOML as a plain string,
`{env = "NAME"}` (an environment variable), `{file = "PATH"}` (a file, relative to the config
file's directory) or `{credential = "NAME"}` (a systemd credential,
`$CREDENTIALS_DIRECTORY/NAME`); they print as `**********`.

Clearance thresholds, DEFAULTS per voltage class, configurable per site. The critical limits
are the minimum clearances of the Chinese standards for 110-500 kV overhead lines; warning adds
a margin; notice is the line's protection zone. Check them against the rules that bind your
utility before relying on them. Sources (metres):
- GB 50545-2010 "Code for design of 110 kV-750 kV overhead transmission line", ch. 13, and
  DL/T 741 "Operating code for overhead transmission line": vertical distance conductor-tree at
  natural growth height, conductor-building at maximum sag, net (3-D) distances under maximum
  wind.
- GB 26859 (power safety work rules, line part): minimum distance of cranes, lifting machinery
  and their loads to live conductors (used for cranes and vehicles, vertical and 3-D alike).
- Electric Power Facilities Protection Regulations and their rules of implementation:
  protection zone beside the outer conductors (35-110 kV 10 m, 154-330 kV 15 m, 500 kV 20 m).

| kV  | tree vert / 3-D | building vert / 3-D | crane, vehicle | warning margin | zone |
|-----|-----------------|---------------------|----------------|----------------|------|
| 110 | 4.0 / 3.5       | 5.0 / 4.0           | 5.0            | +2.0           | 10   |
| 220 | 4.5 / 4.0       | 6.0 / 5.0           | 6.0            | +2.0           | 15   |
| 330 | 5.5 / 5.0       | 7.0 / 6.0           | 7.0            | +2.0           | 15   |
| 500 | 7.0 / 7.0       | 9.0 / 8.5           | 8.5            | +3.0           | 20   |

Class `other` (what a detector cannot name) takes the largest limits of the named classes.
Notice: vertical = max(zone, critical + margin), 3-D = zone. A line voltage between rows takes
the next higher row (66 kV -> 110 kV); above 500 kV there is no default row and the config must
give every class in full.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SecretStr,
    ValidationInfo,
    field_validator,
    model_validator,
)

OBJECT_CLASSES = ("tree", "crane", "building", "vehicle", "other")
SEVERITIES = ("notice", "warning", "critical")


@dataclass(frozen=True)
class VoltageClassDefaults:
    """One row of the default table: minimum clearances (critical) in metres."""

    voltage_kv: int
    tree_vertical_m: float
    tree_3d_m: float
    building_vertical_m: float
    building_3d_m: float
    machinery_m: float  # cranes and vehicles, vertical and 3-D
    warning_margin_m: float
    protection_zone_m: float


DEFAULT_CLEARANCES_BY_KV: dict[int, VoltageClassDefaults] = {
    row.voltage_kv: row
    for row in (
        VoltageClassDefaults(110, 4.0, 3.5, 5.0, 4.0, 5.0, 2.0, 10.0),
        VoltageClassDefaults(220, 4.5, 4.0, 6.0, 5.0, 6.0, 2.0, 15.0),
        VoltageClassDefaults(330, 5.5, 5.0, 7.0, 6.0, 7.0, 2.0, 15.0),
        VoltageClassDefaults(500, 7.0, 7.0, 9.0, 8.5, 8.5, 3.0, 20.0),
    )
}


def voltage_class_for(line_voltage_kv: float) -> int | None:
    """The default-table row for a line voltage: the smallest class >= it, None above 500 kV."""
    for kv in sorted(DEFAULT_CLEARANCES_BY_KV):
        if line_voltage_kv <= kv:
            return kv
    return None


def default_threshold_tree(voltage_class_kv: int) -> dict[str, Any]:
    """The `[thresholds]` table (plain TOML-like dict) of the defaults for a voltage class."""
    row = DEFAULT_CLEARANCES_BY_KV[voltage_class_kv]
    critical = {
        "tree": (row.tree_vertical_m, row.tree_3d_m),
        "building": (row.building_vertical_m, row.building_3d_m),
        "crane": (row.machinery_m, row.machinery_m),
        "vehicle": (row.machinery_m, row.machinery_m),
    }
    critical["other"] = (
        max(v for v, _ in critical.values()),
        max(d for _, d in critical.values()),
    )
    zone = row.protection_zone_m
    classes: dict[str, Any] = {}
    for name, (vertical_m, clearance_3d_m) in critical.items():
        margin = row.warning_margin_m
        classes[name] = {
            "critical": {"vertical_m": vertical_m, "clearance_3d_m": clearance_3d_m},
            "warning": {
                "vertical_m": vertical_m + margin,
                "clearance_3d_m": clearance_3d_m + margin,
            },
            "notice": {"vertical_m": max(zone, vertical_m + margin), "clearance_3d_m": zone},
        }
    return {"voltage_class_kv": voltage_class_kv, "protection_zone_m": zone, **classes}


# ---------------------------------------------------------------- secrets

MAX_SECRET_FILE_BYTES = 65536
_SECRET_FORMS = "a string, {env = NAME}, {file = PATH} or {credential = NAME}"


def _context(info: ValidationInfo) -> tuple[Mapping[str, str], Path]:
    """The environment and base directory the loader passes as validation context."""
    ctx = info.context if isinstance(info.context, dict) else {}
    env = ctx.get("env")
    base_dir = ctx.get("base_dir")
    return (
        env if isinstance(env, Mapping) else os.environ,
        base_dir if isinstance(base_dir, Path) else Path.cwd(),
    )


def _read_secret_file(path: Path, what: str) -> str:
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_SECRET_FILE_BYTES + 1)
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else "unreadable"
        raise ValueError(f"cannot read {what} {str(path)!r}: {reason}") from None
    if len(raw) > MAX_SECRET_FILE_BYTES:
        raise ValueError(f"{what} {str(path)!r} is larger than {MAX_SECRET_FILE_BYTES} bytes")
    try:
        text = raw.decode("utf-8").rstrip("\r\n")
    except UnicodeDecodeError:
        raise ValueError(f"{what} {str(path)!r} is not UTF-8 text") from None
    if not text:
        raise ValueError(f"{what} {str(path)!r} is empty")
    return text


def _resolve_secret(value: Any, info: ValidationInfo) -> Any:
    """Turn `{env = ..}`, `{file = ..}` or `{credential = ..}` into the secret's text."""
    if not isinstance(value, dict):
        return value  # a plain string (or a wrong type, refused by SecretStr without its value)
    if len(value) != 1:
        raise ValueError(f"a secret is {_SECRET_FORMS}")
    ((kind, ref),) = value.items()
    if kind not in ("env", "file", "credential") or not isinstance(ref, str) or not ref:
        raise ValueError(f"a secret is {_SECRET_FORMS}")
    env, base_dir = _context(info)
    if kind == "env":
        text = env.get(ref)
        if not text:
            raise ValueError(f"environment variable {ref} is not set or empty")
        return text
    if kind == "file":
        return _read_secret_file(base_dir / ref, "secret file")
    creds = env.get("CREDENTIALS_DIRECTORY")
    if not creds:
        raise ValueError(f"credential {ref!r}: CREDENTIALS_DIRECTORY is not set (systemd)")
    if "/" in ref or ref in (".", ".."):
        raise ValueError("a credential name is a plain file name")
    return _read_secret_file(Path(creds) / ref, "credential")


Secret = Annotated[SecretStr, BeforeValidator(_resolve_secret)]


def _refuse_password_in_url(url: str, key: str) -> None:
    try:
        password = urlsplit(url).password
    except ValueError:
        raise ValueError("not a valid URL") from None
    if password is not None:
        raise ValueError(f"the URL holds a password; give it in {key} (env or file) instead")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


Port = Annotated[int, Field(ge=1, le=65535)]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
Coordinate = Annotated[float, Field(ge=-1e5, le=1e5, allow_inf_nan=False)]


# ---------------------------------------------------------------- cameras


class CameraMount(_Model):
    """Where a dome hangs and how it counts pan: with its PTZ reading and the lens's focal
    length at the reported zoom, the nominal camera a survey proposal associates markers with
    when the view has no calibration yet (`geometry.ptz.nominal_camera`). A tape-measured
    position and a compass heading are enough: association allows about 1 deg and 10 %."""

    position_gcs: tuple[Coordinate, Coordinate, Coordinate] = Field(
        description="The dome's optical centre, GCS metres (about 0.1 m is enough)."
    )
    pan_zero_deg: float = Field(
        default=0.0,
        ge=-360.0,
        le=360.0,
        description="The dome's pan reading when it looks along GCS +y (the line).",
    )
    roll_deg: float = Field(default=0.0, ge=-10.0, le=10.0, description="Mounting roll.")
    f_wide_mm: float = Field(
        default=4.7, gt=0.0, le=100.0, description="Focal length at zoom 1 (DS-2DE4220IW-D)."
    )
    pixel_pitch_um: float = Field(
        default=2.8, gt=0.0, le=50.0, description="Sensor pixel pitch (1/2.8 in., 1080p)."
    )


class CameraConfig(_Model):
    """One PTZ dome: where it answers, how to log in, which protocol drives PTZ."""

    host: str = Field(
        min_length=1,
        max_length=253,
        pattern=r"^[A-Za-z0-9_.:\[\]-]+$",
        description="Host name or IP address of the camera.",
    )
    onvif_port: Port = Field(default=80, description="ONVIF device service HTTP port.")
    isapi_port: Port = Field(default=80, description="Hikvision ISAPI HTTP port.")
    isapi_https: bool = Field(default=False, description="Speak ISAPI over HTTPS.")
    rtsp_url: str | None = Field(
        default=None,
        max_length=2048,
        pattern=r"^rtsps?://",
        description="RTSP stream URL without credentials; unset: ask the camera over ONVIF.",
    )
    username: str = Field(default="admin", min_length=1, max_length=64, description="Login.")
    password: Secret = Field(description="Login password (secret: env, file or credential).")
    ptz_protocol: Literal["onvif", "isapi"] = Field(
        default="onvif", description="Protocol that moves the dome to presets."
    )
    connect_timeout_s: float = Field(
        default=3.0, gt=0.0, le=60.0, description="TCP connect timeout per request."
    )
    request_timeout_s: float = Field(
        default=10.0, gt=0.0, le=120.0, description="Whole-request timeout (ONVIF/ISAPI)."
    )
    move_timeout_s: float = Field(
        default=30.0, gt=0.0, le=300.0, description="Longest wait for a preset move to settle."
    )
    mount: CameraMount | None = Field(
        default=None, description="Where the dome hangs: nominal cameras for survey proposals."
    )

    @field_validator("rtsp_url")
    @classmethod
    def _no_credentials_in_url(cls, url: str | None) -> str | None:
        if url is not None:
            _refuse_password_in_url(url, "cameras.<side>.password")
        return url


class CamerasConfig(_Model):
    """The stereo pair."""

    left: CameraConfig = Field(description="Left camera (as seen from the tower, looking out).")
    right: CameraConfig = Field(description="Right camera.")
    max_skew_s: float = Field(
        default=0.1, gt=0.0, le=5.0, description="Largest time difference within a frame pair."
    )


# ---------------------------------------------------------------- views, schedule, conductors


class PreprocessConfig(_Model):
    """Image pre-processing of a view's capture (`vision.preprocess`): a burst of pairs per
    cycle, each camera's burst registered (anti-shake) and averaged into one image, then
    optionally de-fogged and de-noised. The defaults are off: one pair, as grabbed."""

    frames: int = Field(
        default=1,
        ge=1,
        le=16,
        description="Pairs grabbed in a row per cycle (N); each camera's N frames are averaged "
        "into one image, noise falling by about sqrt(N). 1: the single pair as grabbed. Cost: "
        "N frames at the stream's frame rate to grab, and with anti_shake ~0.1 s CPU per extra "
        "frame and camera to register (the two cameras run side by side).",
    )
    anti_shake: bool = Field(
        default=True,
        description="Register every frame of the burst to its first frame (sub-pixel "
        "translation) before averaging, so the tower's sway does not smear the average; a "
        "frame that does not register is left out. Off: frames averaged as grabbed.",
    )
    average: Literal["clipped", "mean", "median"] = Field(
        default="clipped",
        description="How the burst is averaged: 'clipped' (mean of the samples near the "
        "per-pixel median: quiet and free of passers-by' ghosts), 'mean' (quietest, but a "
        "passer-by leaves a 1/N ghost) or 'median' (robust, noisier).",
    )
    defog: bool = Field(
        default=False,
        description="De-fog (dark channel, relative to the calibration's reference frame, so "
        "a clear frame is left nearly unchanged). Trade-off: it changes intensities while the "
        "references stay raw, so the baseline change detector sees more change in fog and the "
        "stereo detector measures frames it would refuse as fog, with noise amplified by 1/t; "
        "matching accuracy does not improve (ZNCC ignores local contrast). Off by default.",
    )
    denoise: Literal["off", "bilateral", "nlm"] = Field(
        default="off",
        description="De-noise the result: 'bilateral' (~40 ms) or 'nlm' (non-local means, "
        "~3 s per camera). It removes texture along with noise and did not help matching or "
        "drift registration in the benchmarks; leave it 'off' for measurement.",
    )

    @property
    def enabled(self) -> bool:
        """Whether the capture is changed at all (False: one pair, as grabbed)."""
        return self.frames > 1 or self.defog or self.denoise != "off"


class ViewConfig(_Model):
    """One view: a left and a right preset looking at one stretch of the corridor."""

    name: Name = Field(description="View name, unique per tower (used in alarms and the API).")
    left_preset_id: str = Field(
        min_length=1, max_length=64, description="Preset id on the left camera, as it names it."
    )
    right_preset_id: str = Field(
        min_length=1, max_length=64, description="Preset id on the right camera."
    )
    calibration_file: Path | None = Field(
        default=None,
        description="towerwatch.calibration/1 file imported when the view has no active "
        "calibration (relative to the config file); unset: calibrate through the admin API.",
    )
    interval_s: float = Field(
        default=300.0, ge=10.0, le=86400.0, description="Time between surveillance cycles."
    )
    corridor_near_m: float = Field(
        default=20.0, gt=0.0, le=5000.0, description="Nearest watched distance from the tower."
    )
    corridor_far_m: float = Field(
        default=400.0, gt=0.0, le=5000.0, description="Farthest watched distance from the tower."
    )
    enabled: bool = Field(default=True, description="Schedule cycles for this view.")
    preprocess: PreprocessConfig = Field(
        default_factory=PreprocessConfig,
        description="Image pre-processing of each cycle's capture ([views.preprocess]); "
        "default off.",
    )

    @model_validator(mode="after")
    def _near_before_far(self) -> ViewConfig:
        if self.corridor_far_m <= self.corridor_near_m:
            raise ValueError("corridor_far_m must be greater than corridor_near_m")
        return self


class ScheduleConfig(_Model):
    """APScheduler settings shared by the view jobs, plus the housekeeping jobs."""

    jitter_s: float = Field(
        default=5.0, ge=0.0, le=3600.0, description="Random delay added to each view's run."
    )
    misfire_grace_s: float = Field(
        default=60.0, ge=1.0, le=86400.0, description="A late run still starts within this."
    )
    coalesce: bool = Field(default=True, description="Run missed runs of a job once, not each.")
    health_interval_s: float = Field(
        default=60.0, ge=5.0, le=86400.0, description="Time between camera health checks."
    )
    retention_interval_s: float = Field(
        default=86400.0, ge=60.0, le=7 * 86400.0, description="Time between retention sweeps."
    )


class ConductorConfig(_Model):
    """One phase conductor of the span: attachment points in GCS and mid-span sag."""

    name: Name = Field(description="Phase name (A, B, C ...), unique per tower.")
    A_gcs: tuple[Coordinate, Coordinate, Coordinate] = Field(
        description="Attachment point at this tower, GCS metres (z up)."
    )
    B_gcs: tuple[Coordinate, Coordinate, Coordinate] = Field(
        description="Attachment point at the next tower, GCS metres."
    )
    sag_m: float = Field(
        ge=0.0, le=500.0, description="Sag below the chord's midpoint, metres (0: straight)."
    )

    @model_validator(mode="after")
    def _real_span(self) -> ConductorConfig:
        span_m = math.hypot(self.B_gcs[0] - self.A_gcs[0], self.B_gcs[1] - self.A_gcs[1])
        if span_m < 1.0:
            raise ValueError("A_gcs and B_gcs must be at least 1 m apart horizontally")
        if self.sag_m > 0.5 * span_m:
            raise ValueError("sag_m must not exceed half the horizontal span")
        return self


# ---------------------------------------------------------------- thresholds


class ClearanceLimits(_Model):
    """One severity: an object closer than either limit raises it."""

    vertical_m: float = Field(
        ge=0.0, le=100.0, description="Vertical clearance below which this severity applies."
    )
    clearance_3d_m: float = Field(
        ge=0.0, le=100.0, description="3-D clearance below which this severity applies."
    )


class ClassThresholds(_Model):
    """Limits for one object class; notice >= warning >= critical."""

    notice: ClearanceLimits = Field(description="Early notice (e.g. the protection zone).")
    warning: ClearanceLimits = Field(description="Close to the minimum clearance.")
    critical: ClearanceLimits = Field(description="Minimum clearance of the standard violated.")

    @model_validator(mode="after")
    def _ordered(self) -> ClassThresholds:
        for attr in ("vertical_m", "clearance_3d_m"):
            n, w, c = (getattr(s, attr) for s in (self.notice, self.warning, self.critical))
            if not n >= w >= c:
                raise ValueError(f"{attr} must satisfy notice >= warning >= critical")
        return self

    def severity(self, vertical_m: float, clearance_3d_m: float) -> str | None:
        """The most severe level whose limits the clearances (metres) fall below, or None."""
        for name in ("critical", "warning", "notice"):
            lim: ClearanceLimits = getattr(self, name)
            if vertical_m < lim.vertical_m or clearance_3d_m < lim.clearance_3d_m:
                return name
        return None


class ThresholdsConfig(_Model):
    """Clearance thresholds per object class; defaults from the voltage-class table."""

    voltage_class_kv: int | None = Field(
        default=None,
        ge=110,
        le=500,
        description="Row of the default table used (110, 220, 330, 500); set from "
        "line_voltage_kv unless given; unset above 500 kV (all classes then required).",
    )
    protection_zone_m: float = Field(
        ge=0.0, le=100.0, description="Protection zone beside the outer conductors."
    )
    tree: ClassThresholds = Field(description="Trees and vegetation.")
    crane: ClassThresholds = Field(description="Cranes and lifting machinery.")
    building: ClassThresholds = Field(description="Buildings and fixed structures.")
    vehicle: ClassThresholds = Field(description="Vehicles and mobile machinery.")
    other: ClassThresholds = Field(description="Anything else (the fallback class).")

    @field_validator("voltage_class_kv")
    @classmethod
    def _known_row(cls, kv: int | None) -> int | None:
        if kv is not None and kv not in DEFAULT_CLEARANCES_BY_KV:
            rows = ", ".join(str(k) for k in DEFAULT_CLEARANCES_BY_KV)
            raise ValueError(f"no default row for {kv} kV (rows: {rows})")
        return kv

    def for_class(self, object_class: str) -> ClassThresholds:
        """Thresholds of an object class; unknown classes get `other`."""
        if object_class in OBJECT_CLASSES:
            limits: ClassThresholds = getattr(self, object_class)
            return limits
        return self.other


def _deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------- storage, api


class StorageConfig(_Model):
    """Database and retention."""

    database_url: str | None = Field(
        default=None,
        max_length=2048,
        pattern=r"^(sqlite:///|postgresql\+psycopg://)",
        description="sqlite:///PATH (relative: under data_dir) or postgresql+psycopg://USER@"
        "HOST:PORT/DB without password; unset: sqlite under data_dir.",
    )
    database_password: Secret | None = Field(
        default=None, description="PostgreSQL password (secret: env, file or credential)."
    )
    retention_days: int = Field(
        default=90, ge=1, le=3650, description="Cycles older than this are deleted."
    )
    snapshot_retention_days: int = Field(
        default=30, ge=1, le=3650, description="Snapshots older than this are deleted."
    )
    spool_max_records: int = Field(
        default=10_000,
        ge=1,
        le=10_000_000,
        description="Cycle reports kept on disk while the database is away (alarms never drop).",
    )
    spool_max_mb: float = Field(
        default=200.0, gt=0.0, le=100_000.0, description="Disk the spool may take, megabytes."
    )
    spool_drain_interval_s: float = Field(
        default=15.0, ge=1.0, le=3600.0, description="How often queued reports are retried."
    )
    busy_timeout_s: float = Field(
        default=5.0, gt=0.0, le=120.0, description="SQLite busy timeout / lock wait."
    )

    @field_validator("database_url")
    @classmethod
    def _no_password_in_url(cls, url: str | None) -> str | None:
        if url is not None:
            _refuse_password_in_url(url, "storage.database_password")
        return url

    @property
    def is_sqlite(self) -> bool:
        """True for an SQLite database."""
        return self.database_url is None or self.database_url.startswith("sqlite:")


class ApiConfig(_Model):
    """The REST API listener."""

    host: str = Field(
        default="127.0.0.1",
        min_length=1,
        max_length=253,
        pattern=r"^[A-Za-z0-9_.:\[\]-]+$",
        description="Listen address (loopback by default; put a TLS proxy in front).",
    )
    port: Port = Field(default=8080, description="Listen port.")
    cors_origins: list[Annotated[str, Field(pattern=r"^https?://", max_length=256)]] = Field(
        default_factory=list, max_length=32, description="Allowed CORS origins; empty: CORS off."
    )
    max_body_bytes: int = Field(
        default=1_048_576, ge=1024, le=64 * 1_048_576, description="Largest request body."
    )
    auth_failures_burst: int = Field(
        default=30,
        ge=1,
        le=100_000,
        description="Failed authentications a client address may make before it gets 429.",
    )
    auth_failures_per_minute: float = Field(
        default=30.0,
        gt=0.0,
        le=100_000.0,
        description="Rate at which a client address earns failed attempts back.",
    )
    bootstrap_admin_key: Secret | None = Field(
        default=None,
        description="Admin API key stored (hashed) at start if absent (secret: env or file).",
    )


# ---------------------------------------------------------------- the tower


DetectorName = Literal["stereo", "baseline"]


class TowerConfig(_Model):
    """Everything one tower's daemon needs. Built by `towerwatch.config.load_config`."""

    tower_id: Name = Field(description="Tower identifier, e.g. the line name and tower number.")
    line_voltage_kv: float = Field(
        gt=0.0, le=1200.0, description="Nominal line voltage; selects default thresholds."
    )
    data_dir: Path = Field(
        description="State directory (database, snapshots); relative: to the config file. "
        "Default: $STATE_DIRECTORY (systemd) or /var/lib/towerwatch."
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        default="INFO", description="Root log level."
    )
    cameras: CamerasConfig = Field(description="The camera pair.")
    views: list[ViewConfig] = Field(min_length=1, max_length=64, description="Watched views.")
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig, description="Job scheduling.")
    conductors: list[ConductorConfig] = Field(
        min_length=1, max_length=32, description="Phase conductors of the span."
    )
    thresholds: ThresholdsConfig = Field(description="Clearance thresholds per object class.")
    storage: StorageConfig = Field(
        default_factory=StorageConfig, description="Database and retention."
    )
    api: ApiConfig = Field(default_factory=ApiConfig, description="REST API.")
    detectors: list[DetectorName] = Field(
        default_factory=lambda: list[DetectorName](["stereo"]),
        min_length=1,
        max_length=2,
        description="Automatic detectors run every cycle besides flagged points: 'stereo' "
        "(dense stereo above the learned ground, the default) and/or 'baseline' (change "
        "against the reference frames).",
    )

    @model_validator(mode="before")
    @classmethod
    def _fill_defaults(cls, data: Any, info: ValidationInfo) -> Any:
        """Default data_dir from the environment; merge site thresholds over the table."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        env, _ = _context(info)
        if "data_dir" not in data:
            state = env.get("STATE_DIRECTORY", "").split(":")[0]
            data["data_dir"] = state or "/var/lib/towerwatch"
        site = data.get("thresholds", {})
        kv = data.get("line_voltage_kv")
        if not isinstance(site, dict) or isinstance(kv, bool) or not isinstance(kv, int | float):
            return data
        row = site.get("voltage_class_kv")
        if row is None:
            row = voltage_class_for(kv)  # NaN and > 500 kV: None
        if isinstance(row, int | float) and not isinstance(row, bool):
            if row in DEFAULT_CLEARANCES_BY_KV:
                data["thresholds"] = _deep_merge(default_threshold_tree(int(row)), site)
        return data

    @field_validator("views")
    @classmethod
    def _unique_views(cls, views: list[ViewConfig]) -> list[ViewConfig]:
        _refuse_duplicates([v.name for v in views], "view")
        return views

    @field_validator("conductors")
    @classmethod
    def _unique_conductors(cls, conductors: list[ConductorConfig]) -> list[ConductorConfig]:
        _refuse_duplicates([c.name for c in conductors], "conductor")
        return conductors

    @model_validator(mode="after")
    def _resolve_paths(self, info: ValidationInfo) -> TowerConfig:
        """Make data_dir and calibration files absolute; default the database under data_dir."""
        _, base_dir = _context(info)
        if not self.data_dir.is_absolute():
            self.data_dir = base_dir / self.data_dir
        for view in self.views:
            if view.calibration_file is not None and not view.calibration_file.is_absolute():
                view.calibration_file = base_dir / view.calibration_file
        url = self.storage.database_url
        if url is None:
            self.storage.database_url = f"sqlite:///{self.data_dir / 'towerwatch.sqlite3'}"
        elif url.startswith("sqlite:///") and not url[len("sqlite:///") :].startswith("/"):
            self.storage.database_url = f"sqlite:///{self.data_dir / url[len('sqlite:///') :]}"
        return self

    def view(self, name: str) -> ViewConfig:
        """The view called `name` (KeyError if none)."""
        for view in self.views:
            if view.name == name:
                return view
        raise KeyError(name)


def _refuse_duplicates(names: list[str], what: str) -> None:
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise ValueError(f"duplicate {what} name {name!r}")
        seen.add(name)
