"""Errors of the device layer: every adapter maps its library's failures onto these.

Each carries the camera name. Messages never contain credentials.
"""

from __future__ import annotations


class DeviceError(Exception):
    """A camera call failed; `camera` names the device."""

    def __init__(self, camera: str, message: str) -> None:
        self.camera = camera
        super().__init__(f"{camera}: {message}")


class Unreachable(DeviceError):
    """No connection (refused, no route, DNS)."""


class AuthFailed(DeviceError):
    """The camera refused the credentials (or the clock offset broke digest auth)."""


class DeviceTimeout(DeviceError):
    """The camera did not answer within the call's timeout."""


class NotSupported(DeviceError):
    """The camera does not offer this call (ONVIF ActionNotSupported, ISAPI notSupport)."""


class DeviceRefused(DeviceError):
    """The camera answered with an error status (ISAPI ResponseStatus, SOAP Fault)."""

    def __init__(
        self,
        camera: str,
        message: str,
        status_code: str | None = None,
        sub_status: str | None = None,
    ) -> None:
        self.status_code = status_code
        self.sub_status = sub_status
        super().__init__(camera, message)


class MalformedResponse(DeviceError):
    """The answer could not be parsed (bad XML, missing elements)."""


class PresetFault(DeviceError):
    """A preset did not settle at its recorded pose within the time allowed."""
