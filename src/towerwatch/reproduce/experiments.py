"""The paper's experiments re-run on the simulated field set-up (no I/O; see report.py).

Each experiment takes the scene and a seed and returns plain dicts ready for results.json.
Random streams are keyed per data set (survey, obstacle clicks, boards, ...) so that one
experiment's draws do not shift another's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.boards import calibrate_boards
from towerwatch.geometry.calibration import StereoCalibration
from towerwatch.geometry.camera import Camera, project
from towerwatch.geometry.errors import GeometryError
from towerwatch.geometry.gcs_align import gcs_from_wcs
from towerwatch.geometry.partial import area_ratio_percent, fit_exponential, hull_area_m2, keep_best
from towerwatch.geometry.planes import calibrate_planes, group_planes
from towerwatch.geometry.regulation import regulate_focal
from towerwatch.geometry.resection import calibrate_resection
from towerwatch.geometry.survey import Survey
from towerwatch.geometry.triangulation import triangulate, triangulate_vertical
from towerwatch.reproduce import paper
from towerwatch.sim.observe import (
    board_corners_gcs,
    observe_points,
    obstacle_end_points,
    simulate_survey,
    true_cameras,
)
from towerwatch.sim.scene import Scene

Array = NDArray[np.float64]

# Keys of the random streams, one per data set.
_SURVEY, _OBSTACLE, _OBSTACLE_FINE, _POLES, _BOARDS, _PARTIAL = range(6)


def rng_for(seed: int, stream: int) -> np.random.Generator:
    """An independent generator for one data set of one seed."""
    return np.random.default_rng([seed, stream])


@dataclass(frozen=True)
class ObstacleClicks:
    """Clicked foot and top pixels of every obstacle position."""

    names: list[str]
    foot_left: Array
    foot_right: Array
    top_left: Array
    top_right: Array
    sigma_px: float


def click_obstacles(scene: Scene, rng: np.random.Generator, sigma_px: float) -> ObstacleClicks:
    """Noisy clicks of each obstacle's end points (foot, top) in both images."""
    ends = obstacle_end_points(scene)
    pts = []
    for name, foot, top in ends:
        pts += [(f"{name}.foot", foot), (f"{name}.top", top)]
    obs = observe_points(scene, pts, rng, sigma_px)
    return ObstacleClicks(
        [n for n, _, _ in ends],
        np.array([o.uv_left for o in obs[0::2]]),
        np.array([o.uv_right for o in obs[0::2]]),
        np.array([o.uv_left for o in obs[1::2]]),
        np.array([o.uv_right for o in obs[1::2]]),
        sigma_px,
    )


def summarize_heights(heights: Array, truth_m: float) -> dict[str, Any]:
    """Paper-style ME (error of the mean, %), SE (RMS error, m), and mean |error| (%).

    The paper's Table 3 ME is |mean(h) - truth| / truth (it reproduces 4 of its 5 columns),
    which hides scatter; the mean absolute relative error is the stricter figure.
    """
    h = np.asarray(heights, dtype=np.float64)
    return {
        "heights_m": [float(v) for v in h],
        "me_percent": float(abs(h.mean() - truth_m) / truth_m * 100),
        "se_m": float(np.sqrt(np.mean((h - truth_m) ** 2))),
        "mean_abs_rel_error_percent": float(np.mean(np.abs(h - truth_m)) / truth_m * 100),
    }


def two_point_heights(cal: StereoCalibration, c: ObstacleClicks) -> Array:
    """Euclidean distance between reconstructed foot and top (any frame)."""
    foot = triangulate(cal, c.foot_left, c.foot_right, c.sigma_px).X
    top = triangulate(cal, c.top_left, c.top_right, c.sigma_px).X
    return np.asarray(np.linalg.norm(top - foot, axis=1), dtype=np.float64)


def vertical_difference_heights(cal: StereoCalibration, c: ObstacleClicks) -> Array:
    """z_top - z_foot of independently reconstructed end points (GCS)."""
    foot = triangulate(cal, c.foot_left, c.foot_right, c.sigma_px).X
    top = triangulate(cal, c.top_left, c.top_right, c.sigma_px).X
    return np.asarray(top[:, 2] - foot[:, 2], dtype=np.float64)


