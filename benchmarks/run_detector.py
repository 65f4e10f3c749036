"""StereoDetector on rendered demo frames: speed, recall, false alarms, top-point error.

    .venv/bin/python benchmarks/run_detector.py [--fa-seconds 180] [--out FILE]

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
import math
import os
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from towerwatch.capture.pair import FramePair  # noqa: E402
from towerwatch.capture.registration import ReferenceFrame  # noqa: E402
from towerwatch.capture.rtsp_reader import Frame  # noqa: E402
from towerwatch.config.models import default_threshold_tree  # noqa: E402
from towerwatch.devices.base import PTZPosition  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration  # noqa: E402
from towerwatch.geometry.camera import Camera, rays_gcs  # noqa: E402
from towerwatch.geometry.conductor import Catenary, nearest_clearance  # noqa: E402
from towerwatch.monitoring.detector import Candidate, DetectionInput  # noqa: E402
from towerwatch.monitoring.measure import Measured, depth_range_m, measure_candidates  # noqa: E402
from towerwatch.monitoring.stereo_detector import StereoDetector  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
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

Array = NDArray[np.float64]
Image = NDArray[np.uint8]
SIDES = ("left", "right")
LIMITS = default_threshold_tree(220)
WARN_M = {k: LIMITS[k]["warning"]["clearance_3d_m"] for k in ("crane", "tree")}
ON_OBJECT_M = 2.0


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


def true_point_on_ray(cam: Camera, uv: tuple[float, float], ob: Obstacle) -> Array | None:
    """Where the pixel's ray first passes within a member's radius and 1.5 px of its axis."""
    C = cam.center_gcs
    d = rays_gcs(cam, np.array([uv]))[0]
    best: tuple[float, Array] | None = None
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
        gap = float(np.linalg.norm(C + s_ray * d - q))
        footprint = 1.5 * s_ray / cam.focal_px  # a pixel and a half at that range
        if gap <= r + footprint and s_ray > 0 and (best is None or s_ray < best[0]):
            best = (s_ray, C + s_ray * d)
    return None if best is None else best[1]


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
            truth = true_point_on_ray(inp.calibration.left, top.uv_left, ob)
            row = {"y": y, "x": x, "found": True, "top_z": float(X[2]), "on_ray": truth is not None}
            if truth is not None:
                row["dz"] = float(X[2] - truth[2])
                row["dX"] = float(np.linalg.norm(X - truth))
                row["dclr"] = (
                    top.obj.clearance.distance_m - nearest_clearance(cond, truth).distance_m
                )
                row["true_z"] = float(truth[2])
            rows.append(row)
            log(f"near top {x, y}: {row}")
    return {"rows": rows}


# --- report -----------------------------------------------------------------------------------


LIMITS = (
    "**Known limits** (seen in these runs): a crane jib's thin lattice (2-3 px at 300 m) against "
    "the textured far hills is below the half-size dense pass's resolution, so the jib tip "
    "beyond a conductor crossing may be missed and the least clearance measured too large "
    "(warned, but at a "
    "lower severity than the truth deserves); a periodic lattice can be matched a period off "
    "(at 300 m one pixel of disparity is 9 m of range), giving measured points off the object "
    "(counted above) and, rarely, a ghost object in front of the crane, which the detector "
    "drops when it floats in front of farther background away from any standing object; "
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
        "a rendered crane member. dz and dX: measured minus that point; clearance error: "
        "clearance of the measured point minus that of the true point; top: the highest "
        "measured point of the crane (the rendered apex stands at 20 m + a member radius, "
        f"~0.06 m). dz median {pct(dz, 50):+.3f} m (p5 {pct(dz, 5):+.3f}, p95 "
        f"{pct(dz, 95):+.3f}); absolute clearance error median {pct(dclr, 50):.3f} m, p95 "
        f"{pct(dclr, 95):.3f} m.",
        "",
        "| y (m) | x (m) | top z (m) | true z at its pixel (m) | dz (m) | dX (m) | clearance error (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in near["rows"]:
        if not r["found"]:
            lines.append(f"| {r['y']:.0f} | {r['x']:.0f} | not measured | | | | |")
        elif not r["on_ray"]:
            lines.append(
                f"| {r['y']:.0f} | {r['x']:.0f} | {r['top_z']:.2f} | ray misses the crane | | | |"
            )
        else:
            lines.append(
                f"| {r['y']:.0f} | {r['x']:.0f} | {r['top_z']:.2f} | {r['true_z']:.2f} | "
                f"{r['dz']:+.3f} | {r['dX']:.2f} | {r['dclr']:+.3f} |"
            )
    lines += ["", LIMITS]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fa-seconds", type=float, default=180.0)
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--placements", type=int, default=20)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    args.load = os.getloadavg()
    demo = load_scene("demo")
    speed = bench_speed(demo, args.reps)
    recall = bench_recall(demo, args.placements)
    near = bench_near_tops(demo)
    fa = bench_false_alarms(demo, args.fa_seconds)
    text = report(speed, recall, fa, near, args)
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
