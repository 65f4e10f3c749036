"""Simulated-camera rendering and drift re-registration benchmarks; prints a Markdown section.

    .venv/bin/python benchmarks/run_render.py [--seconds 10] [--offsets 20]

- Streaming: both demo cameras render and JPEG-encode (quality 90, as the simulated cameras
  do) in parallel threads at their presets, sharing one Renderer; frames/s per camera.
- First frame at a new pose (ground, objects), a draft frame, and a frame after an obstacle
  moved (`Renderer.with_scene`).
- Registration: random 0.1 deg drifts (random direction) of either demo camera against its
  preset reference frame, sensor noise on both frames; error of the recovered rotation.
- Marker positions: centroids of the rendered white markers against `project()`.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from run_geometry import machine  # noqa: E402

from towerwatch.devices.base import PTZPosition  # noqa: E402
from towerwatch.geometry.camera import project  # noqa: E402
from towerwatch.geometry.ptz import angle_between_rotations_deg  # noqa: E402
from towerwatch.sim.observe import pole_markers, true_cameras  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import load_scene  # noqa: E402
from towerwatch.vision.registration import estimate_rotation  # noqa: E402


def streaming(seconds: float, cameras: int) -> list[float]:
    """Frames/s per camera with `cameras` threads rendering and encoding at the presets."""
    scene = load_scene("demo")
    renderer = Renderer(scene)
    cams = true_cameras(scene)[:cameras]
    for cam in cams:
        renderer.static_frame(cam)  # the first frame at a pose is not part of streaming
    counts = [0] * len(cams)
    stop = threading.Event()

    def run(k: int) -> None:
        rng = np.random.default_rng(k)
        while not stop.is_set():
            frame = renderer.render(cams[k], rng)
            ok, _ = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
            assert ok
            counts[k] += 1

    threads = [threading.Thread(target=run, args=(k,)) for k in range(len(cams))]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    return [c / elapsed for c in counts]


def pose_costs() -> dict[str, float]:
    """Seconds for a first frame at new poses, a draft frame and a frame after a scene change."""
    scene = load_scene("demo")
    spec = scene.left
    home = preset_position(spec)
    renderer = Renderer(scene)
    renderer.static_frame(camera_at(spec, home))  # textures
    firsts, drafts, moves = [], [], []
    for k in range(1, 6):
        cam = camera_at(spec, PTZPosition(home.pan_deg + 0.01 * k, home.tilt_deg, home.zoom))
        t = time.perf_counter()
        renderer.static_frame(cam, draft=True)
        drafts.append(time.perf_counter() - t)
        t = time.perf_counter()
        renderer.static_frame(cam)
        firsts.append(time.perf_counter() - t)
        crane = next(o for o in scene.obstacles if o.kind == "crane")
        moved = dataclasses.replace(crane, foot_gcs=(-40.0 + 3 * k, 280.0, 0.0))
        others = tuple(o for o in scene.obstacles if o is not crane)
        changed = renderer.with_scene(dataclasses.replace(scene, obstacles=(*others, moved)))
        t = time.perf_counter()
        changed.static_frame(cam)
        moves.append(time.perf_counter() - t)
    return {
        "first_s": statistics.median(firsts),
        "draft_s": statistics.median(drafts),
        "moved_s": statistics.median(moves),
    }


def registration(n: int, drift_deg: float) -> dict[str, float]:
    """Error statistics of re-registration over n random drifts of drift_deg."""
    scene = load_scene("demo")
    renderer = Renderer(scene)
    rng = np.random.default_rng(2024)
    refs = {}
    for spec in (scene.left, scene.right):
        cam = camera_at(spec, preset_position(spec))
        refs[spec.name] = (cam, renderer.render(cam, np.random.default_rng(1)))
    errors, times, residuals = [], [], []
    refused = 0
    for k in range(n):
        spec = scene.left if k % 2 == 0 else scene.right
        ref_cam, ref_img = refs[spec.name]
        home = preset_position(spec)
        phi = rng.uniform(0, 2 * math.pi)
        pose = PTZPosition(
            home.pan_deg + drift_deg * math.cos(phi),
            home.tilt_deg + drift_deg * math.sin(phi),
            home.zoom,
        )
        cur_cam = camera_at(spec, pose)
        cur = renderer.render(cur_cam, rng)
        t = time.perf_counter()
        reg = estimate_rotation(ref_img, cur, ref_cam.K, ref_cam.dist)
        times.append(time.perf_counter() - t)
        if not reg.ok:
            refused += 1
            continue
        errors.append(angle_between_rotations_deg(reg.R_delta, cur_cam.R @ ref_cam.R.T))
        residuals.append(reg.residual_px)
    f = scene.left.focal_px
    e = np.array(errors)
    return {
        "n": n,
        "refused": refused,
        "median_deg": float(np.median(e)),
        "p90_deg": float(np.percentile(e, 90)),
        "max_deg": float(e.max()),
        "max_px": float(math.radians(e.max()) * f),
        "residual_px": float(np.median(residuals)),
        "time_s": statistics.median(times),
    }


def isolated_markers(scene, cam, clear_px: float = 9.0) -> list[int]:
    """Indices of markers no other pole comes within clear_px of in the image."""
    markers = pole_markers(scene)
    uv = project(cam, np.array([m[2] for m in markers]))
    feet = {m[1]: np.array([m[2][0], m[2][1], scene.poles.ground_z_m]) for m in markers}
    top = max(scene.poles.marker_heights_m) + 0.2
    keep = []
    for i, (_, pole, _) in enumerate(markers):
        near = False
        for other, foot in feet.items():
            if other != pole:
                a, b = project(cam, np.vstack([foot, foot + [0.0, 0.0, top]]))
                t = np.clip(np.dot(uv[i] - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
                near |= bool(np.linalg.norm(uv[i] - (a + t * (b - a))) < clear_px)
        if not near:
            keep.append(i)
    return keep


def marker_errors() -> dict[str, float]:
    """Marker centroid errors (px), both cameras of the demo and paper scenes, lens on."""
    blob, exact, total = [], [], 0
    for name in ("demo", "paper"):
        scene = load_scene(name)
        if name == "paper":  # its nine obstacle positions were separate shots
            scene = dataclasses.replace(scene, obstacles=())
        grey = dataclasses.replace(scene.appearance, marker_rgb=scene.appearance.pole_rgb)
        renderer = Renderer(scene)
        plain = renderer.with_scene(dataclasses.replace(scene, appearance=grey))
        X = np.array([m[2] for m in pole_markers(scene)])
        for cam in true_cameras(scene, distortion=True):
            g = cv2.cvtColor(renderer.render(cam), cv2.COLOR_BGR2GRAY).astype(float)
            g0 = cv2.cvtColor(plain.render(cam), cv2.COLOR_BGR2GRAY).astype(float)
            uv = project(cam, X)
            total += len(X)
            for i in isolated_markers(scene, cam):
                u, v = uv[i]
                u0, v0 = round(u), round(v)
                vv, uu = np.mgrid[v0 - 7 : v0 + 8, u0 - 7 : u0 + 8]
                d = np.abs(g - g0)[v0 - 7 : v0 + 8, u0 - 7 : u0 + 8]
                c = np.array([(d * uu).sum(), (d * vv).sum()]) / d.sum()
                w = np.clip(g[v0 - 7 : v0 + 8, u0 - 7 : u0 + 8] - 205.0, 0, None)
                cb = np.array([(w * uu).sum(), (w * vv).sum()]) / w.sum()
                exact.append(float(np.hypot(*(c - [u, v]))))
                blob.append(float(np.hypot(*(cb - [u, v]))))
    ex, bl = np.array(exact), np.array(blob)
    return {
        "markers": len(ex),
        "of": total,
        "exact_median_px": float(np.median(ex)),
        "exact_max_px": float(ex.max()),
        "blob_median_px": float(np.median(bl)),
        "blob_max_px": float(bl.max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--offsets", type=int, default=20)
    args = ap.parse_args()
    two = streaming(args.seconds, 2)
    one = streaming(args.seconds / 2, 1)
    costs = pose_costs()
    reg = registration(args.offsets, 0.1)
    mk = marker_errors()
    print(f"""## Simulated cameras: rendering and drift re-registration

