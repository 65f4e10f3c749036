"""Run every experiment, write DIR/report.md, PNG figures and DIR/results.json."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from towerwatch.fileio import write_atomic
from towerwatch.geometry.gcs_align import alignment_error, gcs_from_wcs
from towerwatch.geometry.resection import calibrate_resection
from towerwatch.reproduce import experiments as ex
from towerwatch.reproduce import figures, paper
from towerwatch.sim.scene import Scene

TARGET_SEEDS = 30

TABLE3_ORDER = (
    "before_f_regulation",
    "after_f_regulation",
    "partial_two_point",
    "gcs_one_point",
    "partial_one_point",
    "resection_one_point",
    "resection_two_point",
    "resection_vertical_line",
)
TABLE3_LABEL = {
    "before_f_regulation": "planes, two-point, before f regulation",
    "after_f_regulation": "planes, two-point, after f regulation",
    "partial_two_point": "planes (partial poles), two-point",
    "gcs_one_point": "planes + GCS step, one-point",
    "partial_one_point": "planes (partial) + GCS step, one-point",
    "resection_one_point": "resection (ours), one-point",
    "resection_two_point": "resection (ours), two-point vertical difference",
    "resection_vertical_line": "resection (ours), two-point as one vertical line",
}


def _f(v: float | None, nd: int = 2) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


def run_all(scene: Scene, seed: int, target_seeds: int = TARGET_SEEDS) -> dict[str, Any]:
    """Every experiment of the reproduction; returns results plus the objects figures need."""
    t0 = time.perf_counter()
    t3 = ex.table3(scene, seed)
    cals = t3["calibrations"]
    survey = t3["survey"]
    clicks = ex.click_obstacles(scene, ex.rng_for(seed, 1), 0.5)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    studies = {
        "planes (paper)": ex.partial_study(scene, survey, clicks, seed, calibrate="planes"),
        "resection (ours)": ex.partial_study(scene, survey, clicks, seed, calibrate="resection"),
    }
    timings["partial_s"] = time.perf_counter() - t
    t = time.perf_counter()
    targets = ex.target_statistics(scene, range(seed, seed + target_seeds))
    timings["targets_s"] = time.perf_counter() - t
    t = time.perf_counter()
    cal_times = []
    for _ in range(5):
        t1 = time.perf_counter()
        calibrate_resection(survey)
        cal_times.append(time.perf_counter() - t1)
    timings["resection_calibration_100_points_median_s"] = float(np.median(cal_times))
    results: dict[str, Any] = {
        "scene": scene.name,
        "seed": seed,
        "table1": {k: v for k, v in ex.table1(scene, seed).items() if k != "calibration"},
        "area_ratio": ex.area_ratios(scene, survey),
        "table2": {
            "resection": ex.table2(scene, cals["resection"], seed),
            "planes_gcs": ex.table2(scene, cals["gcs"], seed),
        },
        "regulation": {
            name: [
                {"iteration": s.iteration, "k": s.k, "fl_px": s.fl_px, "fr_px": s.fr_px}
                for s in cals[key].regulation
            ]
            for name, key in (("planes", "after"), ("planes_partial", "partial"))
        },
        "alignment_H_m": {
            "planes_before_regulation": alignment_error(
                gcs_from_wcs(cals["before"], survey), survey
            ),
            "planes_after_regulation": alignment_error(cals["gcs"], survey),
            "planes_partial": alignment_error(cals["partial"], t3["partial_survey"]),
            "resection": alignment_error(cals["resection"], survey),
            "true_cameras": alignment_error(ex.true_calibration(scene), survey),
        },
        "table3": {k: t3["methods"][k] for k in TABLE3_ORDER},
        "partial": {
            name: {k: v for k, v in st.items() if k != "samples"} | {"samples": st["samples"]}
            for name, st in studies.items()
        },
        "targets": targets,
        "focal_px": {
            name: {"left": c.left.focal_px, "right": c.right.focal_px} for name, c in cals.items()
        },
    }
    timings["total_s"] = time.perf_counter() - t0
    results["timings"] = timings
    results["machine"] = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
    }
    return {"results": results, "calibrations": cals, "studies": studies}


def write_report(out: Path, scene: Scene, run: dict[str, Any]) -> None:
    """Write figures, results.json and report.md into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    r = run["results"]
    figures.setup_top_view(scene, out / "fig_setup.png")
    figures.regulation_trace(
        {"all poles": run["calibrations"]["after"], "partial": run["calibrations"]["partial"]},
        out / "fig7_regulation.png",
    )
    figures.table3_heights(r["table3"], out / "fig_table3.png")
    figures.partial_by_poles(run["studies"], out / "fig12_partial_poles.png")
    figures.partial_by_area(run["studies"], out / "fig13_partial_area.png")
    write_atomic(out / "results.json", json.dumps(r, indent=1) + "\n")
    write_atomic(out / "report.md", render_markdown(r))


