"""End to end one-point height of the paper's 1.72 m obstacle from rendered frames (issue 5).

    .venv/bin/python benchmarks/run_height_e2e.py [--seeds 5] [--out /tmp/notes/e2e_bench.md]

No clicked point anywhere; every pixel comes from the rendered frames of the "paper" scene:

1. Calibration: the pole array is rendered at the true cameras (the scene's cameras have no
   lens distortion, `observe.true_cameras(scene)`; `--distortion` renders and calibrates with
   the scene's `dist_example` instead), `vision.markers.propose_survey` finds the markers from
   nominal cameras 0.3 deg off about a random axis with the focal length 2 % off and the
   principal point at the image centre, and `geometry.calibrate.calibrate_survey` (resection,
   GCS) calibrates on what it proposed.
2. Per obstacle position (Table 3's nine), the site is rendered with the person there and,
   once, without it (the reference frames). The poles are gone by then (the paper moved one
   pole through the 25 positions; the scene also puts O5 on the feet of P33 and C5). The
   object is the largest region of `vision.change.changed_regions` against the reference.
   `silhouette_top` measures the top of its silhouette to a few hundredths of a pixel: the top
   edge and the left and right boundaries below it, each a straight boundary fitted jointly
   over the lines that cross it (background from the reference frame | a narrow band of one
   colour, a side face seen obliquely | the object's own colour per line, all blurred by one
   Gaussian whose width is fitted too), the boundaries running along the GCS vertical as the
   calibration projects it. Its corners are the top row at the left and at the right boundary.
3. One-point height (GCS z): the left corners of both images are triangulated together, and
   the right corners; the farther (lower) of the two points is the height. Why: the top row
   of a silhouette seen from above is the object's far top edge; a corner whose boundary is a
   far vertical edge lies on it, while a boundary formed by a nearer vertical edge meets the
   top row's ray in front of the object and above it.

Figures per seed (fresh sensor noise everywhere, fresh nominal cameras): marker centroid RMS
against the true projections, the calibration's reprojection RMS, each silhouette feature's
error against the true projection of the head corner it stands for (the person is drawn as a
0.5 m x 0.3 m body under a 0.2 m x 0.2 m x 0.24 m head, `sim.render_objects`; truth used
only to score), the heights, their mean |error| / 1.72 m and the paper's ME
(|mean - 1.72| / 1.72). The heights the method gives from the exact silhouettes (true corner
projections, true cameras) are shown too: what remains there is the geometry's, not the
measurement's. The brief's simple method (the changed region's top pixel matched by
`vision.epipolar.match_along_epipolar`) is run on the same frames for comparison.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).parent))
from machine import machine  # noqa: E402

from towerwatch.geometry.calibrate import CalibrateOptions, calibrate_survey  # noqa: E402
from towerwatch.geometry.calibration import StereoCalibration, rotation_from_vector  # noqa: E402
from towerwatch.geometry.camera import Camera, project  # noqa: E402
from towerwatch.geometry.errors import GeometryError  # noqa: E402
from towerwatch.geometry.resection import ResectionOptions  # noqa: E402
from towerwatch.geometry.survey import SurveyPoint  # noqa: E402
from towerwatch.geometry.triangulation import triangulate  # noqa: E402
from towerwatch.monitoring.box_top import pair_top  # noqa: E402
from towerwatch.reproduce import paper  # noqa: E402
from towerwatch.sim.observe import pole_markers, true_cameras  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import Obstacle, Scene, load_scene  # noqa: E402
from towerwatch.vision.change import changed_regions  # noqa: E402
from towerwatch.vision.epipolar import match_along_epipolar  # noqa: E402
from towerwatch.vision.markers import ProposedSurvey, propose_survey  # noqa: E402
from towerwatch.vision.silhouette import SilhouetteTop  # noqa: E402

Array = NDArray[np.float64]
Image = NDArray[np.uint8]

TRUE_HEIGHT_M = paper.OBSTACLE_HEIGHT_M
HEAD_HALF_M = 0.1  # the person's head is 0.2 m square (sim.render_objects), truth side only
POINT_SIGMA_PX = 0.1  # pixel sigma given to triangulation (it only weights the covariance)
# random streams of one seed
_NOMINAL, _CAL_NOISE, _REF_NOISE, _OBS_NOISE = range(4)


# ---------------------------------------------------------------------------------------------
# The site and its frames


def site_scenes(scene: Scene) -> tuple[Scene, Scene, list[Scene]]:
    """(calibration scene: poles, no obstacle; empty site; one scene per obstacle position)."""
    calib = dataclasses.replace(scene, obstacles=())
    no_poles = dataclasses.replace(scene.poles, x_m=(), y_m=())
    empty = dataclasses.replace(calib, poles=no_poles, check_poles=())
    return calib, empty, [dataclasses.replace(empty, obstacles=(ob,)) for ob in scene.obstacles]


class SiteFrames:
    """Static frames of the calibration pole array, the empty site and each obstacle position.

    Each pose is painted once (renderers of one look share the ground); `noisy` adds fresh
    sensor noise, a few ms a frame.
    """

    def __init__(self, scene: Scene, distortion: bool = False) -> None:
        calib, empty, positions = site_scenes(scene)
        self.scene = scene
        self.cameras = true_cameras(calib, distortion)
        self.calibration = Renderer(calib, cache_size=2)
        self.empty = self.calibration.with_scene(empty)
        self.positions = [self.calibration.with_scene(s) for s in positions]
        self.names = [ob.name for ob in scene.obstacles]
        t0 = time.perf_counter()
        for r in (self.calibration, self.empty, *self.positions):
            for cam in self.cameras:
                r.static_frame(cam)
        self.render_s = time.perf_counter() - t0

    def noisy(self, renderer: Renderer, rng: np.random.Generator) -> tuple[Image, Image]:
        """(left, right) frames of one renderer with fresh sensor noise."""
        left, right = (renderer.render(cam, rng) for cam in self.cameras)
        return left, right


# ---------------------------------------------------------------------------------------------
# Step 1: calibration from the rendered pole array


def nominal_camera(
    cam: Camera, rng: np.random.Generator, size: tuple[int, int], deg: float, focal_rel: float
) -> Camera:
    """The true camera turned by `deg` about a random axis, focal length off by +-focal_rel."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = rotation_from_vector(axis * math.radians(deg)) @ cam.R
    f = cam.focal_px * (1.0 + focal_rel * float(rng.choice([-1.0, 1.0])))
    K = np.array([[f, 0.0, (size[0] - 1) / 2], [0.0, f, (size[1] - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K, np.zeros(5), R, -R @ cam.center_gcs)


def survey_points(scene: Scene) -> list[SurveyPoint]:
    """The surveyed markers without pixels."""
    return [
        SurveyPoint(mid, (float(X[0]), float(X[1]), float(X[2])), None, None, pole)
        for mid, pole, X in pole_markers(scene)
    ]


@dataclass(frozen=True)
class CalibrationRun:
    """The calibration from rendered markers and its diagnostics."""

    cal: StereoCalibration
    proposal: ProposedSurvey
    marker_rms_px: float  # radial RMS of the proposed centres against the true projections
    markers_found: int
    markers_total: int
    reprojection_rms_px: float  # worse camera
    seconds: float


def calibrate_from_frames(
    frames: SiteFrames, rng: np.random.Generator, images: tuple[Image, Image]
) -> CalibrationRun:
    """propose_survey from nominal cameras, then calibrate_survey (resection, GCS)."""
    scene = frames.scene
    points = survey_points(scene)
    nominal = [nominal_camera(c, rng, scene.image_size, 0.3, 0.02) for c in frames.cameras]
    t0 = time.perf_counter()
    proposal = propose_survey(
        images[0], images[1], points, nominal[0], nominal[1], scene.image_size
    )
    distortion = bool(np.any(frames.cameras[0].dist))
    options = CalibrateOptions(resection=ResectionOptions(distortion_terms=2 if distortion else 0))
    cal = calibrate_survey(proposal.survey, options)
    seconds = time.perf_counter() - t0
    X = np.array([p.xyz_gcs for p in points])
    errs = []
    for side, cam in zip(("left", "right"), frames.cameras, strict=True):
        truth = project(cam, X)
        for i, m in enumerate(proposal.associations[side].matches):
            if m.uv is not None:
                errs.append(float(np.hypot(*(np.asarray(m.uv) - truth[i]))))
    rms = [v for v in cal.rms_px().values() if v is not None]
    return CalibrationRun(
        cal,
        proposal,
        math.sqrt(float(np.mean(np.square(errs)))),
        len(errs),
        2 * len(points),
        max(rms),
        seconds,
    )


# ---------------------------------------------------------------------------------------------
# Step 2: the top of the object's silhouette, sub-pixel (`towerwatch.vision.silhouette`) along
# the image slope of the GCS vertical there


# ---------------------------------------------------------------------------------------------
# Step 3: one-point height


@dataclass(frozen=True)
class TopHeight:
    """The one-point height of an object's top from its silhouette tops in both images."""

    height_m: float  # GCS z of the chosen corner point
    corner: str  # "left" or "right": the farther of the two corner points
    heights_m: dict[str, float]  # both corners
    X_gcs: Array
    tops: tuple[SilhouetteTop, SilhouetteTop]


def measure_top(
    cal: StereoCalibration,
    references: tuple[Image, Image],
    currents: tuple[Image, Image],
) -> TopHeight:
    """Find the object (largest change), its silhouette tops, and its one-point height (GCS):
    the daemon's `monitoring.box_top.pair_top` on the largest changed region of each image."""
    regions = []
    sides = zip(references, currents, (cal.left, cal.right), ("left", "right"), strict=True)
    for ref, cur, cam, side in sides:
        found = changed_regions(ref, cur, cam.K, np.eye(3))
        if not found:
            raise ValueError(f"{side} image: nothing changed against the reference")
        regions.append(found[0])
    top = pair_top(cal, references, currents, (regions[0], regions[1]), POINT_SIGMA_PX)
    return TopHeight(top.heights_m[top.corner], top.corner, top.heights_m, top.X_gcs, top.tops)


# ---------------------------------------------------------------------------------------------
# Truth, used only to score


def head_corners_gcs(ob: Obstacle) -> dict[str, Array]:
    """Top corners of the rendered person's head (FL front-left ... BR back-right; GCS)."""
    x, y, z = ob.foot_gcs
    top = z + ob.height_m
    d = HEAD_HALF_M
    return {
        "FL": np.array([x - d, y - d, top]),
        "FR": np.array([x + d, y - d, top]),
        "BL": np.array([x - d, y + d, top]),
        "BR": np.array([x + d, y + d, top]),
    }


def true_silhouette_top(cam: Camera, ob: Obstacle) -> tuple[float, float, float, str, str]:
    """(v_top, u_left, u_right, left edge, right edge) of the exact head silhouette."""
    tops = head_corners_gcs(ob)
    lows = {k: X - np.array([0.0, 0.0, 0.2]) for k, X in tops.items()}
    pt = {k: project(cam, X)[0] for k, X in tops.items()}
    pl = {k: project(cam, X)[0] for k, X in lows.items()}
    v_top = min(p[1] for p in pt.values())
    u_at = {
        k: pl[k][0] + (pt[k][0] - pl[k][0]) * (v_top - pl[k][1]) / (pt[k][1] - pl[k][1])
        for k in tops
    }
    lk, rk = min(u_at, key=u_at.__getitem__), max(u_at, key=u_at.__getitem__)
    return v_top, u_at[lk], u_at[rk], lk, rk


def exact_silhouette_height(cal: StereoCalibration, cams: Sequence[Camera], ob: Obstacle) -> float:
    """The method's height from the exact silhouette tops (what the geometry leaves)."""
    t = [true_silhouette_top(c, ob) for c in cams]
    rec = triangulate(
        cal,
        [(t[0][1], t[0][0]), (t[0][2], t[0][0])],
        [(t[1][1], t[1][0]), (t[1][2], t[1][0])],
        POINT_SIGMA_PX,
    )
    ranges = np.linalg.norm(rec.X[:, :2] - cal.left.center_gcs[:2], axis=1)
    return float(rec.X[int(np.argmax(ranges)), 2])


# ---------------------------------------------------------------------------------------------
# The brief's simple method, for comparison


def simple_method(
    cal: StereoCalibration, references: tuple[Image, Image], currents: tuple[Image, Image]
) -> tuple[float | None, str]:
    """Top pixel of the left changed region, matched along its epipolar curve: (height, reason)."""
    found = changed_regions(references[0], currents[0], cal.left.K, np.eye(3))
    if not found:
        return None, "no change"
    gray = [cv2.cvtColor(c, cv2.COLOR_BGR2GRAY) for c in currents]
    m = match_along_epipolar(gray[0], gray[1], found[0].top_uv, cal.left, cal.right, (40.0, 200.0))
    if m.uv_right is None:
        return None, m.reason.split(":")[0]
    X = triangulate(cal, [found[0].top_uv], [m.uv_right], m.sigma_px).X[0]
    return float(X[2]), ""


# ---------------------------------------------------------------------------------------------
# One seed and the report


def summarize(heights: Sequence[float] | Array) -> dict[str, float]:
    """Mean |error| and the paper's ME (error of the mean), percent of 1.72 m; RMS error, m."""
    h = np.asarray(heights, dtype=np.float64)
    return {
        "mae_percent": float(np.mean(np.abs(h - TRUE_HEIGHT_M)) / TRUE_HEIGHT_M * 100),
        "me_percent": float(abs(h.mean() - TRUE_HEIGHT_M) / TRUE_HEIGHT_M * 100),
        "rms_m": float(np.sqrt(np.mean((h - TRUE_HEIGHT_M) ** 2))),
    }


def run_seed(
    frames: SiteFrames, seed: int, positions: Sequence[int] | None = None, compare: bool = True
) -> dict[str, Any]:
    """Calibrate and measure every (or the given) obstacle position with one seed's noise.

    `compare` also runs the brief's simple method on each position.
    """
    scene = frames.scene
    idx = list(range(len(frames.names))) if positions is None else list(positions)
    cal_images = frames.noisy(frames.calibration, np.random.default_rng([seed, _CAL_NOISE]))
    calib = calibrate_from_frames(frames, np.random.default_rng([seed, _NOMINAL]), cal_images)
    cal = calib.cal
    ref_rng = np.random.default_rng([seed, _REF_NOISE])
    obs_rng = np.random.default_rng([seed, _OBS_NOISE])
    refs = frames.noisy(frames.empty, ref_rng)
    rows = []
    t0 = time.perf_counter()
    for i in idx:
        ob = scene.obstacles[i]
        cur = frames.noisy(frames.positions[i], obs_rng)
        row: dict[str, Any] = {"name": ob.name}
        try:
            top = measure_top(cal, refs, cur)
        except (ValueError, GeometryError) as exc:
            row.update(height_m=math.nan, refused=str(exc))
            rows.append(row)
            continue
        row.update(height_m=top.height_m, corner=top.corner, both_m=top.heights_m, refused="")
        truth = [true_silhouette_top(c, ob) for c in frames.cameras]
        row["feature_err_px"] = [
            (t.v_top_px - tr[0], t.u_left_px - tr[1], t.u_right_px - tr[2])
            for t, tr in zip(top.tops, truth, strict=True)
        ]
        row["true_edges"] = [(tr[3], tr[4]) for tr in truth]
        k = 1 if top.corner == "left" else 2
        row["corner_err_px"] = [
            float(np.hypot(e[0], e[k])) for e in row["feature_err_px"]
        ]  # the chosen corner against the true projection of the silhouette corner
        row["blur_px"] = float(np.median(top.tops[0].blur_px))
        if compare:
            row["simple"] = simple_method(cal, refs, cur)
        rows.append(row)
    measure_s = (time.perf_counter() - t0) / max(len(idx), 1)
    truth_cal = StereoCalibration(scene.image_size, *frames.cameras, frame="gcs", method="truth")
    exact = [exact_silhouette_height(truth_cal, frames.cameras, scene.obstacles[i]) for i in idx]
    exact_est = [exact_silhouette_height(cal, frames.cameras, scene.obstacles[i]) for i in idx]
    heights = [r["height_m"] for r in rows if not r["refused"]]
    return {
        "seed": seed,
        "calibration": calib,
        "rows": rows,
        "summary": summarize(heights) if heights else {},
        "refused": sum(1 for r in rows if r["refused"]),
        "exact_truth_cal_m": exact,
        "exact_est_cal_m": exact_est,
        "measure_s": measure_s,
    }


def _pct(h: float) -> str:
    return f"{(h - TRUE_HEIGHT_M) / TRUE_HEIGHT_M * 100:+.2f} %"


def report(frames: SiteFrames, runs: list[dict[str, Any]], distortion: bool, seconds: float) -> str:
    """The Markdown section."""
    scene = frames.scene
    med = statistics.median
    names = frames.names
    n_seeds = len(runs)
    lines = [
        "## End-to-end one-point height from rendered frames (issue 5)",
        "",
        f"Machine: {machine()}.",
        f"Command: `.venv/bin/python benchmarks/run_height_e2e.py --seeds {n_seeds}"
        + (" --distortion" if distortion else "")
        + "`"
        + f" ({seconds:.0f} s; static renders {frames.render_s:.1f} s).",
        "",
        "No clicked point: markers found by `propose_survey` from nominal cameras 0.3 deg and 2 % "
        "off, `calibrate_survey` (resection, GCS"
        + (", k1 k2 estimated" if distortion else ", no lens distortion as in the scene")
        + "); the person found by `changed_regions` against a frame of the empty site, the top "
        "of its silhouette fitted sub-pixel (`silhouette_top`), the top-left corners of both "
        "images triangulated together and the top-right ones, the farther point's GCS z taken. "
        f"Medians over {n_seeds} seeds (fresh sensor noise and nominal cameras per seed).",
        "",
        "### Figures per step",
        "",
        "| step | figure | median over seeds |",
        "|---|---|---|",
    ]
    cal_rows = [
        (
            "markers",
            "centroid RMS vs true projection (px, radial)",
            med(r["calibration"].marker_rms_px for r in runs),
            "{:.3f}",
        ),
        (
            "markers",
            "found (both images, of 200)",
            med(r["calibration"].markers_found for r in runs),
            "{:.0f}",
        ),
        (
            "calibration",
            "reprojection RMS (px, worse camera)",
            med(r["calibration"].reprojection_rms_px for r in runs),
            "{:.3f}",
        ),
        (
            "calibration",
            "height error at the exact silhouette tops, this calibration (mean abs, %)",
            med(summarize(r["exact_est_cal_m"])["mae_percent"] for r in runs),
            "{:.2f}",
        ),
    ]
    feats = [
        e for r in runs for row in r["rows"] if not row["refused"] for e in row["feature_err_px"]
    ]
    if feats:
        arr = np.array(feats)
        cal_rows += [
            (
                "silhouette",
                "top row error (px, RMS)",
                float(np.sqrt(np.mean(arr[:, 0] ** 2))),
                "{:.3f}",
            ),
            (
                "silhouette",
                "side boundary error at the top row (px, RMS)",
                float(np.sqrt(np.mean(arr[:, 1:] ** 2))),
                "{:.3f}",
            ),
        ]
        disp = []
        for r in runs:
            for row in r["rows"]:
                if row["refused"]:
                    continue
                k = 1 if row["corner"] == "left" else 2
                disp.append(row["feature_err_px"][0][k] - row["feature_err_px"][1][k])
        cal_rows.append(
            (
                "silhouette",
                "disparity error of the chosen corners (px, RMS)",
                float(np.sqrt(np.mean(np.square(disp)))),
                "{:.3f}",
            )
        )
        off = [
            o for r in runs for row in r["rows"] if not row["refused"] for o in row["corner_err_px"]
        ]
        cal_rows.append(
            (
                "silhouette",
                "chosen top point vs the true projection of its head corner (px, RMS radial)",
                float(np.sqrt(np.mean(np.square(off)))),
                "{:.3f}",
            )
        )
        cal_rows.append(
            (
                "silhouette",
                "fitted blur (px, Gaussian sigma; the renderer's 0.6 plus pixel effects)",
                med(row["blur_px"] for r in runs for row in r["rows"] if not row["refused"]),
                "{:.2f}",
            )
        )
    cal_rows.append(
        (
            "timing",
            "propose_survey + calibrate_survey (s)",
            med(r["calibration"].seconds for r in runs),
            "{:.2f}",
        )
    )
    cal_rows.append(
        (
            "timing",
            "measure one position, both methods (s)",
            med(r["measure_s"] for r in runs),
            "{:.2f}",
        )
    )
    for step, fig, val, fmt in cal_rows:
        lines.append(f"| {step} | {fig} | {fmt.format(val)} |")
    # per-position table
    lines += [
        "",
        "### Heights per position",
        "",
        "Median over seeds of each position's height; 'exact' is the method's height from the "
        "exact silhouette tops with the true cameras (the geometry's own share of the error); "
        "paper: Table 3, one-point GCS column.",
        "",
        "| position | foot (x, y) m | height (m) | error | spread over seeds (m) | corner | exact | paper |",
        "|---|---|---|---|---|---|---|---|",
    ]
    paper_h = paper.TABLE3["gcs_one_point"]["heights_m"]
    for j, name in enumerate(names):
        hs = [r["rows"][j]["height_m"] for r in runs if not r["rows"][j]["refused"]]
        ob = scene.obstacles[j]
        corners = Counter(r["rows"][j].get("corner", "-") for r in runs)
        exact = runs[0]["exact_truth_cal_m"][j]
        if hs:
            h = med(hs)
            spread = f"{min(hs):.3f}-{max(hs):.3f}"
            lines.append(
                f"| {name} | ({ob.foot_gcs[0]:g}, {ob.foot_gcs[1]:g}) | {h:.3f} | {_pct(h)} | "
                f"{spread} | {corners.most_common(1)[0][0]} | {_pct(exact)} | {paper_h[j]:.3f} |"
            )
        else:
            lines.append(f"| {name} | | refused | | | | {_pct(exact)} | {paper_h[j]:.3f} |")
    maes = [r["summary"]["mae_percent"] for r in runs if r["summary"]]
    mes = [r["summary"]["me_percent"] for r in runs if r["summary"]]
    rms = [r["summary"]["rms_m"] for r in runs if r["summary"]]
    exact_s = summarize(runs[0]["exact_truth_cal_m"])
    ph = np.array(paper_h)
    paper_s = summarize(ph)
    lines += [
        "",
        "### Summary",
        "",
        "| figure | this pipeline (median over seeds) | range over seeds | exact silhouettes | paper |",
        "|---|---|---|---|---|",
        f"| mean relative error, mean \\|h - 1.72\\| / 1.72 | {med(maes):.2f} % | "
        f"{min(maes):.2f}-{max(maes):.2f} % | {exact_s['mae_percent']:.2f} % | "
        f"{paper_s['mae_percent']:.2f} % (from its heights) |",
        f"| paper's ME, \\|mean h - 1.72\\| / 1.72 | {med(mes):.2f} % | {min(mes):.2f}-{max(mes):.2f} % | "
        f"{exact_s['me_percent']:.2f} % | 10.46 % printed ({paper_s['me_percent']:.2f} % from its heights) |",
        f"| RMS error (m) | {med(rms):.3f} | {min(rms):.3f}-{max(rms):.3f} | {exact_s['rms_m']:.3f} | "
        f"{paper_s['rms_m']:.3f} (SE 0.21 printed) |",
        f"| positions refused | {sum(r['refused'] for r in runs)} of {sum(len(r['rows']) for r in runs)} | | | |",
        "",
        "Target: mean relative error <= 1.5 % (aim 1.0 %; 0.1 px points give about 0.7 % in this "
        "geometry).",
        "",
        "Where the error comes from. About half is the geometry's: at x = 0 (O2, O5, O8) each "
        "camera's silhouette is bounded by a different far vertical edge of the head (the left "
        "camera sees its left side, the right camera its right side), so no corner is the same "
        "3-D point in both images and the heights come out 0.8-0.9 % high even from exact "
        "silhouettes (column 'exact'). Off-centre positions see one far edge in both images and "
        "are exact there. The rest is the measurement: the corners' disparity error and the top "
        "row's error above (1 px of disparity is about 5 % of the height here, 1 px on the top "
        "row about 0.9 %). The calibration adds nothing visible (exact tops measured with it: "
        "the same figure as with the true cameras).",
    ]
    simple = [row["simple"] for r in runs for row in r["rows"] if "simple" in row]
    ok = [h for h, _ in simple if h is not None]
    reasons = Counter(reason for h, reason in simple if h is None)
    lines += [
        "",
        f"The brief's simple method (the changed region's top pixel matched by "
        f"`match_along_epipolar`, depths 40-200 m) on the same frames: {len(ok)} of "
        f"{len(simple)} tops matched"
        + (f" (mean relative error {summarize(ok)['mae_percent']:.1f} %)" if ok else "")
        + "; refused: "
        + ", ".join(f"{k} {v}" for k, v in reasons.most_common())
        + ". A window on the top of a head is half background at another depth: the matcher's "
        "depth-edge and score checks refuse it, as they should.",
    ]
    return "\n".join(lines) + "\n"


def _runs(frames: SiteFrames, seeds: int, tag: str) -> list[dict[str, Any]]:
    runs = []
    for seed in range(seeds):
        run = run_seed(frames, seed)
        s = run["summary"]
        print(
            f"{tag} seed {seed}: mean relative error {s.get('mae_percent', math.nan):.2f} %, "
            f"ME {s.get('me_percent', math.nan):.2f} %, refused {run['refused']}",
            file=sys.stderr,
        )
        runs.append(run)
    return runs


def distortion_section(runs: list[dict[str, Any]]) -> str:
    """A short section: the same pipeline with lens distortion rendered and estimated."""
    med = statistics.median
    maes = [r["summary"]["mae_percent"] for r in runs if r["summary"]]
    mes = [r["summary"]["me_percent"] for r in runs if r["summary"]]
    disp = [
        row["feature_err_px"][0][k] - row["feature_err_px"][1][k]
        for r in runs
        for row in r["rows"]
        if not row["refused"]
        for k in [1 if row["corner"] == "left" else 2]
    ]
    refused = sum(r["refused"] for r in runs)
    return "\n".join(
        [
            "",
            f"### With lens distortion ({len(runs)} seeds)",
            "",
            "The same, rendered through each camera's `dist_example` (k1 -0.08 / -0.06, k2 0.4 / "
            "0.3) and calibrated with k1, k2 estimated (`ResectionOptions(distortion_terms=2)`).",
            "",
            "| figure | median over seeds | range |",
            "|---|---|---|",
            f"| marker centroid RMS (px) | {med(r['calibration'].marker_rms_px for r in runs):.3f} | |",
            f"| calibration reprojection RMS (px) | "
            f"{med(r['calibration'].reprojection_rms_px for r in runs):.3f} | |",
            f"| disparity error of the chosen corners (px, RMS over all) | "
            f"{math.sqrt(float(np.mean(np.square(disp)))):.3f} | |",
            f"| mean relative error | {med(maes):.2f} % | {min(maes):.2f}-{max(maes):.2f} % |",
            f"| paper's ME | {med(mes):.2f} % | {min(mes):.2f}-{max(mes):.2f} % |",
            f"| positions refused | {refused} of {sum(len(r['rows']) for r in runs)} | |",
            "",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument(
        "--distortion", action="store_true", help="render and calibrate with lens distortion"
    )
    ap.add_argument(
        "--also-distortion",
        type=int,
        default=0,
        metavar="SEEDS",
        help="append a short section with lens distortion over this many seeds",
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    frames = SiteFrames(load_scene("paper"), distortion=args.distortion)
    runs = _runs(frames, args.seeds, "distortion" if args.distortion else "ideal lens")
    extra = ""
    if args.also_distortion and not args.distortion:
        lens = SiteFrames(load_scene("paper"), distortion=True)
        extra = distortion_section(_runs(lens, args.also_distortion, "distortion"))
    text = report(frames, runs, args.distortion, time.perf_counter() - t0)
    if args.also_distortion:
        text = text.replace(
            f"--seeds {args.seeds}`",
            f"--seeds {args.seeds} --also-distortion {args.also_distortion}`",
        )
    text += extra
    print(text)
    if args.out is not None:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