def one_point_heights(cal: StereoCalibration, c: ObstacleClicks) -> tuple[Array, Array]:
    """(z of the top point, its 1-sigma) in GCS."""
    rec = triangulate(cal, c.top_left, c.top_right, c.sigma_px)
    return rec.X[:, 2].copy(), np.sqrt(np.diag(rec.cov)[2::3])


def vertical_line_heights(cal: StereoCalibration, c: ObstacleClicks) -> tuple[Array, Array]:
    """(height, 1-sigma) of foot and top reconstructed as one vertical line (GCS)."""
    h, s = [], []
    for i in range(len(c.names)):
        line = triangulate_vertical(
            cal,
            [c.foot_left[i], c.top_left[i]],
            [c.foot_right[i], c.top_right[i]],
            c.sigma_px,
        )
        hv, sv = line.height_between(0, 1)
        h.append(hv)
        s.append(sv)
    return np.array(h), np.array(s)


def true_calibration(scene: Scene) -> StereoCalibration:
    """The scene's true cameras as a GCS calibration (no covariance)."""
    left, right = true_cameras(scene)
    return StereoCalibration(scene.image_size, left, right, frame="gcs", method="truth")


def partial_survey(scene: Scene, survey: Survey) -> Survey:
    """The survey restricted to the scene's partial-calibration poles."""
    keep = {p.id for p in survey.points if p.pole in set(scene.partial_poles)}
    return survey.subset(keep)


def _planes_regulated(survey: Survey) -> StereoCalibration:
    return regulate_focal(lambda s: calibrate_planes(s, validate=False), survey)


def table3(scene: Scene, seed: int, sigma_px: float = 0.5) -> dict[str, Any]:
    """Table 3: the obstacle height at 9 positions by every method, with the calibrations used."""
    survey = simulate_survey(scene, rng_for(seed, _SURVEY), sigma_px)
    clicks = click_obstacles(scene, rng_for(seed, _OBSTACLE), sigma_px)
    truth = paper.OBSTACLE_HEIGHT_M
    before = calibrate_planes(survey, validate=False)
    after = _planes_regulated(survey)
    gcs = gcs_from_wcs(after, survey)
    part = partial_survey(scene, survey)
    part_after = _planes_regulated(part)
    part_gcs = gcs_from_wcs(part_after, part)
    res = calibrate_resection(survey)
    one, one_sigma = one_point_heights(res, clicks)
    line, line_sigma = vertical_line_heights(res, clicks)
    methods = {
        "before_f_regulation": summarize_heights(two_point_heights(before, clicks), truth),
        "after_f_regulation": summarize_heights(two_point_heights(after, clicks), truth),
        "partial_two_point": summarize_heights(two_point_heights(part_after, clicks), truth),
        "gcs_one_point": summarize_heights(one_point_heights(gcs, clicks)[0], truth),
        "partial_one_point": summarize_heights(one_point_heights(part_gcs, clicks)[0], truth),
        "resection_one_point": summarize_heights(one, truth),
        "resection_two_point": summarize_heights(vertical_difference_heights(res, clicks), truth),
        "resection_vertical_line": summarize_heights(line, truth),
    }
    methods["resection_one_point"]["sigma_m"] = one_sigma.tolist()
    methods["resection_vertical_line"]["sigma_m"] = line_sigma.tolist()
    return {
        "methods": methods,
        "calibrations": {
            "before": before,
            "after": after,
            "gcs": gcs,
            "partial": part_gcs,
            "resection": res,
        },
        "survey": survey,
        "partial_survey": part,
    }


