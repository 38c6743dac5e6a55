"""SET_POSITION_TARGET_LOCAL_NED for velocity + yaw-rate control: type_mask and fields.

``type_mask`` bits say which fields the vehicle must *ignore* (MAVLink
POSITION_TARGET_TYPEMASK): bit 0..2 x/y/z position, 3..5 velocity, 6..8 acceleration,
9 force, 10 yaw, 11 yaw rate. Velocity + yaw rate only = ignore position, acceleration
and yaw = 0b0000_0101_1100_0111 = 0x05C7 = 1479 (ArduPilot "Copter commands in Guided
mode"; PX4 offboard accepts the same combination). With 0x0DC7 = 3527 (yaw rate ignored
too) ArduCopter turns to face the direction of travel and drops yaw-rate commands, so the
bridge never sends it.

Frames: MAV_FRAME_LOCAL_NED (1) by default: the body command is rotated into north-east-
down by the vehicle's current yaw. On request MAV_FRAME_BODY_NED (8) (ArduPilot and PX4)
or MAV_FRAME_BODY_OFFSET_NED (9) (ArduPilot; behaves as 8 there): forward-right-down
velocities, rotated by the vehicle's heading only.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from . import frames

Array = NDArray[np.float64]

# POSITION_TARGET_TYPEMASK bits (MAVLink common.xml)
IGNORE_PX = 1 << 0
IGNORE_PY = 1 << 1
IGNORE_PZ = 1 << 2
IGNORE_VX = 1 << 3
IGNORE_VY = 1 << 4
IGNORE_VZ = 1 << 5
IGNORE_AX = 1 << 6
IGNORE_AY = 1 << 7
IGNORE_AZ = 1 << 8
FORCE_SET = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11

IGNORE_POSITION = IGNORE_PX | IGNORE_PY | IGNORE_PZ
IGNORE_VELOCITY = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACCEL = IGNORE_AX | IGNORE_AY | IGNORE_AZ

#: Velocity + yaw rate only: 0x05C7 = 1479.
TYPE_MASK_VELOCITY_YAW_RATE = IGNORE_POSITION | IGNORE_ACCEL | IGNORE_YAW
#: Velocity only (yaw and yaw rate ignored): 0x0DC7 = 3527. Not used by the bridge.
TYPE_MASK_VELOCITY_ONLY = TYPE_MASK_VELOCITY_YAW_RATE | IGNORE_YAW_RATE

# MAV_FRAME values (MAVLink common.xml)
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9

FRAME_NAMES = {
    "local": MAV_FRAME_LOCAL_NED,
    "body": MAV_FRAME_BODY_NED,
    "body-offset": MAV_FRAME_BODY_OFFSET_NED,
}


@dataclass(frozen=True)
class SetpointFields:
    """Every field of one SET_POSITION_TARGET_LOCAL_NED, in MAVLink order and units."""

    time_boot_ms: int
    target_system: int
    target_component: int
    coordinate_frame: int
    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    afx: float
    afy: float
    afz: float
    yaw: float
    yaw_rate: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def scaled_command(u_norm: Array, input_scale: tuple[float, float, float, float]) -> Array:
    """Normalized controller input -> physical body FLU command [m/s, m/s, m/s, rad/s]."""
    u = np.asarray(u_norm, dtype=float)
    return u * np.asarray(input_scale, dtype=float)


def velocity_setpoint(
    cmd_flu: Array,
    psi_enu: float,
    *,
    frame: int = MAV_FRAME_LOCAL_NED,
    time_boot_ms: int = 0,
    target_system: int = 1,
    target_component: int = 1,
) -> SetpointFields:
    """Fields of a velocity + yaw-rate setpoint for the physical body FLU command ``cmd_flu``.

    ``psi_enu`` is the vehicle's current yaw in the controller frame (used only by
    MAV_FRAME_LOCAL_NED). Non-finite commands are refused (ValueError): the caller must hold.
    """
    cmd = np.asarray(cmd_flu, dtype=float)
    if cmd.shape != (4,) or not np.all(np.isfinite(cmd)) or not math.isfinite(psi_enu):
        raise ValueError(f"setpoint needs a finite (4,) command and yaw, got {cmd!r}, {psi_enu!r}")
    if frame == MAV_FRAME_LOCAL_NED:
        vx, vy, vz, yr = frames.command_to_local_ned(cmd, psi_enu)
    elif frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
        vx, vy, vz, yr = frames.command_to_body_frd(cmd)
    else:
        raise ValueError(
            f"frame {frame}: use MAV_FRAME_LOCAL_NED (1), BODY_NED (8) or BODY_OFFSET_NED (9)"
        )
    return SetpointFields(
        time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF,
        target_system=int(target_system),
        target_component=int(target_component),
        coordinate_frame=int(frame),
        type_mask=TYPE_MASK_VELOCITY_YAW_RATE,
        x=0.0,
        y=0.0,
        z=0.0,
        vx=vx,
        vy=vy,
        vz=vz,
        afx=0.0,
        afy=0.0,
        afz=0.0,
        yaw=0.0,
        yaw_rate=yr,
    )


def hold_setpoint(
    *,
    frame: int = MAV_FRAME_LOCAL_NED,
    time_boot_ms: int = 0,
    target_system: int = 1,
    target_component: int = 1,
) -> SetpointFields:
    """Zero velocity and zero yaw rate (the bounded 'hold' command)."""
    return velocity_setpoint(
        np.zeros(4),
        0.0,
        frame=frame,
        time_boot_ms=time_boot_ms,
        target_system=target_system,
        target_component=target_component,
    )


def encode(mav: object, f: SetpointFields) -> object:
    """The pymavlink SET_POSITION_TARGET_LOCAL_NED message of ``f`` (``mav``: a MAVLink object)."""
    return mav.set_position_target_local_ned_encode(  # type: ignore[attr-defined]
        f.time_boot_ms,
        f.target_system,
        f.target_component,
        f.coordinate_frame,
        f.type_mask,
        f.x,
        f.y,
        f.z,
        f.vx,
        f.vy,
        f.vz,
        f.afx,
        f.afy,
        f.afz,
        f.yaw,
        f.yaw_rate,
    )


@dataclass(frozen=True)
class DecodedSetpoint:
    """What a receiver (the plant stub) makes of a SET_POSITION_TARGET_LOCAL_NED.

    ``cmd_flu`` is the body FLU velocity command (m/s) and yaw rate (rad/s); ``None`` when
    the message carries no velocity (unsupported here). ``yaw_rate_used`` is False when bit 11
    is set (the yaw rate is then 0).
    """

    cmd_flu: Array | None
    yaw_rate_used: bool
    frame_ok: bool
    reason: str = ""


def decode_velocity(
    msg_frame: int,
    type_mask: int,
    vx: float,
    vy: float,
    vz: float,
    yaw_rate: float,
    psi_enu: float,
    accepted_frames: tuple[int, ...] = (
        MAV_FRAME_LOCAL_NED,
        MAV_FRAME_BODY_NED,
        MAV_FRAME_BODY_OFFSET_NED,
    ),
) -> DecodedSetpoint:
    """Interpret a velocity setpoint like an autopilot: honour ``type_mask`` and ``frame``."""
    if msg_frame not in accepted_frames:
        return DecodedSetpoint(None, False, False, f"frame {msg_frame} not supported")
    if type_mask & IGNORE_VELOCITY == IGNORE_VELOCITY:
        return DecodedSetpoint(
            None, False, True, "no velocity in type_mask (position/acceleration only)"
        )
    if type_mask & IGNORE_VELOCITY:
        return DecodedSetpoint(None, False, True, "velocity must give all three axes")
    if not all(math.isfinite(v) for v in (vx, vy, vz)):
        return DecodedSetpoint(None, False, True, "non-finite velocity")
    yr_used = not (type_mask & IGNORE_YAW_RATE)
    yr = yaw_rate if yr_used and math.isfinite(yaw_rate) else 0.0
    if msg_frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
        cmd = frames.body_frd_to_command(vx, vy, vz, yr)
    else:
        cmd = frames.local_ned_to_command(vx, vy, vz, yr, psi_enu)
    return DecodedSetpoint(cmd, yr_used, True)
