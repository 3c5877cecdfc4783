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
    ├── IdentifyError(reason)      a flight cannot identify an airframe's loops: a stream or a
    │                              parameter missing, an excitation too small, a poor fit
    ├── ExcitationRefused(reason)  the vehicle is not in a state an excitation flight may start
    │                              from (not armed, too low, a mode it may not command, PX4)
    └── LinkError                  something went wrong on the MAVLink link
        ├── TransportClosed        the socket or serial device can carry no more bytes
        ├── LinkLost               the autopilot stopped talking
        ├── CommandTimeout(command)
        │                          a COMMAND_LONG got no COMMAND_ACK after all retries
        ├── CommandRejected(command, result)
        │                          the autopilot answered a command with a failure result
        └── ParamsIncomplete(missing, count)
                                   the parameter list did not come whole before the timeout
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


class IdentifyError(CompanionError):
    """Raised when a flight cannot identify a loop: what is missing or too poor, and why."""


class ExcitationRefused(CompanionError):
    """Raised when an excitation flight may not start: the vehicle is not armed, not flying
    high enough, in a mode it may not take over, or an autopilot it cannot fly."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(f"excitation refused: {reason}")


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


class ParamsIncomplete(LinkError):
    """Raised when the parameter list did not come whole before the timeout: ``missing`` of
    ``count`` indexes never arrived (``count`` None: not one PARAM_VALUE came)."""

    def __init__(self, missing: int | None, count: int | None, timeout_s: float) -> None:
        self.missing = missing
        self.count = count
        if count is None:
            text = f"no PARAM_VALUE in {timeout_s:g} s"
        else:
            text = f"{missing} of {count} parameters missing after {timeout_s:g} s"
        super().__init__(f"parameter fetch: {text}")
