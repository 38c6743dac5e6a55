"""What a flight is given and what it gives back: :class:`FlyOptions`, :class:`FlightResult`.

Kept apart from :mod:`bridge.flight` so that the flight's pieces (:mod:`bridge.session`,
:mod:`bridge.procedures`, :mod:`bridge.control_loop`, :mod:`bridge.ending`) read the options
without importing the flight.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from bridge._simapi import Scenario, SimLog
from bridge.mavdefs import MAV_COMP_ID_ONBOARD_COMPUTER

EXIT_OK = 0
EXIT_FENCE_REFUSED = 2
EXIT_FENCE = 7
EXIT_INTERRUPTED = 130


@dataclass
class FlyOptions:
    """Options of ``rti-nmpc fly`` (see :func:`bridge.cli.add_fly_parser` for their help)."""

    connect: str
    scenario: str | Scenario = "circle"
    takeoff_alt_m: float | None = None
    duration_s: float | None = None
    json_path: str | None = None
    log_dir: str | None = None
    tlog_path: str | None = None
    frame: str = "local"
    on_exit: str = "land"
    origin: str = "start"
    controller: str | None = None
    horizon: int | None = None
    vehicle: str | None = None
    profile: str = "auto"  # weights: auto | autopilot | paper | scenario (see bridge.cli)
    dead_time: float | str | None = None  # None: the scenario's (default "auto")
    dialect: str | None = None
    telemetry: str = "position"
    telemetry_hz: float = 50.0
    stale_s: float = 0.25
    hold_s: float = 1.0
    heartbeat_timeout_s: float = 10.0
    stream_timeout_s: float = 5.0  # waiting for telemetry: re-request + say so this often (wall s)
    ready_timeout_s: float = 90.0
    takeoff_timeout_s: float = 40.0
    command_timeout_s: float = 1.0
    mode_confirm_s: float = 3.0
    #: after a heartbeat says the vehicle left the flight mode: listen this long (vehicle s)
    #: for heartbeats that contradict it (two sources under one id) before giving up control
    mode_change_confirm_s: float = 2.5
    signing_key: str | None = None
    source_system: int = 1
    source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int | None = None
    min_alt_m: float = 0.5
    link_lost_s: float = 5.0
    land_timeout_s: float = 60.0  # after LAND: wait this long (vehicle s) for touchdown + disarm
    quiet: bool = False
    fence: str | None = None  # --fence SPEC (bridge.fence syntax); None: derived from the scenario
    no_fence: bool = False  # --no-fence


@dataclass
class FlightResult:
    """What a flight produced: exit code and message, the log, metrics and loop statistics."""

    exit_code: int
    message: str
    log: SimLog | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    loop: dict[str, Any] = field(default_factory=dict)
    link: dict[str, Any] = field(default_factory=dict)
    dialect: str | None = None
    files: dict[str, str] = field(default_factory=dict)
    output: str = ""  # filled by bridge.testing (the captured console output)
    fence: dict[str, Any] = field(default_factory=dict)  # the geofence and any breach
    landing: dict[str, Any] = field(default_factory=dict)  # the exit action: touchdown, disarm

    def summary(self) -> dict[str, Any]:
        return {
            "exit_code": self.exit_code,
            "message": self.message,
            "dialect": self.dialect,
            "loop": self.loop,
            "link": self.link,
            "files": self.files,
            "fence": self.fence,
            "landing": self.landing,
        }
