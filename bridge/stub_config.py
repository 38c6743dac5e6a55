"""The plant stub's settings and what it records of each setpoint (see :mod:`bridge.stub`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from . import dialect as dl
from ._simapi import Gust, PlantConfig


@dataclass(frozen=True)
class StubConfig:
    """Settings of the plant stub.

    Attributes:
        dialect: ``"ardupilot"`` or ``"px4"``.
        plant: the simulator's plant settings (vehicle, gain error, gusts, noise, delay).
        x0: initial true state in the controller frame (ENU, z up); default on the ground
            at the origin, heading north (ENU yaw pi/2).
        speedup: simulated seconds per wall second.
        physics_dt_s: integration/telemetry tick, s (simulated).
        system_id, component_id: the stub's MAVLink ids.
        ready_after_s: simulated time until the position estimate is usable (EKF ready).
        guided_timeout_s: ArduPilot GUID_TIMEOUT.
        offboard_loss_s: PX4 setpoint-loss timeout (COM_OF_LOSS_T-like).
        offboard_stream_min_s: PX4: a setpoint stream must be this old before OFFBOARD.
        default_stream_hz: PX4 default rate of LOCAL_POSITION_NED and ATTITUDE.
        gusts_from_control: gust windows count from the first obeyed setpoint that commands
            horizontal motion or yaw (take-off climbs and zero-velocity holds do not count), so
            a scenario's gusts hit the same part of the flight as in simulation; False: from boot.
        refuse_offboard, refuse_message_interval: fault switches (OFFBOARD always denied;
            SET_MESSAGE_INTERVAL answered UNSUPPORTED, so only REQUEST_DATA_STREAM works).
        signing_key: 32-byte MAVLink 2 key: sign everything, reject unsigned input.
        status_period_s: wall seconds between one-line status prints (0: never).
    """

    dialect: str = "ardupilot"
    plant: PlantConfig = field(default_factory=PlantConfig)
    x0: tuple[float, ...] = (0.0, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0)
    speedup: float = 1.0
    physics_dt_s: float = 0.01
    system_id: int = 1
    component_id: int = dl.MAV_COMP_ID_AUTOPILOT1
    ready_after_s: float = 2.0
    guided_timeout_s: float = 3.0
    offboard_loss_s: float = 0.5
    offboard_stream_min_s: float = 1.0
    default_stream_hz: float = 50.0
    takeoff_speed_m_s: float = 1.0
    land_speed_m_s: float = 0.7
    gusts_from_control: bool = True
    refuse_offboard: bool = False
    refuse_message_interval: bool = False
    signing_key: bytes | None = None
    status_period_s: float = 0.0

    def __post_init__(self) -> None:
        if self.dialect not in dl.DIALECTS:
            raise ValueError(f"dialect {self.dialect!r}: use 'ardupilot' or 'px4'")
        if not (math.isfinite(self.speedup) and 0.01 <= self.speedup <= 1000):
            raise ValueError(f"speedup {self.speedup!r}: use a number in 0.01..1000")
        if not (0.0005 <= self.physics_dt_s <= 0.05):
            raise ValueError(f"physics_dt_s {self.physics_dt_s!r}: use 0.0005..0.05 s")


@dataclass(frozen=True)
class ReceivedSetpoint:
    """A SET_POSITION_TARGET_LOCAL_NED as the stub saw it (for tests and the status line)."""

    t_s: float
    src_system: int
    frame: int
    type_mask: int
    vx: float
    vy: float
    vz: float
    yaw_rate: float
    obeyed: bool


def gust_from_text(text: str) -> Gust:
    """``AXIS:T_START:DURATION:VMAX`` (e.g. ``y:5:3:0.2``) -> a gust window."""
    parts = text.split(":")
    if len(parts) != 4:
        raise ValueError(
            f"--gust {text!r}: use AXIS:T_START_S:DURATION_S:V_MAX_M_S, e.g. y:5:3:0.2"
        )
    return Gust(parts[0], float(parts[1]), float(parts[2]), float(parts[3]))