Machine: {machine()}. `benchmarks/run_render.py` on the `demo` scene, 1920 x 1080.

| Streaming (render + JPEG q90 per frame, static pose) | frames/s per camera |
|---|---|
| both cameras at once, one thread each (target >= 5) | {two[0]:.1f} (left), {two[1]:.1f} (right) |
| one camera alone | {one[0]:.1f} |

A pose's first frame is painted once and cached: {costs["first_s"]:.2f} s (ground texture
and objects); a draft frame for a camera in motion {costs["draft_s"]:.2f} s; after an obstacle
moved (`Renderer.with_scene`, ground reused) {costs["moved_s"]:.2f} s. Later frames at the pose
add only sensor noise.

| Drift re-registration, {reg["n"]} random {0.1} deg drifts (target <= 0.005 deg) | |
|---|---|
| refused | {reg["refused"]} |
| rotation error, median / p90 / max | {reg["median_deg"]:.5f} / {reg["p90_deg"]:.5f} / {reg["max_deg"]:.5f} deg |
| largest error in pixels (f = {load_scene("demo").left.focal_px:.0f} px) | {reg["max_px"]:.3f} px |
| inlier RMS residual, median | {reg["residual_px"]:.3f} px |
| time per registration, median | {reg["time_s"] * 1000:.0f} ms |

| Rendered marker centroids vs `project()` (demo + paper, both cameras, lens distortion on; {mk["markers"]} of {mk["of"]} markers clear of other poles in the image) | median | max |
|---|---|---|
| centroid of the image difference the marker makes | {mk["exact_median_px"]:.3f} px | {mk["exact_max_px"]:.3f} px |
| centroid of the thresholded white blob (grey > 205) | {mk["blob_median_px"]:.3f} px | {mk["blob_max_px"]:.3f} px |
""")


if __name__ == "__main__":
    main()
