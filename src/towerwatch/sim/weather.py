"""Weather painted over a rendered frame: what the simulated domes see in rain and fog.

Fog: a uniform veil of density d (0 clear, 1 nothing seen) in front of everything,
out = (1 - d) scene + d grey, plus sensor noise. Rain as a dome sees it: spray washes the
scene out towards a grey, and drops near the lens are blurred bright streaks, slanted by the
wind, different in every frame and in each camera (nothing a stereo pair can match, and gone
a frame later).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

RAIN_WASH_PER_DROP = 1.5e-4  # the share of the picture spray greys out, per streak drawn
RAIN_WASH_MAX = 0.6
RAIN_GREY = 170.0
RAIN_SLANT = 0.25  # horizontal run of a streak per unit of its length
FOG_GREY = 200.0
SENSOR_NOISE = 3.0  # grey levels, added after the weather


def fog(image: NDArray[np.uint8], rng: np.random.Generator, density: float) -> NDArray[np.uint8]:
    """`image` (BGR or grey, uint8) seen through fog of `density` in [0, 1]."""
    if not 0.0 <= density <= 1.0:
        raise ValueError(f"fog density must be in [0, 1], got {density}")
    out = (1.0 - density) * image.astype(np.float32) + density * FOG_GREY
    out += rng.normal(0.0, SENSOR_NOISE, out.shape).astype(np.float32)
    return np.asarray(np.clip(out, 0, 255), dtype=np.uint8)


def rain(image: NDArray[np.uint8], rng: np.random.Generator, drops: int) -> NDArray[np.uint8]:
    """`image` (BGR or grey, uint8) in rain of `drops` streaks (400 light, 2500 heavy)."""
    if drops < 0:
        raise ValueError(f"drops must be >= 0, got {drops}")
    wash = min(RAIN_WASH_MAX, RAIN_WASH_PER_DROP * drops)  # heavier rain, more spray
    out = (1.0 - wash) * image.astype(np.float32) + wash * RAIN_GREY
    h, w = image.shape[:2]
    streaks = np.zeros((h, w), np.float32)
    xs, ys = rng.integers(0, w, drops), rng.integers(0, h, drops)
    lengths = rng.integers(30, 160, drops)
    bright = rng.uniform(20.0, 70.0, drops)
    for x, y, n, b in zip(xs, ys, lengths, bright, strict=True):
        end = (int(x + RAIN_SLANT * n), int(y + n))
        cv2.line(streaks, (int(x), int(y)), end, float(b), 2)
    blurred = np.asarray(cv2.GaussianBlur(streaks, (0, 0), 1.5), dtype=np.float32)
    out += blurred[..., None] if image.ndim == 3 else blurred
    out += rng.normal(0.0, SENSOR_NOISE, out.shape).astype(np.float32)
    return np.asarray(np.clip(out, 0, 255), dtype=np.uint8)
