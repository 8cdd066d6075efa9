"""Typed error tree for drivers and cameras: everything a transport raises is a DriverError."""


class DriverError(Exception):
    """Base of every error raised by a robot driver or camera."""


class DriverOpenError(DriverError):
    """The transport could not be opened (missing device, permission, bad port)."""


class DriverClosed(DriverError):
    """An operation was attempted on a driver that is not open."""


class DriverDisconnected(DriverError):
    """The transport went away while open (unplugged cable, closed pty, bus off).

    `still_down` marks a call refused while the link is already known lost (waiting to retry,
    or a reconnect that failed): one unplug is one disconnect however many calls it refuses."""

    def __init__(self, message: str, still_down: bool = False):
        super().__init__(message)
        self.still_down = still_down


class ArmRefused(DriverError):
    """The actuators did not confirm an arm (a fault they will not clear, or no answer)."""


class DriverTimeout(DriverError):
    """No complete reading arrived within the timeout."""

    def __init__(self, message: str, timeout_s: float):
        super().__init__(message)
        self.timeout_s = timeout_s


class CommandRejected(DriverError):
    """A JointCommand failed validation; nothing was sent to the transport."""

    def __init__(self, message: str, field: str, joints: tuple[int, ...]):
        super().__init__(message)
        self.field = field
        self.joints = joints


class CameraError(DriverError):
    """The camera failed: disappeared, returned garbage, or could not be opened."""


class CameraTimeout(CameraError):
    """No frame arrived within the timeout."""