def _table3_md(r: dict[str, Any]) -> list[str]:
    lines = [
        "| method | " + " | ".join(str(i) for i in range(1, 10)) + " | ME % (paper def.) | "
        "mean abs. rel. error % | SE m | paper ME % | paper SE m |",
        "|---|" + "---|" * 9 + "---|---|---|---|---|",
    ]
    for k in TABLE3_ORDER:
        m = r["table3"][k]
        p = paper.TABLE3.get(k)
        hs = " | ".join(f"{h:.3f}" for h in m["heights_m"])
        lines.append(
            f"| {TABLE3_LABEL[k]} | {hs} | {m['me_percent']:.2f} | "
            f"{m['mean_abs_rel_error_percent']:.2f} | {m['se_m']:.3f} | "
            f"{_f(p['me_percent'] if p else None)} | {_f(p['se_m'] if p else None)} |"
        )
    lines.append(
        "| paper, after f regulation | "
        + " | ".join(f"{h:.3f}" for h in paper.TABLE3["after_f_regulation"]["heights_m"])
        + " | 6.64 | | 0.15 | | |"
    )
    return lines


def _by_n_tail(r: dict[str, Any], study: str, tag: str) -> str:
    """Mean error of the largest pole counts of a study (the last third), formatted."""
    vals = list(r["partial"][study][f"{tag}mean_error_by_poles_m"].values())
    return f"{np.mean(vals[-max(1, len(vals) // 3) :]):.3f}"


def _by_n_head(r: dict[str, Any], study: str) -> str:
    vals = list(r["partial"][study]["mean_error_by_poles_m"].values())
    return f"{vals[0]:.3f}"


