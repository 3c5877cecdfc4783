"""The exception tree of handover-companion.

::

    CompanionError                 base of every error this package raises on purpose
    ├── ProfileError(path, key, reason)
    │                              an airframe profile is malformed, non-physical or would
    │                              give an unstable transform
    ├── ModelError(path, reason)   a detector model folder is missing, corrupt or mismatched
    ├── TlogError(path, reason)    a telemetry log cannot be read or written
    ├── DatasetError(path, reason) a training dataset folder or file is missing, malformed or
    │                              of another format version
    ├── ScenarioError(reason)      a simulator scenario name or option is not understood
    ├── ConfigError(reason)        a service option or the environment it runs in is unusable
    └── LinkError                  something went wrong on the MAVLink link
        ├── TransportClosed        the socket or serial device can carry no more bytes
        ├── LinkLost               the autopilot stopped talking
        ├── CommandTimeout(command)
        │                          a COMMAND_LONG got no COMMAND_ACK after all retries
        └── CommandRejected(command, result)
                                   the autopilot answered a command with a failure result
"""

from __future__ import annotations

from pathlib import Path


class CompanionError(Exception):
    """Base class of every error raised on purpose by handover-companion."""


class ProfileError(CompanionError):
    """Raised when an airframe profile is malformed, non-physical or unstable."""

    def __init__(self, path: str | Path, key: str, reason: str) -> None:
        self.path = str(path)
        self.key = key
        self.reason = reason
        super().__init__(f"{self.path}: {key}: {reason}")


class ModelError(CompanionError):
    """Raised when a detector model folder is missing, corrupt or does not match."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class TlogError(CompanionError):
    """Raised when a telemetry log cannot be read or written."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class DatasetError(CompanionError):
    """Raised when a dataset folder or file is missing, malformed or of another version."""

    def __init__(self, path: str | Path, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class ScenarioError(CompanionError):
    """Raised when a simulator scenario name or option is not understood."""


class LinkError(CompanionError):
    """Base class of errors on the MAVLink link."""


class ConfigError(CompanionError):
    """Raised when a service option, a key file or the event-log folder is unusable."""


class TransportClosed(LinkError):
    """Raised when a transport can no longer carry bytes (peer closed, device gone)."""


class LinkLost(LinkError):
    """Raised when the autopilot stops talking."""


class CommandTimeout(LinkError):
    """Raised when a COMMAND_LONG got no COMMAND_ACK after all retries."""

    def __init__(self, command: int) -> None:
        self.command = command
        super().__init__(f"command {command}: no COMMAND_ACK")


class CommandRejected(LinkError):
    """Raised when the autopilot answered a command with a failure result."""

    def __init__(self, command: int, result: int) -> None:
        self.command = command
        self.result = result
        super().__init__(f"command {command}: rejected with result {result}")
