"""Pole-marker detection benchmark (issue 5): centroid accuracy, association, calibration.

    .venv/bin/python benchmarks/run_markers.py --seeds 10 --out /tmp/notes/markers_bench.md

Per seed and scene (demo, paper), the true cameras are the scene's turned by a random 0.05 deg
(preset repeatability), both frames are rendered with fresh sensor noise, and the nominal
cameras are the true ones turned by 0.5 deg about a random axis with the focal length 1-5 %
off, the principal point at the image centre and no distortion. `propose_survey` finds and
associates the markers; the proposed survey is calibrated (resection) and compared with a
calibration from 0.5 px clicks of the same scene (`simulate_survey`). Check-pole accuracy:
the check poles' markers at their true pixels, triangulated with each calibration. Figures
are medians over seeds; "wrong" counts every proposed pixel more than 1 px from its marker's
true projection or nearer another marker's.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from machine import machine

from towerwatch.geometry.calibrate import calibrate_survey
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.errors import InputError
from towerwatch.geometry.ptz import pan_tilt_from_R
from towerwatch.geometry.survey import SurveyPoint
from towerwatch.geometry.triangulation import triangulate
from towerwatch.sim.observe import pole_markers, simulate_survey, true_cameras
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import CameraSpec, Scene, load_scene
from towerwatch.vision.markers import find_survey_markers, propose_survey


def turned(cam: Camera, rng: np.random.Generator, angle_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return rotation_from_vector(axis * math.radians(angle_deg)) @ cam.R


def jittered_spec(
    spec: CameraSpec, cam: Camera, rng: np.random.Generator, deg: float
) -> CameraSpec:
    pan, tilt, roll = pan_tilt_from_R(turned(cam, rng, deg))
    return dataclasses.replace(spec, pan_deg=pan, tilt_deg=tilt, roll_deg=roll)


def nominal_of(cam: Camera, rng: np.random.Generator, size: tuple[int, int], deg: float) -> Camera:
    R = turned(cam, rng, deg)
    f = cam.focal_px * (1.0 + rng.uniform(0.01, 0.05) * rng.choice([-1.0, 1.0]))
    K = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1]])
    return Camera(K, np.zeros(5), R, -R @ cam.center_gcs)


def check_errors_m(cal: StereoCalibration, scene: Scene) -> tuple[float, float]:
    """(RMS 3-D error, RMS height error) in metres of the check-pole markers."""
    L, R = true_cameras(scene)
    X = np.array(
        [
            np.add(cp.foot_gcs, (0.0, 0.0, h))
            for cp in scene.check_poles
            for h in cp.marker_heights_m
        ]
    )
    rec = triangulate(
        cal, project(L, X), project(R, X), np.full(len(X), 0.2), [str(i) for i in range(len(X))]
    )
    d = rec.X - X
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), float(np.sqrt(np.mean(d[:, 2] ** 2)))


def one_seed(
    base: Scene, seed: int, jitter_deg: float, nominal_deg: float, distortion: bool
) -> dict:
    rng = np.random.default_rng([seed, 5])
    L0, R0 = true_cameras(base)
    scene = dataclasses.replace(
        base,
        left=jittered_spec(base.left, L0, rng, jitter_deg),
        right=jittered_spec(base.right, R0, rng, jitter_deg),
    )
    cams = true_cameras(scene, distortion)
    renderer = Renderer(scene, cache_size=2)
    images = [renderer.render(c, rng) for c in cams]
    nominal = [nominal_of(c, rng, scene.image_size, nominal_deg) for c in cams]
    points = [
        SurveyPoint(mid, (float(X[0]), float(X[1]), float(X[2])), None, None, pole)
        for mid, pole, X in pole_markers(scene)
    ]
    t0 = time.perf_counter()
    proposal = propose_survey(*images, points, *nominal, scene.image_size)
    elapsed = time.perf_counter() - t0
    X = np.array([p.xyz_gcs for p in points])
    ids = [p.id for p in points]
    out: dict = {"time_s": elapsed, "sigma_est": proposal.centroid_sigma_px, "frames": []}
    for side, cam in zip(("left", "right"), cams, strict=True):
        truth = project(cam, X)
        w, h = scene.image_size
        visible = int(
            np.sum(
                (truth[:, 0] >= 0)
                & (truth[:, 0] <= w - 1)
                & (truth[:, 1] >= 0)
                & (truth[:, 1] <= h - 1)
            )
        )
        errs, axis_errs, wrong = [], [], 0
        for m in proposal.associations[side].matches:
            if m.uv is None:
                continue
            d = np.linalg.norm(truth - np.asarray(m.uv), axis=1)
            own = d[ids.index(m.id)]
            d[ids.index(m.id)] = np.inf
            if own > 1.0 or d.min() < own:
                wrong += 1
                continue
            errs.append(own)
            axis_errs.extend(np.asarray(m.uv) - truth[ids.index(m.id)])
        out["frames"].append(
            {
                "rms_px": math.sqrt(np.mean(np.square(errs))),
                "axis_rms_px": math.sqrt(np.mean(np.square(axis_errs))),
                "p90_px": float(np.percentile(errs, 90)),
                "max_px": float(np.max(errs)),
                "found": len(errs) + wrong,
                "visible": visible,
                "wrong": wrong,
                "rotation_deg": proposal.associations[side].rotation_deg,
            }
        )
    out["reasons"] = Counter(reason_kind(u.reason) for u in proposal.unresolved)
    if not distortion:
        for label, survey in (
            ("detected", proposal.survey),
            ("clicks", simulate_survey(scene, np.random.default_rng([seed, 6]), 0.5)),
        ):
            cal = calibrate_survey(survey)
            e3, ez = check_errors_m(cal, scene)
            out[label] = {
                "rms_px": max(v for v in cal.rms_px().values() if v is not None),
                "focal_err_px": max(
                    abs(cal.camera(s).focal_px - c.focal_px)
                    for s, c in zip(("left", "right"), cams, strict=True)
                ),
                "centre_err_m": max(
                    float(np.linalg.norm(cal.camera(s).center_gcs - c.center_gcs))
                    for s, c in zip(("left", "right"), cams, strict=True)
                ),
                "check_3d_m": e3,
                "check_z_m": ez,
            }
    return out


def beyond_limits(base: Scene, draws: int) -> list[str]:
    """Rows: nominal cameras further off than the limits must be refused, never mismatched."""
    cam = true_cameras(base)[0]
    image = Renderer(base).render(cam, np.random.default_rng(1))
    points = [
        SurveyPoint(mid, (float(X[0]), float(X[1]), float(X[2])), None, None, pole)
        for mid, pole, X in pole_markers(base)
    ]
    truth = project(cam, np.array([p.xyz_gcs for p in points]))
    rows = []
    for deg, focal in ((0.5, 0.05), (0.6, 0.06), (0.8, 0.03), (1.0, 0.03), (0.3, 0.10)):
        refused = wrong = proposed = 0
        for k in range(draws):
            rng = np.random.default_rng([k, 7])
            R = turned(cam, rng, deg)
            f = cam.focal_px * (1.0 + focal * rng.choice([-1.0, 1.0]))
            K = np.array([[f, 0, 959.5], [0, f, 539.5], [0, 0, 1]])
            nominal = Camera(K, np.zeros(5), R, -R @ cam.center_gcs)
            try:
                a = find_survey_markers(image, points, nominal, base.image_size)
            except InputError:
                refused += 1
                continue
            for i, m in enumerate(a.matches):
                if m.uv is not None:
                    proposed += 1
                    wrong += int(np.hypot(*(np.asarray(m.uv) - truth[i])) > 1.0)
        rows.append(
            f"| {base.name} | {deg:g} deg, {100 * focal:g} % | {draws - refused} | {refused} | "
            f"{proposed} | {wrong} |"
        )
    return rows


def reason_kind(reason: str) -> str:
    """A reason without its numbers and positions, to count reasons by kind."""
    kind = reason.split(" (")[0].split(" within")[0].split("; ")[0]
    return re.sub(r"\d+(\.\d+)?", "#", kind)


def med(values: list[float]) -> float:
    return statistics.median(values)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jitter-deg", type=float, default=0.05)
    ap.add_argument("--nominal-deg", type=float, default=0.5)
    ap.add_argument("--out", default="/tmp/notes/markers_bench.md")
    args = ap.parse_args()
    rows, cal_rows, reason_lines = [], [], []
    for name, distortion in (("demo", False), ("paper", False), ("paper", True)):
        base = load_scene(name)
        runs = [
            one_seed(base, 100 + s, args.jitter_deg, args.nominal_deg, distortion)
            for s in range(args.seeds)
        ]
        frames = [f for r in runs for f in r["frames"]]
        label = f"{name}{' (lens distortion)' if distortion else ''}"
        rows.append(
            f"| {label} | {med([f['rms_px'] for f in frames]):.3f} | "
            f"{med([f['axis_rms_px'] for f in frames]):.3f} | "
            f"{med([f['p90_px'] for f in frames]):.3f} | {max(f['max_px'] for f in frames):.2f} | "
            f"{100 * med([f['found'] / f['visible'] for f in frames]):.0f} % "
            f"({min(f['found'] for f in frames)}-{max(f['found'] for f in frames)} of "
            f"{frames[0]['visible']}) | {sum(f['wrong'] for f in frames)} | "
            f"{med([r['sigma_est'] for r in runs]):.3f} | {med([r['time_s'] for r in runs]):.2f} s |"
        )
        total = sum((r["reasons"] for r in runs), Counter())
        reason_lines.append(
            f"- {label}: "
            + "; ".join(f"{k} ({v / len(runs):.1f} per pair)" for k, v in total.most_common())
        )
        if not distortion:
            for key, what in (
                ("rms_px", "calibration reprojection RMS (px, worse camera)"),
                ("focal_err_px", "focal length error (px, worse camera)"),
                ("centre_err_m", "optical centre error (m, worse camera)"),
                ("check_3d_m", "check-pole markers, 3-D RMS error (m)"),
                ("check_z_m", "check-pole markers, height RMS error (m)"),
            ):
                det = med([r["detected"][key] for r in runs])
                clk = med([r["clicks"][key] for r in runs])
                cal_rows.append(f"| {name} | {what} | {det:.4f} | {clk:.4f} |")
        print(f"{label}: done", file=sys.stderr)
    limit_rows = [r for name in ("demo", "paper") for r in beyond_limits(load_scene(name), 20)]
    text = f"""## Pole-marker detection (issue 5)

