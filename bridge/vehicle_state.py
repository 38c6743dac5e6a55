"""What the bridge has heard from the vehicle (newest message of each kind) and link counters."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

from . import dialect as dl

MSG_ID_EXTENDED_SYS_STATE = 245
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
LANDED_STATE_NAMES = {0: "undefined", 1: "on ground", 2: "in air", 3: "taking off", 4: "landing"}


@dataclass
class Stamped:
    """The newest message of one type and when (wall, monotonic) it arrived."""

    msg: Any
    wall_s: float


@dataclass
class LinkStats:
    rx_accepted: int = 0
    rx_bad: int = 0
    rx_other_system: int = 0
    rx_before_lock: int = 0
    rx_unsigned_rejected: int = 0
    rx_implausible: int = 0  # telemetry rejected as implausible (Link.implausible says why)
    rx_signed_no_key: int = 0  # signed frames received while the bridge has no signing key
    heartbeat_conflicts: int = 0  # heartbeats returning to a state left < CONFLICT_WINDOW_S ago
    tx: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class VehicleState:
    """Everything the bridge has heard from the vehicle (newest of each kind)."""

    heartbeat: Stamped | None = None
    local_position: Stamped | None = None
    attitude: Stamped | None = None
    odometry: Stamped | None = None
    ekf_flags: int | None = None
    sys_status: Stamped | None = None
    landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)
    acks: dict[int, Stamped] = field(default_factory=dict)
    statustext: deque[str] = field(default_factory=lambda: deque(maxlen=20))
    heartbeats: int = 0

    @property
    def custom_mode(self) -> int | None:
        return None if self.heartbeat is None else int(self.heartbeat.msg.custom_mode)

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and bool(
            self.heartbeat.msg.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED
        )
