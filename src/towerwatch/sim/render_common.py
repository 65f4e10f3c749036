"""What the renderer's modules share: array types, the near plane and colour helpers."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
F32 = NDArray[np.float32]
Image = NDArray[np.uint8]

NEAR_M = 0.5  # geometry closer to the camera than this (depth) is clipped away


def _f32(a: object) -> F32:
    """An array as float32 (no copy when it is one already, e.g. from cv2)."""
    return np.asarray(a, dtype=np.float32)


def _bgr(rgb: tuple[int, int, int]) -> F32:
    """BGR float32 colour of an RGB tuple."""
    return np.array([rgb[2], rgb[1], rgb[0]], dtype=np.float32)


def _unit(v: Array) -> Array:
    n = float(np.linalg.norm(v))
    out: Array = v / n if n > 0 else v
    return out
