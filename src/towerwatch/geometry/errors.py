"""Errors of the geometry layer.

`InputError` and its subclasses mean "the data cannot give a trustworthy answer": the CLI maps
them to exit status 2 with their one-line message. Each carries the point ids involved.
"""

from __future__ import annotations

from collections.abc import Iterable


class GeometryError(Exception):
    """Base of every error the geometry layer raises on purpose."""


def one_line(text: str, limit: int = 400) -> str:
    r"""Text safe for a one-line message: control characters escaped, length capped.

    >>> one_line("P1\nx")
    'P1\\nx'
    """
    out = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    return out if len(out) <= limit else out[: limit - 3] + "..."


class InputError(GeometryError, ValueError):
    """Unusable input: names the problem and the point ids involved (always one line)."""

    def __init__(self, message: str, ids: Iterable[str] = ()) -> None:
        self.ids = sorted(set(ids))
        if self.ids:
            shown = ", ".join(self.ids[:12]) + (" ..." if len(self.ids) > 12 else "")
            message = f"{message} (ids: {shown})"
        super().__init__(one_line(message))


class CalibrationError(GeometryError):
    """Calibration could not produce a trustworthy result."""


class DegenerateSurvey(CalibrationError, InputError):
    """The survey's geometry cannot determine the cameras (too few, coplanar, ill-conditioned)."""


class TriangulationError(InputError):
    """A point cannot be reconstructed (rays parallel, point behind a camera)."""
