"""Image pre-processing (vision/preprocess.py): effect on matching and marker centroids, cost.

    .venv/bin/python benchmarks/run_preprocess.py [--frames 8] [--out FILE] [--quick]

Scene: the demo site with its obstacles replaced by four textured walls 150-300 m out (behind
the calibration poles, so none hides a pole), check poles removed. Truth: the true cameras at
the presets (`sim.observe`).

- Matching: `vision.epipolar.match_along_epipolar` (default MatchParams, depths 25-500 m) of
  known GCS points, on walls and on open ground, kept only where no wall edge or pole comes
  within 12 px of them in either image; the query is the point's true left pixel, the error
  the distance of the answer from its true right pixel. Median and RMS error of the answered
  points, share answered, and share of answers more than 1 px off.
- Markers: an intensity-weighted centroid of the white band in a 15 x 15 window around each
  marker's true projection (weights: gray above the midpoint of the window's median and 98th
  percentile), over the markers no other pole comes within 9 px of; RMS distance from truth.
- Conditions: clear (the demo's sensor noise, sigma 2 per channel); noisy (sigma 8); sway
  (each frame of a burst at an independent random pan/tilt offset of 0.015 deg RMS, ~1.4 px,
  the first frame at the preset); haze (the renderer's haze_m = 300 m, which hazes ground
  and ridges only: the renderer does not haze poles, walls or markers); fog veil (a uniform
  veil I = J t + A (1 - t), t = 0.4, A the horizon sky, laid over the whole noise-free frame,
  sensor noise sigma 2 added after: fog in front of everything).
- Each configuration turns steps on from a single raw frame (the newest of the burst): "avg"
  is N registered frames averaged (anti-shake on), "mean, no reg" averages without
  registration, "anti-shake" stabilises the newest frame alone, "defog (ref)" uses a clear
  frame of the view as reference, "defog" is the classic prior.
- Cost: median wall and process-CPU milliseconds over runs on 1920 x 1080 BGR frames.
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
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from towerwatch.devices.base import PTZPosition  # noqa: E402
from towerwatch.geometry.camera import Camera, depth_m, project  # noqa: E402
from towerwatch.sim.observe import pole_markers  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import CameraSpec, Obstacle, Scene, load_scene  # noqa: E402
from towerwatch.vision.epipolar import match_along_epipolar  # noqa: E402
from towerwatch.vision.preprocess import (  # noqa: E402
    AverageParams,
    DenoiseParams,
    PreprocessParams,
    ShiftParams,
    average_frames,
    defog,
    denoise,
    preprocess,
    register_frame,
    stabilise,
    warp_to_reference,
)

try:  # the real marker detector, when it is there (written alongside this benchmark)
    from towerwatch.vision.markers import MarkerParams, measure_marker
except ImportError:  # pragma: no cover
    measure_marker = None  # type: ignore[assignment]

Image = NDArray[np.uint8]
Array = NDArray[np.float64]
DEPTHS = (25.0, 500.0)
WALLS = ((-18.0, 150.0, 10.0), (8.0, 170.0, 12.0), (-4.0, 260.0, 14.0), (30.0, 300.0, 20.0))
WALL_HEIGHT_M, WALL_DEPTH_M = 14.0, 0.4
CLEAR_PX = 12.0  # no wall edge or pole this close to a matched point
SWAY_DEG = 0.015
VEIL_T = 0.4


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def bench_scene() -> Scene:
    demo = load_scene("demo")
    walls = tuple(
        Obstacle(f"wall{i}", (x, y, 0.0), WALL_HEIGHT_M, "box", w, WALL_DEPTH_M, 0.0)
        for i, (x, y, w) in enumerate(WALLS)
    )
    return dataclasses.replace(demo, obstacles=walls, check_poles=())


def preset_cam(spec: CameraSpec, dpan: float = 0.0, dtilt: float = 0.0) -> Camera:
    home = preset_position(spec)
    return camera_at(spec, PTZPosition(home.pan_deg + dpan, home.tilt_deg + dtilt, home.zoom))


# --- points with known truth -------------------------------------------------------------------


def _wall_boxes(cam: Camera) -> list[tuple[float, float, float, float, float]]:
    """(u0, v0, u1, v1, depth) image bounding box of each wall."""
    out = []
    for x0, y0, w in WALLS:
        corners = np.array(
            [
                [x0 + sx * w / 2, y0 + sy * WALL_DEPTH_M / 2, z]
                for sx in (-1, 1)
                for sy in (-1, 1)
                for z in (0.0, WALL_HEIGHT_M)
            ]
        )
        uv = project(cam, corners)
        out.append((*uv.min(axis=0), *uv.max(axis=0), y0))
    return out


def _pole_segments(scene: Scene, cam: Camera) -> list[tuple[Array, Array]]:
    feet = {m[1]: m[2] for m in pole_markers(scene)}
    top = max(scene.poles.marker_heights_m) + 0.2
    segs = []
    for X in feet.values():
        foot = np.array([X[0], X[1], scene.poles.ground_z_m])
        a, b = project(cam, np.vstack([foot, foot + [0.0, 0.0, top]]))
        segs.append((a, b))
    return segs


def _seg_dist(p: Array, a: Array, b: Array) -> float:
    t = float(np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * (b - a))))


def truth_points(scene: Scene, cams: tuple[Camera, Camera], n: int) -> list[tuple[str, Array]]:
    """(kind, X_gcs) of wall and ground points seen cleanly by both cameras."""
    rng = np.random.default_rng(0)
    boxes = [_wall_boxes(c) for c in cams]
    poles = [_pole_segments(scene, c) for c in cams]
    W, H = scene.image_size
    out: list[tuple[str, Array]] = []
    tries = 0
    while len(out) < n and tries < 50 * n:
        tries += 1
        if len(out) % 2 == 0:
            k = int(rng.integers(len(WALLS)))
            x0, y0, w = WALLS[k]
            X = np.array(
                [x0 + rng.uniform(-0.5, 0.5) * w, y0 - WALL_DEPTH_M / 2, rng.uniform(0.3, 13.7)]
            )
            kind, own = "wall", k
        else:
            X = np.array([rng.uniform(-35, 35), rng.uniform(100, 450), 0.0])
            kind, own = "ground", -1
        ok = True
        for c, bx, segs in zip(cams, boxes, poles, strict=True):
            uv = project(c, X)[0]
            if not (30 < uv[0] < W - 30 and 30 < uv[1] < H - 30):
                ok = False
                break
            for j, (u0, v0, u1, v1, y0) in enumerate(bx):
                inside = (
                    u0 - CLEAR_PX < uv[0] < u1 + CLEAR_PX and v0 - CLEAR_PX < uv[1] < v1 + CLEAR_PX
                )
                if j == own:
                    # on its own wall: away from the wall's edges
                    ok &= (
                        u0 + CLEAR_PX < uv[0] < u1 - CLEAR_PX
                        and v0 + CLEAR_PX < uv[1] < v1 - CLEAR_PX
                    )
                elif inside and (own < 0 or y0 < WALLS[own][1]):
                    ok = False  # behind or beside a nearer wall (or the ground behind a wall)
            ok &= all(_seg_dist(uv, a, b) > CLEAR_PX for a, b in segs)
            if not ok:
                break
        if ok:
            out.append((kind, X))
    return out


def isolated_markers(scene: Scene, cam: Camera, clear_px: float = 9.0) -> list[int]:
    markers = pole_markers(scene)
    uv = project(cam, np.array([m[2] for m in markers]))
    segs: dict[str, tuple[Array, ...]] = {}
    top = max(scene.poles.marker_heights_m) + 0.2
    for _, pole, X in markers:
        foot = np.array([X[0], X[1], scene.poles.ground_z_m])
        segs[pole] = tuple(project(cam, np.vstack([foot, foot + [0.0, 0.0, top]])))
    keep = []
    for i, (_, pole, _) in enumerate(markers):
        if all(_seg_dist(uv[i], a, b) >= clear_px for p, (a, b) in segs.items() if p != pole):
            keep.append(i)
    return keep


# --- measurements -----------------------------------------------------------------------------


def gray(img: Image) -> Image:
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


def match_stats(
    pair: tuple[Image, Image], cams: tuple[Camera, Camera], points: list[tuple[str, Array]]
) -> dict[str, float]:
    gl, gr = gray(pair[0]), gray(pair[1])
    errors = []
    for _, X in points:
        uv_l, uv_r = project(cams[0], X)[0], project(cams[1], X)[0]
        m = match_along_epipolar(gl, gr, (float(uv_l[0]), float(uv_l[1])), cams[0], cams[1], DEPTHS)
        if m.uv_right is not None:
            errors.append(float(np.hypot(*(np.array(m.uv_right) - uv_r))))
    e = np.array(errors)
    return {
        "answered": len(e) / len(points),
        "median_px": float(np.median(e)) if len(e) else math.nan,
        "rms_px": float(np.sqrt(np.mean(e**2))) if len(e) else math.nan,
        "gross": float(np.mean(e > 1.0)) if len(e) else math.nan,
    }


def centroid(g: NDArray[np.float64], u: float, v: float, half: int = 7) -> Array | None:
    u0, v0 = round(u), round(v)
    win = g[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1]
    lo, hi = float(np.median(win)), float(np.percentile(win, 98))
    w = np.clip(win - 0.5 * (lo + hi), 0.0, None)
    if w.sum() <= 0:
        return None
    vv, uu = np.mgrid[v0 - half : v0 + half + 1, u0 - half : u0 + half + 1]
    return np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()


def marker_stats(
    pair: tuple[Image, Image], cams: tuple[Camera, Camera], scene: Scene
) -> dict[str, float]:
    """RMS error (px) of the simple centroid and, when available, of `measure_marker`."""
    X = np.array([m[2] for m in pole_markers(scene)])
    simple, real, tried = [], [], 0
    band_m = scene.appearance.marker_band_m
    for img, cam in zip(pair, cams, strict=True):
        g = gray(img).astype(np.float64)
        uv = project(cam, X)
        z = depth_m(cam, X)
        for i in isolated_markers(scene, cam):
            c = centroid(g, *uv[i])
            simple.append(math.inf if c is None else float(np.hypot(*(c - uv[i]))))
            if measure_marker is not None:
                tried += 1
                det = measure_marker(
                    g.astype(np.float32),
                    (float(uv[i][0]), float(uv[i][1])),
                    float(cam.K[1, 1] * band_m / z[i]),
                    MarkerParams(),
                )
                if det.problem is None:
                    real.append(float(np.hypot(*(np.array(det.uv) - uv[i]))))
    e, r = np.array(simple), np.array(real)
    return {
        "n": float(len(e)),
        "rms_px": float(np.sqrt(np.mean(e**2))),
        "real_rms_px": float(np.sqrt(np.mean(r**2))) if len(r) else math.nan,
        "real_share": len(r) / tried if tried else math.nan,
    }


# --- conditions --------------------------------------------------------------------------------


@dataclasses.dataclass
class Condition:
    name: str
    bursts: tuple[list[Image], list[Image]]  # per camera, frames of a burst
    clear_refs: tuple[Image, Image]  # a clear frame of each view (defog reference)
    configs: list[str]


def _veil(frame: Image, A_bgr: Array, rng: np.random.Generator, sigma: float) -> Image:
    hazy = frame.astype(np.float64) * VEIL_T + A_bgr * (1.0 - VEIL_T)
    return np.clip(np.rint(hazy + rng.normal(0.0, sigma, frame.shape)), 0, 255).astype(np.uint8)


def build_conditions(scene: Scene, n: int, quick: bool) -> list[Condition]:
    base = Renderer(scene)
    cams = (preset_cam(scene.left), preset_cam(scene.right))
    t0 = time.perf_counter()

    def burst(r: Renderer, cam: Camera, seed: int) -> list[Image]:
        return [r.render(cam, np.random.default_rng(seed + k)) for k in range(n)]

    clear = (burst(base, cams[0], 100), burst(base, cams[1], 200))
    refs = (
        base.render(cams[0], np.random.default_rng(7)),
        base.render(cams[1], np.random.default_rng(8)),
    )
    out = [
        Condition(
            "clear (noise 2)",
            clear,
            refs,
            [
                "raw",
                "avg mean",
                "avg median",
                "avg clipped",
                "defog",
                "defog (ref)",
                "bilateral",
                "nlm",
            ],
        )
    ]
    app = scene.appearance
    noisy_r = base.with_scene(
        dataclasses.replace(scene, appearance=dataclasses.replace(app, noise_sigma=8.0))
    )
    out.append(
        Condition(
            "noisy (noise 8)",
            (burst(noisy_r, cams[0], 300), burst(noisy_r, cams[1], 400)),
            refs,
            [
                "raw",
                "avg mean",
                "avg median",
                "avg clipped",
                "bilateral",
                "nlm",
                "avg clipped + bilateral",
            ],
        )
    )
    log(f"clear and noisy bursts rendered ({time.perf_counter() - t0:.0f} s)")
    rng = np.random.default_rng(11)
    sway: list[list[Image]] = [[], []]
    for k in range(n):
        for j, spec in enumerate((scene.left, scene.right)):
            d = (0.0, 0.0) if k == 0 else tuple(rng.normal(0.0, SWAY_DEG, 2))
            sway[j].append(
                base.render(preset_cam(spec, *d), np.random.default_rng(500 + 10 * k + j))
            )
    log(f"sway bursts rendered ({time.perf_counter() - t0:.0f} s)")
    out.append(
        Condition(
            "sway 0.015 deg",
            (sway[0], sway[1]),
            refs,
            ["raw", "anti-shake", "avg mean, no reg", "avg clipped", "avg median"],
        )
    )
    hz = Renderer(dataclasses.replace(scene, appearance=dataclasses.replace(app, haze_m=300.0)))
    fog_configs = [
        "raw",
        "avg clipped",
        "defog",
        "defog (ref)",
        "avg clipped + defog",
        "avg clipped + defog (ref)",
    ]
    out.append(
        Condition(
            "haze 300 m (ground only)",
            (burst(hz, cams[0], 600), burst(hz, cams[1], 700)),
            refs,
            fog_configs,
        )
    )
    A = np.array(app.sky_horizon_rgb[::-1], dtype=np.float64)
    vrng = np.random.default_rng(13)
    veil = tuple(
        [_veil(np.asarray(base.static_frame(c)), A, vrng, app.noise_sigma) for _ in range(n)]
        for c in cams
    )
    out.append(Condition(f"fog veil t = {VEIL_T}", (veil[0], veil[1]), refs, fog_configs))
    log(f"haze and veil rendered ({time.perf_counter() - t0:.0f} s)")
    if quick:
        for c in out:
            c.configs = c.configs[:3]
    return out


SINGLE = PreprocessParams(average_frames=False, anti_shake=False)


def config_params(name: str) -> PreprocessParams:
    """The PreprocessParams of a configuration name."""
    p = SINGLE
    if name.startswith("avg"):
        method = "mean" if "mean" in name else "median" if "median" in name else "clipped"
        p = dataclasses.replace(
            p,
            average_frames=True,
            anti_shake="no reg" not in name,
            average=AverageParams(method=method),
        )
    if name == "anti-shake":
        p = dataclasses.replace(p, anti_shake=True)
    if "defog" in name:
        p = dataclasses.replace(p, defog=True)
    if "bilateral" in name or name == "nlm":
        method = "nlm" if name == "nlm" else "bilateral"
        p = dataclasses.replace(p, denoise=True, noise=DenoiseParams(method=method))
    return p


def run_condition(
    cond: Condition, scene: Scene, cams: tuple[Camera, Camera], points: list[tuple[str, Array]]
) -> list[tuple[str, dict[str, float], dict[str, float]]]:
    rows = []
    for name in cond.configs:
        p = config_params(name)
        pair, used = [], 0
        for j in range(2):
            ref = cond.clear_refs[j] if "(ref)" in name else None
            result = preprocess(cond.bursts[j], p, clear_reference=ref)
            pair.append(result.image)
            used += len(result.used)
        m = match_stats((pair[0], pair[1]), cams, points)
        m["frames"] = used / 2
        k = marker_stats((pair[0], pair[1]), cams, scene)
        log(f"  {cond.name} / {name}: {m} {k}")
        rows.append((name, m, k))
    return rows


# --- averaging statistics, sway recovery and cost ---------------------------------------------


def averaging_table(scene: Scene, sigma: float) -> list[tuple[int, dict[str, float]]]:
    """Noise std against the noise-free frame for N frames, and a one-frame passer-by's ghost."""
    app = dataclasses.replace(scene.appearance, noise_sigma=sigma)
    r = Renderer(dataclasses.replace(scene, appearance=app))
    cam = preset_cam(scene.left)
    clean = np.asarray(r.static_frame(cam)).astype(np.float64)
    frames = [r.render(cam, np.random.default_rng(900 + k)) for k in range(16)]
    rows = []
    for n in (1, 2, 4, 8, 16):
        row = {}
        for method in ("mean", "median", "clipped"):
            avg = average_frames(frames[:n], AverageParams(method=method))
            row[method] = float(np.std(avg - clean))
            if n == 8:
                moved = [f.copy() for f in frames[:8]]
                moved[3][500:540, 900:940] = 255
                ghost = average_frames(moved, AverageParams(method=method))[500:540, 900:940]
                row[f"ghost {method}"] = float(np.mean(ghost - clean[500:540, 900:940]))
        rows.append((n, row))
    return rows


