"""MAVLink values and command encoders the bridge and the stub use (common.xml,
ardupilotmega.xml, PX4's custom_mode packing). Pure data, no I/O: :mod:`bridge.dialect`
re-exports every name, so ``from bridge import dialect as dl; dl.MAV_RESULT_ACCEPTED`` works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

# MAVLink common.xml values used by the bridge and the stub
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12

MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_STATE_UNINIT = 0
MAV_STATE_BOOT = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}

MAV_DATA_STREAM_EXTENDED_STATUS = 2
MAV_DATA_STREAM_POSITION = 6
MAV_DATA_STREAM_EXTRA1 = 10
MAV_DATA_STREAM_EXTRA3 = 12

# message ids
MSG_ID_HEARTBEAT = 0
MSG_ID_SYS_STATUS = 1
MSG_ID_ATTITUDE = 30
MSG_ID_LOCAL_POSITION_NED = 32
MSG_ID_ODOMETRY = 331
MSG_ID_EKF_STATUS_REPORT = 193
MSG_ID_EXTENDED_SYS_STATE = 245

# EKF_STATUS_REPORT flags (ardupilotmega.xml EKF_STATUS_FLAGS)
EKF_ATTITUDE = 1
EKF_VELOCITY_HORIZ = 2
EKF_VELOCITY_VERT = 4
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_POS_VERT_AGL = 64
EKF_CONST_POS_MODE = 128
EKF_PRED_POS_HORIZ_REL = 256
EKF_PRED_POS_HORIZ_ABS = 512


def ekf_can_fly(flags: int) -> bool:
    """ArduPilot is ready for GUIDED: absolute horizontal position, not constant-position mode."""
    return bool(flags & EKF_POS_HORIZ_ABS) and not (flags & EKF_CONST_POS_MODE)


class Autopilot(str, Enum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"


# ArduCopter flight modes (custom_mode numbers)
COPTER_MODES = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
}
COPTER_MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}

# PX4 main and AUTO sub modes
PX4_MAIN = {
    "MANUAL": 1,
    "ALTCTL": 2,
    "POSCTL": 3,
    "AUTO": 4,
    "ACRO": 5,
    "OFFBOARD": 6,
    "STABILIZED": 7,
    "RATTITUDE": 8,
}
PX4_MAIN_NAMES = {v: k for k, v in PX4_MAIN.items()}
PX4_AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
PX4_AUTO_SUB_NAMES = {v: k for k, v in PX4_AUTO_SUB.items()}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 mode: main mode in bits 16-23, sub mode in 24-31."""
    return ((int(main_mode) & 0xFF) << 16) | ((int(sub_mode) & 0xFF) << 24)


def px4_split(custom_mode: int) -> tuple[int, int]:
    """(main_mode, sub_mode) of a PX4 ``custom_mode``."""
    return ((int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF)


def px4_mode_name(custom_mode: int) -> str:
    main, sub = px4_split(custom_mode)
    name = PX4_MAIN_NAMES.get(main, f"MAIN{main}")
    if main == PX4_MAIN["AUTO"]:
        return f"AUTO.{PX4_AUTO_SUB_NAMES.get(sub, str(sub))}"
    return name


PX4_OFFBOARD = px4_custom_mode(PX4_MAIN["OFFBOARD"])
PX4_HOLD = px4_custom_mode(PX4_MAIN["AUTO"], PX4_AUTO_SUB["LOITER"])
PX4_LAND = px4_custom_mode(PX4_MAIN["AUTO"], PX4_AUTO_SUB["LAND"])
PX4_TAKEOFF = px4_custom_mode(PX4_MAIN["AUTO"], PX4_AUTO_SUB["TAKEOFF"])
PX4_POSCTL = px4_custom_mode(PX4_MAIN["POSCTL"])


@dataclass(frozen=True)
class Command:
    """One COMMAND_LONG: the command id and its seven parameters."""

    command: int
    params: tuple[float, float, float, float, float, float, float]

    def __str__(self) -> str:
        return f"command {self.command} params {self.params}"


def make_command(command: int, *p: float) -> Command:
    full = tuple(float(v) for v in p) + (0.0,) * (7 - len(p))
    return Command(command, full)  # type: ignore[arg-type]


def arm_command(arm: bool = True) -> Command:
    return make_command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)


def message_interval_command(message_id: int, rate_hz: float) -> Command:
    """MAV_CMD_SET_MESSAGE_INTERVAL: param1 message id, param2 interval in microseconds
    (-1 disables the stream)."""
    interval = -1.0 if rate_hz <= 0 else round(1e6 / rate_hz)
    return make_command(MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id), interval)


def takeoff_command(altitude_m: float) -> Command:
    """MAV_CMD_NAV_TAKEOFF with the altitude in param7 (ArduPilot: metres above home)."""
    return make_command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, float(altitude_m))
