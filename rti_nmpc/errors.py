"""Exception hierarchy of rti-nmpc.

Configuration and input errors are raised eagerly (at construction or load time)
and subclass :class:`ValueError`. Solver failures in the control loop are *never*
raised: they are reported as a status in :class:`rti_nmpc.result.StepResult`.
"""

from __future__ import annotations


class RtiNmpcError(Exception):
    """Base class of every error raised by rti-nmpc."""


class ConfigError(RtiNmpcError, ValueError):
    """A configuration value is invalid.

    The message names the field, the offending value and how to fix it.
    """

    def __init__(self, field: str, value: object, fix: str) -> None:
        self.field = field
        self.value = value
        self.fix = fix
        super().__init__(f"{field}: invalid value {value!r}; {fix}")


class FileFormatError(RtiNmpcError, ValueError):
    """A TOML file (vehicle, scenario) cannot be used: syntax, unknown key or wrong type."""

    def __init__(self, source: str, message: str) -> None:
        self.source = source
        super().__init__(f"{source}: {message}")


class PathError(RtiNmpcError, ValueError):
    """A path or timing law is invalid (e.g. too few waypoints)."""


class MeasurementError(RtiNmpcError, ValueError):
    """A state vector passed to a helper (not the hot path) has the wrong shape or is non-finite."""


class UsageError(RtiNmpcError, ValueError):
    """A command-line or input problem, reported by the front door as one line and exit 2."""