def sway_recovery(scene: Scene, n: int) -> dict[str, float]:
    """Error of the anti-shake shifts against the true image motion of the swayed poses."""
    r = Renderer(scene)
    rng = np.random.default_rng(21)
    ref_cam = preset_cam(scene.left)
    frames, truth = [r.render(ref_cam, np.random.default_rng(1))], [np.zeros(2)]
    u, v = np.meshgrid(np.linspace(300, 1600, 5), np.linspace(200, 900, 4))
    uv = np.column_stack([u.ravel(), v.ravel()])
    rays = np.linalg.inv(ref_cam.K) @ np.vstack([uv.T, np.ones(len(uv))])
    X = (ref_cam.center_gcs[:, None] + ref_cam.R.T @ (rays * 1e5)).T
    for k in range(1, n):
        cam = preset_cam(scene.left, *rng.normal(0.0, SWAY_DEG, 2))
        frames.append(r.render(cam, np.random.default_rng(1 + k)))
        truth.append((project(cam, X) - uv).mean(axis=0))
    st = stabilise(frames)
    err = np.linalg.norm(st.shifts_px - np.array(truth), axis=1)[1:]
    mag = np.linalg.norm(np.array(truth), axis=1)[1:]
    return {
        "n": float(n - 1),
        "refused": float(len(st.refused)),
        "sway_rms_px": float(np.sqrt(np.mean(mag**2))),
        "err_rms_px": float(np.sqrt(np.mean(err**2))),
        "err_max_px": float(err.max()),
    }


