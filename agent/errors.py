"""The one error hierarchy of PhenoRig (agent and host).

Every error is a ``PhenoRigError``; where a builtin fits, the error is also that builtin
(``LimitError`` is a ``ValueError``, ``DeviceTimeout`` a ``TimeoutError``) so callers can catch
either. Device errors always carry the device's name and prefix their message with it.
"""

from __future__ import annotations


class PhenoRigError(Exception):
    """Root of every error PhenoRig raises on purpose."""


class ConfigError(PhenoRigError, ValueError):
    """A rig file is invalid. ``problems`` lists (dotted key path, what was expected)."""

    def __init__(self, file: str, problems: list[tuple[str, str]]):
        self.file = file
        self.problems = problems
        lines = [f"{file}: {path or '<top>'}: {what}" for path, what in problems]
        super().__init__("\n".join(lines))


class CommandError(PhenoRigError, ValueError):
    """A command (Zenoh, HTTP, CLI) was malformed or not allowed now; nothing was changed."""


class ArgumentError(CommandError):
    """A command's arguments failed validation (wrong type, not finite, out of range, unknown key).
    The same category over Zenoh (``"error": "ArgumentError"``) and HTTP (422)."""


class PlanError(PhenoRigError, ValueError):
    """A plan cannot be built from its spec or parameters."""


class RunStateError(PhenoRigError):
    """An illegal run-state transition was requested (e.g. resume while running)."""


class BusError(PhenoRigError):
    """The Zenoh bus could not be opened or used."""


class StorageError(PhenoRigError, OSError):
    """Spool, journal or recorded-run storage failed or is corrupt."""


class FolderLocked(StorageError, RunStateError):
    """A spool or journal folder is held by another agent process (the message names its pid)."""


class SpoolFull(StorageError):
    """The on-board spool has no room; the run must wait for acknowledgements."""


class ReconstructionError(PhenoRigError):
    """A host pipeline could not produce a trustworthy result; the message says which stage failed."""


class DeviceError(PhenoRigError):
    """A device failed. ``device`` names it; the message starts with ``[device]``."""

    def __init__(self, device: str, message: str):
        self.device = device
        self.detail = message
        super().__init__(f"[{device}] {message}")


class DeviceTimeout(DeviceError, TimeoutError):
    """A device did not answer or finish within its deadline."""


class DeviceDisconnected(DeviceError, ConnectionError):
    """A device vanished (unplugged, port closed, USB link lost)."""


class ProtocolError(DeviceError):
    """A device sent bytes that do not fit its protocol (garbage, bad checksum, wrong reply)."""


class DeviceRejected(DeviceError, ValueError):
    """The device refused a command or setting (an error reply)."""

    def __init__(self, device: str, message: str, code: int | str | None = None):
        self.code = code
        super().__init__(device, message)


class LimitError(DeviceError, ValueError):
    """A request lies outside the configured limits; refused before anything was sent."""


class MotionFault(DeviceError):
    """Motion hardware reported an alarm or lost position; the rig was put in a safe state."""

    def __init__(self, device: str, message: str, code: int | str | None = None):
        self.code = code
        super().__init__(device, message)


class DeviceUnavailable(DeviceError, ImportError):
    """The library or hardware a driver needs is not present on this board."""