Machine: {machine()}.
Command: `.venv/bin/python benchmarks/run_markers.py --seeds {args.seeds}`.

Per seed and scene: true cameras turned by a random {args.jitter_deg:g} deg, both frames
rendered (blur 0.6 px, noise 2 grey levels), nominal cameras {args.nominal_deg:g} deg off about a
random axis with the focal length 1-5 % off, principal point at the image centre, no
distortion. Medians over {args.seeds} seeds x 2 cameras; wrong associations summed over all
frames (a pixel more than 1 px from its marker's true projection, or nearer another's).

### Centroids and association

| scene | radial RMS (px) | per-axis RMS (px) | p90 (px) | worst (px) | found | wrong | est. sigma (px/axis) | time per pair |
|---|---|---|---|---|---|---|---|---|
{chr(10).join(rows)}

Target: centroid error <= 0.2 px RMS; wrong associations 0. "Found" is of the markers the
true camera sees inside the image (hidden ones included). Markers left unresolved, by reason:
{chr(10).join(reason_lines)}

### Calibration from detected markers vs 0.5 px clicks (resection, medians over seeds)

Check-pole markers at their true pixels, triangulated with each calibration.

| scene | figure | detected markers | 0.5 px clicks (`simulate_survey`) |
|---|---|---|---|
{chr(10).join(cal_rows)}

### Nominal cameras at and beyond the limits (0.6 deg, 6 %): beyond them refused, never mismatched

Left camera, one frame per scene, 20 random nominal errors of each size (random axis, focal
sign random). "Proposed" counts marker pixels proposed over all accepted draws.

| scene | nominal error | accepted | refused | proposed | wrong |
|---|---|---|---|---|---|
{chr(10).join(limit_rows)}
"""
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
