"""Scene description as plain data: cameras, calibration poles, obstacles, boards, conductors.

A scene is loaded from JSON (`load_scene`); the same description drives synthetic observations
(`sim.observe`) and the rendered images of the simulated cameras (`sim.render`): distant ridges
and the look of ground, sky and poles (`Appearance`) matter only to the renderer. Colours are
RGB, 0-255. Nothing here computes.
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


OBSTACLE_KINDS = ("person", "box", "vehicle", "tree", "crane")


@dataclass(frozen=True)
class Obstacle:
    """An upright object: foot point on the ground (GCS) and height (m); `kind` sets its look.

    Kinds (see OBSTACLE_KINDS; others render as "box"): "person" and "box"/"vehicle" are
    cuboids `width_m` across by `length_m` along `azimuth_deg` (0: as wide as long); "tree" is a
    trunk with a round crown `width_m` across whose top is at `height_m`; "crane" is a tower
    crane whose lattice mast `width_m` wide reaches `height_m`, with a jib `jib_m` long
    (0: 0.9 x height) towards `azimuth_deg`. Azimuths turn clockwise from GCS +y seen from
    above, like pan.
    """

    name: str
    foot_gcs: tuple[float, float, float]
    height_m: float
    kind: str = "person"
    width_m: float = 0.5
    length_m: float = 0.0
    azimuth_deg: float = 0.0
    jib_m: float = 0.0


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
    diameter_m: float = 0.03  # as rendered (a 220 kV conductor is 2.5-3.5 cm thick)


@dataclass(frozen=True)
class Ridge:
    """Distant terrain: a hill crest standing in the vertical plane y = distance_m (GCS, m).

    The crest height varies smoothly along x about `crest_m` by up to `relief_m`, with
    features about `wavelength_m` long; its shape comes from `seed`. It hides everything behind
    it, so a crest above the cameras' height closes the ground plane's horizon.
    """

    name: str
    distance_m: float
    crest_m: float
    relief_m: float = 10.0
    wavelength_m: float = 400.0
    seed: int = 0
    color_rgb: tuple[int, int, int] = (84, 104, 80)


@dataclass(frozen=True)
class Appearance:
    """How the renderer paints the site: textures, colours, light, optics and sensor noise."""

    seed: int = 0  # ground and crown textures
    texture_scale_m: float = 1.0  # multiplies every ground texture length
    grass_rgb: tuple[int, int, int] = (98, 112, 64)
    soil_rgb: tuple[int, int, int] = (132, 112, 84)
    sky_horizon_rgb: tuple[int, int, int] = (206, 216, 226)
    sky_zenith_rgb: tuple[int, int, int] = (104, 142, 200)
    haze_m: float = 4000.0  # distance at which colours are 63 % the horizon sky's
    sun_azimuth_deg: float = 140.0  # clockwise from GCS +y
    sun_elevation_deg: float = 40.0
    pole_radius_m: float = 0.03
    pole_rgb: tuple[int, int, int] = (60, 40, 36)
    marker_radius_m: float = 0.04  # white bands centred on the surveyed marker points
    marker_band_m: float = 0.12
    marker_rgb: tuple[int, int, int] = (246, 246, 246)
    blur_px: float = 0.6  # Gaussian sigma of the lens's point spread, pixels
    noise_sigma: float = 2.0  # sensor noise per channel, grey levels (per frame, with an rng)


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
    ridges: tuple[Ridge, ...] = ()
    appearance: Appearance = Appearance()
    description: str = ""
    extras: dict[str, Any] = field(default_factory=dict)


def build_dataclass(tp: Any, value: Any) -> Any:
    """Parsed JSON as the annotated type (dataclasses, tuples); ValueError on unknown keys."""
    origin = get_origin(tp)
    if is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, dict):
            raise ValueError(f"{tp.__name__}: expected an object, got {type(value).__name__}")
        hints = get_type_hints(tp)
        known = {f.name for f in fields(tp)}
        unknown = set(value) - known
        if unknown:
            raise ValueError(f"{tp.__name__}: unknown keys {sorted(unknown)}")
        return tp(**{k: build_dataclass(hints[k], v) for k, v in value.items()})
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(build_dataclass(args[0], v) for v in value)
        if len(args) != len(value):
            raise ValueError(f"expected {len(args)} values, got {len(value)}")
        return tuple(build_dataclass(a, v) for a, v in zip(args, value, strict=True))
    if tp is float:
        return float(value)
    if tp is int:
        return int(value)
    return value


def scene_from_dict(data: dict[str, Any]) -> Scene:
    """A Scene from its JSON form; ValueError names an unknown or malformed key."""
    scene: Scene = build_dataclass(Scene, data)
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
