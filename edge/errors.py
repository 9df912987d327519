"""The few named errors edge raises."""


class EdgeError(Exception):
    """Base of every error edge raises on purpose."""


class ConfigError(EdgeError):
    """A configuration key has a bad value; the message names key, value and what is accepted."""


class FrameError(EdgeError):
    """A SKEL/1 message is malformed; the message names the line and the problem.

    ``reason`` is a short machine-readable tag used for drop counters.
    """

    def __init__(self, message: str, reason: str = "malformed") -> None:
        super().__init__(message)
        self.reason = reason


class RecordingError(EdgeError):
    """A recording file cannot be read or a line of it is malformed."""