def table1(scene: Scene, seed: int, sigma_px: float = 0.5) -> dict[str, Any]:
    """Table 1: checkerboard calibration at ~80 m and the corner distances it reconstructs."""
    left, right = true_cameras(scene)
    rng = rng_for(seed, _BOARDS)
    obj, uv_l, uv_r = [], [], []
    for board in scene.checkerboards:
        o, X = board_corners_gcs(board)
        obj.append(o)
        uv_l.append(project(left, X) + rng.normal(0, sigma_px, (len(X), 2)))
        uv_r.append(project(right, X) + rng.normal(0, sigma_px, (len(X), 2)))
    # The 80 m boards leave the focal length undetermined: the product refuses such a
    # calibration, so the guard is switched off here to show what it would have returned.
    # Distortion is held at zero: these views cannot determine it either (k2 ~ -1e5 if freed).
    cal = calibrate_boards(
        obj,
        uv_l,
        uv_r,
        scene.image_size,
        names=[b.name for b in scene.checkerboards],
        max_focal_sigma_ratio=None,
        fix_distortion=True,
    )
    # P1..P6: top row left/middle/right and bottom row of the first board's inner corners.
    cols, rows = scene.checkerboards[0].squares
    nc = cols - 1
    grid = [
        (0, 0),
        (0, nc // 2),
        (0, nc - 1),
        (rows - 2, 0),
        (rows - 2, nc // 2),
        (rows - 2, nc - 1),
    ]
    idx = [r * nc + c for r, c in grid]
    rec = triangulate(cal, uv_l[0][idx], uv_r[0][idx], sigma_px)
    pairs = [(0, 1), (1, 2), (2, 5), (0, 3), (3, 4), (4, 5)]
    o0 = obj[0][idx]
    real = [float(np.linalg.norm(o0[a] - o0[b])) for a, b in pairs]
    recon = [float(np.linalg.norm(rec.X[a] - rec.X[b])) for a, b in pairs]
    true_base = float(np.linalg.norm(left.center_gcs - right.center_gcs))
    clicks = click_obstacles(scene, rng_for(seed, _OBSTACLE), sigma_px)
    obstacle = summarize_heights(two_point_heights(cal, clicks), paper.OBSTACLE_HEIGHT_M)
    return {
        "obstacle_two_point": obstacle,
        "focal_sigma_percent": {
            s: 100 * cal.extras["mono_intrinsics_sigma_px"][s]["fx"] / cal.camera(s).K[0, 0]
            for s in ("left", "right")
        },
        "points_wcs_m": rec.X.tolist(),
        "pairs": [f"P{a + 1}-P{b + 1}" for a, b in pairs],
        "real_m": real,
        "reconstructed_m": recon,
        "average_error_m": float(np.mean(np.abs(np.array(recon) - np.array(real)))),
        "focal_px": {"left": cal.left.focal_px, "right": cal.right.focal_px},
        "baseline_m": cal.baseline_m,
        "true_baseline_m": true_base,
        "calibration": cal,
    }


def _overlap_fraction(
    left: Camera, right: Camera, size: tuple[int, int], depth_y_m: float
) -> float:
    """Share of the left image whose rays, at the plane y = depth, land inside the right image."""
    w, h = size
    u, v = np.meshgrid(np.linspace(0, w - 1, 97), np.linspace(0, h - 1, 55))
    uv = np.column_stack([u.ravel(), v.ravel()])
    from towerwatch.geometry.camera import rays_gcs

    d = rays_gcs(left, uv)
    C = left.center_gcs
    s = (depth_y_m - C[1]) / d[:, 1]
    X = C + s[:, None] * d
    p = project(right, X)
    inside = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    return float(inside.mean())


def area_ratios(scene: Scene, survey: Survey) -> dict[str, Any]:
    """Ratio of the calibration area (image hull, left camera) to the overlapping FOV, percent."""
    left, right = true_cameras(scene)
    w, h = scene.image_size
    depth = float(np.mean(scene.poles.y_m))
    overlap_px2 = _overlap_fraction(left, right, scene.image_size, depth) * w * h
    boards = np.vstack([project(left, board_corners_gcs(b)[1]) for b in scene.checkerboards])
    _, _, uv_poles = survey.arrays("left")
    return {
        "overlap_fraction_of_image": overlap_px2 / (w * h),
        "checkerboard_percent": 100 * hull_area_m2(boards) / overlap_px2,
        "poles_percent": 100 * hull_area_m2(uv_poles) / overlap_px2,
        "depth_of_overlap_plane_m": depth,
    }


def table2(
    scene: Scene, cal: StereoCalibration, seed: int, sigma_px: float = 0.5
) -> dict[str, Any]:
    """Table 2: the 3 m pole (markers 1 m .. 4 m) at the check positions."""
    rng = rng_for(seed, _POLES)
    vertical, free = [], []
    for cp in scene.check_poles:
        foot = np.asarray(cp.foot_gcs, dtype=np.float64)
        pts = [(f"{cp.name}.{j}", foot + [0, 0, z]) for j, z in enumerate(cp.marker_heights_m)]
        obs = observe_points(scene, pts, rng, sigma_px)
        L = [o.uv_left for o in obs]
        R = [o.uv_right for o in obs]
        line = triangulate_vertical(cal, L, R, sigma_px)
        h, s = line.height_between(0, len(pts) - 1)
        vertical.append((h, s))
        ends = triangulate(cal, [L[0], L[-1]], [R[0], R[-1]], sigma_px).X
        free.append(float(np.linalg.norm(ends[1] - ends[0])))
    truth = cp.marker_heights_m[-1] - cp.marker_heights_m[0]
    hv = np.array([v for v, _ in vertical])
    return {
        "positions": [cp.name for cp in scene.check_poles],
        "truth_m": truth,
        "vertical_line_m": hv.tolist(),
        "vertical_line_sigma_m": [s for _, s in vertical],
        "vertical_line_average_error_m": float(np.mean(np.abs(hv - truth))),
        "two_point_m": free,
        "two_point_average_error_m": float(np.mean(np.abs(np.array(free) - truth))),
    }


def _sample_plane_subsets(
    survey: Survey, rng: np.random.Generator, draws: int
) -> list[tuple[int, set[str]]]:
    """The paper's random process: 3-6 of the planes, 2-4 poles of each, `draws` times each."""
    planes = group_planes(survey)
    out = []
    for n_planes in range(3, min(6, len(planes)) + 1):
        for per_plane in (2, 3, 4):
            for _ in range(draws):
                chosen = rng.choice(len(planes), size=n_planes, replace=False)
                poles: set[str] = set()
                for k in chosen:
                    names = list(planes[k].poles)
                    take = min(per_plane, len(names))
                    poles |= set(rng.choice(names, size=take, replace=False).tolist())
                out.append((len(poles), poles))
    return out


def partial_study(
    scene: Scene,
    survey: Survey,
    clicks: ObstacleClicks,
    seed: int,
    draws: int = 10,
    calibrate: str = "planes",
) -> dict[str, Any]:
    """Fig. 12-13 and Eq. 9: obstacle-height error over random pole subsets.

    `planes` follows the paper (planes + regulation, two-point height, 3-6 planes of 2-4
    poles); `resection` draws random subsets of 3..25 poles and uses the one-point height in
    GCS. Each calibration is scored twice: with the clicked obstacle points (the paper's
    figure) and with exact pixels (the error the calibration alone causes).
    """
    rng = rng_for(seed, _PARTIAL + (0 if calibrate == "planes" else 100))
    exact = click_obstacles(scene, rng, 0.0)
    exact = ObstacleClicks(
        exact.names,
        exact.foot_left,
        exact.foot_right,
        exact.top_left,
        exact.top_right,
        clicks.sigma_px,
    )
    poles_xy = {p.pole: p.xyz_gcs[:2] for p in survey.points if p.pole is not None}
    all_xy = np.array(list(poles_xy.values()))
    if calibrate == "planes":
        subsets = _sample_plane_subsets(survey, rng, draws)
        fit_cal: Callable[[Survey], StereoCalibration] = _planes_regulated
        measure: Callable[[StereoCalibration, ObstacleClicks], Array] = two_point_heights
    else:
        names = sorted(poles_xy)
        subsets = [
            (n, set(rng.choice(names, size=n, replace=False).tolist()))
            for n in (3, 4, 5, 6, 8, 10, 12, 16, 20, 25)
            for _ in range(draws)
        ]
        fit_cal = calibrate_resection

        def measure(cal: StereoCalibration, c: ObstacleClicks) -> Array:
            return one_point_heights(cal, c)[0]

    truth = paper.OBSTACLE_HEIGHT_M
    rows: list[dict[str, Any]] = []
    for n, poles in subsets:
        sub = survey.subset({p.id for p in survey.points if p.pole in poles})
        ratio = area_ratio_percent(np.array([poles_xy[p] for p in poles]), all_xy)
        try:
            cal = fit_cal(sub)
            err = float(np.mean(np.abs(measure(cal, clicks) - truth)))
            err_cal = float(np.mean(np.abs(measure(cal, exact) - truth)))
            reason = ""
        except GeometryError as exc:
            err, err_cal, reason = float("nan"), float("nan"), str(exc).split(" (ids")[0]
        rows.append(
            {
                "n_poles": n,
                "poles": sorted(poles),
                "area_percent": ratio,
                "error_m": err,
                "calibration_error_m": err_cal,
                "refused": reason,
            }
        )
    out: dict[str, Any] = {
        "method": calibrate,
        "samples": rows,
        "refused": int(sum(1 for r in rows if r["refused"])),
    }
    for key, tag in (("error_m", ""), ("calibration_error_m", "calibration_")):
        keep = keep_best([r[key] for r in rows], [r["n_poles"] for r in rows])
        kept = [r for r, k in zip(rows, keep, strict=True) if k and np.isfinite(r[key])]
        fit = fit_exponential([r["area_percent"] for r in kept], [r[key] for r in kept])
        by_n: dict[int, list[float]] = {}
        for r in kept:
            by_n.setdefault(r["n_poles"], []).append(r[key])
        out[f"{tag}kept"] = len(kept)
        out[f"{tag}mean_error_by_poles_m"] = {
            str(k): float(np.mean(v)) for k, v in sorted(by_n.items())
        }
        out[f"{tag}fit"] = {
            "a_m": fit.a,
            "b_per_percent": fit.b,
            "a_ci_m": list(fit.a_ci),
            "b_ci": list(fit.b_ci),
            "n": fit.n,
            "rms_m": fit.rms,
        }
    return out


def target_statistics(scene: Scene, seeds: range, sigma_px: float = 0.5) -> dict[str, Any]:
    """The issue's accuracy targets for the default method, over many seeds (medians).

    Each seed draws a new survey (calibration clicks at `sigma_px`) and new obstacle clicks at
    0.5 px and 0.2 px. Coverage counts true values inside +/- 1 predicted sigma.
    """
    truth = paper.OBSTACLE_HEIGHT_M
    per_seed: dict[str, list[float]] = {
        k: []
        for k in (
            "one_point_05",
            "two_point_05",
            "one_point_02",
            "two_point_02",
            "vertical_line_05",
            "pole_error_m",
        )
    }
    inside, total = 0, 0
    for seed in seeds:
        survey = simulate_survey(scene, rng_for(seed, _SURVEY), sigma_px)
        cal = calibrate_resection(survey)
        for tag, sig, stream in (("05", 0.5, _OBSTACLE), ("02", 0.2, _OBSTACLE_FINE)):
            clicks = click_obstacles(scene, rng_for(seed, stream), sig)
            h1, s1 = one_point_heights(cal, clicks)
            h2 = vertical_difference_heights(cal, clicks)
            per_seed[f"one_point_{tag}"].append(float(np.mean(np.abs(h1 - truth)) / truth * 100))
            per_seed[f"two_point_{tag}"].append(float(np.mean(np.abs(h2 - truth)) / truth * 100))
            if tag == "05":
                hv, sv = vertical_line_heights(cal, clicks)
                per_seed["vertical_line_05"].append(
                    float(np.mean(np.abs(hv - truth)) / truth * 100)
                )
                inside += int(np.sum(np.abs(h1 - truth) <= s1) + np.sum(np.abs(hv - truth) <= sv))
                total += 2 * len(h1)
        per_seed["pole_error_m"].append(table2(scene, cal, seed)["vertical_line_average_error_m"])
    return {
        "seeds": len(seeds),
        "median": {k: float(np.median(v)) for k, v in per_seed.items()},
        "p90": {k: float(np.percentile(v, 90)) for k, v in per_seed.items()},
        "coverage_1sigma": inside / total,
        "coverage_points": total,
    }
