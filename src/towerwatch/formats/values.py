"""Parsing of numbers in contract files, with errors that name the field."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from towerwatch.geometry.errors import InputError


def parse_vector(
    value: Any, n: int, where: str, allow_null: bool = False
) -> tuple[float, ...] | None:
    """A list of n finite numbers (or None where allowed); InputError names `where`."""
    if value is None and allow_null:
        return None
    if not isinstance(value, list | tuple) or len(value) != n:
        raise InputError(f"{where}: expected a list of {n} numbers, got {repr(value)[:60]}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise InputError(f"{where}: {v!r} is not a number")
        try:
            out.append(float(v))
        except OverflowError:
            raise InputError(f"{where}: {str(v)[:20]}... is too large") from None
    if not all(math.isfinite(v) for v in out):
        raise InputError(f"{where}: NaN or infinite value")
    return tuple(out)


def parse_matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    """A finite numeric matrix of the given shape; InputError names `where`."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: not a numeric matrix") from None
    if arr.shape != shape:
        raise InputError(f"{where}: expected shape {list(shape)}, got {list(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: NaN or infinite value")
    return arr


def parse_positive(value: Any, where: str) -> float:
    """A finite positive number; InputError names `where`."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(f"{where}: {repr(value)[:60]} is not a number")
    try:
        v = float(value)
    except OverflowError:
        raise InputError(f"{where}: {str(value)[:20]}... is too large") from None
    if not (math.isfinite(v) and v > 0):
        raise InputError(f"{where}: must be a positive number, got {v}")
    return v


MAX_FOCAL_PX = 1e6


def parse_camera_matrix(value: Any, where: str) -> np.ndarray:
    """A pinhole K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with 0 < fx, fy < 1e6 pixels."""
    K = parse_matrix(value, (3, 3), where)
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise InputError(
            f"{where}: not a camera matrix (expected rows [.., .., ..], [0, .., ..], [0, 0, 1])"
        )
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not 0 < f < MAX_FOCAL_PX:
            raise InputError(
                f"{where}: focal length {name} = {f:g} px is not in (0, {MAX_FOCAL_PX:g})"
            )
    if abs(K[0, 1]) > 0.1 * K[0, 0]:
        raise InputError(f"{where}: skew {K[0, 1]:g} is implausibly large")
    if max(abs(K[0, 2]), abs(K[1, 2])) > MAX_FOCAL_PX:
        raise InputError(f"{where}: principal point ({K[0, 2]:g}, {K[1, 2]:g}) is implausible")
    return K