def timed(fn: Callable[[], object], runs: int) -> tuple[float, float]:
    """Median (wall, process CPU) milliseconds of fn; CPU time is steadier on a shared machine
    but counts every thread OpenCV runs."""
    walls, cpus = [], []
    for _ in range(runs):
        t, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls) * 1000.0, statistics.median(cpus) * 1000.0


def costs(scene: Scene, n: int, quick: bool) -> list[tuple[str, tuple[float, float]]]:
    r = Renderer(scene)
    cam = preset_cam(scene.left)
    frames = [r.render(cam, np.random.default_rng(k)) for k in range(n)]
    moved = r.render(preset_cam(scene.left, 0.01, -0.01), np.random.default_rng(99))
    shift = register_frame(frames[0], moved)
    runs = 2 if quick else 5
    rows = [
        ("register one frame (translation)", timed(lambda: register_frame(frames[0], moved), runs)),
        (
            "register one frame (euclidean)",
            timed(lambda: register_frame(frames[0], moved, ShiftParams(motion="euclidean")), runs),
        ),
        (
            "warp one frame (bicubic)",
            timed(lambda: warp_to_reference(moved, shift, frames[0]), runs),
        ),
    ]
    for method in ("mean", "median", "clipped"):
        rows.append(
            (
                f"average {n} frames, {method} (per output frame)",
                timed(lambda m=method: average_frames(frames, AverageParams(method=m)), runs),
            )
        )
    rows += [
        (
            f"preprocess {n} frames, default (anti-shake + clipped)",
            timed(lambda: preprocess(frames), runs),
        ),
        ("defog (classic)", timed(lambda: defog(frames[0]), runs)),
        (
            "defog (clear reference)",
            timed(lambda: defog(frames[0], clear_reference=frames[1]), runs),
        ),
        ("denoise bilateral", timed(lambda: denoise(frames[0]), runs)),
        (
            "denoise non-local means",
            timed(lambda: denoise(frames[0], DenoiseParams(method="nlm")), 1 if quick else 3),
        ),
    ]
    return rows


