"""One exception tree for every device (ARCHITECTURE: HAL contract)."""

from __future__ import annotations


class DeviceError(Exception):
    """Base of every HAL error."""


class NotConnected(DeviceError):
    """A device method was called before `connect()` or after `close()`."""


class ConnectionLost(DeviceError):
    """The link to the device dropped."""


class DeviceTimeout(DeviceError):
    """A blocking call did not finish within its timeout."""


class ProtocolError(DeviceError):
    """The device answered something the driver cannot parse."""


class DeviceFault(DeviceError):
    """The device reports a fault; `code` is the vendor's error code when there is one."""

    def __init__(self, message: str, code: int | None = None):
        super().__init__(message if code is None else f"{message} (code {code})")
        self.code = code


class PreshapeUnsupported(DeviceError):
    """A gripper that only opens and closes fully was asked for a given opening."""


class SafetyViolation(DeviceError):
    """A motion target was refused before anything was sent (workspace box or joint limits)."""


class UnknownDriver(DeviceError):
    """No driver is registered under the requested name."""
