"""Staff marks on conductors: `{"marks": {"PHASE": [[u, v], ...]}}`, left-image pixels."""

from __future__ import annotations

from typing import Any

from towerwatch.formats.values import parse_vector
from towerwatch.geometry.errors import InputError


def parse_marks(doc: Any, phases: set[str]) -> dict[str, list[tuple[float, float]]]:
    """Marks per phase from a MARKS document; InputError names what is wrong."""
    if not isinstance(doc, dict) or not isinstance(doc.get("marks"), dict) or not doc["marks"]:
        raise InputError('marks file: expected {"marks": {"PHASE": [[u, v], ...]}}')
    out: dict[str, list[tuple[float, float]]] = {}
    for name, points in doc["marks"].items():
        if name not in phases:
            raise InputError(f"marks file: no conductor {name!r} in the config", sorted(phases))
        if not isinstance(points, list) or not points:
            raise InputError(f"marks file: {name}: expected a list of [u, v] pixels")
        uvs = []
        for k, p in enumerate(points):
            uv = parse_vector(p, 2, f"marks {name}[{k}]")
            assert uv is not None  # parse_vector returns None only when null is allowed
            uvs.append((uv[0], uv[1]))
        out[name] = uvs
    return out
