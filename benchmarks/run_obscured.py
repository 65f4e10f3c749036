"""Registration refusals told apart: hidden by weather (not measured) or moved (camera_moved).

    .venv/bin/python benchmarks/run_obscured.py [--seeds 3]

Scene: the demo site, both cameras' reference frames rendered at their presets. Each
condition renders the current frame (a 0.03/-0.02 deg landing drift, or the move named), lays
the weather over it (`sim.weather`: rain streaks and spray, a fog veil; night: the scene
dimmed to a share of its light plus sensor noise sigma 2), and runs what the cycle runs:
`vision.registration.estimate_rotation`, then, on a refusal that is not a measured move,
`check_overview`. Per condition, over both cameras and `--seeds` frames each: how often the
fine registration answered, the overview correlation and contrast (median, min-max) and the
verdict the cycle would draw (registered / obscured / camera_moved). Markdown on stdout.
"""

from __future__ import annotations

import argparse
import statistics
from collections import Counter
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from towerwatch.sim.optics import camera_at, preset_position
from towerwatch.sim.render import Renderer
from towerwatch.sim.scene import load_scene
from towerwatch.sim.weather import fog, rain
from towerwatch.vision.registration import check_overview, estimate_rotation, prepare_reference

Image = NDArray[np.uint8]
Weather = Callable[[Image, np.random.Generator], Image]


def _night(light: float) -> Weather:
    def dim(image: Image, rng: np.random.Generator) -> Image:
        out = light * image.astype(np.float64) + rng.normal(0.0, 2.0, image.shape)
        return np.clip(out, 0, 255).astype(np.uint8)

    return dim


def _clear(image: Image, _rng: np.random.Generator) -> Image:
    return image


# name, (pan, tilt) offset in degrees, weather, the verdict that is right
CONDITIONS: list[tuple[str, tuple[float, float], Weather, str]] = [
    ("clear", (0.03, -0.02), _clear, "registered"),
    ("light rain (400 drops)", (0.03, -0.02), lambda im, g: rain(im, g, 400), "registered"),
    ("rain (1500 drops)", (0.03, -0.02), lambda im, g: rain(im, g, 1500), "any"),
    ("heavy rain (2500 drops)", (0.03, -0.02), lambda im, g: rain(im, g, 2500), "obscured"),
    ("rain (4000 drops)", (0.03, -0.02), lambda im, g: rain(im, g, 4000), "obscured"),
    ("fog 0.5", (0.03, -0.02), lambda im, g: fog(im, g, 0.5), "obscured"),
    ("fog 0.9", (0.03, -0.02), lambda im, g: fog(im, g, 0.9), "obscured"),
    ("fog 0.97", (0.03, -0.02), lambda im, g: fog(im, g, 0.97), "obscured"),
    ("dusk (5 % light)", (0.03, -0.02), _night(0.05), "obscured"),
    ("night (1 % light)", (0.03, -0.02), _night(0.01), "obscured"),
    ("blank picture", (0.03, -0.02), lambda im, _g: np.full_like(im, 90), "obscured"),
    ("moved 0.6 deg", (0.6, 0.0), _clear, "camera_moved"),
    ("moved 0.6 deg, heavy rain", (0.6, 0.0), lambda im, g: rain(im, g, 2500), "camera_moved"),
    ("moved 1 deg, heavy rain", (1.0, 0.0), lambda im, g: rain(im, g, 2500), "camera_moved"),
    ("moved 3 deg, heavy rain", (3.0, 0.0), lambda im, g: rain(im, g, 2500), "camera_moved"),
    ("moved 1 deg, fog 0.9", (1.0, 0.0), lambda im, g: fog(im, g, 0.9), "camera_moved"),
    ("tilted up 20 deg (sky)", (0.0, -20.0), _clear, "camera_moved"),
]


def _range(values: list[float]) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values):.2f} ({min(values):.2f}-{max(values):.2f})"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3, help="frames per camera and condition")
    args = ap.parse_args()
    scene = load_scene("demo")
    renderer = Renderer(scene)
    specs = {"left": scene.left, "right": scene.right}
    refs = {}
    for side, spec in specs.items():
        cam = camera_at(spec, preset_position(spec))
        image = renderer.render(cam, rng=np.random.default_rng(100))
        refs[side] = (cam, image, prepare_reference(image))
    print("| Condition | fine registration ok | overview ZNCC | contrast | verdicts | right |")
    print("|---|---|---|---|---|---|")
    wrong = 0
    for k, (name, (dpan, dtilt), weather, want) in enumerate(CONDITIONS):
        verdicts: Counter[str] = Counter()
        zncc, contrast = [], []
        ok = 0
        for side, spec in specs.items():
            cam, ref_image, prepared = refs[side]
            home = preset_position(spec)
            pose = replace(home, pan_deg=home.pan_deg + dpan, tilt_deg=home.tilt_deg + dtilt)
            for seed in range(args.seeds):
                rng = np.random.default_rng([k, seed, side == "left"])
                cur = weather(renderer.render(camera_at(spec, pose), rng=rng), rng)
                reg = estimate_rotation(ref_image, cur, cam.K, cam.dist, prepared=prepared)
                if reg.ok:
                    ok += 1
                    verdicts["registered"] += 1
                    continue
                check = None if reg.moved else check_overview(prepared, cur, cam.K)
                if check is not None:
                    zncc.append(check.zncc)
                    contrast.append(check.contrast)
                verdicts["obscured" if check is not None and check.hidden else "camera_moved"] += 1
        n = sum(verdicts.values())
        right = verdicts[want] if want != "any" else verdicts["registered"] + verdicts["obscured"]
        wrong += n - right
        shown = ", ".join(f"{v} {c}" for v, c in sorted(verdicts.items()))
        print(
            f"| {name} | {ok}/{n} | {_range(zncc)} | {_range(contrast)} | {shown} "
            f"| {right}/{n} ({want}) |"
        )
    print(f"\n{wrong} wrong verdicts")
    return 1 if wrong else 0


if __name__ == "__main__":
    raise SystemExit(main())
