"""A whole surveillance rig on loopback for cycle tests and the cycle benchmark.

The simulated demo pair (`sim.cameras.SimulatedPair`) driven by the production adapters (ONVIF
for the left dome, ISAPI for the right), production RTSP readers and pair grabber, a migrated
SQLite database under a data directory, the scene's conductors and the 220 kV thresholds.
`Rig.calibrate` makes an active calibration the way production does: both domes to their
preset, the pose each landed at, a pole survey seen from there, `calibrate_survey`, reference
frames grabbed at that pose, stored and activated through `storage.calibrations`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from net_support import free_base_port
from towerwatch.capture.pair import FramePair, PairGrabber
from towerwatch.capture.rtsp_reader import RtspReader, StreamState
from towerwatch.config.models import ThresholdsConfig, ViewConfig, default_threshold_tree
from towerwatch.devices.base import PTZCamera, PTZPosition
from towerwatch.devices.isapi import IsapiCamera
from towerwatch.devices.onvif import OnvifPTZCamera
from towerwatch.devices.verify import wait_for_preset
from towerwatch.fileio import write_atomic
from towerwatch.formats.calibration_file import calibration_to_dict
from towerwatch.geometry.calibrate import calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, depth_m, project, rays_gcs
from towerwatch.geometry.conductor import Catenary
from towerwatch.geometry.survey import Survey, SurveyPoint
from towerwatch.monitoring.cycle import CycleParams, ViewContext
from towerwatch.monitoring.detector import Detector, FlaggedPoints
from towerwatch.sim.cameras import SimulatedPair
from towerwatch.sim.observe import pole_markers
from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render_objects import _crane, _Projector
from towerwatch.sim.scene import Obstacle, Scene, load_scene
from towerwatch.storage import calibrations as calibration_store
from towerwatch.storage.engine import make_engine, make_session_factory
from towerwatch.storage.migrate import upgrade

VIEW = "span1"
PRESET = "1"
SIDES = ("left", "right")
# Long read timeouts: the sim paints the first frame at each new pose in 1.3 s on an idle
# machine and several times that on two busy cores, and sends nothing meanwhile. Short
# reconnect backoff, so a dropped stream comes back fast.
READER_OPTIONS: dict[str, float] = {
    "open_timeout_s": 10.0,
    "read_timeout_s": 20.0,
    "stall_after_s": 15.0,
    "frozen_after_s": 30.0,
    "backoff_min_s": 0.2,
    "backoff_max_s": 1.0,
}
# Cycle parameters for the sim: its heads report the pose at once, so a short settle is enough.
FAST = CycleParams(settle_s=0.3, poll_s=0.1, move_timeout_s=10.0, grab_timeout_s=20.0)


def conductors_of(scene: Scene) -> tuple[Catenary, ...]:
    """The scene's phases as catenaries (GCS)."""
    return tuple(Catenary.from_sag(c.name, c.A_gcs, c.B_gcs, c.sag_m) for c in scene.conductors)


def survey_from(
    scene: Scene, cams: dict[str, Camera], rng: np.random.Generator, sigma_px: float = 0.3
) -> Survey:
    """The scene's pole survey as clicked in images of cameras `cams` (noisy pixels)."""
    w, h = scene.image_size
    points = []
    for mid, pole, X in pole_markers(scene):
        uv: dict[str, tuple[float, float] | None] = {}
        for side in SIDES:
            cam = cams[side]
            p = project(cam, X[None])[0] + rng.normal(0.0, sigma_px, 2)
            inside = depth_m(cam, X[None])[0] > 0 and 0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1
            uv[side] = (float(p[0]), float(p[1])) if inside else None
        xyz = (float(X[0]), float(X[1]), float(X[2]))
        points.append(SurveyPoint(mid, xyz, uv["left"], uv["right"], pole))
    return Survey(scene.image_size, tuple(points))