# --- report -----------------------------------------------------------------------------------


def fmt(x: float, digits: int = 3) -> str:
    return "—" if not math.isfinite(x) else f"{x:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="few configurations and runs")
    args = ap.parse_args()
    scene = bench_scene()
    cams = (preset_cam(scene.left), preset_cam(scene.right))
    points = truth_points(scene, cams, args.points)
    n_wall = sum(1 for k, _ in points if k == "wall")
    log(f"{len(points)} truth points ({n_wall} on walls)")
    conds = build_conditions(scene, args.frames, args.quick)
    results = [(c, run_condition(c, scene, cams, points)) for c in conds]
    log("averaging statistics")
    avg2 = averaging_table(scene, 2.0)
    log("sway recovery")
    sway = sway_recovery(scene, args.frames)
    log("costs")
    cost = costs(scene, args.frames, args.quick)

    L = ["## Image pre-processing (vision/preprocess.py)", ""]
    load = os.getloadavg()[0]
    L.append(f"Machine: {machine()}; load average {load:.1f} at the end (2 cores shared).")
    L.append(
        f"`.venv/bin/python benchmarks/run_preprocess.py --frames {args.frames}`"
        f"{' --quick' if args.quick else ''}: demo site with four textured walls 150-300 m out, "
        f"{len(points)} GCS points with known truth ({n_wall} on walls, {len(points) - n_wall} on "
        f"open ground, none within {CLEAR_PX:.0f} px of a wall edge or pole), matched by "
        f"`match_along_epipolar` (default MatchParams, depths 25-500 m); marker centroids: "
        f"intensity-weighted centroid of the white band in a 15 x 15 window at the true "
        f"projection, markers clear of other poles, both cameras; `vision.markers.measure_marker` "
        f"seeded at the true projection with the expected band length (share: answers without "
        f"a problem). Bursts of {args.frames} frames; "
        f'"raw" is the newest frame alone. Truth is always the preset cameras.'
    )
    L.append("")
    L.append(
        "| condition | steps | frames used | answered | median err px | RMS err px | answers > 1 px | "
        "marker centroid RMS px | measure_marker RMS px (measured) |"
    )
    L.append("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for cond, rows in results:
        for name, m, k in rows:
            L.append(
                f"| {cond.name} | {name} | {m['frames']:.0f} | {100 * m['answered']:.0f} % | {fmt(m['median_px'])} | "
                f"{fmt(m['rms_px'])} | {100 * m['gross']:.1f} % | {fmt(k['rms_px'])} | "
                f"{fmt(k['real_rms_px'])} ({100 * k['real_share']:.0f} %) |"
            )
    L.append("")
    L.append(
        "Averaging (left camera, sensor noise 2 per channel): std of the result against the "
        "noise-free render, grey levels; ghost: mean excess brightness where a white "
        "40 x 40 px square crossed one frame of 8 (the clean frame is 0)."
    )
    L.append("")
    L.append("| N | mean | median | clipped |")
    L.append("|---:|---:|---:|---:|")
    for n, row in avg2:
        L.append(f"| {n} | {row['mean']:.2f} | {row['median']:.2f} | {row['clipped']:.2f} |")
    ghost = avg2[3][1]
    L.append("")
    L.append(
        f"Ghost of a one-frame passer-by, N = 8: mean {ghost['ghost mean']:.1f}, median "
        f"{ghost['ghost median']:.1f}, clipped {ghost['ghost clipped']:.1f} grey levels."
    )
    L.append("")
    L.append(
        f"Anti-shake: {sway['n']:.0f} frames swayed {sway['sway_rms_px']:.2f} px RMS "
        f"(0.015 deg per axis) against the first; shift error {sway['err_rms_px']:.3f} px RMS, "
        f"{sway['err_max_px']:.3f} px max, {sway['refused']:.0f} refused."
    )
    L.append("")
    L.append("| step (1920 x 1080 BGR) | median wall ms | median CPU ms |")
    L.append("|---|---:|---:|")
    for name, (wall, cpu) in cost:
        L.append(f"| {name} | {wall:.0f} | {cpu:.0f} |")
    text = "\n".join(L) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
