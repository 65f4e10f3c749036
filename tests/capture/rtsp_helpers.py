"""Helpers for the loopback RTSP tests: a frame-counter pattern source and its decoder."""

from __future__ import annotations

import threading
import time

import numpy as np

COUNTER_BITS = 16
BLOCK_PX = 64


class CounterSource:
    """Frames with their number drawn as 16 black/white blocks on a textured background."""

    def __init__(self, width_px: int = 1920, height_px: int = 1080, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:height_px, 0:width_px]
        base = np.stack([xx * 255 // width_px, yy * 255 // height_px, (xx + yy) % 256], axis=-1)
        texture = rng.integers(-20, 20, size=(height_px // 8, width_px // 8, 1))
        base = base + np.kron(texture, np.ones((8, 8, 1), dtype=np.int64))
        self.base = np.clip(base, 0, 255).astype(np.uint8)
        self.count = 0
        self.sent: dict[int, np.ndarray] = {}  # the last few frames, by number
        self.rendered_mono: dict[int, float] = {}  # when each frame was drawn
        self._lock = threading.Lock()

    def __call__(self) -> np.ndarray:
        with self._lock:
            self.count += 1
            n = self.count
            self.rendered_mono[n] = time.monotonic()
        img = self.base.copy()
        for bit in range(COUNTER_BITS):
            value = 255 if (n >> bit) & 1 else 0
            img[:BLOCK_PX, bit * BLOCK_PX : (bit + 1) * BLOCK_PX] = value
        with self._lock:
            self.sent[n] = img
            self.sent.pop(n - 50, None)
        return img


def decode_counter(img: np.ndarray) -> int:
    """The frame number drawn by CounterSource, read back from a decoded frame."""
    centres = img[BLOCK_PX // 2, BLOCK_PX // 2 :: BLOCK_PX][:COUNTER_BITS].mean(axis=-1)
    return sum(1 << bit for bit, v in enumerate(centres) if v > 128)


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio of two uint8 images."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)
