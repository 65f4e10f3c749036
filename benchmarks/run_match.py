"""Epipolar matcher speed (before/after) and `towerwatch match` on a real pair; prints Markdown.

    .venv/bin/python benchmarks/run_match.py [--queries 2000] [--seed 0] [--out FILE]

Speed: every call of `vision.epipolar.match_along_epipolar` timed on two demo-site cases of
tests/vision/test_epipolar.py (1920x1080, f = 5390 px, B = 2 m, depths 25-500 m): the
rendered textured walls (the test's 150 wall points) and the demo scene itself (400 seeded
points with gradient texture). "before" is the module at commit BEFORE_COMMIT (read with
`git show`, exhaustive 0.25 px search in float64), timed call by call interleaved with the
current one, so that the machine's load falls on both alike; "exhaustive" is the current
module scoring every sample (MatchParams(exhaustive=True)).

Real pair: the Middlebury 2014 "motorcycle" pair at quarter size with ground-truth
disparity, as scikit-image ships it inside its wheel (`skimage.data.stereo_motorcycle`, no
download), through the `towerwatch match` command on files: a calibration from the pair's
published intrinsics (f, principal point, doffs, baseline; R = I), the depth range from the
ground-truth disparity range (+-5 %), seeded queries on textured pixels (15x15 gray std > 5)
with valid ground truth whose match lies inside the right image. Occluded queries (hidden
in the right view, found from the ground truth) are kept: answering one is an error.
Progress on stderr.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from types import ModuleType
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(ROOT / "tests" / "vision"))
sys.path.insert(0, str(ROOT / "tests" / "cli"))
from machine import machine  # noqa: E402
from test_epipolar import DEPTHS, WALL_DEPTH_M, WALL_HEIGHT_M, WALLS, _wall_points  # noqa: E402

from towerwatch.commands import match as match_command  # noqa: E402
from towerwatch.formats.calibration_file import calibration_from_dict  # noqa: E402
from towerwatch.geometry.camera import Camera, project  # noqa: E402
from towerwatch.sim.optics import camera_at, preset_position  # noqa: E402
from towerwatch.sim.render import Renderer  # noqa: E402
from towerwatch.sim.scene import Obstacle, PoleGrid, load_scene  # noqa: E402
from towerwatch.vision import epipolar  # noqa: E402

BEFORE_COMMIT = "da467bef759bc22bc00484174a2bc6b8d890ef54"  # epipolar.py before issue 5
MB_F_PX, MB_CX, MB_CY, MB_DOFFS_PX, MB_BASELINE_M = 994.978, 311.193, 254.877, 31.086, 0.193001


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


@functools.cache
def before_module() -> ModuleType | None:
    """epipolar.py as it was at BEFORE_COMMIT, imported under another name; None without git."""
    try:
        src = subprocess.run(
            ["git", "show", f"{BEFORE_COMMIT}:src/towerwatch/vision/epipolar.py"],
            cwd=ROOT,
            capture_output=True,
            check=True,
            text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        log(f"no 'before' version: {exc}")
        return None
    path = Path(tempfile.mkdtemp()) / "epipolar_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("epipolar_before", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _gray(renderer: Renderer, cam: Camera, seed: int) -> np.ndarray:
    bgr = renderer.render(cam, rng=np.random.default_rng(seed))
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


def speed_cases() -> list[tuple[str, np.ndarray, np.ndarray, tuple[Camera, Camera], list]]:
    """(name, left gray, right gray, cameras, query pixels) of the two demo-site cases."""
    demo = load_scene("demo")
    walls = tuple(
        Obstacle(f"wall{i}", (x, y, 0.0), WALL_HEIGHT_M, "box", w, WALL_DEPTH_M, 0.0)
        for i, (x, y, w) in enumerate(WALLS)
    )
    walls_scene = dataclasses.replace(
        demo, obstacles=walls, conductors=(), check_poles=(), poles=PoleGrid(x_m=(), y_m=())
    )
    out = []
    for name, scene in (("walls", walls_scene), ("demo scene", demo)):
        log(f"rendering {name}")
        cams = (
            camera_at(scene.left, preset_position(scene.left)),
            camera_at(scene.right, preset_position(scene.right)),
        )
        r = Renderer(scene)
        lg, rg = _gray(r, cams[0], 11), _gray(r, cams[1], 12)
        if name == "walls":
            uvs = [tuple(project(cams[0], X)[0]) for X in _wall_points(cams)]
        else:
            rng = np.random.default_rng(5)
            gx, gy = cv2.Sobel(lg, cv2.CV_32F, 1, 0), cv2.Sobel(lg, cv2.CV_32F, 0, 1)
            mag = cv2.GaussianBlur(np.hypot(gx, gy), (0, 0), 5)
            cand = np.argwhere(mag > np.percentile(mag, 40))
            pick = cand[rng.choice(len(cand), 400, replace=False)]
            uvs = [(float(u) + 0.3, float(v) - 0.2) for v, u in pick]
        out.append((name, lg, rg, cams, uvs))
    return out


def _same(a: Any, b: Any) -> bool:
    if (a.uv_right is None) != (b.uv_right is None):
        return False
    if a.uv_right is None:
        return bool(a.reason.split(":")[0] == b.reason.split(":")[0])
    return bool(np.allclose(a.uv_right, b.uv_right, atol=1e-3))


def speed_section() -> str:
    """The "epipolar matcher speed" Markdown section."""
    before = before_module()
    exhaustive = epipolar.MatchParams(exhaustive=True)
    rows, notes = [], []
    for name, lg, rg, cams, uvs in speed_cases():
        log(f"timing {name}: {len(uvs)} queries")
        t: dict[str, list[float]] = {"before": [], "exhaustive": [], "after": []}
        same, edge, n_matched = 0, 0, 0
        for uv in uvs:
            runs = [("after", epipolar.match_along_epipolar, None)]
            runs.append(("exhaustive", epipolar.match_along_epipolar, exhaustive))
            if before is not None:
                runs.append(("before", before.match_along_epipolar, None))
            got = {}
            for key, fn, params in runs:
                t0 = time.perf_counter()
                got[key] = fn(lg, rg, uv, *cams, DEPTHS, params)
                t[key].append(time.perf_counter() - t0)
            n_matched += got["after"].uv_right is not None
            if before is not None:
                if _same(got["before"], got["after"]):
                    same += 1
                elif got["after"].reason.startswith(epipolar.DEPTH_EDGE):
                    edge += 1
        med = {k: 1e3 * statistics.median(v) for k, v in t.items() if v}
        speedup = f"{med['before'] / med['after']:.1f}x" if "before" in med else "n/a"
        before_ms = f"{med['before']:.2f}" if "before" in med else "n/a"
        rows.append(
            f"| {name} | {len(uvs)} | {before_ms} | {med['exhaustive']:.2f} | "
            f"{med['after']:.2f} | {speedup} | {n_matched} |"
        )
        if before is not None:
            notes.append(
                f"{name}: {same} of {len(uvs)} answers identical to before (same pixel within "
                f"0.001 px, or refused for the same reason), {edge} newly refused by the "
                f"half-window check ({epipolar.DEPTH_EDGE}), {len(uvs) - same - edge} other"
            )
    table = "\n".join(rows)
    agreement = "\n".join(f"- {n}" for n in notes)
    return f"""### Epipolar matcher speed

