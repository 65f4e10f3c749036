"""The pole survey as plain data: surveyed GCS marker positions and their pixels in each image.

Validation here names the offending point ids; it is what turns bad survey input into a clear
`InputError` before any estimation starts.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.errors import InputError

Array = NDArray[np.float64]
Side = Literal["left", "right"]
SIDES: tuple[Side, Side] = ("left", "right")


@dataclass(frozen=True)
class SurveyPoint:
    """A surveyed marker: GCS position (metres) and its pixel in each image (None if unseen)."""

    id: str
    xyz_gcs: tuple[float, float, float]
    uv_left: tuple[float, float] | None = None
    uv_right: tuple[float, float] | None = None
    pole: str | None = None

    def uv(self, side: Side) -> tuple[float, float] | None:
        """The pixel of this marker in the image of `side`."""
        return self.uv_left if side == "left" else self.uv_right


@dataclass(frozen=True)
class Intrinsics:
    """Lab intrinsics for one camera, with optional 1-sigma priors (pixels)."""

    K: Array
    dist: Array = field(default_factory=lambda: np.zeros(5))
    sigma_f_px: float | None = None
    sigma_c_px: float | None = None


@dataclass(frozen=True)
class Survey:
    """A calibration survey: image size (width, height) in pixels and the surveyed markers."""

    image_size: tuple[int, int]
    points: tuple[SurveyPoint, ...]
    intrinsics: dict[str, Intrinsics] | None = None
    right_scale: float = 1.0  # right pixels are in an image resized by this (regulation)

    def image_size_of(self, side: Side) -> tuple[int, int]:
        """Image size (width, height) in the pixels of `side` (the right one may be resized)."""
        if side == "left" or self.right_scale == 1.0:
            return self.image_size
        w, h = self.image_size
        return round(w * self.right_scale), round(h * self.right_scale)

    def seen(self, side: Side) -> list[SurveyPoint]:
        """Markers that have a pixel in the image of `side`."""
        return [p for p in self.points if p.uv(side) is not None]

    def arrays(self, side: Side) -> tuple[list[str], Array, Array]:
        """(ids, xyz_gcs (N, 3), uv (N, 2)) of the markers seen by `side`."""
        pts = self.seen(side)
        ids = [p.id for p in pts]
        xyz = np.array([p.xyz_gcs for p in pts], dtype=np.float64).reshape(-1, 3)
        uv = np.array([p.uv(side) for p in pts], dtype=np.float64).reshape(-1, 2)
        return ids, xyz, uv

    def without(self, ids: set[str], side: Side | None = None) -> Survey:
        """A copy with the pixels of `ids` dropped (in one image, or both when side is None)."""
        pts = []
        for p in self.points:
            if p.id in ids:
                p = replace(
                    p,
                    uv_left=None if side in (None, "left") else p.uv_left,
                    uv_right=None if side in (None, "right") else p.uv_right,
                )
            pts.append(p)
        return replace(self, points=tuple(pts))

    def subset(self, keep_ids: set[str]) -> Survey:
        """A copy holding only the markers in `keep_ids`."""
        return replace(self, points=tuple(p for p in self.points if p.id in keep_ids))

    def poles(self) -> dict[str, list[SurveyPoint]]:
        """Markers grouped by pole name, in survey order (markers without a pole are skipped)."""
        out: dict[str, list[SurveyPoint]] = {}
        for p in self.points:
            if p.pole is not None:
                out.setdefault(p.pole, []).append(p)
        return out


def validate_survey(survey: Survey, min_points: int = 6) -> None:
    """Raise InputError naming the problem and ids: duplicates, non-finite, off-image, too few."""
    w, h = survey.image_size
    if w <= 0 or h <= 0:
        raise InputError(f"image_size must be positive, got {list(survey.image_size)}")
    dupes = [i for i, n in Counter(p.id for p in survey.points).items() if n > 1]
    if dupes:
        raise InputError("duplicate point ids", dupes)
    bad = [
        p.id
        for p in survey.points
        if not all(math.isfinite(c) for c in p.xyz_gcs)
        or any(
            uv is not None and not all(math.isfinite(c) for c in uv)
            for uv in (p.uv_left, p.uv_right)
        )
    ]
    if bad:
        raise InputError("NaN or infinite coordinates", bad)
    outside = [
        f"{p.id}:{side}"
        for side in SIDES
        for p in survey.points
        if (uv := p.uv(side)) is not None
        and not (
            -0.5 <= uv[0] <= survey.image_size_of(side)[0] - 0.5
            and -0.5 <= uv[1] <= survey.image_size_of(side)[1] - 0.5
        )
    ]
    if outside:
        raise InputError(f"pixels outside the {w}x{h} image", outside)
    for side in SIDES:
        n = len(survey.seen(side))
        if n < min_points:
            raise InputError(
                f"{side} camera has {n} usable points; at least {min_points} are needed",
                [p.id for p in survey.seen(side)],
            )
