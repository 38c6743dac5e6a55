"""The bridge's errors: each carries the process exit code the command line reports it with."""

from __future__ import annotations


class BridgeError(RuntimeError):
    """A bounded wait ran out or the vehicle refused something; the message says what to do."""

    exit_code = 1


class NoHeartbeatError(BridgeError):
    exit_code = 4


class VehicleRefusedError(BridgeError):
    exit_code = 5


class LinkLostError(BridgeError):
    exit_code = 4


class ModeChangedError(BridgeError):
    """The vehicle left the flight mode (pilot/GCS or a failsafe): the bridge stopped commanding."""

    exit_code = 3


class HeartbeatConflictError(BridgeError):
    """Heartbeats from the vehicle's system/component contradict each other (mode or armed
    state flip back and forth): two sources claim to be the vehicle. Without signing the bridge
    cannot tell which is real: it answers with the safe action (hold, then the exit action)."""

    exit_code = 8
