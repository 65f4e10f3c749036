"""Dome poses <-> ONVIF generic PTZ spaces, defined once for the simulated dome and the adapter.

The dome's own units (devices.base.PTZPosition): `pan_deg` 0..360 clockwise, `tilt_deg`
positive looking down, `zoom` the optical factor. ONVIF's PositionGenericSpace is
PanTilt x, y in [-1, 1] and Zoom x in [0, 1]; each maker chooses how it maps onto the
mechanics. The mapping here, for the Hikvision DS-2DE4220IW-D:

- pan: x = -1..1 linearly onto 0..360 deg (as Hikvision does; x = 0 is pan 180 deg);
- tilt: y = +1 at the top of the dome's range (-15 deg, above the horizon) down to
  y = -1 at 90 deg (straight down), linearly, so that +y looks up as ONVIF's generic space
  suggests;
- zoom: x = 0..1 linearly onto the optical factor 1..20.

Change the range constants here (and nowhere else) to match another dome.
"""

from __future__ import annotations

from towerwatch.devices.base import PTZPosition

PANTILT_POSITION_SPACE = "http://www.onvif.org/ver10/tptz/PanTiltSpaces/PositionGenericSpace"
ZOOM_POSITION_SPACE = "http://www.onvif.org/ver10/tptz/ZoomSpaces/PositionGenericSpace"

TILT_MIN_DEG = -15.0  # the dome's highest look (y = +1)
TILT_MAX_DEG = 90.0  # straight down (y = -1)
ZOOM_MIN = 1.0  # zoom x = 0
ZOOM_MAX = 20.0  # zoom x = 1


def pan_x_from_pan_deg(pan_deg: float) -> float:
    """ONVIF generic pan x in [-1, 1) from the dome's pan in degrees (wrapped to 0..360).

    >>> pan_x_from_pan_deg(0.0), pan_x_from_pan_deg(180.0), pan_x_from_pan_deg(270.0)
    (-1.0, 0.0, 0.5)
    >>> pan_x_from_pan_deg(-90.0)
    0.5
    """
    return (pan_deg % 360.0) / 180.0 - 1.0


def pan_deg_from_pan_x(pan_x: float) -> float:
    """The dome's pan in degrees 0..360 from ONVIF generic pan x in [-1, 1].

    >>> pan_deg_from_pan_x(-1.0), pan_deg_from_pan_x(0.0), pan_deg_from_pan_x(1.0)
    (0.0, 180.0, 0.0)
    """
    _check_range("pan x", pan_x, -1.0, 1.0)
    return ((pan_x + 1.0) * 180.0) % 360.0


def tilt_y_from_tilt_deg(tilt_deg: float) -> float:
    """ONVIF generic tilt y in [-1, 1] from the dome's tilt in degrees (positive down).

    >>> tilt_y_from_tilt_deg(-15.0), tilt_y_from_tilt_deg(90.0), tilt_y_from_tilt_deg(37.5)
    (1.0, -1.0, 0.0)
    """
    _check_range("tilt_deg", tilt_deg, TILT_MIN_DEG, TILT_MAX_DEG)
    return 1.0 - 2.0 * (tilt_deg - TILT_MIN_DEG) / (TILT_MAX_DEG - TILT_MIN_DEG)


def tilt_deg_from_tilt_y(tilt_y: float) -> float:
    """The dome's tilt in degrees (positive down) from ONVIF generic tilt y in [-1, 1].

    >>> tilt_deg_from_tilt_y(1.0), tilt_deg_from_tilt_y(-1.0), tilt_deg_from_tilt_y(0.0)
    (-15.0, 90.0, 37.5)
    """
    _check_range("tilt y", tilt_y, -1.0, 1.0)
    return TILT_MIN_DEG + (1.0 - tilt_y) * 0.5 * (TILT_MAX_DEG - TILT_MIN_DEG)


def zoom_x_from_zoom(zoom: float) -> float:
    """ONVIF generic zoom x in [0, 1] from the optical zoom factor.

    >>> zoom_x_from_zoom(1.0), zoom_x_from_zoom(20.0), round(zoom_x_from_zoom(10.5), 12)
    (0.0, 1.0, 0.5)
    """
    _check_range("zoom", zoom, ZOOM_MIN, ZOOM_MAX)
    return (zoom - ZOOM_MIN) / (ZOOM_MAX - ZOOM_MIN)


def zoom_from_zoom_x(zoom_x: float) -> float:
    """The optical zoom factor from ONVIF generic zoom x in [0, 1].

    >>> zoom_from_zoom_x(0.0), zoom_from_zoom_x(1.0), zoom_from_zoom_x(0.5)
    (1.0, 20.0, 10.5)
    """
    _check_range("zoom x", zoom_x, 0.0, 1.0)
    return ZOOM_MIN + zoom_x * (ZOOM_MAX - ZOOM_MIN)


def generic_from_position(position: PTZPosition) -> tuple[float, float, float]:
    """(pan x, tilt y, zoom x) in ONVIF generic spaces from a dome pose; ValueError off range.

    >>> generic_from_position(PTZPosition(90.0, 37.5, 1.0))
    (-0.5, 0.0, 0.0)
    """
    return (
        pan_x_from_pan_deg(position.pan_deg),
        tilt_y_from_tilt_deg(position.tilt_deg),
        zoom_x_from_zoom(position.zoom),
    )


def position_from_generic(pan_x: float, tilt_y: float, zoom_x: float) -> PTZPosition:
    """A dome pose from (pan x, tilt y, zoom x) in ONVIF generic spaces; ValueError off range.

    >>> position_from_generic(-0.5, 0.0, 0.0)
    PTZPosition(pan_deg=90.0, tilt_deg=37.5, zoom=1.0)
    """
    return PTZPosition(
        pan_deg_from_pan_x(pan_x), tilt_deg_from_tilt_y(tilt_y), zoom_from_zoom_x(zoom_x)
    )


def _check_range(what: str, value: float, low: float, high: float) -> None:
    """Raise ValueError when value lies outside [low, high] (NaN included)."""
    if not low <= value <= high:
        raise ValueError(f"{what} {value!r} outside [{low}, {high}]")
