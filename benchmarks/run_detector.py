"""StereoDetector on rendered demo frames: speed, recall, false alarms, top-point error.

    .venv/bin/python benchmarks/run_detector.py [--parts abcdr] [--fa-seconds 180]
        [--fa-real-cycles 300] [--fa-real-seconds S] [--fa-real-seed 7] [--out FILE]

(a) Speed: `StereoDetector.detect` per 1920x1080 pair (the learned ground cached, as in
    the daemon) on the busiest demo frame (trees, poles, the crane driven in) and on a clear
    frame, beside a bare cv2.StereoSGBM call on the same rectified half-size region with the
    same disparity count, in the same run; medians. A bare full-size SGBM over the whole
    frame (the naive alternative) is timed too.
(b) Recall: seeded placements of a crane or a tree whose true least clearance (from the
    rendered geometry) is inside the 220 kV warning distance of its class; detected = a
    measured point (after `measure_candidates`, i.e. refined and triangulated) within 2 m of
    the object with a measured clearance inside that warning distance.
(c) False alarms: clear-corridor frames (no obstacles) with fresh sensor noise at four
    poses (home and three drifts of a few hundredths of a degree), as many cycles as
    --fa-seconds allow; a false alarm = a cycle with any measured candidate.
(r) False alarms on a realistic clear corridor (the issue's target): edge trees beyond the
    reporting distance and shrubs, all swaying per cycle; each dome lands off its preset as
    the simulated PTZ does and is re-registered against its reference as in the daemon;
    frames and references through JPEG; sensor noise. A false alarm = a cycle in which a
    measured point gets a severity from the rules; phantoms (measured points whose sight
    misses every plant) and cycles with any measured point are counted too. Stops after
    --fa-real-cycles or --fa-real-seconds, whichever comes first. See `report_real`.
(d) Top point of a 20 m crane 40-120 m away after triangulation: the demo view at zoom 3
    cannot see a 20 m top nearer than ~170 m (its view ends 2.4 deg above the horizon), so a
    wider variant of the demo view is used (zoom 1.5, tilt 0.5 deg down, corridor 30-200 m);
    errors against the rendered apex (the members' radius puts the drawn top ~0.06 m above
    the nominal height, ignored here) and the clearance error of the measured top point.
Progress on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.stats import beta

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from towerwatch.capture.pair import FramePair  # noqa: E402
from towerwatch.capture.registration import (  # noqa: E402
    CameraMoved,
    ReferenceFrame,
    ViewObscured,
    reregister,
)
from towerwatch.capture.rtsp_reader import Frame  # noqa: E402
from towerwatch.config.models import ThresholdsConfig, default_threshold_tree  # noqa: E402
from towerwatch.devices.base import PTZPosition  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration  # noqa: E402
from towerwatch.geometry.camera import Camera, project, rays_gcs  # noqa: E402
from towerwatch.geometry.conductor import Catenary, nearest_clearance  # noqa: E402
from towerwatch.monitoring.detector import Candidate, DetectionInput  # noqa: E402
from towerwatch.monitoring.measure import Measured, depth_range_m, measure_candidates  # noqa: E402
from towerwatch.monitoring.rules import decide_object  # noqa: E402
from towerwatch.monitoring.stereo_detector import (  # noqa: E402
    FrameRefused,
    StereoDetector,
    StereoParams,
)
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer, _Lru  # noqa: E402
from towerwatch.sim.scene import Obstacle, PoleGrid, Scene, load_scene  # noqa: E402
from towerwatch.vision.dense import (  # noqa: E402
    DenseParams,
    _roi_maps,
    _warp,
    num_disparities,
    rectify,
    reduce,
    sgbm_matcher,
)
from towerwatch.vision.epipolar import MatchParams  # noqa: E402

Array = NDArray[np.float64]
Image = NDArray[np.uint8]
SIDES = ("left", "right")
LIMITS = default_threshold_tree(220)
WARN_M = {k: LIMITS[k]["warning"]["clearance_3d_m"] for k in ("crane", "tree")}
ON_OBJECT_M = 2.0
REACH_PX = 4.0  # a measured top this close beside a member takes that member's point as truth


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def clear(scene: Scene) -> Scene:
    """The scene without obstacles and calibration poles: the clear corridor."""
    return dataclasses.replace(scene, obstacles=(), check_poles=(), poles=PoleGrid((), ()))


def conductors_of(scene: Scene) -> list[Catenary]:
    return [Catenary.from_sag(c.name, c.A_gcs, c.B_gcs, c.sag_m) for c in scene.conductors]


def cams_of(scene: Scene, drift: tuple[float, float] = (0.0, 0.0)) -> dict[str, Camera]:
    out = {}
    for k, s in enumerate(SIDES):
        spec = getattr(scene, s)
        home = preset_position(spec)
        sign = 1.0 if k == 0 else -0.8
        pose = PTZPosition(
            home.pan_deg + sign * drift[0], home.tilt_deg + sign * drift[1], home.zoom
        )
        out[s] = camera_at(spec, pose)
    return out


def render(r: Renderer, cams: dict[str, Camera], seed: int) -> dict[str, Image]:
    return {s: r.render(cams[s], np.random.default_rng([seed, k])) for k, s in enumerate(SIDES)}


def make_input(
    refs: dict[str, ReferenceFrame],
    images: dict[str, Image],
    cams: dict[str, Camera],
    corridor: tuple[float, float],
) -> DetectionInput:
    now = datetime.now(UTC)
    frames = {s: Frame(images[s], 1.0, now, 1, s) for s in SIDES}
    cal = StereoCalibration((1920, 1080), cams["left"], cams["right"])
    R_delta = {s: cams[s].R @ refs[s].camera.R.T for s in SIDES}
    return DetectionInput(
        "bench", FramePair(frames["left"], frames["right"], 0.0), cal, refs, R_delta, *corridor
    )


def measure(
    inp: DetectionInput, cands: list[Candidate], conductors: list[Catenary]
) -> list[Measured]:
    m, _ = measure_candidates(
        cands,
        inp.pair.left.image,
        inp.pair.right.image,
        inp.calibration,
        conductors,
        depth_range_m(inp.corridor_near_m, inp.corridor_far_m),
        corridor_m=(inp.corridor_near_m, inp.corridor_far_m),
    )
    return m


# --- truth of the rendered objects --------------------------------------------------------


def crane_members(ob: Obstacle) -> list[tuple[Array, Array, float]]:
    """(a, b, radius) of every lattice member, as sim/render_objects.py draws the crane."""
    foot = np.asarray(ob.foot_gcs, dtype=np.float64)
    w = max(ob.width_m, 0.3)
    top = ob.height_m - w
    jib = ob.jib_m if ob.jib_m > 0 else 0.9 * ob.height_m
    az = math.radians(ob.azimuth_deg)
    fwd = np.array([math.sin(az), math.cos(az), 0.0])
    side = np.array([math.cos(az), -math.sin(az), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    r = max(0.04 * w, 0.03)
    out: list[tuple[Array, Array, float]] = []
    corners = [
        foot + (sx * side + sy * fwd) * (w / 2) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    n_panels = max(1, round(top / w))
    for k in range(4):
        pk, qk = corners[k], corners[(k + 1) % 4]
        out.append((pk, pk + top * z, 1.3 * r))
        for i in range(n_panels):
            z0, z1 = top * i / n_panels, top * (i + 1) / n_panels
            out.append((pk + z1 * z, qk + z1 * z, r))
            a, b = (pk + z0 * z, qk + z1 * z) if i % 2 == 0 else (qk + z0 * z, pk + z1 * z)
            out.append((a, b, r))
    head = foot + top * z
    apex = head + (ob.height_m - top) * z
    for c in corners:
        out.append((c + top * z, apex, r))
    for length, sign in ((jib, 1.0), (0.3 * jib, -1.0)):
        n_j = max(1, round(length / w))
        lo = [head + sx * side * (w / 2.0) for sx in (-1.0, 1.0)]
        hi = head + 0.8 * w * z
        end = sign * length * fwd
        for base in lo:
            out.append((base, base + end, 1.2 * r))
        out.append((hi, hi + end * 0.98, 1.2 * r))
        for i in range(n_j):
            f0, f1 = sign * length * i / n_j * fwd, sign * length * (i + 1) / n_j * fwd
            for base in lo:
                out.append((base + f0, hi + f1, r))
            out.append((lo[0] + f1, lo[1] + f1, r))
    out.append((apex, head + 0.8 * w * z + 0.7 * jib * fwd, 0.6 * r))
    out.append((apex, head + 0.8 * w * z - 0.3 * jib * fwd, 0.6 * r))
    trolley = head + 0.6 * jib * fwd
    out.append((trolley, trolley - max(0.55 * top, 1.0) * z, 0.02))
    return out


def crane_boxes(ob: Obstacle, step_m: float = 0.25) -> Array:
    """Surface samples (N, 3) of the crane's ballast, cab and hook block (upright cuboids)."""
    foot = np.asarray(ob.foot_gcs, dtype=np.float64)
    w = max(ob.width_m, 0.3)
    top = ob.height_m - w
    jib = ob.jib_m if ob.jib_m > 0 else 0.9 * ob.height_m
    az = math.radians(ob.azimuth_deg)
    fwd = np.array([math.sin(az), math.cos(az), 0.0])
    side = np.array([math.cos(az), -math.sin(az), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    head = foot + top * z
    hook = head + 0.6 * jib * fwd - max(0.55 * top, 1.0) * z
    boxes = [
        (head - 0.3 * jib * 0.85 * fwd - 1.6 * z, 1.4 * w, 2.0, 1.6),
        (head + (w / 2 + 0.6) * side - 1.8 * z, 1.2, 1.6, 1.6),
        (hook - 0.5 * z, 0.5, 0.5, 0.5),
    ]
    pts = []
    for base, width, length, height in boxes:
        a = np.arange(-0.5, 0.5 + 1e-9, step_m / max(width, length, height))
        g = np.stack(np.meshgrid(a, a, a + 0.5, indexing="ij"), axis=-1).reshape(-1, 3)
        pts.append(
            base + g[:, :1] * width * side + g[:, 1:2] * length * fwd + g[:, 2:] * height * z
        )
    return np.vstack(pts)


def samples(segments: list[tuple[Array, Array]], step_m: float = 0.25) -> Array:
    pts = []
    for a, b in segments:
        n = max(int(np.linalg.norm(b - a) / step_m), 1) + 1
        pts.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.vstack(pts)


def true_point_on_ray(
    cam: Camera, uv: tuple[float, float], ob: Obstacle
) -> tuple[Array, float] | None:
    """(point, pixels off) of the measured pixel's truth on the crane, or None.

    Where the pixel's ray first passes within a member's radius and 1.5 px of its axis
    (pixels off 0); else, for a pixel just beside the silhouette (a top snapped to the sky
    edge), the point of the member that passes nearest the ray within REACH_PX, with the
    pixels between the ray and that member's outline.
    """
    C = cam.center_gcs
    d = rays_gcs(cam, np.array([uv]))[0]
    best: tuple[float, Array] | None = None
    nearest: tuple[float, Array] | None = None
    for a, b, r in crane_members(ob):
        e = b - a
        # closest approach between the ray C + s d and the segment a + t e
        A = np.array([[d @ d, -(d @ e)], [-(d @ e), e @ e]])
        rhs = np.array([(a - C) @ d, -((a - C) @ e)])
        try:
            s_ray, t_seg = np.linalg.solve(A, rhs)
        except np.linalg.LinAlgError:
            continue
        t_seg = float(np.clip(t_seg, 0.0, 1.0))
        q = a + t_seg * e
        s_ray = float((q - C) @ d)
        if s_ray <= 0:
            continue
        gap = float(np.linalg.norm(C + s_ray * d - q))
        px_m = s_ray / cam.focal_px  # a pixel at that range
        if gap <= r + 1.5 * px_m and (best is None or s_ray < best[0]):
            best = (s_ray, C + s_ray * d)
        off_px = max(gap - r, 0.0) / px_m
        if off_px <= REACH_PX and (nearest is None or off_px < nearest[0]):
            nearest = (off_px, q)
    if best is not None:
        return best[1], 0.0
    return None if nearest is None else (nearest[1], nearest[0])


def distance_to_object(X: Array, ob: Obstacle) -> float:
    if ob.kind == "crane":
        segs = [(a, b) for a, b, _ in crane_members(ob)]
        pts = np.vstack([samples(segs, 0.2), crane_boxes(ob)])
        return float(np.min(np.linalg.norm(pts - X, axis=1)))
    centre = np.asarray(ob.foot_gcs) + [0.0, 0.0, ob.height_m - ob.width_m / 2]
    trunk = np.linalg.norm(X[:2] - centre[:2]) if X[2] < centre[2] else math.inf
    return float(min(abs(np.linalg.norm(X - centre) - ob.width_m / 2), trunk))


def true_clearance(ob: Obstacle, conductors: list[Catenary]) -> float:
    if ob.kind == "crane":
        segs = [(a, b) for a, b, _ in crane_members(ob)]
        pts = np.vstack([samples(segs, 0.5), crane_boxes(ob, 0.5)])
        return min(nearest_clearance(conductors, p).distance_m for p in pts)
    centre = np.asarray(ob.foot_gcs) + [0.0, 0.0, ob.height_m - ob.width_m / 2]
    return max(nearest_clearance(conductors, centre).distance_m - ob.width_m / 2, 0.0)


# --- (a) speed ------------------------------------------------------------------------------


def bench_speed(demo: Scene, reps: int) -> dict[str, object]:
    cams = cams_of(demo)
    base = Renderer(clear(demo))
    refs_img = render(base, cams, 0)
    refs = {s: ReferenceFrame(s, cams[s], refs_img[s]) for s in SIDES}
    crane = dataclasses.replace(
        next(o for o in demo.obstacles if o.name == "crane"), foot_gcs=(-24.0, 250.0, 0.0)
    )
    busy = base.with_scene(dataclasses.replace(demo, obstacles=(*demo.obstacles[:-1], crane)))
    frames = {"busy": render(busy, cams, 1), "clear": render(base, cams, 2)}
    det = StereoDetector(conductors_of(demo))
    corridor = (60.0, 400.0)
    t0 = time.perf_counter()
    det.ground_for(make_input(refs, frames["clear"], cams, corridor))
    ground_s = time.perf_counter() - t0
    p = DenseParams()
    rect = rectify(cams["left"], cams["right"], (1920, 1080), p.scale)
    n_disp = num_disparities(rect, 60.0 * 0.9)
    out: dict[str, object] = {"ground_s": ground_s, "n_disp": n_disp}
    for name, imgs in frames.items():
        inp = make_input(refs, imgs, cams, corridor)
        det.detect(inp)  # warm-up
        total, sgbm_in, bare, stages = [], [], [], []
        # the detector's own rectified region (with its left extension) and disparity count
        assert det.last_region_px is not None
        u0, v0, u1, v1 = det.last_region_px
        wide = (u0 - n_disp, v0, u1, v1)
        left_r, _ = _warp(
            reduce(imgs["left"], rect),
            _roi_maps(rect.K_left, rect.left.dist, rect.R1, rect.K_rect, wide),
            p.block_px,
        )
        right_r, _ = _warp(
            reduce(imgs["right"], rect),
            _roi_maps(rect.K_right, rect.right.dist, rect.R2, rect.K_rect, wide),
            p.block_px,
        )
        w, h = u1 - u0, v1 - v0
        matcher = sgbm_matcher(p, n_disp)
        for _ in range(reps):
            t = time.perf_counter()
            cands = det.detect(inp)
            total.append(time.perf_counter() - t)
            sgbm_in.append(det.last_timings_s["sgbm"])
            stages.append(dict(det.last_timings_s))
            t = time.perf_counter()
            matcher.compute(left_r, right_r)
            bare.append(time.perf_counter() - t)
        out[name] = {
            "total": statistics.median(total),
            "sgbm_in": statistics.median(sgbm_in),
            "bare": statistics.median(bare),
            "stages": {k: statistics.median(s[k] for s in stages) for k in stages[0]},
            "candidates": len(cands),
            "objects": len(det.last_objects),
            "region": (w, h),
        }
        log(f"speed {name}: {out[name]}")
    # the naive alternative: full size, whole frame, disparities to the near end
    rect1 = rectify(cams["left"], cams["right"], (1920, 1080), 1.0)
    n1 = num_disparities(rect1, 60.0 * 0.9)
    g1 = [cv2.cvtColor(frames["busy"][s], cv2.COLOR_BGR2GRAY) for s in SIDES]
    m1 = sgbm_matcher(DenseParams(scale=1.0), n1)
    full = []
    for _ in range(max(2, reps // 3)):
        t = time.perf_counter()
        m1.compute(g1[0], g1[1])
        full.append(time.perf_counter() - t)
    out["full_size"] = {"s": statistics.median(full), "n_disp": n1}
    return out


# --- (b) recall -----------------------------------------------------------------------------


def placements(demo: Scene, conductors: list[Catenary], n: int, seed: int) -> list[Obstacle]:
    """Seeded cranes and trees inside the warning distance with their tops in view."""
    rng = np.random.default_rng(seed)
    crane0 = next(o for o in demo.obstacles if o.name == "crane")
    out: list[Obstacle] = []
    tries = 0
    while len(out) < n and tries < 4000:
        tries += 1
        if len(out) % 2 == 0:
            y = rng.uniform(170.0, 330.0)
            h_max = 13.0 + math.tan(math.radians(2.2)) * y  # top inside the view
            ob = dataclasses.replace(
                crane0,
                name=f"crane{len(out)}",
                foot_gcs=(float(rng.uniform(-22.0, 14.0)), float(y), 0.0),
                height_m=float(rng.uniform(18.0, h_max)),
                jib_m=float(rng.uniform(16.0, 24.0)),
                azimuth_deg=float(rng.uniform(0.0, 360.0)),
            )
        else:
            w = float(rng.uniform(5.0, 8.0))
            ob = Obstacle(
                f"tree{len(out)}",
                (float(rng.uniform(-12.0, 12.0)), float(rng.uniform(110.0, 340.0)), 0.0),
                float(rng.uniform(9.0, 16.0)),
                kind="tree",
                width_m=w,
            )
        if true_clearance(ob, conductors) < WARN_M[ob.kind]:
            out.append(ob)
    return out


def bench_recall(demo: Scene, n: int) -> dict[str, object]:
    cams = cams_of(demo)
    base = Renderer(clear(demo))
    refs_img = render(base, cams, 0)
    refs = {s: ReferenceFrame(s, cams[s], refs_img[s]) for s in SIDES}
    cond = conductors_of(demo)
    det = StereoDetector(cond)
    rows = []
    for k, ob in enumerate(placements(demo, cond, n, seed=11)):
        imgs = render(base.with_scene(dataclasses.replace(clear(demo), obstacles=(ob,))), cams, k)
        inp = make_input(refs, imgs, cams, (60.0, 400.0))
        cands = det.detect(inp)
        meas = measure(inp, cands, cond)
        on = [m for m in meas if distance_to_object(np.asarray(m.obj.X_gcs), ob) < ON_OBJECT_M]
        got = min((m.obj.clearance.distance_m for m in on), default=math.inf)
        truth = true_clearance(ob, cond)
        rows.append(
            {
                "kind": ob.kind,
                "truth": truth,
                "measured": got,
                "found": bool(on),
                "warned": got < WARN_M[ob.kind],
                "off": len(meas) - len(on),
            }
        )
        log(f"recall {k}: {ob.kind} at {ob.foot_gcs[:2]} true {truth:.2f} m, got {got:.2f} m")
    return {"rows": rows}


# --- (c) false alarms -----------------------------------------------------------------------


def bench_false_alarms(demo: Scene, seconds: float) -> dict[str, object]:
    home = cams_of(demo)
    base = Renderer(clear(demo), cache_size=16)
    refs_img = render(base, home, 0)
    refs = {s: ReferenceFrame(s, home[s], refs_img[s]) for s in SIDES}
    cond = conductors_of(demo)
    det = StereoDetector(cond)
    poses = [cams_of(demo, d) for d in ((0, 0), (0.04, -0.02), (-0.03, 0.03), (0.05, 0.04))]
    for cams in poses:
        render(base, cams, 0)  # paint each pose once
    cycles = alarms = with_candidates = refused = 0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        cams = poses[cycles % len(poses)]
        inp = make_input(refs, render(base, cams, 1000 + cycles), cams, (60.0, 400.0))
        cycles += 1
        try:
            cands = det.detect(inp)
        except ValueError:
            refused += 1
            continue
        if cands:
            with_candidates += 1
            alarms += bool(measure(inp, cands, cond))
    log(f"false alarms: {alarms} in {cycles} cycles ({with_candidates} with candidates)")
    return {"cycles": cycles, "alarms": alarms, "with_candidates": with_candidates,
            "refused": refused}  # fmt: skip


# --- (r) false alarms, realistic: codec, pointing error, swaying vegetation -----------------

LANDING_SIGMA_DEG = 0.03  # sim.ptz_model.SimulatedPTZ's default spread of a preset landing
JPEG_QUALITY = 75  # coarser than the simulated RTSP stream's 85 (sim/rtsp_server.py)
H264_KBPS = 4096  # a DS-2DE4220IW-D main stream's default bit rate at 1080p25
H264_CLIP = 5  # frames encoded per picture: an I-frame, then P-frames; the last is used
H264_EXTRA_NOISE = 1.0  # fresh sensor noise per clip frame, grey levels (on the render's 2)
POSE_POOL = 20  # exactly rendered landings per dome (a new pose costs ~1-2.5 s to paint)
CLEAR_MARGIN_M = 0.5  # edge trees stand this far beyond the detector's reporting distance
SIGHT_M = 1.0  # a measured point whose line of sight passes this near a plant looks at it


@dataclass(frozen=True)
class Plant:
    """A tree or shrub of the realistic clear corridor and how far its crown top sways."""

    ob: Obstacle
    sway_m: float  # amplitude of the crown top's displacement in the strongest gust
    role: str  # "edge tree" (beside the corridor) or "shrub" (in it, below the 2 m threshold)


def vegetation(conductors: list[Catenary], seed: int) -> list[Plant]:
    """Seeded trees lining the corridor beyond the reporting distance and shrubs in it.

    A tree nearer than `StereoParams.max_clearance_m` (20 m) to a conductor is a real object
    the detector reports and measures, so the edge trees stand farther than that even at full
    sway (plus CLEAR_MARGIN_M), and nothing stands within the 15 m protection zone: any alarm
    is then a false one. The shrubs (0.8-1.5 m) stand in the corridor below the detector's
    2 m object threshold.
    """
    rng = np.random.default_rng([seed, 1])
    limit = StereoParams().max_clearance_m + CLEAR_MARGIN_M
    out: list[Plant] = []
    for k, y in enumerate(np.arange(112.0, 345.0, 18.0)):
        side = 1.0 if k % 2 == 0 else -1.0
        h = float(rng.uniform(8.0, 16.0))
        w = float(rng.uniform(5.0, 8.0))
        sway = float(rng.uniform(0.15, 0.45))
        x = side * float(rng.uniform(24.0, 30.0))
        y_m = float(y + rng.uniform(-5.0, 5.0))
        ob = Obstacle(f"E{k}", (x, y_m, 0.0), h, kind="tree", width_m=w)
        while true_clearance(ob, conductors) - sway < limit:  # pushed out until clear
            ob = dataclasses.replace(ob, foot_gcs=(ob.foot_gcs[0] + side, y_m, 0.0))
        out.append(Plant(ob, sway, "edge tree"))
    for k in range(8):
        h = float(rng.uniform(0.8, 1.5))
        foot = (float(rng.uniform(-12.0, 12.0)), float(rng.uniform(110.0, 340.0)), 0.0)
        ob = Obstacle(f"S{k}", foot, h, kind="tree", width_m=float(rng.uniform(0.8, h)))
        out.append(Plant(ob, float(rng.uniform(0.03, 0.08)), "shrub"))
    return out


def swayed(plants: list[Plant], wind_az_deg: float, rng: np.random.Generator) -> list[Obstacle]:
    """The plants in this cycle's gust: each shifted along the wind by its own phase.

    The whole plant shifts by the crown top's displacement (Obstacle has no lean), so the
    trunk's foot moves too: harsher than a real tree, whose foot stays put.
    """
    gust = float(rng.uniform(0.3, 1.0))
    az = math.radians(wind_az_deg + rng.normal(0.0, 20.0))
    along = np.array([math.sin(az), math.cos(az)])
    across = np.array([math.cos(az), -math.sin(az)])
    out = []
    for p in plants:
        d = p.sway_m * gust * (rng.uniform(-1.0, 1.0) * along + 0.3 * rng.normal() * across)
        x, y, z = p.ob.foot_gcs
        out.append(dataclasses.replace(p.ob, foot_gcs=(x + float(d[0]), y + float(d[1]), z)))
    return out


def codec(image: Image, quality: int = JPEG_QUALITY) -> Image:
    """A JPEG round trip: 8x8 DCT blocking and ringing, as a stream adds; 0: none."""
    if quality <= 0:
        return image
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return np.asarray(cv2.imdecode(buf, cv2.IMREAD_COLOR), dtype=np.uint8)


def ffmpeg_exe() -> str:
    """The system ffmpeg (the Makefile's system-deps installs it), with libx264, or exit."""
    exe = shutil.which("ffmpeg")
    if exe is None:
        sys.exit("--fa-real-codec h264 needs ffmpeg with libx264 on PATH (make system-deps)")
    return exe


def h264(image: Image, kbps: int, seed: list[int]) -> Image:
    """An H.264 stream's picture of a still scene: the last of H264_CLIP frames (the image with
    fresh sensor noise each, H264_EXTRA_NOISE grey levels) through libx264 at a constant kbps,
    1080p25, one I-frame then P-frames (no B-frames), as a dome's main stream sends; decoded
    back with ffmpeg. A P-frame of a noisy still scene is what a grab takes mid-GOP: the noise
    is partly frozen from earlier frames, partly coded coarsely, blocks of 4-16 px."""
    h, w = image.shape[:2]
    rng = np.random.default_rng(seed)
    clip = [
        np.clip(image + rng.normal(0.0, H264_EXTRA_NOISE, image.shape), 0, 255).astype(np.uint8)
        for _ in range(H264_CLIP)
    ]
    exe = ffmpeg_exe()
    # 4:2:0 conversions by OpenCV (BT.601, rounded) both ways: ffmpeg's own swscale path
    # darkened the picture by 1.4-2.8 grey levels even with a lossless encode
    yuv = b"".join(cv2.cvtColor(f, cv2.COLOR_BGR2YUV_I420).tobytes() for f in clip)
    raw = ["-f", "rawvideo", "-pix_fmt", "yuv420p", "-s", f"{w}x{h}", "-r", "25"]
    enc = subprocess.run(
        [exe, "-v", "error", *raw, "-i", "pipe:0", "-c:v", "libx264", "-preset", "veryfast",
         "-profile:v", "main", "-bf", "0", "-g", "50",
         "-b:v", f"{kbps}k", "-maxrate", f"{kbps}k", "-bufsize", f"{2 * kbps}k",
         "-f", "h264", "pipe:1"],
        input=yuv, capture_output=True, check=True,
    )  # fmt: skip
    dec = subprocess.run(
        [exe, "-v", "error", "-f", "h264", "-i", "pipe:0", "-f", "rawvideo", "-pix_fmt",
         "yuv420p", "pipe:1"],
        input=enc.stdout, capture_output=True, check=True,
    )  # fmt: skip
    frames = np.frombuffer(dec.stdout, np.uint8).reshape(-1, h * 3 // 2, w)
    if len(frames) != H264_CLIP:
        raise RuntimeError(f"h264 round trip gave {len(frames)} frames, not {H264_CLIP}")
    return np.asarray(cv2.cvtColor(frames[-1], cv2.COLOR_YUV2BGR_I420), dtype=np.uint8)


def landings(scene: Scene, rng: np.random.Generator) -> dict[str, list[Camera]]:
    """POSE_POOL true cameras per dome, each landing off its preset by N(0, sigma) per axis."""
    out: dict[str, list[Camera]] = {}
    for s in SIDES:
        spec = getattr(scene, s)
        home = preset_position(spec)
        e = rng.normal(0.0, LANDING_SIGMA_DEG, (POSE_POOL, 2))
        out[s] = [
            camera_at(spec, PTZPosition(home.pan_deg + a, home.tilt_deg + b, home.zoom))
            for a, b in e
        ]
    return out


def angle_deg(R_a: Array, R_b: Array) -> float:
    """Angle of the rotation between two camera rotations, degrees."""
    c = (np.trace(R_a @ R_b.T) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def sight_of(C_gcs: Array, X_gcs: Array, plants: list[Obstacle]) -> tuple[str, float]:
    """The plant nearest the line of sight C -> X and by how much that sight misses it (m).

    A point measured on a plant at a wrong range (a far crown's depth scatters by metres)
    still looks at it; a point whose sight misses every plant shows nothing that is there.
    """
    d = (X_gcs - C_gcs) / np.linalg.norm(X_gcs - C_gcs)
    best = ("", math.inf)
    for ob in plants:
        r = ob.width_m / 2
        foot = np.asarray(ob.foot_gcs, dtype=np.float64)
        centre = foot + [0.0, 0.0, max(ob.height_m - r, r)]
        trunk = foot + np.linspace(0.0, 1.0, 20)[:, None] * (centre - foot)
        P = np.vstack([centre, trunk]) - C_gcs
        off = np.linalg.norm(P - (P @ d)[:, None] * d, axis=1)
        miss = float(
            max(min(off[0] - r, float(np.min(off[1:])) - max(0.06 * ob.width_m, 0.08)), 0.0)
        )
        if miss < best[1]:
            best = (ob.name, miss)
    return best


def bench_false_alarms_real(
    demo: Scene,
    max_cycles: int,
    seconds: float,
    seed: int,
    jpeg: int = JPEG_QUALITY,
    true_pose: bool = False,
    still: bool = False,
    h264_kbps: int = 0,
) -> dict[str, object]:
    """Clear-corridor cycles as the daemon sees them: see `report_real`.

    `h264_kbps` > 0: frames and references go through H.264 at that rate (`h264`) instead of
    JPEG. For finding causes: `jpeg` 0 skips the codec, `true_pose` gives the detector the true
    cameras instead of the registered ones, `still` keeps the plants at rest.
    """

    def through_codec(image: Image, key: list[int]) -> Image:
        return h264(image, h264_kbps, key) if h264_kbps > 0 else codec(image, jpeg)

    scene = clear(demo)
    cond = conductors_of(demo)
    plants = vegetation(cond, seed)
    rest = dataclasses.replace(scene, obstacles=tuple(p.ob for p in plants))
    base = Renderer(rest)
    # every pooled landing's background stays cached (the renderer keeps 4; each is 25 MB)
    base._shared.backgrounds = _Lru(2 * POSE_POOL + 2)
    home = cams_of(rest)
    refs = {
        s: ReferenceFrame(
            s,
            home[s],
            through_codec(base.render(home[s], np.random.default_rng([seed, 0, k])), [seed, 0, k]),
        )
        for k, s in enumerate(SIDES)
    }
    pool = landings(rest, np.random.default_rng([seed, 2]))
    t = time.perf_counter()
    for s in SIDES:
        for cam in pool[s]:
            base.static_frame(cam)
    log(f"fa-real: {len(plants)} plants, {2 * POSE_POOL} landings painted in "
        f"{time.perf_counter() - t:.0f} s")  # fmt: skip
    in_view = sum(
        bool(0 <= uv[0] < 1920 and 0 <= uv[1] < 1080)
        for p in plants
        for uv in project(home["left"], [[*p.ob.foot_gcs[:2], p.ob.height_m - p.ob.width_m / 2]])
    )
    thresholds = ThresholdsConfig(**default_threshold_tree(220))
    det = StereoDetector(cond)
    wind_az = float(np.random.default_rng([seed, 3]).uniform(0.0, 360.0))
    counts = dict.fromkeys(
        ("cycles", "alarms", "phantoms", "measured", "with_candidates", "camera_moved"), 0
    )
    per_plant: dict[str, list[tuple[int, float, float]]] = {}
    moved_log: list[tuple[int, list[tuple[str, str, float]]]] = []
    cycle_s: list[float] = []
    refused: dict[str, int] = {}
    events: list[dict[str, object]] = []
    stage_s: dict[str, list[float]] = {
        k: [] for k in ("cycle", "render", "codec", "registration", "detect", "measure")
    }
    reg_err_px: list[float] = []
    landing_deg: list[float] = []
    t_start = time.perf_counter()
    codec_pool = ThreadPoolExecutor(len(SIDES), thread_name_prefix="codec")
    while counts["cycles"] < max_cycles and time.perf_counter() - t_start < seconds:
        c = counts["cycles"]
        counts["cycles"] += 1
        rng = np.random.default_rng([seed, 4, c])
        t0 = time.perf_counter()
        k_pose = {s: int(i) for s, i in zip(SIDES, rng.integers(POSE_POOL, size=2), strict=True)}
        cams = {s: pool[s][k_pose[s]] for s in SIDES}
        now_plants = swayed(plants, wind_az, rng)
        if still:
            now_plants = [p.ob for p in plants]
        r = base.with_scene(dataclasses.replace(rest, obstacles=tuple(now_plants)))
        raw = {s: r.render(cams[s], rng) for s in SIDES}
        t1 = time.perf_counter()
        # the two domes' encodes are separate ffmpeg processes: run them side by side
        jobs = {
            s: codec_pool.submit(through_codec, raw[s], [seed, 4, c, k])
            for k, s in enumerate(SIDES)
        }
        imgs = {s: job.result() for s, job in jobs.items()}
        t2 = time.perf_counter()
        regs, moved = {}, []
        for s in () if true_pose else SIDES:  # as the daemon: each camera re-registered
            try:
                regs[s] = reregister(refs[s], imgs[s])
            except CameraMoved as exc:
                moved.append((s, exc.reason, exc.residual_px))
            except ViewObscured as exc:  # not a device alarm in the daemon, but nothing measured
                moved.append((s, f"obscured: {exc.reason}", math.nan))
        # refused: the daemon measures nothing (a camera_moved device alarm, or a
        # not_measured cycle when obscured); both are counted here as camera_moved
        if moved:
            counts["camera_moved"] += 1
            moved_log.append((c, moved))
            cycle_s.append(time.perf_counter() - t0)
            continue
        t3 = time.perf_counter()
        now = datetime.now(UTC)
        frames = {s: Frame(imgs[s], 1.0, now, 1, s) for s in SIDES}
        if true_pose:  # ablation: the true cameras, registration skipped
            cal = StereoCalibration((1920, 1080), cams["left"], cams["right"])
            R_delta = {s: cams[s].R @ home[s].R.T for s in SIDES}
        else:
            cal = StereoCalibration((1920, 1080), regs["left"].camera, regs["right"].camera)
            R_delta = {s: regs[s].registration.R_delta for s in SIDES}
        for s in SIDES:
            landing_deg.append(angle_deg(cams[s].R, home[s].R))
            f = float(cams[s].K[0, 0])
            reg_err_px.append(math.radians(angle_deg(cal.camera(s).R, cams[s].R)) * f)
        inp = DetectionInput(
            "bench", FramePair(frames["left"], frames["right"], 0.0), cal, refs, R_delta,
            60.0, 400.0,
        )  # fmt: skip
        try:
            cands = det.detect(inp)
        except FrameRefused as exc:
            refused[exc.reason] = refused.get(exc.reason, 0) + 1
            cycle_s.append(time.perf_counter() - t0)
            continue
        t4 = time.perf_counter()
        meas = measure(inp, cands, cond) if cands else []
        t5 = time.perf_counter()
        for k, v in zip(
            stage_s, (t5 - t0, t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True
        ):
            stage_s[k].append(v)
        cycle_s.append(t5 - t0)
        counts["with_candidates"] += bool(cands)
        counts["measured"] += bool(meas)
        alarm = phantom = False
        C_left = cal.left.center_gcs
        for m in meas:
            X = np.asarray(m.obj.X_gcs)
            name, miss_m = sight_of(C_left, X, now_plants)
            verdict = decide_object("bench", m.obj, thresholds)
            severity = getattr(verdict, "severity", "refused")
            ev = {
                "cycle": c,
                "X_gcs": tuple(round(float(v), 2) for v in X),
                "class": m.obj.object_class,
                "clearance_m": m.obj.clearance.distance_m,
                "plant": name,
                "sight_miss_m": miss_m,
                "off_m": distance_to_object(X, next(o for o in now_plants if o.name == name)),
                "severity": severity,
            }
            agg = per_plant.setdefault(name if miss_m <= SIGHT_M else "none", [])
            agg.append((c, ev["clearance_m"], ev["off_m"]))
            alarm |= severity not in (None, "refused")
            phantom |= miss_m > SIGHT_M
            if (severity not in (None, "refused") or miss_m > SIGHT_M) and len(events) < 200:
                events.append(ev)
                log(f"fa-real FALSE ALARM or phantom, cycle {c}: {ev}")
        counts["alarms"] += alarm
        counts["phantoms"] += phantom
        if counts["cycles"] % 25 == 0:
            el = time.perf_counter() - t_start
            log(f"fa-real {counts['cycles']} cycles in {el:.0f} s "
                f"({el / counts['cycles']:.2f} s/cycle): {counts['alarms']} false alarms, "
                f"{counts['phantoms']} with phantoms, {counts['measured']} measured, "
                f"{counts['with_candidates']} with candidates, {counts['camera_moved']} "
                f"camera moved, refused {refused}")  # fmt: skip
    codec_pool.shutdown()
    elapsed = time.perf_counter() - t_start
    log(f"fa-real: {counts} refused {refused} in {elapsed:.0f} s")
    return {
        **counts,
        "refused": refused,
        "events": events,
        "per_plant": per_plant,
        "moved": moved_log,
        "cycle_s": statistics.median(cycle_s) if cycle_s else math.nan,
        "seconds": elapsed,
        "seed": seed,
        "plants": plants,
        "in_view": in_view,
        "wind_az_deg": wind_az,
        "stage_s": {k: statistics.median(v) if v else math.nan for k, v in stage_s.items()},
        "reg_err_px": reg_err_px,
        "landing_deg": landing_deg,
    }


# --- (d) near crane tops ----------------------------------------------------------------------


def wide_view(demo: Scene) -> Scene:
    """The demo pair at zoom 1.5, tilted 0.5 deg down: a 20 m top is in view from 40 m."""
    out = {}
    for s in SIDES:
        spec = getattr(demo, s)
        out[s] = dataclasses.replace(spec, focal_px=spec.focal_px / 2, zoom=1.5, tilt_deg=0.5)
    return dataclasses.replace(clear(demo), left=out["left"], right=out["right"])


def bench_near_tops(demo: Scene) -> dict[str, object]:
    scene = wide_view(demo)
    cams = cams_of(scene)
    base = Renderer(scene)
    refs_img = render(base, cams, 0)
    refs = {s: ReferenceFrame(s, cams[s], refs_img[s]) for s in SIDES}
    cond = conductors_of(scene)
    det = StereoDetector(cond)
    crane0 = next(o for o in demo.obstacles if o.name == "crane")
    rng = np.random.default_rng(5)
    rows = []
    k = 0
    for y in (40.0, 60.0, 80.0, 100.0, 120.0):
        for x in (-10.0, -2.0, 8.0):
            ob = dataclasses.replace(
                crane0, foot_gcs=(x, y, 0.0), height_m=20.0, jib_m=18.0,
                azimuth_deg=float(rng.uniform(0, 360)),
            )  # fmt: skip
            imgs = render(base.with_scene(dataclasses.replace(scene, obstacles=(ob,))), cams, k)
            k += 1
            inp = make_input(refs, imgs, cams, (30.0, 200.0))
            meas = measure(inp, det.detect(inp), cond)
            on = [m for m in meas if distance_to_object(np.asarray(m.obj.X_gcs), ob) < 2.0]
            if not on:
                rows.append({"y": y, "x": x, "found": False})
                log(f"near top {x, y}: not measured")
                continue
            top = max(on, key=lambda m: m.obj.X_gcs[2])
            X = np.asarray(top.obj.X_gcs)
            hit = true_point_on_ray(inp.calibration.left, top.uv_left, ob)
            row = {"y": y, "x": x, "found": True, "top_z": float(X[2]), "on_ray": hit is not None}
            if hit is not None:
                truth, row["off_px"] = hit
                row["dz"] = float(X[2] - truth[2])
                row["dX"] = float(np.linalg.norm(X - truth))
                row["dclr"] = (
                    top.obj.clearance.distance_m - nearest_clearance(cond, truth).distance_m
                )
                row["true_z"] = float(truth[2])
            rows.append(row)
            log(f"near top {x, y}: {row}")
    return {"rows": rows}


# --- (s) sigma on far lattices ---------------------------------------------------------------


def bench_sigma(demo: Scene, n: int) -> dict[str, object]:
    """Refined points on (b)'s cranes: true error against sigma, without and with the matcher's
    residual scaling (`MatchParams.residual_sigma`, off in the daemon)."""
    cams = cams_of(demo)
    base = Renderer(clear(demo))
    refs_img = render(base, cams, 0)
    refs = {s: ReferenceFrame(s, cams[s], refs_img[s]) for s in SIDES}
    cond = conductors_of(demo)
    dets = {
        "noise only (daemon)": StereoDetector(cond),
        "residual-scaled": StereoDetector(
            cond, StereoParams(match=MatchParams(residual_sigma=True))
        ),
    }
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in dets}
    for k, ob in enumerate(placements(demo, cond, n, seed=11)):
        if ob.kind != "crane":
            continue
        imgs = render(base.with_scene(dataclasses.replace(clear(demo), obstacles=(ob,))), cams, k)
        inp = make_input(refs, imgs, cams, (60.0, 400.0))
        for name, det in dets.items():
            for m in measure(inp, det.detect(inp), cond):
                hit = true_point_on_ray(inp.calibration.left, m.uv_left, ob)
                if m.candidate.uv_right is None or hit is None:
                    continue
                X = np.asarray(m.obj.X_gcs)
                rows[name].append(
                    {
                        "y": float(ob.foot_gcs[1]),
                        "err_m": float(np.linalg.norm(X - hit[0])),
                        "sigma_m": float(np.linalg.norm(m.sigma_gcs_m)),
                        "dclr_m": m.obj.clearance.distance_m
                        - nearest_clearance(cond, hit[0]).distance_m,
                        "sigma_clr_m": m.obj.clearance.sigma_distance_m,
                        "sigma_px": m.sigma_px,
                    }
                )
        log(f"sigma: placement {k} done")
    return {"rows": rows}


def report_sigma(sig: dict) -> str:
    lines = [
        "**(s) Sigma of refined points on far lattices** (`benchmarks/run_detector.py --parts s`): "
        "the refined points of (b)'s cranes (170-330 m), truth as in (d). 3-D: distance to "
        "the true point against the norm of the point's GCS sigma; clearance: measured minus "
        "the true point's clearance against the clearance sigma.",
        "",
        "| sigma | points | 3-D error median / p90 (m) | 3-D sigma median (m) | RMS error/sigma 3-D "
        "| within 3 sigma | clearance error median (m) | clearance sigma median (m) "
        "| RMS error/sigma clearance | within 3 sigma | sigma_px median |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rows in sig["rows"].items():
        if not rows:
            lines.append(f"| {name} | 0 | | | | | | | | | |")
            continue
        e = np.array([r["err_m"] for r in rows])
        s3 = np.array([r["sigma_m"] for r in rows])
        dc = np.abs(np.array([r["dclr_m"] for r in rows]))
        sc = np.maximum(np.array([r["sigma_clr_m"] for r in rows]), 1e-6)
        z3, zc = e / s3, dc / sc
        lines.append(
            f"| {name} | {len(rows)} | {np.median(e):.2f} / {np.percentile(e, 90):.2f} | "
            f"{np.median(s3):.2f} | {np.sqrt(np.mean(z3**2)):.2f} | {np.mean(z3 <= 3):.0%} | "
            f"{np.median(dc):.2f} | {np.median(sc):.2f} | {np.sqrt(np.mean(zc**2)):.2f} | "
            f"{np.mean(zc <= 3):.0%} | {np.median([r['sigma_px'] for r in rows]):.2f} |"
        )
    return "\n".join(lines) + "\n"


# --- report -----------------------------------------------------------------------------------


LIMITS = (
    "**Known limits** (seen in these runs): a crane jib's thin lattice (2-3 px at 300 m) against "
    "the textured far hills is below the half-size dense pass's resolution, so the jib tip "
    "beyond a conductor crossing may be missed and the least clearance measured too large "
    "(warned, but at a "
    "lower severity than the truth deserves); a periodic lattice can be matched a period off "
    "(at 300 m one pixel of disparity is 9 m of range), giving measured points off the object "
    "(counted above) and, rarely, a ghost object in front of the crane, which the detector "
    "drops when it floats (farther background or the sky right below it) and no standing "
    "object within 12 m whose top is at most 1.5 m below it holds it up; "
    "flat roofs seen from above measure ~0.25 m high at 150 m (the window spans the slanted "
    "roof). Zero false alarms in N clear cycles bounds the rate below 3/N at 95 %: ~3000 "
    "cycles are needed to show 1 per 1000."
)


def pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q)) if v else math.nan


def report(speed: dict, recall: dict, fa: dict, near: dict, args: argparse.Namespace) -> str:
    busy, clr = speed["busy"], speed["clear"]
    ratio_b = busy["total"] / busy["bare"]
    ratio_c = clr["total"] / clr["bare"]
    rr = recall["rows"]
    found = sum(r["found"] for r in rr)
    warned = sum(r["warned"] for r in rr)
    errs = [r["measured"] - r["truth"] for r in rr if r["found"]]
    fa_rate = fa["alarms"] / max(fa["cycles"], 1)
    bound = 3.0 / max(fa["cycles"], 1)
    nr = [r for r in near["rows"] if r["found"] and r["on_ray"]]
    dz = [r["dz"] for r in nr]
    dclr = [abs(r["dclr"]) for r in nr]
    top_err = [r["top_z"] - 20.0 for r in near["rows"] if r["found"]]
    st = busy["stages"]
    lines = [
        "## Stereo detector: speed, recall, false alarms, top-point error (issue 5, part 3)",
        "",
        f"Machine: {machine()}; 1-minute load average {args.load[0]:.1f} before the run and "
        f"{os.getloadavg()[0]:.1f} after (the machine is shared: timings are noisy; the ratio "
        "is taken in the same run). `benchmarks/run_detector.py "
        f"--fa-seconds {args.fa_seconds:.0f} --reps {args.reps}`. Rendered demo frames "
        "(1920x1080, sensor noise 2 grey levels), references of the clear corridor.",
        "",
        "| Target | Measured | Met |",
        "|---|---|---|",
        f"| detection ≤ 1.0 s per 1920x1080 pair on 2 cores | {busy['total']:.2f} s on the "
        f"busiest demo frame ({busy['objects']} objects, {busy['candidates']} candidates), "
        f"{clr['total']:.2f} s clear (medians of {args.reps}) | "
        f"{'yes' if busy['total'] <= 1.0 else 'no'} |",
        f"| ratio to a bare StereoSGBM on the same region | {ratio_b:.1f}x busy, "
        f"{ratio_c:.1f}x clear (bare SGBM {busy['bare']:.3f} s, half size "
        f"{busy['region'][0]}x{busy['region'][1]} + {speed['n_disp']} px, "
        f"{speed['n_disp']} disparities) | - |",
        f"| recall inside the warning distance ≥ 95 % | {100 * warned / max(len(rr), 1):.0f} % "
        f"warned ({warned}/{len(rr)}), {100 * found / max(len(rr), 1):.0f} % measured on the "
        f"object | {'yes' if warned >= 0.95 * len(rr) else 'no'} |",
        f"| false alarms ≤ 1 per 1000 clear cycles | {fa['alarms']} in {fa['cycles']} cycles "
        f"({1000 * fa_rate:.1f} per 1000; 95 % upper bound {1000 * bound:.1f} per 1000 when 0) |"
        f" {'yes' if fa['alarms'] == 0 and bound <= 0.001 else ('not shown' if fa['alarms'] == 0 else 'no')} |",
        f"| clearance error of a 20 m crane top 40-120 m away ≤ 0.15 m | absolute error of the "
        f"measured top point: median {pct(dclr, 50):.3f} m, p95 {pct(dclr, 95):.3f} m, max "
        f"{max(dclr, default=math.nan):.3f} m ({len(nr)} of {len(near['rows'])} placements); "
        f"highest measured point minus 20 m: median {pct(top_err, 50):+.2f} m, p5 "
        f"{pct(top_err, 5):+.2f} m | {'yes' if dclr and pct(dclr, 95) <= 0.15 else 'no'} |",
        "",
        "**(a) Time per pair**, median seconds (busy frame): "
        + ", ".join(f"{k} {v:.3f}" for k, v in st.items() if k != "ground")
        + f"; the ground model is learned once per reference pair ({speed['ground_s']:.2f} s) "
        f"and cached. A bare full-size StereoSGBM over the whole frame "
        f"({speed['full_size']['n_disp']} disparities) takes {speed['full_size']['s']:.2f} s: "
        "the half-size dense pass with full-size refinement of a few points is the cheaper way.",
        "",
        f"**(b) Recall**: {len(rr)} seeded placements (cranes 18-24 m with random jibs, "
        "trees 9-16 m) with true least clearance inside the 220 kV warning distance "
        f"(crane {WARN_M['crane']:.0f} m, tree {WARN_M['tree']:.0f} m); measured minus true "
        f"least clearance: median {pct(errs, 50):+.2f} m, p5 {pct(errs, 5):+.2f} m, "
        f"p95 {pct(errs, 95):+.2f} m (positive: the least clearance point was not measured or "
        f"measured farther). Measured points off the object: "
        f"{sum(r['off'] for r in rr)}.",
        "",
        "| kind | true least clearance (m) | measured (m) | warned |",
        "|---|---|---|---|",
    ]
    for r in rr:
        lines.append(
            f"| {r['kind']} | {r['truth']:.2f} | {r['measured']:.2f} | {'yes' if r['warned'] else 'NO'} |"
        )
    lines += [
        "",
        f"**(c) False alarms**: {fa['cycles']} clear cycles in {args.fa_seconds:.0f} s at four "
        f"poses; {fa['with_candidates']} cycles gave candidates, {fa['alarms']} a measured "
        f"point (a false alarm), {fa['refused']} refused.",
        "",
        "**(d) 20 m crane tops 40-120 m away** (wide variant of the demo view, zoom 1.5, "
        "corridor 30-200 m). Truth of a measured point: where its left pixel's ray first meets "
        "a rendered crane member (painted far to near in pieces of at most 1 m); for a pixel "
        f"just beside the outline (within {REACH_PX:.0f} px: a top snapped to the sky edge), the "
        "point of the member nearest its ray. dz and dX: measured minus that point; clearance error: "
        "clearance of the measured point minus that of the true point; top: the highest "
        "measured point of the crane (the rendered apex stands at 20 m + a member radius, "
        f"~0.06 m). dz median {pct(dz, 50):+.3f} m (p5 {pct(dz, 5):+.3f}, p95 "
        f"{pct(dz, 95):+.3f}); absolute clearance error median {pct(dclr, 50):.3f} m, p95 "
        f"{pct(dclr, 95):.3f} m.",
        "",
        "| y (m) | x (m) | top z (m) | true z at its pixel (m) | pixel off the outline (px) "
        "| dz (m) | dX (m) | clearance error (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in near["rows"]:
        if not r["found"]:
            lines.append(f"| {r['y']:.0f} | {r['x']:.0f} | not measured | | | | | |")
        elif not r["on_ray"]:
            lines.append(
                f"| {r['y']:.0f} | {r['x']:.0f} | {r['top_z']:.2f} | ray misses the crane | | | | |"
            )
        else:
            lines.append(
                f"| {r['y']:.0f} | {r['x']:.0f} | {r['top_z']:.2f} | {r['true_z']:.2f} | "
                f"{r['off_px']:.1f} | {r['dz']:+.3f} | {r['dX']:.2f} | {r['dclr']:+.3f} |"
            )
    lines += ["", LIMITS]
    return "\n".join(lines) + "\n"


def upper_95(n_events: int, n: int) -> float:
    """One-sided 95 % upper bound of a rate from n_events in n trials (Clopper-Pearson)."""
    if n <= 0:
        return math.nan
    if n_events >= n:
        return 1.0
    return float(beta.ppf(0.95, n_events + 1, n - n_events))  # 3/n (rule of three) at 0


def report_real(fa: dict, args: argparse.Namespace) -> str:
    """The realistic false-alarm section."""
    n = fa["cycles"]
    judged = n - fa["camera_moved"] - sum(fa["refused"].values())
    false = fa["camera_moved"] + fa["alarms"]  # disjoint: a moved cycle measures nothing
    bound = upper_95(false, n)
    bound_cl = upper_95(fa["alarms"], judged)
    bound_ph = upper_95(fa["phantoms"], judged)
    st = fa["stage_s"]
    trees = [p for p in fa["plants"] if p.role == "edge tree"]
    shrubs = [p for p in fa["plants"] if p.role == "shrub"]
    cond = conductors_of(load_scene("demo"))
    clear_m = min(true_clearance(p.ob, cond) - p.sway_m for p in trees)
    reg = fa["reg_err_px"]
    rate = 1000 * false / max(n, 1)
    met = "yes" if bound <= 0.001 else ("not shown" if rate <= 1.0 else "no")
    sides = [s for _, m in fa["moved"] for s, _, _ in m]
    resid = [r for _, m in fa["moved"] for _, _, r in m if math.isfinite(r)]
    reasons: dict[str, int] = {}
    for _, m in fa["moved"]:
        for _, why, _ in m:
            key = re.sub(r"\d+(\.\d+)?", "#", why)  # one key per kind of refusal
            reasons[key] = reasons.get(key, 0) + 1
    severities: dict[str, int] = {}
    for e in fa["events"]:
        severities[str(e["severity"])] = severities.get(str(e["severity"]), 0) + 1
    cmd = (
        "`nice -n 10 .venv/bin/python benchmarks/run_detector.py --parts r "
        f"--fa-real-cycles {args.fa_real_cycles} --fa-real-seed {fa['seed']}"
        + (
            f" --fa-real-seconds {args.fa_real_seconds:.0f}"
            if math.isfinite(args.fa_real_seconds)
            else ""
        )
        + (f" --fa-real-jpeg {args.fa_real_jpeg}" if args.fa_real_jpeg != JPEG_QUALITY else "")
        + (f" --fa-real-h264-kbps {args.fa_real_h264_kbps}" if args.fa_real_h264_kbps else "")
        + (" --fa-real-true-pose" if args.fa_real_true_pose else "")
        + (" --fa-real-still" if args.fa_real_still else "")
        + "`"
    )
    lines = [
        "## Stereo detector: false alarms on a realistic clear corridor (issue 5)",
        "",
        f"Machine: {machine()}; 1-minute load average {args.load[0]:.1f} before the run and "
        f"{os.getloadavg()[0]:.1f} after (shared machine). {cmd}.",
        "",
        "| Target | Measured | Met |",
        "|---|---|---|",
        f"| ≤ 1 false alarm per 1000 clear cycles with sensor noise, codec artefacts, PTZ "
        f"pointing error and moving vegetation | {false} of {n} cycles raised an alarm "
        f"({rate:.1f} per 1000; one-sided 95 % upper bound {1000 * bound:.1f} per 1000): "
        f"{fa['camera_moved']} camera_moved device alarms, {fa['alarms']} clearance alarms "
        f"| {met} |",
        "",
        f"**Counts.** Cycles run: {n} in {fa['seconds']:.0f} s, median {fa['cycle_s']:.2f} s "
        f"per cycle (a measured cycle: render {st['render']:.2f}, codec {st['codec']:.3f}, "
        f"registration {st['registration']:.2f}, detection {st['detect']:.2f}, measurement "
        f"{st['measure']:.3f}, total {st['cycle']:.2f}).",
        f"- camera_moved (registration refused, so the daemon raises a camera_moved device "
        f"alarm, warning, and measures nothing): **{fa['camera_moved']} cycles** "
        f"(left {sides.count('left')}, right {sides.count('right')}; reasons "
        f"{reasons or 'none'}; refused residual median {pct(resid, 50):.2f} px, max "
        f"{max(resid, default=math.nan):.2f} px against the 0.5 px limit);",
        f"- frames refused by the detector (not measured, no alarm): {fa['refused'] or 0}; "
        f"judged by the detector: {judged};",
        f"- clearance false alarms (a measured point the rules give a severity; nothing in "
        f"this corridor is within the 15 m protection zone): **{fa['alarms']} cycles** of "
        f"{judged} judged ({1000 * fa['alarms'] / max(judged, 1):.1f} per 1000, one-sided 95 % "
        f"upper bound {1000 * bound_cl:.1f}); measured points by severity (listed below): "
        f"{severities or 'none'};",
        f"- cycles with a measured point whose line of sight misses every plant by more than "
        f"{SIGHT_M:.0f} m (a phantom, alarm or not): {fa['phantoms']} (one-sided 95 % upper "
        f"bound {1000 * bound_ph:.2f} per 1000);",
        f"- cycles with any measured candidate (the criterion of (c)): {fa['measured']}; "
        f"with candidates: {fa['with_candidates']}. Measured points by what they look at:",
    ]
    for name, rows in sorted(fa["per_plant"].items(), key=lambda kv: -len(kv[1])):
        cyc = len({r[0] for r in rows})
        clr = [r[1] for r in rows]
        off = [r[2] for r in rows]
        what = "nothing (phantom)" if name == "none" else name
        if name != "none":
            ob = next(p.ob for p in fa["plants"] if p.ob.name == name)
            what += (
                f" ({ob.foot_gcs[0]:+.0f}, {ob.foot_gcs[1]:.0f}) m, {ob.height_m:.0f} m high, "
                f"true clearance {true_clearance(ob, cond):.1f} m at rest"
            )
        lines.append(
            f"  - {what}: {len(rows)} points in {cyc} cycles, measured clearance "
            f"{min(clr):.1f}-{max(clr):.1f} m (median {statistics.median(clr):.1f}), 3-D "
            f"distance from the plant median {statistics.median(off):.1f} m, max "
            f"{max(off):.1f} m" + (";" if name == "none" else " (a far crown's range scatters);")
        )
    if not fa["per_plant"]:
        lines.append("  - none;")
    lines += [
        "",
        f"**Set-up** (seed {fa['seed']}; each cycle's draws come from "
        "`numpy.random.default_rng([seed, 4, cycle])`):",
        f"- scene: the demo corridor without its obstacles and poles, plus {len(trees)} edge "
        f"trees 8-16 m high lining both sides 112-340 m out and {len(shrubs)} shrubs "
        f"0.8-1.5 m high in the corridor (below the detector's 2 m object threshold); "
        f"{fa['in_view']} of the {len(fa['plants'])} crowns are in the left view. Each edge "
        f"tree stands at least {clear_m:.1f} m from every conductor even at full sway: a "
        f"tree within the detector's reporting distance "
        f"({StereoParams().max_clearance_m:.0f} m) is a real object to report; beyond it, "
        "the dense pass may still put a crown just inside and measure it (listed above): a "
        "true measurement of a real tree, no alarm by the rules, hence not counted as a "
        "false alarm, but counted separately;",
        "- moving vegetation: every plant is re-rendered per cycle shifted by its own sway, "
        "edge trees 0.15-0.45 m at the crown top in the strongest gust, shrubs 0.03-0.08 m, "
        f"along the wind ({fa['wind_az_deg']:.0f} deg, +- 20 deg per cycle) with a random "
        "phase per plant, a gust strength 0.3-1 per cycle, and 30 % of it across; the whole "
        "plant shifts (its trunk's foot too, harsher than a real tree); the references show "
        "the plants at rest;",
        f"- PTZ pointing error: each dome lands off its preset by N(0, {LANDING_SIGMA_DEG} deg) "
        "in pan and tilt, the spread of `sim.ptz_model.SimulatedPTZ`'s preset landings "
        "(registration accepts up to 0.5 deg). A new pose costs 1-2.5 s to paint, so each "
        f"dome draws per cycle one of {POSE_POOL} such landings rendered exactly "
        f"({POSE_POOL**2} pose pairs); median landing "
        f"{statistics.median(fa['landing_deg']) if fa['landing_deg'] else math.nan:.3f} deg "
        "off the preset. The cameras are corrected by `capture.registration.reregister` "
        "against the references as in the daemon's cycle, never given the true pose: "
        f"registration error median {pct(reg, 50):.2f} px, p99 {pct(reg, 99):.2f} px, max "
        f"{max(reg, default=math.nan):.2f} px;",
        (
            f"- codec artefacts: frames and references through H.264 (libx264 via the system "
            f"ffmpeg, veryfast, main profile, {args.fa_real_h264_kbps} kbit/s constant, "
            f"1080p25, no B-frames): each picture is the last of {H264_CLIP} frames (an "
            f"I-frame, then P-frames) of the still scene with fresh noise of "
            f"{H264_EXTRA_NOISE:.0f} grey level each, as a grab takes a frame mid-GOP (the "
            "noise partly frozen from earlier frames, coded in 4-16 px blocks, deblocked);"
            if args.fa_real_h264_kbps
            else f"- codec artefacts: frames and references round-trip through JPEG at quality "
            f"{args.fa_real_jpeg} (`cv2.imencode`/`imdecode`): 8x8 DCT blocking and ringing "
            "on every frame, coarser than the simulated RTSP stream (quality 85); "
            "`--fa-real-h264-kbps` puts them through H.264 instead;"
        ),
        "- sensor noise: 2 grey levels per channel, fresh per frame.",
    ]
    if fa["events"]:
        lines += [
            "",
            "False alarms and phantoms, every measured point (up to 200):",
            "",
            "| cycle | X_gcs (m) | class | clearance (m) | plant in sight (miss m) | "
            "3-D off it (m) | severity |",
            "|---|---|---|---|---|---|---|",
        ]
        for e in fa["events"]:
            lines.append(
                f"| {e['cycle']} | {e['X_gcs']} | {e['class']} | {e['clearance_m']:.2f} | "
                f"{e['plant']} ({e['sight_miss_m']:.1f}) | {e['off_m']:.1f} | "
                f"{e['severity']} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--parts", default="abcdr", help="a speed, b recall, c simple false "
                    "alarms, d near tops (a-d together), r realistic false alarms, "
                    "s sigma on far lattices")  # fmt: skip
    ap.add_argument("--fa-seconds", type=float, default=180.0)
    ap.add_argument("--fa-real-cycles", type=int, default=300)
    ap.add_argument("--fa-real-seconds", type=float, default=math.inf)
    ap.add_argument("--fa-real-seed", type=int, default=7)
    ap.add_argument("--fa-real-jpeg", type=int, default=JPEG_QUALITY, help="0: no codec")
    ap.add_argument("--fa-real-true-pose", action="store_true", help="skip registration")
    ap.add_argument("--fa-real-still", action="store_true", help="plants at rest")
    ap.add_argument("--fa-real-h264-kbps", type=int, default=0,
                    help=f"H.264 at this rate instead of JPEG (a dome's default: {H264_KBPS})")  # fmt: skip
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--placements", type=int, default=20)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None, help="(r)'s counts and events")
    args = ap.parse_args()
    args.load = os.getloadavg()
    demo = load_scene("demo")
    text = ""
    if set("abcd") & set(args.parts):
        speed = bench_speed(demo, args.reps)
        recall = bench_recall(demo, args.placements)
        near = bench_near_tops(demo)
        fa = bench_false_alarms(demo, args.fa_seconds)
        text += report(speed, recall, fa, near, args)
    if "r" in args.parts:
        real = bench_false_alarms_real(
            demo,
            args.fa_real_cycles,
            args.fa_real_seconds,
            args.fa_real_seed,
            args.fa_real_jpeg,
            args.fa_real_true_pose,
            args.fa_real_still,
            args.fa_real_h264_kbps,
        )
        if args.json is not None:  # first: the figures survive a failing report
            keep = {k: v for k, v in real.items() if k != "plants"}
            keep["plants"] = [dataclasses.asdict(p) for p in real["plants"]]
            args.json.write_text(json.dumps(keep, indent=1, default=str))
        text += ("\n" if text else "") + report_real(real, args)
    if "s" in args.parts:
        text += ("\n" if text else "") + report_sigma(bench_sigma(demo, args.placements))
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
