"""How far across its epipolar lines a survey calibration is off, over the image and depth,
and how far after moving it onto the tie points of a reference pair.

    .venv/bin/python benchmarks/run_epipolar_error.py [--seeds 2027,1,4] [--sigma-px 0.3]
        [--summary-seeds 100-119] [--landing-sigma-deg 0.05]

The demo scene's pole survey is clicked with `sigma_px` of noise in the true cameras
(`tests/monitoring/cycle_fixtures.survey_from`, as the soak calibrates) and calibrated by
the default method. For left pixels on a grid, the scene point at each depth (left camera z)
is projected by the true right camera. Its signed distance across the calibrated epipolar
curve of that pixel is printed in px. The matcher searches that curve, so a thin member
farther off than about a pixel is not found on it (issue 6's soak, `BaselineParams.across_steps_px`).

Then the clear demo corridor is rendered by the true cameras (sensor noise on), its tie
points found (`vision.tiepoints`) and the calibration moved onto them
(`geometry.relative_orientation`); each cell gives the offset before -> after. The
triangulation error of true pixel pairs (scene points on the left grid, projected by the
true cameras) shows what the update does along the lines, where the tie points are blind.
`--landing-sigma-deg` turns both domes about their centres (seeded, per axis) between the
survey and the reference frames, as a preset recall does: the truth is then the landed pose.
The summary's third stage turns the survey calibration onto the landing first, measured
between the survey frames (the pole in view, rendered at the surveyed pose) and the
reference frames (`monitoring.landing`, what the daemon does when it imports a calibration
file that names its survey frames), and then updates it on the tie points.

`--summary-seeds` adds one row per further seed (a range or a list) and the medians over
them, so that one seed's luck does not stand for the method. Prints a Markdown section.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests" / "monitoring"))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from cycle_fixtures import survey_from  # noqa: E402
from machine import machine  # noqa: E402

from towerwatch.geometry.calibrate import calibrate_survey  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector  # noqa: E402
from towerwatch.geometry.camera import Camera, normalized_from_pixels, project  # noqa: E402
from towerwatch.geometry.relative_orientation import refine_relative_orientation  # noqa: E402
from towerwatch.geometry.triangulation import linear_point  # noqa: E402
from towerwatch.monitoring.landing import correct_landing  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import PoleGrid, Scene, load_scene  # noqa: E402
from towerwatch.vision.epipolar import epipolar_segment_px  # noqa: E402
from towerwatch.vision.registration import rotation_angle_deg  # noqa: E402
from towerwatch.vision.tiepoints import find_tie_points  # noqa: E402

GRID_U = (200.0, 960.0, 1700.0)
GRID_V = (100.0, 300.0, 500.0, 900.0)
DEPTHS_M = (30.0, 60.0, 120.0, 250.0, 400.0)
TRI_U = tuple(float(u) for u in range(200, 1800, 300))
TRI_V = tuple(float(v) for v in range(100, 1050, 150))
TRI_DEPTHS_M = (40.0, 80.0, 160.0, 320.0)


def _scene_point(left: Camera, uv: tuple[float, float], z: float) -> np.ndarray:
    xn = np.append(normalized_from_pixels(left, np.array([uv]))[0], 1.0)
    X: np.ndarray = left.R.T @ (z * xn - left.t)
    return X


def across_px(
    true: dict[str, Camera], cal_left: Camera, cal_right: Camera, uv: tuple[float, float], z: float
) -> float:
    """Signed distance (px) of the true right pixel of (uv, depth z) across the calibrated
    curve of uv (positive along the curve's left normal)."""
    X = _scene_point(true["left"], uv, z)
    uv_right = project(true["right"], X[None])[0]
    curve = epipolar_segment_px(cal_left, cal_right, uv, (5.0, 5000.0), step_px=0.1)
    k = int(np.argmin(np.linalg.norm(curve - uv_right, axis=1)))
    tangent = curve[min(k + 1, len(curve) - 1)] - curve[max(k - 1, 0)]
    tangent /= np.linalg.norm(tangent)
    return float((uv_right - curve[k]) @ np.array([-tangent[1], tangent[0]]))


def triangulation_errors(
    true: dict[str, Camera], cal: StereoCalibration, z: float
) -> tuple[np.ndarray, np.ndarray]:
    """|3-D error| and |height error| (m) of true pixel pairs of scene points at depth z."""
    err3, errh = [], []
    for v in TRI_V:
        for u in TRI_U:
            X = _scene_point(true["left"], (u, v), z)
            uv_l = project(true["left"], X[None])[0]
            uv_r = project(true["right"], X[None])[0]
            Xc = linear_point(cal, (uv_l[0], uv_l[1]), (uv_r[0], uv_r[1]))
            err3.append(float(np.linalg.norm(Xc - X)))
            errh.append(abs(float(Xc[2] - X[2])))
    return np.asarray(err3), np.asarray(errh)


def clear(scene: Scene) -> Scene:
    """The scene without obstacles and calibration poles: the reference corridor."""
    return dataclasses.replace(scene, obstacles=(), check_poles=(), poles=PoleGrid((), ()))


def _seed_list(text: str) -> list[int]:
    if not text:
        return []
    if "-" in text:
        a, b = (int(x) for x in text.split("-", 1))
        return list(range(a, b + 1))
    return [int(x) for x in text.split(",")]


def _worst(true: dict[str, Camera], cal: StereoCalibration) -> tuple[float, float]:
    """Largest |offset| over the grid: all depths, and the corridor's 120-400 m."""
    rows = [
        [abs(across_px(true, cal.left, cal.right, (u, v), z)) for z in DEPTHS_M]
        for v in GRID_V
        for u in GRID_U
    ]
    return max(max(r) for r in rows), max(max(r[2:]) for r in rows)


def landed(cam: Camera, rng: np.random.Generator, sigma_deg: float) -> Camera:
    """The camera turned about its centre by a random rotation, sigma_deg per axis."""
    R = rotation_from_vector(np.radians(rng.normal(0.0, sigma_deg, 3))) @ cam.R
    return cam.with_pose(R, -R @ cam.center_gcs)


def stages(
    cal: StereoCalibration,
    frames: dict[str, np.ndarray],
    survey_frames: dict[str, np.ndarray] | None,
    true_turns: dict[str, np.ndarray],
) -> tuple[list[StereoCalibration], list[str]]:
    """The calibrations compared: the survey's, its update on the reference pair and, with
    survey frames, the update of its landing-corrected form; and each update's state (the
    landing's measured turn, and in brackets its error against `true_turns`, millidegrees)."""
    cals, states = [cal], []
    starts = [cal]
    if survey_frames is not None:
        landing = correct_landing(cal, survey_frames, frames)
        if landing.calibration is None:
            states.append(f"landing refused: {landing.reason}")
        else:
            starts.append(landing.calibration)
            turns = ", ".join(
                f"{landing.registrations[s].angle_deg:.3f} deg ("
                f"{1e3 * rotation_angle_deg(landing.registrations[s].R_delta.T @ true_turns[s]):.2f})"
                for s in ("left", "right")
            )
            states.append(f"landing {turns}")
    for start in starts:
        ties = find_tie_points(frames["left"], frames["right"], start.left, start.right)
        ro = refine_relative_orientation(start, ties.uv_left, ties.uv_right)
        cals.append(ro.calibration)
        states.append(f"accepted, {ro.inliers} ties" if ro.accepted else f"refused: {ro.reason}")
    return cals, states


def summary_rows(
    scene: Scene,
    surveyed: dict[str, Camera],
    true: dict[str, Camera],
    frames: dict[str, np.ndarray],
    seeds: list[int],
    sigma_px: float,
    survey_frames: dict[str, np.ndarray] | None = None,
) -> list[str]:
    """One row per seed, survey -> updated (-> landing corrected and updated), and the
    medians over the seeds."""
    true_turns = {s: true[s].R @ surveyed[s].R.T for s in ("left", "right")}
    out = [
        "| seed | update | largest offset, px (120-400 m) | 3-D error median at 160 m, m "
        "| at 320 m, m | height error p95 at 320 m, m |",
        "|---|---|---|---|---|---|",
    ]
    figures: list[list[list[float]]] = []  # seed -> figure -> stage
    for seed in seeds:
        cal = calibrate_survey(survey_from(scene, surveyed, np.random.default_rng(seed), sigma_px))
        cals, states = stages(cal, frames, survey_frames, true_turns)
        vals = [
            [_worst(true, c)[1] for c in cals],
            [float(np.median(triangulation_errors(true, c, 160.0)[0])) for c in cals],
            [float(np.median(triangulation_errors(true, c, 320.0)[0])) for c in cals],
            [float(np.percentile(triangulation_errors(true, c, 320.0)[1], 95)) for c in cals],
        ]
        figures.append(vals)
        cells = [" -> ".join(f"{x:.2f}" for x in fig) for fig in vals]
        out.append(f"| {seed} | {'; '.join(states)} | " + " | ".join(cells) + " |")
    cells = []
    for k in range(4):
        per_stage = np.array([f[k] for f in figures if len(f[k]) == len(figures[0][k])])
        med = " -> ".join(f"{x:.2f}" for x in np.median(per_stage, axis=0))
        better = ", ".join(
            str(int(np.sum(per_stage[:, j] < per_stage[:, 0])))
            for j in range(1, per_stage.shape[1])
        )
        cells.append(f"{med} (better than the survey in {better} of {len(per_stage)})")
    out.append("| median | | " + " | ".join(cells) + " |")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="2027,1,4", help="survey click-noise seeds")
    ap.add_argument("--sigma-px", type=float, default=0.3, help="click noise, px (1-sigma)")
    ap.add_argument("--summary-seeds", default="", help="more seeds, one row each: A-B or a,b")
    ap.add_argument(
        "--landing-sigma-deg",
        type=float,
        default=0.0,
        help="preset recall between survey and references",
    )
    args = ap.parse_args()
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
        summary_seeds = _seed_list(args.summary_seeds)
    except ValueError:
        ap.error(
            f"seeds are integers separated by commas, or A-B; got {args.seeds!r}, "
            f"{args.summary_seeds!r}"
        )
    scene = load_scene("demo")
    surveyed = {
        s: camera_at(getattr(scene, s), preset_position(getattr(scene, s)))
        for s in ("left", "right")
    }
    turn = np.random.default_rng(99)
    true = {s: landed(c, turn, args.landing_sigma_deg) for s, c in surveyed.items()}
    command = f"--seeds {args.seeds} --sigma-px {args.sigma_px:g}"
    if args.summary_seeds:
        command += f" --summary-seeds {args.summary_seeds}"
    if args.landing_sigma_deg:
        command += f" --landing-sigma-deg {args.landing_sigma_deg:g}"
    moved = (
        f" Between the survey and the reference frames both domes turned about their centres "
        f"by N(0, {args.landing_sigma_deg:g} deg) per axis, as a preset recall does; the truth is "
        "the landed pose."
        if args.landing_sigma_deg
        else ""
    )
    out = [
        "## Survey calibration: epipolar offset across the lines, and its update on the "
        "reference pair (issues 5 and 6)",
        "",
        f"Machine: {machine()}. `benchmarks/run_epipolar_error.py {command}`: the demo survey "
        f"clicked with {args.sigma_px:g} px noise, calibrated by resection; px across the "
        f"calibrated curve of each left pixel, per depth (left camera z).{moved}",
        "",
    ]
    renderer = Renderer(clear(scene))
    frames = {
        s: renderer.render(true[s], np.random.default_rng([7, k]))
        for k, s in enumerate(("left", "right"))
    }
    survey_renderer = Renderer(dataclasses.replace(scene, obstacles=(), check_poles=()))
    survey_frames = {  # the pole in view, the domes where they were surveyed
        s: survey_renderer.render(surveyed[s], np.random.default_rng([8, k]))
        for k, s in enumerate(("left", "right"))
    }
    for seed in seeds:
        cal = calibrate_survey(
            survey_from(scene, surveyed, np.random.default_rng(seed), args.sigma_px)
        )
        rms = max(v for v in cal.rms_px().values() if v is not None)
        t0 = time.perf_counter()
        ties = find_tie_points(frames["left"], frames["right"], cal.left, cal.right)
        t1 = time.perf_counter()
        ro = refine_relative_orientation(cal, ties.uv_left, ties.uv_right)
        t2 = time.perf_counter()
        refined = ro.calibration
        out += [
            f"Seed {seed} (calibration RMS {rms:.2f} px). Tie points: {len(ties)} of "
            f"{ties.corners} corners in {t1 - t0:.2f} s; update in {t2 - t1:.2f} s, "
            f"{'accepted' if ro.accepted else 'refused: ' + ro.reason}; {ro.inliers} inliers, "
            f"epipolar distance RMS {ro.rms_before_px:.3f} -> {ro.rms_after_px:.3f} px (sigma "
            f"{ro.sigma_px:.3f} px), prior chi^2 {ro.prior_chi2:.1f} (p = {ro.prior_p:.2f}). "
            "Offset across the curve, px, survey -> updated:",
            "",
            "| left pixel | " + " | ".join(f"{z:.0f} m" for z in DEPTHS_M) + " |",
            "|---|" + "---|" * len(DEPTHS_M),
        ]
        worst = {"survey": [0.0, 0.0], "updated": [0.0, 0.0]}  # all depths, 120-400 m
        for v in GRID_V:
            for u in GRID_U:
                cells = []
                for i, z in enumerate(DEPTHS_M):
                    a = across_px(true, cal.left, cal.right, (u, v), z)
                    b = across_px(true, refined.left, refined.right, (u, v), z)
                    for key, x in (("survey", a), ("updated", b)):
                        worst[key][0] = max(worst[key][0], abs(x))
                        if i >= 2:
                            worst[key][1] = max(worst[key][1], abs(x))
                    cells.append(f"{a:+.2f} -> {b:+.2f}")
                out.append(f"| ({u:.0f}, {v:.0f}) | " + " | ".join(cells) + " |")
        out += [
            "",
            f"Largest: survey {worst['survey'][0]:.2f} px ({worst['survey'][1]:.2f} at "
            f"120-400 m), updated {worst['updated'][0]:.2f} px ({worst['updated'][1]:.2f}).",
            "",
            "| triangulation, depth | survey: 3-D median / p95, m | height median / p95, m "
            "| updated: 3-D median / p95, m | height median / p95, m |",
            "|---|---|---|---|---|",
        ]
        for z in TRI_DEPTHS_M:
            row = [f"| {z:.0f} m"]
            for c in (cal, refined):
                e3, eh = triangulation_errors(true, c, z)
                row.append(f"{np.median(e3):.2f} / {np.percentile(e3, 95):.2f}")
                row.append(f"{np.median(eh):.3f} / {np.percentile(eh, 95):.3f}")
            out.append(" | ".join(row) + " |")
        out.append("")
    if summary_seeds:
        out += [
            f"Seeds {args.summary_seeds}, one row each, survey -> updated -> landing corrected "
            "from the survey frames (`monitoring.landing`) and updated:",
            "",
            *summary_rows(
                scene, surveyed, true, frames, summary_seeds, args.sigma_px, survey_frames
            ),
            "",
        ]
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
