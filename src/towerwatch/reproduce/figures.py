"""PNG figures of the reproduction (matplotlib, Agg backend; one function per figure)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from towerwatch.geometry.calibration import StereoCalibration  # noqa: E402
from towerwatch.geometry.partial import ExponentialFit  # noqa: E402
from towerwatch.reproduce import paper  # noqa: E402
from towerwatch.sim.scene import Scene  # noqa: E402


def _save(fig: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    plt.close(fig)
    tmp.replace(path)


def setup_top_view(scene: Scene, path: Path) -> None:
    """Top view (GCS x, y) of cameras, calibration poles, partial subset, obstacles, boards."""
    fig, ax = plt.subplots(figsize=(6, 6))
    g = scene.poles
    xs, ys = np.meshgrid(g.x_m, g.y_m)
    ax.scatter(xs.ravel(), ys.ravel(), marker="s", c="k", s=18, label="calibration poles")
    part = [(g.x_m[int(p[2]) - 1], g.y_m[int(p[1]) - 1]) for p in scene.partial_poles]
    if part:
        px, py = zip(*part, strict=True)
        ax.scatter(
            px, py, facecolors="none", edgecolors="tab:orange", s=120, label="partial subset"
        )
    ox = [o.foot_gcs[0] for o in scene.obstacles]
    oy = [o.foot_gcs[1] for o in scene.obstacles]
    ax.scatter(ox, oy, marker="^", c="tab:red", label="1.72 m obstacle")
    cx = [c.foot_gcs[0] for c in scene.check_poles]
    cy = [c.foot_gcs[1] for c in scene.check_poles]
    ax.scatter(cx, cy, marker="x", c="tab:green", label="check poles (Table 2)")
    for cam in (scene.left, scene.right):
        ax.scatter([cam.position_gcs[0]], [cam.position_gcs[1]], marker="o", c="tab:blue")
    ax.annotate("cameras (13 m)", (scene.left.position_gcs[0], 2.0))
    b = scene.checkerboards[0]
    ax.plot(
        [b.center_gcs[0] - b.size_m[0] / 2, b.center_gcs[0] + b.size_m[0] / 2],
        [b.center_gcs[1]] * 2,
        c="tab:purple",
        lw=3,
        label="checkerboard (4 m)",
    )
    ax.set_xlabel("x across the line (m)")
    ax.set_ylabel("y along the line (m)")
    ax.set_title(f"Scene '{scene.name}' seen from above")
    ax.set_xlim(-20, 20)
    ax.legend(loc="center left", fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, path)


def regulation_trace(cals: dict[str, StereoCalibration], path: Path) -> None:
    """Fig. 7 analogue: fl and fr per calibration, and epsilon and k."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, cal in cals.items():
        it = [s.iteration for s in cal.regulation]
        axes[0].plot(it, [s.fl_px for s in cal.regulation], "o-", label=f"{name}: fl")
        axes[0].plot(it, [s.fr_px for s in cal.regulation], "s--", label=f"{name}: fr (k-scaled)")
        eps = [abs(s.epsilon_px) for s in cal.regulation]
        axes[1].plot(it, eps, "o-", label=f"{name}: |fl-fr| px")
        dk = [abs(s.k - 1) * 1e4 for s in cal.regulation]
        axes[1].plot(it, dk, "x:", label=f"{name}: |k-1| x 1e4")
    axes[0].set_xlabel("calibration i")
    axes[0].set_ylabel("focal length (px)")
    axes[0].legend(fontsize=8)
    axes[1].set_yscale("log")
    axes[1].axhline(1.0, c="gray", lw=0.8)
    axes[1].set_xlabel("calibration i")
    axes[1].legend(fontsize=8)
    fig.suptitle("Focal-length regulation (paper Fig. 7: 9 calibrations, final |fl-fr| = 0.9 px)")
    _save(fig, path)


def table3_heights(methods: dict[str, dict[str, Any]], path: Path) -> None:
    """Obstacle heights at the 9 positions per method against the truth."""
    fig, ax = plt.subplots(figsize=(10, 4.5))
    pos = np.arange(1, 10)
    for k, (name, m) in enumerate(methods.items()):
        ax.plot(pos + (k - len(methods) / 2) * 0.06, m["heights_m"], "o", label=name, ms=4)
    ax.axhline(paper.OBSTACLE_HEIGHT_M, c="k", lw=1, label="truth 1.72 m")
    ax.set_xlabel("obstacle position")
    ax.set_ylabel("measured height (m)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax.set_title("Table 3 analogue: obstacle height by method")
    _save(fig, path)


_PARTIAL_KINDS = (("", "clicked points", "-"), ("calibration_", "calibration only", ":"))


def partial_by_poles(studies: dict[str, dict[str, Any]], path: Path) -> None:
    """Fig. 12 analogue: mean obstacle-height error against the number of poles."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, st in studies.items():
        for tag, label, style in _PARTIAL_KINDS:
            d = st[f"{tag}mean_error_by_poles_m"]
            ax.plot([int(k) for k in d], list(d.values()), "o" + style, label=f"{name}, {label}")
    ax.set_xlabel("number of poles used")
    ax.set_ylabel("mean |height error| (m), worst 10 % removed")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Partial calibration: error vs pole count (Fig. 12)")
    _save(fig, path)


def partial_by_area(studies: dict[str, dict[str, Any]], path: Path) -> None:
    """Fig. 13 analogue: error against distribution-area ratio with the exponential fits."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    x = np.linspace(0, 100, 200)
    seen: list[float] = []
    for name, st in studies.items():
        for tag, label, style in _PARTIAL_KINDS:
            key = f"{tag}error_m"
            rows = [r for r in st["samples"] if np.isfinite(r[key])]
            seen += [r[key] for r in rows]
            pts = ax.scatter(
                [r["area_percent"] for r in rows],
                [r[key] for r in rows],
                s=8,
                alpha=0.4,
                marker="o" if not tag else "x",
            )
            f = st[f"{tag}fit"]
            fit = ExponentialFit(
                f["a_m"],
                f["b_per_percent"],
                tuple(f["a_ci_m"]),
                tuple(f["b_ci"]),
                f["n"],
                f["rms_m"],
            )
            ax.plot(
                x,
                fit(x),
                style,
                color=np.asarray(pts.get_facecolor())[0, :3],
                label=f"{name}, {label}: {fit.a:.3g} exp(-{fit.b:.3g} x)",
            )
    ax.set_xlabel("distribution-area ratio x (%)")
    ax.set_ylabel("mean |height error| (m)")
    ax.set_yscale("log")
    if seen:  # the data's range: an extrapolated fit must not squash the samples
        ax.set_ylim(0.5 * min(seen), 2.0 * max(seen))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Partial calibration: error vs area (Fig. 13, Eq. 9)")
    _save(fig, path)