Median milliseconds per `match_along_epipolar` call (forward search, checks and left-right
back-match), 1920x1080 demo-site frames, depths 25-500 m (searched 16.7 m to 50 km: a 640 px
segment). before = commit {BEFORE_COMMIT[:7]} (exhaustive, float64); exhaustive = now with
`MatchParams(exhaustive=True)` (float32, every 0.25 px sample); after = now (integer-pixel
proxy by cv2.matchTemplate, exact refinement of the best and rival peaks).

| case | queries | before ms | exhaustive ms | after ms | before / after | matched after |
|---|---|---|---|---|---|---|
{table}

{agreement}
"""


def motorcycle_files(d: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """Write the pair and its calibration into d; (ground-truth disparity, calibration doc)."""
    from skimage import data  # optional: the bench and test extras

    left, right, disp = data.stereo_motorcycle()
    h, w = disp.shape
    K = np.array([[MB_F_PX, 0, MB_CX], [0, MB_F_PX, MB_CY], [0, 0, 1.0]])
    K_right = K.copy()
    K_right[0, 2] += MB_DOFFS_PX  # the right principal point lies doffs further right
    eye = np.eye(3).tolist()
    cal = {
        "format": "towerwatch.calibration/1",
        "image_size": [w, h],
        "left": {"K": K.tolist(), "dist": [0] * 5, "R": eye, "t": [0, 0, 0]},
        "right": {"K": K_right.tolist(), "dist": [0] * 5, "R": eye, "t": [-MB_BASELINE_M, 0, 0]},
    }
    (d / "cal.json").write_text(json.dumps(cal))
    for name, img in (("left.png", left), ("right.png", right)):
        cv2.imwrite(str(d / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    return disp, cal


def occluded_mask(disp: np.ndarray) -> np.ndarray:
    """Left pixels hidden in the right view: a nearer pixel of the row lands on the same column."""
    valid = np.isfinite(disp)
    D = np.where(valid, disp, -1.0)
    h, w = D.shape
    occ = np.zeros((h, w), dtype=bool)
    u = np.arange(w)
    for v in range(h):
        ur = u - D[v]
        for shift in range(1, 70):  # nearer pixels to the right, up to the disparity range
            nearer = np.zeros(w, dtype=bool)
            nearer[:-shift] = (D[v, shift:] > D[v, :-shift] + 1.0) & (
                np.abs(ur[shift:] - ur[:-shift]) < 0.75
            )
            occ[v] |= nearer
    return occ & valid


def _stats(err: np.ndarray, n: int) -> tuple[str, str, str, str]:
    ae = np.abs(err)
    return (
        f"{len(ae) / n:.1%}",
        f"{np.median(ae):.3f}" if len(ae) else "n/a",
        f"{np.mean(ae <= 1.0):.1%}" if len(ae) else "n/a",
        f"{np.mean(ae > 2.0):.1%}" if len(ae) else "n/a",
    )


def real_pair_section(n_queries: int, seed: int) -> str:
    """The "towerwatch match on a real pair" Markdown section."""
    try:
        import skimage
    except ImportError:
        return "### towerwatch match on a real pair\n\nscikit-image is not installed: skipped.\n"
    d = Path(tempfile.mkdtemp())
    disp, cal = motorcycle_files(d)
    h, w = disp.shape
    valid = np.isfinite(disp)
    gray = cv2.imread(str(d / "left.png"), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    mean = cv2.boxFilter(gray, -1, (15, 15))
    std = np.sqrt(np.maximum(cv2.boxFilter(gray * gray, -1, (15, 15)) - mean**2, 0))
    ok = valid & (std > 5.0)
    ok[:12], ok[-12:], ok[:, :12], ok[:, -12:] = False, False, False, False
    ok &= np.arange(w)[None, :] - np.where(valid, disp, 0) > 12
    cand = np.argwhere(ok)
    pick = cand[np.random.default_rng(seed).choice(len(cand), n_queries, replace=False)]
    occ = occluded_mask(disp)[pick[:, 0], pick[:, 1]]
    fb = MB_F_PX * MB_BASELINE_M
    near = fb / (float(disp[valid].max()) + MB_DOFFS_PX) / 1.05
    far = fb / (float(disp[valid].min()) + MB_DOFFS_PX) * 1.05
    queries = [{"id": f"p{i}", "left": [float(u), float(v)]} for i, (v, u) in enumerate(pick)]
    (d / "q.json").write_text(json.dumps({"queries": queries, "depth_range_m": [near, far]}))

    log(f"towerwatch match: {n_queries} queries on the motorcycle pair")
    parser = argparse.ArgumentParser()
    match_command.register(parser.add_subparsers())
    args = parser.parse_args(
        ["match", *(str(d / n) for n in ("cal.json", "left.png", "right.png", "q.json"))]
    )
    t0 = time.perf_counter()
    doc = args.run(args)
    wall_s = time.perf_counter() - t0
    truth_u = pick[:, 1] - disp[pick[:, 0], pick[:, 1]]
    answered = np.array([m["right"] is not None for m in doc["matches"]])
    right_u = np.array([m["right"][0] if m["right"] else np.nan for m in doc["matches"]])
    err = right_u - truth_u
    reasons = Counter(
        (m["reason"] or "matched").split(":")[0] for m in doc["matches"]
    ).most_common()

    # the same queries without the half-window check, and with the matcher before this issue
    lg = cv2.imread(str(d / "left.png"), cv2.IMREAD_GRAYSCALE)
    rg = cv2.imread(str(d / "right.png"), cv2.IMREAD_GRAYSCALE)
    c = calibration_from_dict(cal)
    variants = {
        "now, back-match uniqueness off": (epipolar, epipolar.MatchParams(unique_back=False)),
        "now, half-window check off": (epipolar, epipolar.MatchParams(half_tol_px=0)),
    }
    before = before_module()
    if before is not None:
        variants[f"before ({BEFORE_COMMIT[:7]})"] = (before, None)
    rows = [("`towerwatch match` (now)", err[answered], answered)]
    # the command again without depth_range_m: its default range from the rig's scale
    (d / "q_default.json").write_text(json.dumps({"queries": queries}))
    args.queries = str(d / "q_default.json")
    doc_default = args.run(args)
    a_def = np.array([m["right"] is not None for m in doc_default["matches"]])
    u_def = np.array([m["right"][0] if m["right"] else np.nan for m in doc_default["matches"]])
    lo, hi = doc_default["depth_range_m"]
    label = f"`towerwatch match`, default depth range ({lo:.2f} m to {hi:.0f} m)"
    rows.append((label, (u_def - truth_u)[a_def], a_def))
    for label, (mod, params) in variants.items():
        log(f"matching again: {label}")
        e, a = [], []
        for (v, u), tu in zip(pick, truth_u, strict=True):
            m = mod.match_along_epipolar(
                lg, rg, (float(u), float(v)), c.left, c.right, (near, far), params
            )
            a.append(m.uv_right is not None)
            e.append(m.uv_right[0] - tu if m.uv_right is not None else np.nan)
        rows.append((label, np.array(e)[np.array(a)], np.array(a)))
    table = []
    for label, e, _ in rows:
        s = _stats(e, n_queries)
        table.append(f"| {label} | {s[0]} | {s[1]} | {s[2]} | {s[3]} |")
    # where the wrong answers of the command come from
    wrong = answered & (np.abs(err) > 2.0)
    visible = answered & ~occ
    split = (
        f"Of the {int(answered.sum())} answers, {int((answered & occ).sum())} are for the "
        f"{int(occ.sum())} occluded queries ({np.mean(np.abs(err[answered & occ]) > 2):.0%} of "
        f"those wrong); {np.mean(np.abs(err[visible]) > 2):.1%} of the answers for visible "
        f"queries are wrong by > 2 px; {int(wrong.sum())} wrong in all, "
        f"{int((wrong & occ).sum())} of them occluded."
    )
    sigma = np.array([m["sigma_px"] if m["right"] else np.nan for m in doc["matches"]])
    good = answered & (np.abs(err) <= 2.0)
    z_rms = float(np.sqrt(np.mean((err[good] / sigma[good]) ** 2)))
    split += (
        f" RMS(error / sigma_px) over the answers within 2 px is {z_rms:.1f} (about 1 on "
        f"rendered frames). It was 4.2 while sigma_px modelled sensor noise only (commit "
        f"6786545): real views differ by more (perspective across the window, lighting, "
        f"resampling), and sigma_px is now scaled by the peak's excess residual over that "
        f"noise (`vision.epipolar._excess_residual`)."
    )
    reason_text = ", ".join(f"{k} {v}" for k, v in reasons)
    version = skimage.__version__
    d_lo, d_hi = float(disp[valid].min()), float(disp[valid].max())
    return f"""### towerwatch match on a real pair

