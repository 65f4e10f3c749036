"""Errors of the capture layer: what a surveillance cycle gets when it cannot have a fresh pair.

Each carries the camera name. Messages never contain credentials or stream URLs.
"""

from __future__ import annotations


class CaptureError(Exception):
    """No usable frame or pair; `camera` names the camera at fault."""

    def __init__(self, camera: str, message: str) -> None:
        self.camera = camera
        super().__init__(f"{camera}: {message}")


class StreamDown(CaptureError):
    """The stream cannot be opened or was lost (refused, unauthorized, not found, timeout)."""


class StreamStalled(CaptureError):
    """The stream is open but no fresh frame came in time."""


class StreamFrozen(CaptureError):
    """Frames come, but the picture has not changed (a hung encoder or sensor)."""


class SkewTooLarge(CaptureError):
    """Both streams deliver, but no left/right pair was captured close enough in time."""

    def __init__(self, camera: str, message: str, skew_s: float, max_skew_s: float) -> None:
        self.skew_s = skew_s
        self.max_skew_s = max_skew_s
        super().__init__(camera, message)