def render_markdown(r: dict[str, Any]) -> str:
    """The human-readable report: every table with the paper's figure beside ours."""
    t1, ar, t2, tg = r["table1"], r["area_ratio"], r["table2"], r["targets"]
    t3 = r["table3"]
    med = tg["median"]
    H = r["alignment_H_m"]
    reg = r["regulation"]["planes"]
    L: list[str] = []
    L += [
        "# towerwatch reproduction of the seed paper",
        "",
        f"Scene `{r['scene']}`, seed {r['seed']}; run time {r['timings']['total_s']:.1f} s on "
        f"{r['machine']['processor']} ({r['machine']['platform']}, Python "
        f"{r['machine']['python']}).",
        "",
        "Everything here is simulated: the paper's field set-up rebuilt as data "
        "(`src/towerwatch/sim/scenes/paper.json`): two domes 2 m apart and 13 m up, "
        "1920 x 1080, focal lengths 5184.2 / 5088.2 px (the paper's first calibration), a 5 x 5 "
        "grid of 4 m poles at 5 m spacing from 75 m, the 1.72 m obstacle at 9 positions, and a "
        "3 m x 4 m checkerboard at 80 m in 5 orientations. Clicks carry Gaussian noise of "
        "0.5 px per axis. The simulation was not tuned toward the paper's numbers; where they "
        "differ, the text says why we think they do.",
        "",
        "![set-up](fig_setup.png)",
        "",
        "## Table 1: checkerboard calibration at 80 m",
        "",
        "| pair | " + " | ".join(t1["pairs"]) + " | average error m |",
        "|---|" + "---|" * (len(t1["pairs"]) + 1),
        "| real (ours) | " + " | ".join(f"{v:.2f}" for v in t1["real_m"]) + " | |",
        "| reconstructed (ours) | "
        + " | ".join(f"{v:.2f}" for v in t1["reconstructed_m"])
        + f" | {t1['average_error_m']:.2f} |",
        "| real (paper) | " + " | ".join(f"{v:.2f}" for v in paper.TABLE1_REAL_M) + " | |",
        "| reconstructed (paper) | "
        + " | ".join(f"{v:.2f}" for v in paper.TABLE1_RECONSTRUCTED_M)
        + f" | {paper.TABLE1_AVERAGE_ERROR_M:.2f} |",
        "",
        f"The checkerboard calibration gives focal lengths {t1['focal_px']['left']:.0f} / "
        f"{t1['focal_px']['right']:.0f} px (true 5184 / 5088) and a baseline of "
        f"{t1['baseline_m']:.2f} m (true {t1['true_baseline_m']:.2f} m). A 4 m board at 80 m "
        "spans about 200 px: its five views barely constrain perspective, so focal length "
        f"and distance trade off freely (the focal length's own 1-sigma is "
        f"{t1['focal_sigma_percent']['left']:.0f} % / {t1['focal_sigma_percent']['right']:.0f} %"
        " of f; towerwatch refuses such a calibration, and the guard was switched off here). "
        "Our corner pairs are inner corners 1.5 m and 2 m apart rather than the paper's 2 m and "
        "3 m.",
        "",
        "Here the simulation disagrees with the paper. Distances on the board itself come out "
        "nearly right, because the calibration was fitted to exactly those corners; the "
        "failure shows as soon as the calibration is used off the board: the 1.72 m obstacle "
        f"measures {t1['obstacle_two_point']['mean_abs_rel_error_percent']:.0f} % wrong on "
        f"average (mean of the nine heights "
        f"{np.mean(t1['obstacle_two_point']['heights_m']):.2f} m) with this calibration. The "
        "paper's 16.58 m errors on the board's own corners need more than ideal clicks: a "
        "warped board or corner detections of several pixels would do it.",
        "",
        "## Calibration area over the overlapping field of view",
        "",
        "| | ours % | paper % |",
        "|---|---|---|",
        f"| checkerboard (5 views) | {ar['checkerboard_percent']:.2f} | "
        f"{paper.AREA_RATIO_PERCENT['checkerboard']} |",
        f"| poles (25 positions) | {ar['poles_percent']:.2f} | "
        f"{paper.AREA_RATIO_PERCENT['poles']} |",
        "",
        "The ratio is the convex hull of the calibration points in the left image over the "
        "part of the left image that the right camera also sees at the pole field's mean "
        f"distance ({ar['depth_of_overlap_plane_m']:.0f} m; "
        f"{100 * ar['overlap_fraction_of_image']:.1f} % of the image).",
        "",
        "## Table 2: the 3 m pole at 5 positions",
        "",
        "| | " + " | ".join(t2["resection"]["positions"]) + " | average error m |",
        "|---|" + "---|" * (len(t2["resection"]["positions"]) + 1),
        "| resection, vertical line (ours) | "
        + " | ".join(f"{v:.3f}" for v in t2["resection"]["vertical_line_m"])
        + f" | {t2['resection']['vertical_line_average_error_m']:.3f} |",
        "| resection, free two-point (ours) | "
        + " | ".join(f"{v:.3f}" for v in t2["resection"]["two_point_m"])
        + f" | {t2['resection']['two_point_average_error_m']:.3f} |",
        "| planes + GCS, vertical line | "
        + " | ".join(f"{v:.3f}" for v in t2["planes_gcs"]["vertical_line_m"])
        + f" | {t2['planes_gcs']['vertical_line_average_error_m']:.3f} |",
        "| paper | "
        + " | ".join(f"{v:.3f}" for v in paper.TABLE2_HEIGHTS_M)
        + f" | {paper.TABLE2_AVERAGE_ERROR_M:.3f} |",
        "",
        "Our check poles stand between the calibration positions and were not used to "
        "calibrate. The vertical-line reconstruction estimates one (x, y) for all four markers "
        "of a plumb pole, so the height rests on the angle between markers at a depth pooled "
        "over 16 pixel coordinates, instead of on two independent depths.",
        "",
        "## Fig. 7: focal-length regulation",
        "",
        "| i | k | fl px | fr px (in the k-scaled right image) | fl - fr px |",
        "|---|---|---|---|---|",
    ]
    for s in reg:
        L.append(
            f"| {s['iteration']} | {s['k']:.6f} | {s['fl_px']:.1f} | {s['fr_px']:.1f} | "
            f"{s['fl_px'] - s['fr_px']:.2f} |"
        )
    L += [
        "",
        f"Paper: {paper.REGULATION_ITERATIONS} calibrations, final |fl - fr| = "
        f"{paper.REGULATION_FINAL_EPSILON_PX} px, focal lengths {paper.FOCAL_AFTER_PX['left']} / "
        f"{paper.FOCAL_AFTER_PX['right']} px. Ours: {len(reg)} calibrations. Zhang's method is "
        "equivariant under image scaling once the principal point it holds moves with the "
        "resized image, so k2 = fl1 / fr1 (Eq. 1) lands at once; holding the principal point "
        "at the unscaled image centre instead, we measured 8 calibrations, close to the "
        "paper's 9. The fl and fr "
        "here are the per-camera Zhang estimates; the stereo step assumes equal focal lengths "
        "(the paper's 'ideal stereo vision model'), which is why regulation matters for the "
        "planes method. For the resection method, which estimates each focal length on its "
        "own, scaling the right image changes nothing but the units (tested): regulation "
        "converges in two calibrations and leaves the reconstruction unchanged.",
        "",
        "![regulation](fig7_regulation.png)",
        "",
        "Alignment error H of Eq. 8 (largest per-pole error after the WCS -> GCS step):",
        "",
        "| calibration | H ours m | H paper m |",
        "|---|---|---|",
        f"| planes, before regulation | {_f(H['planes_before_regulation'], 3)} | "
        f"{paper.H_BEFORE_REGULATION_M} |",
        f"| planes, after regulation | {_f(H['planes_after_regulation'], 3)} | "
        f"{paper.H_AFTER_REGULATION_M} |",
        f"| planes, partial poles | {_f(H['planes_partial'], 3)} | {paper.H_PARTIAL_M} |",
        f"| resection (ours, no alignment step needed) | {_f(H['resection'], 3)} | |",
        f"| the true cameras (noise floor of the clicks) | {_f(H['true_cameras'], 3)} | |",
        "",
        "H is computed from markers triangulated from their clicks, so even perfect cameras "
        "leave an H of the size in the last row: at 85 m a 0.5 px click moves a triangulated "
        "point by about 0.5 m in depth. After regulation the planes method reaches that floor; "
        "the paper's 0.27 m suggests finer clicks than our 0.5 px, or an H taken over fewer "
        "poles.",
        "",
        "## Table 3: the 1.72 m obstacle at 9 positions",
        "",
    ]
    L += _table3_md(r)
    L += [
        "",
        "ME follows the paper's definition, which its Table 3 reproduces in four of five "
        "columns: the error of the mean of the nine heights, |mean(h) - 1.72| / 1.72. That "
        "hides scatter (the paper's partial two-point column has ME 0.57 % with SE 0.22 m), so "
        "we also give the mean absolute relative error, mean(|h - 1.72|) / 1.72, and judge our "
        "targets on it. SE is the RMS error about 1.72 m (it reproduces the paper's SE "
        "column). The paper's one-point column is the Y coordinate in its GCS; ours is z.",
        "",
        "![table3](fig_table3.png)",
        "",
        "## Fig. 12-13 and Eq. 9: partial calibration",
        "",
        "| study | error of | samples | refused as untrustworthy | fit E = a exp(-b x) | "
        "a 95 % CI | b 95 % CI |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, st in r["partial"].items():
        for tag, label in (("", "clicked points"), ("calibration_", "calibration only")):
            f = st[f"{tag}fit"]
            L.append(
                f"| {name} | {label} | {len(st['samples'])} | {st['refused']} | "
                f"E = {f['a_m']:.3g} exp(-{f['b_per_percent']:.3g} x) m | "
                f"[{f['a_ci_m'][0]:.3g}, {f['a_ci_m'][1]:.3g}] | "
                f"[{f['b_ci'][0]:.3g}, {f['b_ci'][1]:.3g}] |"
            )
    L += [
        f"| paper | clicked points | 120 | | E = {paper.EQ9['a']} exp(-{paper.EQ9['b']} x) | | |",
        "",
        "x is the distribution-area ratio in percent (hull of the chosen pole feet over the "
        "400 m^2 hull of all 25). The paper's planes study draws 3-6 of its planes and 2-4 "
        "poles from each, 10 times each; the worst 10 % per pole count are dropped before "
        "fitting. Our resection study draws random subsets of 3-25 poles. The paper does not "
        "state E's unit; ours is metres of mean absolute height error, so compare decay "
        "rates b rather than a. Calibrations our estimator refuses (ill-conditioned or "
        "degenerate pole layouts) count as the worst samples; the paper kept them and removed "
        "'singular solutions' only by the 10 % rule.",
        "",
        "Where we disagree with the paper: the planes method's two-point height barely "
        "depends on the pole subset here. With exact obstacle pixels its error is "
        f"{_by_n_tail(r, 'planes (paper)', 'calibration_')} m once 5 or more poles are "
        "used: a length measured within one depth slice is insensitive to the calibration's "
        "errors, which mostly scale depth. Its clicked-point error stays near "
        f"{_by_n_tail(r, 'planes (paper)', '')} m, set by the click noise (the Euclidean "
        "distance is biased upward by independent depth errors of the two end points). "
        "The one-point height in GCS does depend on the calibration, and our resection "
        "study shows the paper's trend: "
        f"{_by_n_head(r, 'resection (ours)')} m with 3 poles down to "
        f"{_by_n_tail(r, 'resection (ours)', '')} m with all of them. Its decay rate "
        f"b = {r['partial']['resection (ours)']['fit']['b_per_percent']:.3f} per percent is "
        f"{paper.EQ9['b'] / r['partial']['resection (ours)']['fit']['b_per_percent']:.0f} "
        f"times slower than the paper's {paper.EQ9['b']}: the paper's "
        "errors at small area were far larger (tens of centimetres to metres), which points "
        "to ill-conditioned calibrations that an estimator with a conditioning check refuses.",
        "",
    ]
    for name, st in r["partial"].items():
        by_n = st["mean_error_by_poles_m"]
        by_n_cal = st["calibration_mean_error_by_poles_m"]
        L += [
            f"| {name}: poles | " + " | ".join(by_n) + " |",
            "|---|" + "---|" * len(by_n),
            "| mean error, clicked points, m | "
            + " | ".join(f"{v:.3f}" for v in by_n.values())
            + " |",
            "| mean error, calibration only, m | "
            + " | ".join(f"{by_n_cal.get(k, float('nan')):.3f}" for k in by_n)
            + " |",
            "",
        ]
    L += [
        "![by poles](fig12_partial_poles.png) ![by area](fig13_partial_area.png)",
        "",
        f"## Targets (default method, medians over {tg['seeds']} seeds)",
        "",
        "| target | measured | goal | paper |",
        "|---|---|---|---|",
        f"| one-point height, 0.5 px clicks: mean abs. rel. error | "
        f"{med['one_point_05']:.2f} % | <= 3.5 % | 10.46 % |",
        f"| two-point (vertical difference), 0.5 px | {med['two_point_05']:.2f} % | <= 5 % | "
        "6.64 % |",
        f"| two-point as one vertical line, 0.5 px | {med['vertical_line_05']:.2f} % | | |",
        f"| one-point, 0.2 px obstacle points | {med['one_point_02']:.2f} % | <= 1.5 % | |",
        f"| two-point (vertical difference), 0.2 px | {med['two_point_02']:.2f} % | <= 2 % | |",
        f"| 3 m pole height error | {med['pole_error_m']:.3f} m | <= 0.03 m | 0.12 m |",
        f"| 100-point calibration time | "
        f"{r['timings']['resection_calibration_100_points_median_s']:.3f} s | <= 1 s | |",
        f"| true value within +/- 1 sigma | {100 * tg['coverage_1sigma']:.1f} % of "
        f"{tg['coverage_points']} | 60-75 % | |",
        "",
        "90th percentiles over the seeds: "
        + ", ".join(f"{k} {v:.3g}" for k, v in tg["p90"].items())
        + ".",
        "",
        f"Single-seed Table 3 values above move by about a third of their size from seed to "
        f"seed (nine positions share one calibration), which is why the targets use medians "
        f"over seeds. This run's resection one-point figure: "
        f"{t3['resection_one_point']['mean_abs_rel_error_percent']:.2f} %.",
        "",
    ]
    return "\n".join(L)