Middlebury 2014 "motorcycle" (quarter size, 741x500, disparity {d_lo:.1f} to {d_hi:.1f} px),
shipped in the scikit-image {version} wheel; calibration from its published intrinsics
(R = I, B = {MB_BASELINE_M} m), depth range {near:.2f}-{far:.2f} m. {n_queries} seeded
queries (seed {seed}) on textured pixels with valid ground truth; error = answered u minus
ground-truth u (v is exact by construction). The command ran in {wall_s:.1f} s
({1e3 * wall_s / n_queries:.1f} ms per query, image reading included).

| matcher | answered | median abs. error px | within 1 px (of answered) | wrong > 2 px (of answered) |
|---|---|---|---|---|
{chr(10).join(table)}

{split}

Reasons (command): {reason_text}.
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--out", default=None, help="also write the Markdown here")
    args = parser.parse_args()
    parts = [
        f"## Correspondence (issue 5)\n\nMachine: {machine()}.\n"
        f"Command: `.venv/bin/python benchmarks/run_match.py --queries {args.queries} "
        f"--seed {args.seed}`.\n"
    ]
    if not args.skip_speed:
        parts.append(speed_section())
    if not args.skip_real:
        parts.append(real_pair_section(args.queries, args.seed))
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    parts.append(f"Load average (1, 5, 15 min) at the end: {load} on {os.cpu_count()} cores.\n")
    text = "\n".join(parts)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
