"""Staff marks on conductors: `{"marks": {"PHASE": [[u, v], ...]}}`, left-image pixels."""

from __future__ import annotations

from typing import Any

from towerwatch.formats.values import parse_vector
from towerwatch.geometry.errors import InputError

MAX_MARKS = 200  # per phase: a few dozen suffice, more is a mistake or an attack


def parse_marks(doc: Any, phases: set[str] | None = None) -> dict[str, list[tuple[float, float]]]:
    """Marks per phase from a MARKS document; InputError names what is wrong. With `phases`,
    a mark on a phase not among them is wrong too."""
    if not isinstance(doc, dict) or not isinstance(doc.get("marks"), dict) or not doc["marks"]:
        raise InputError('marks: expected {"marks": {"PHASE": [[u, v], ...]}}')
    out: dict[str, list[tuple[float, float]]] = {}
    for name, points in doc["marks"].items():
        if phases is not None and name not in phases:
            raise InputError(f"marks: no conductor {name!r} in the config", sorted(phases))
        if not isinstance(points, list) or not points:
            raise InputError(f"marks: {name}: expected a list of [u, v] pixels")
        if len(points) > MAX_MARKS:
            raise InputError(f"marks: {name}: {len(points)} marks; at most {MAX_MARKS}")
        uvs = []
        for k, p in enumerate(points):
            uv = parse_vector(p, 2, f"marks {name}[{k}]")
            assert uv is not None  # parse_vector returns None only when null is allowed
            uvs.append((uv[0], uv[1]))
        out[name] = uvs
    return out
