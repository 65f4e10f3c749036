"""Heights and distances from reconstructed points, each with its 1-sigma (metres, GCS).

One-point height is z of the top point (the ground datum is z = 0). Two-point heights are the
paper's Euclidean distance between the end points and their vertical difference; both use the
joint covariance, since points measured with the same calibration share its errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from towerwatch.geometry.errors import InputError
from towerwatch.geometry.triangulation import Reconstruction

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Measured:
    """A measured length in metres with its 1-sigma."""

    value_m: float
    sigma_m: float

    def covers(self, truth_m: float, k: float = 1.0) -> bool:
        """Whether truth lies within +/- k sigma.

        >>> Measured(1.70, 0.05).covers(1.72)
        True
        """
        return abs(self.value_m - truth_m) <= k * self.sigma_m


def _require_gcs(frame: str) -> None:
    if frame != "gcs":
        raise InputError("heights need a calibration in GCS (z up); this one is in WCS")


def one_point_height(rec: Reconstruction, i: int, frame: str = "gcs") -> Measured:
    """Height above the datum (z in GCS) of point i."""
    _require_gcs(frame)
    return Measured(float(rec.X[i, 2]), float(np.sqrt(rec.cov[3 * i + 2, 3 * i + 2])))


def two_point_distance(rec: Reconstruction, i: int, j: int) -> Measured:
    """Euclidean distance between points i and j (any frame)."""

    def fn(X: Array) -> Array:
        return np.array([np.linalg.norm(X[j] - X[i])])

    value, cov = rec.propagate(fn)
    return Measured(float(value[0]), float(np.sqrt(cov[0, 0])))


def two_point_vertical(rec: Reconstruction, i: int, j: int, frame: str = "gcs") -> Measured:
    """Vertical difference z_j - z_i between points i and j (GCS)."""
    _require_gcs(frame)
    a, b = 3 * i + 2, 3 * j + 2
    var = rec.cov[a, a] + rec.cov[b, b] - 2 * rec.cov[a, b]
    return Measured(float(rec.X[j, 2] - rec.X[i, 2]), float(np.sqrt(max(var, 0.0))))
