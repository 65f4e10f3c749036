"""Scene description as plain data: cameras, calibration poles, obstacles, boards, conductors.

A scene is loaded from JSON (`load_scene`); the same description drives synthetic observations
(`sim.observe`) and, later, rendered images for the simulated cameras. Nothing here computes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

SCENE_DIR = "scenes"


@dataclass(frozen=True)
class CameraSpec:
    """A simulated dome at a PTZ pose: true position (GCS, m), pose (deg), intrinsics (px)."""

    name: str
    position_gcs: tuple[float, float, float]
    pan_deg: float
    tilt_deg: float
    focal_px: float
    principal_point_px: tuple[float, float]
    roll_deg: float = 0.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    dist_example: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    zoom: float = 3.0  # the dome's zoom factor at this pose (paper: Z003)
    pan_zero_deg: float = 0.0  # the dome reports pan_device = pan_deg + pan_zero_deg (mod 360)


@dataclass(frozen=True)
class PoleGrid:
    """Calibration pole positions: a grid of feet (x across, y along) with markers at heights."""

    x_m: tuple[float, ...]
    y_m: tuple[float, ...]
    marker_heights_m: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
    ground_z_m: float = 0.0


@dataclass(frozen=True)
class CheckPole:
    """A pole placed only to check measurements (paper Table 2), not used in calibration."""

    name: str
    foot_gcs: tuple[float, float, float]
    marker_heights_m: tuple[float, ...] = (1.0, 4.0)


@dataclass(frozen=True)
class Obstacle:
    """An upright object: foot point on the ground (GCS) and height (m)."""

    name: str
    foot_gcs: tuple[float, float, float]
    height_m: float
    kind: str = "person"
    width_m: float = 0.5


@dataclass(frozen=True)
class Checkerboard:
    """A planar board: centre (GCS), size (m), squares (cols, rows), yaw and pitch (deg)."""

    name: str
    center_gcs: tuple[float, float, float]
    size_m: tuple[float, float]
    squares: tuple[int, int]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0


@dataclass(frozen=True)
class ConductorSpec:
    """One phase: attachment points A and B (GCS, m) and mid-span sag (m)."""

    name: str
    A_gcs: tuple[float, float, float]
    B_gcs: tuple[float, float, float]
    sag_m: float


@dataclass(frozen=True)
class Scene:
    """A whole simulated site."""

    name: str
    image_size: tuple[int, int]
    left: CameraSpec
    right: CameraSpec
    poles: PoleGrid
    check_poles: tuple[CheckPole, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    checkerboards: tuple[Checkerboard, ...] = ()
    conductors: tuple[ConductorSpec, ...] = ()
    partial_poles: tuple[str, ...] = ()
    description: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


def _build(tp: Any, value: Any) -> Any:
    """Turn parsed JSON into the annotated type (dataclasses, tuples), refusing unknown keys."""
    origin = get_origin(tp)
    if is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ValueError(f"{tp.__name__}: expected an object, got {type(value).__name__}")
        hints = get_type_hints(tp)
        known = {f.name for f in fields(tp)}
        unknown = set(value) - known
        if unknown:
            raise ValueError(f"{tp.__name__}: unknown keys {sorted(unknown)}")
        return tp(**{k: _build(hints[k], v) for k, v in value.items()})
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v) for v in value)
        if len(args) != len(value):
            raise ValueError(f"expected {len(args)} values, got {len(value)}")
        return tuple(_build(a, v) for a, v in zip(args, value, strict=True))
    if tp is float:
        return float(value)
    if tp is int:
        return int(value)
    return value


def scene_from_dict(data: dict[str, Any]) -> Scene:
    """A Scene from its JSON form; ValueError names an unknown or malformed key."""
    scene: Scene = _build(Scene, data)
    return scene


def builtin_scene_names() -> list[str]:
    """Names of the scenes shipped with the package."""
    root = resources.files("towerwatch.sim") / SCENE_DIR
    return sorted(p.name.removesuffix(".json") for p in root.iterdir() if p.name.endswith(".json"))


def load_scene(name_or_path: str) -> Scene:
    """Load a built-in scene by name (e.g. "paper") or a scene JSON file by path."""
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        text = path.read_text()
    else:
        res = resources.files("towerwatch.sim") / SCENE_DIR / f"{name_or_path}.json"
        if not res.is_file():
            raise FileNotFoundError(
                f"no scene {name_or_path!r}: not a file, and built-in scenes are "
                f"{builtin_scene_names()}"
            )
        text = res.read_text()
    return scene_from_dict(json.loads(text))
