"""The one error root of uavmon and its short tree.

::

    MonitorError                  every error uavmon raises on purpose
    ├── ConfigError               a config file or option that cannot be used
    ├── InputError                a file given by the user that cannot be read
    │   ├── LogFormatError        not a log, or damaged past what was read
    │   ├── ModelFileError        a model file missing, truncated, of another version or shape
    │   └── FenceError            a geofence file that does not validate
    ├── TelemetryRejected         one sample refused at the boundary (counted, never fatal)
    └── ServiceError              a runtime adapter (MAVSDK, Zenoh, SQLite) failed

The CLI prints ``str(error)`` as one line and exits with code 2 for the first three
families; library errors are wrapped at the adapters with ``raise ... from e``.
"""


class MonitorError(Exception):
    """Root of every error uavmon raises on purpose."""


class ConfigError(MonitorError):
    """A config file or command-line option that cannot be used."""


class InputError(MonitorError):
    """A user-supplied file that cannot be read."""


class LogFormatError(InputError):
    """A flight log that is not a log, or is damaged past the part already read."""


class ModelFileError(InputError):
    """A model file that is missing, truncated, of another version or of the wrong shape."""


class FenceError(InputError):
    """A geofence file that does not validate."""


class TelemetryRejected(MonitorError):
    """One telemetry sample refused at the boundary; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


class ServiceError(MonitorError):
    """A runtime adapter (MAVSDK, Zenoh, SQLite) failed."""