class _Recorder(_Projector):
    """A projector that keeps the 3-D geometry the renderer would draw (nothing is drawn)."""

    def __init__(self, cam: Camera) -> None:
        super().__init__(cam)
        self.segments: list[tuple[np.ndarray, np.ndarray, float]] = []
        self.faces: list[np.ndarray] = []

    def segment(self, A: Any, B: Any, radius_m: float, colour: Any) -> None:  # noqa: ARG002
        self.segments.append((np.asarray(A, float), np.asarray(B, float), float(radius_m)))

    def polygon(self, X_gcs: Any, colour: Any, textured: bool = False) -> None:  # noqa: ARG002
        self.faces.append(np.asarray(X_gcs, float))


def crane_geometry(crane: Obstacle, cam: Camera) -> _Recorder:
    """The crane's members (cylinders) and faces visible from `cam`, exactly as rendered."""
    rec = _Recorder(cam)
    _crane(rec, crane, np.ones(3, np.float32), np.array([0.0, 0.0, 1.0]))
    return rec


def _ray_segment(C: np.ndarray, d: np.ndarray, A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(distance, ray parameter) of the closest approach of ray C + t d to segment A-B."""
    u = B - A
    w = C - A
    a, b, c = float(u @ u), float(u @ d), float(u @ w)
    denom = a - b * b  # |d| = 1
    s = 0.0 if denom < 1e-12 else float(np.clip((c - b * float(d @ w)) / denom, 0.0, 1.0))
    q = A + s * u
    t = float((q - C) @ d)
    return float(np.linalg.norm(C + t * d - q)), t


def _ray_face(C: np.ndarray, d: np.ndarray, quad: np.ndarray) -> tuple[float, float]:
    """(distance outside the convex face, ray parameter) where the ray meets its plane."""
    n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
    n /= np.linalg.norm(n)
    if abs(float(n @ d)) < 1e-9:
        return np.inf, np.inf
    t = float(n @ (quad[0] - C)) / float(n @ d)
    P = C + t * d
    outside = 0.0
    centre = quad.mean(axis=0)
    for i in range(len(quad)):
        e = quad[(i + 1) % len(quad)] - quad[i]
        out_dir = np.cross(e, n)
        out_dir /= np.linalg.norm(out_dir)
        if float(out_dir @ (centre - quad[i])) > 0:
            out_dir = -out_dir
        outside = max(outside, float(out_dir @ (P - quad[i])))
    return outside, t


def ray_hit(
    cam: Camera, uv: tuple[float, float], geometry: _Recorder, tol_m: float = 0.1
) -> tuple[np.ndarray, float]:
    """The GCS point pixel uv sees on the geometry, and how far the ray passes from it (m).

    The nearest hit within tol_m (members are cylinders, faces convex polygons); else the
    place the ray passes closest to the geometry.
    """
    C = cam.center_gcs
    d = rays_gcs(cam, [uv])[0]
    found = [
        (dist - r, t) for A, B, r in geometry.segments for dist, t in [_ray_segment(C, d, A, B)]
    ]
    found += [_ray_face(C, d, quad) for quad in geometry.faces]
    hits = [t for miss, t in found if miss <= tol_m and t > 0]
    if hits:
        return C + min(hits) * d, 0.0
    miss, t = min(found)
    return C + t * d, miss


def stands_in_scene(
    scene: Scene, X: np.ndarray, sigma_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> bool:
    """X (GCS) is on something standing in the scene, an obstacle or a calibration pole,
    within 2.5 m plus 3 sigma (a far point's range sigma runs to metres)."""
    margin_m = 2.5 + 3.0 * max(sigma_m)
    for o in scene.obstacles:
        if np.hypot(*(X[:2] - o.foot_gcs[:2])) <= o.width_m / 2 + margin_m:
            if X[2] <= o.foot_gcs[2] + o.height_m + margin_m:
                return True
    poles = [(x, y) for x in scene.poles.x_m for y in scene.poles.y_m]
    poles += [(c.foot_gcs[0], c.foot_gcs[1]) for c in scene.check_poles]
    top = max(scene.poles.marker_heights_m, default=0.0) + margin_m
    return any(np.hypot(X[0] - x, X[1] - y) <= margin_m and X[2] <= top for x, y in poles)


@dataclass
class Calibrated:
    """An activated calibration and the true cameras at the pose it was made at."""

    id: int
    true_cameras: dict[str, Camera]
    poses: dict[str, PTZPosition]


SIM_LANDING_SIGMA_DEG = 0.03  # sim.ptz_model.SimulatedPTZ's default


@dataclass
class Rig:
    """Everything a view's cycles need, on the simulated pair.

    `pair` is the in-process SimulatedPair (fault switches, true head poses); None when the
    sim runs in another process with exact landings (the benchmark), where a head's true
    pose is its preset's.
    """

    pair: SimulatedPair | None
    scene: Scene
    cameras: dict[str, PTZCamera]
    readers: dict[str, RtspReader]
    grabber: PairGrabber
    data_dir: Path
    database_url: str
    view: ViewConfig
    flagged: FlaggedPoints
    conductors: tuple[Catenary, ...]
    thresholds: ThresholdsConfig
    closers: list[object] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.engine = make_engine(self.database_url)
        self.session_factory = make_session_factory(self.engine)

    def context(
        self, detectors: Sequence[Detector] | None = None, params: CycleParams = FAST
    ) -> ViewContext:
        """A ViewContext of the rig's view (default detectors: the flagged points only)."""
        return ViewContext(
            view=self.view,
            cameras=self.cameras,
            grabber=self.grabber,
            conductors=self.conductors,
            thresholds=self.thresholds,
            detectors=list(detectors) if detectors is not None else [self.flagged],
            session_factory=self.session_factory,
            data_dir=self.data_dir,
            params=params,
        )

    @property
    def sim(self) -> SimulatedPair:
        """The in-process simulated pair (fault switches, obstacles)."""
        assert self.pair is not None, "the sim runs in another process"
        return self.pair

    def set_landing_sigma(self, sigma_deg: float) -> None:
        """How far preset landings scatter: the sim's 0.03 deg (a new pose, and a 1-3 s first
        frame, per goto) or 0 (every goto lands on the preset and frames come from the
        renderer's per-pose cache). The sim has no public knob: this sets the heads' field."""
        for cam in self.sim.cameras.values():
            cam.ptz._sigma = sigma_deg

    def spec(self, side: str) -> Any:
        """The scene's CameraSpec of a side."""
        return self.scene.left if side == "left" else self.scene.right

    def preset_pose(self, side: str) -> PTZPosition:
        """The pose the dome's preset was stored at."""
        if self.pair is None:
            return preset_position(self.spec(side))
        return self.pair.cameras[side].ptz.presets()[0].position

    def true_pose(self, side: str) -> PTZPosition:
        """Where the dome's head really points now."""
        if self.pair is None:
            return self.preset_pose(side)  # exact landings, the head is at rest on its preset
        return self.pair.cameras[side].ptz.position()

    def wait_streaming(self, timeout_s: float = 20.0) -> None:
        """Block until both readers stream (after a fault was switched off)."""
        for side, reader in self.readers.items():
            if not reader.wait_state({StreamState.STREAMING}, timeout_s):
                raise RuntimeError(f"{side} reader not streaming: {reader.health()}")

    def goto_and_settle(self) -> float:
        """Both domes to the preset; the monotonic time both had settled."""
        for cam in self.cameras.values():
            cam.goto_preset(PRESET)
        for side, cam in self.cameras.items():
            wait_for_preset(
                cam,
                self.preset_pose(side),
                tolerance_deg=0.5,
                settle_s=0.3,
                timeout_s=20,
                poll_s=0.1,
            )
        return time.monotonic()

    def flush_frames(self) -> None:
        """Back to the preset, then wait out any frame the sim was still painting at an old
        pose: its renderer may take seconds for a new pose, and such a frame arrives after
        the head settled (a latency real cameras keep well below the settle time)."""
        first = self.grabber.grab_pair(self.goto_and_settle())
        self.grabber.grab_pair(max(first.left.t_mono, first.right.t_mono) + 1e-3)

    def calibrate(self, seed: int = 0) -> Calibrated:
        """Calibrate the view where the domes land now, grab references, store and activate."""
        self.wait_streaming()
        settled = self.goto_and_settle()
        true_pose = {side: self.true_pose(side) for side in SIDES}
        cams = {side: camera_at(self.spec(side), true_pose[side]) for side in SIDES}
        cal = calibrate_survey(survey_from(self.scene, cams, np.random.default_rng(seed)))
        return self.activate(cal, self.grabber.grab_pair(settled), cams)

    def activate(
        self, cal: StereoCalibration, frames: FramePair, true_cameras: dict[str, Camera]
    ) -> Calibrated:
        """Store `cal` with `frames` as its references, at the poses the domes report now,
        and activate it."""
        reported = {side: cam.status().position for side, cam in self.cameras.items()}
        true_pose = {side: self.true_pose(side) for side in SIDES}
        now = datetime.now(UTC)
        rms = [v for v in cal.rms_px().values() if v is not None]
        with self.session_factory() as session:
            row = calibration_store.add_calibration(
                session, VIEW, calibration_to_dict(cal), cal.method, max(rms), "test", now
            )
            paths = {}
            for side, frame in (("left", frames.left), ("right", frames.right)):
                ok, buf = cv2.imencode(".png", frame.image)
                assert ok
                paths[side] = f"calibrations/cal-{row.id}.{side}.png"
                write_atomic(self.data_dir / paths[side], buf.tobytes())
            poses = {
                side: {"pan_deg": p.pan_deg, "tilt_deg": p.tilt_deg, "zoom": p.zoom}
                for side, p in reported.items()
            }
            calibration_store.activate_calibration(
                session,
                row.id,
                ptz_poses=poses,
                reference_left_path=paths["left"],
                reference_right_path=paths["right"],
                who="test",
                at=now,
            )
            session.commit()
            return Calibrated(row.id, true_cameras, true_pose)

    def stop(self) -> None:
        """Stop readers, adapters and the simulated pair."""
        for reader in self.readers.values():
            reader.stop()
        for cam in self.cameras.values():
            close = getattr(cam, "close", None)
            if close is not None:
                close()
        self.engine.dispose()
        if self.pair is not None:
            self.pair.stop()


def build_rig(
    ends: dict[str, Any],
    data_dir: Path,
    scene: Scene,
    pair: SimulatedPair | None = None,
    database_url: str | None = None,
) -> Rig:
    """Adapters, readers, grabber and a migrated database for the cameras of a ready line."""
    host, port = ends["left"]["onvif"].split("/")[2].split(":")
    left, right = ends["left"], ends["right"]
    cameras: dict[str, PTZCamera] = {
        "left": OnvifPTZCamera("left", host, int(port), left["username"], left["password"]),
        "right": IsapiCamera("right", right["isapi"], right["username"], right["password"]),
    }
    readers = {
        side: RtspReader(
            side,
            ends[side]["rtsp"],
            username=ends[side]["username"],
            password=ends[side]["password"],
            **READER_OPTIONS,  # type: ignore[arg-type]
        ).start()
        for side in SIDES
    }
    grabber = PairGrabber(readers["left"], readers["right"], max_skew_s=0.1, timeout_s=20.0)
    data_dir.mkdir(parents=True, exist_ok=True)
    url = database_url or f"sqlite:///{data_dir / 'towerwatch.sqlite3'}"
    upgrade(url)
    view = ViewConfig(
        name=VIEW,
        left_preset_id=PRESET,
        right_preset_id=PRESET,
        corridor_near_m=20.0,
        corridor_far_m=400.0,
    )
    return Rig(
        pair=pair,
        scene=scene,
        cameras=cameras,
        readers=readers,
        grabber=grabber,
        data_dir=data_dir,
        database_url=url,
        view=view,
        flagged=FlaggedPoints(VIEW),
        conductors=conductors_of(scene),
        thresholds=ThresholdsConfig(**default_threshold_tree(220)),
    )


def start_rig(
    data_dir: Path,
    scene: Scene | None = None,
    fps: float = 10.0,
    database_url: str | None = None,
    jpeg_quality: int = 85,
) -> Rig:
    """Start the simulated pair in this process, and a rig on it under data_dir."""
    scene = scene or load_scene("demo")
    pair = SimulatedPair(scene, base_port=free_base_port(), fps=fps, jpeg_quality=jpeg_quality)
    pair.start()
    try:
        return build_rig(pair.ready_line()["cameras"], data_dir, scene, pair, database_url)
    except BaseException:
        pair.stop()
        raise
