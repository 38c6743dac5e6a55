"""Autopilot dialects: how ArduPilot (Copter) and PX4 name modes and what they require.

Pure data and encoders, no I/O.

ArduPilot Copter
    HEARTBEAT.autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA (3); ``custom_mode`` is the Copter mode
    number: GUIDED = 4, LOITER = 5, LAND = 9, BRAKE = 17, ... Velocity setpoints act only in
    GUIDED, armed, after MAV_CMD_NAV_TAKEOFF (altitude in param7, relative to home). GUIDED
    and arming are refused until the EKF has an absolute horizontal position
    (EKF_STATUS_REPORT flag EKF_POS_HORIZ_ABS set, EKF_CONST_POS_MODE clear). After
    GUID_TIMEOUT (3 s) without a setpoint the vehicle stops. Streams are off until requested
    (MAV_CMD_SET_MESSAGE_INTERVAL, or the legacy REQUEST_DATA_STREAM groups
    POSITION (6) -> LOCAL_POSITION_NED, EXTRA1 (10) -> ATTITUDE, EXTRA3 (12) -> EKF_STATUS_REPORT).

PX4
    HEARTBEAT.autopilot = MAV_AUTOPILOT_PX4 (12); ``custom_mode`` packs
    ``main_mode << 16 | sub_mode << 24`` (union px4_custom_mode: reserved u16, main u8, sub u8).
    OFFBOARD = main mode 6 (custom_mode 393216); AUTO (4) sub modes TAKEOFF 2, LOITER 3
    (Hold), LAND 6. OFFBOARD is accepted only while a setpoint stream (> 2 Hz) is already
    arriving, and left (failsafe after COM_OF_LOSS_T) when it stops. Set with
    MAV_CMD_DO_SET_MODE: param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main mode,
    param3 = sub mode.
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


def _cmd(command: int, *p: float) -> Command:
    full = tuple(float(v) for v in p) + (0.0,) * (7 - len(p))
    return Command(command, full)  # type: ignore[arg-type]


def arm_command(arm: bool = True) -> Command:
    return _cmd(MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)


def message_interval_command(message_id: int, rate_hz: float) -> Command:
    """MAV_CMD_SET_MESSAGE_INTERVAL: param1 message id, param2 interval in microseconds
    (-1 disables the stream)."""
    interval = -1.0 if rate_hz <= 0 else round(1e6 / rate_hz)
    return _cmd(MAV_CMD_SET_MESSAGE_INTERVAL, float(message_id), interval)


def takeoff_command(altitude_m: float) -> Command:
    """MAV_CMD_NAV_TAKEOFF with the altitude in param7 (ArduPilot: metres above home)."""
    return _cmd(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, float(altitude_m))


@dataclass(frozen=True)
class Dialect:
    """What the bridge needs to know about one autopilot family."""

    autopilot: Autopilot
    flight_mode: int  # custom_mode the controller flies in (GUIDED / OFFBOARD)
    hold_mode: int  # LOITER / AUTO.LOITER (Hold)
    land_mode: int  # LAND / AUTO.LAND
    stream_before_mode: bool  # PX4: setpoints must already stream before OFFBOARD
    takeoff_by_command: bool  # ArduPilot: NAV_TAKEOFF in GUIDED; PX4: climb in OFFBOARD
    arm_before_mode: bool  # order of arming vs entering the flight mode
    needs_ekf_report: bool  # wait for EKF_STATUS_REPORT before GUIDED
    setpoint_timeout_s: float  # the vehicle's own setpoint-loss timeout (documented value)

    @property
    def name(self) -> str:
        return self.autopilot.value

    def mode_name(self, custom_mode: int) -> str:
        if self.autopilot is Autopilot.ARDUPILOT:
            return COPTER_MODE_NAMES.get(int(custom_mode), f"MODE{int(custom_mode)}")
        return px4_mode_name(custom_mode)

    def set_mode_command(self, custom_mode: int) -> Command:
        """MAV_CMD_DO_SET_MODE for ``custom_mode`` (the HEARTBEAT encoding of the mode)."""
        if self.autopilot is Autopilot.ARDUPILOT:
            return _cmd(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(custom_mode))
        main, sub = px4_split(custom_mode)
        return _cmd(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(main), float(sub))

    def custom_mode_from_command(self, params: tuple[float, ...]) -> int:
        """Inverse of :meth:`set_mode_command` (used by the stub)."""
        if self.autopilot is Autopilot.ARDUPILOT:
            return int(params[1])
        return px4_custom_mode(int(params[1]), int(params[2]))

    def same_mode(self, a: int, b: int) -> bool:
        if self.autopilot is Autopilot.PX4:
            ma, sa = px4_split(a)
            mb, sb = px4_split(b)
            # PX4 ignores the sub mode outside AUTO
            return ma == mb and (sa == sb or ma != PX4_MAIN["AUTO"])
        return int(a) == int(b)

    def exit_mode(self, action: str) -> int | None:
        """Mode for the end-of-run action ``land`` / ``loiter``; ``None`` for ``hold`` (stay)."""
        if action == "land":
            return self.land_mode
        if action == "loiter":
            return self.hold_mode
        return None


ARDUPILOT = Dialect(
    autopilot=Autopilot.ARDUPILOT,
    flight_mode=COPTER_MODES["GUIDED"],
    hold_mode=COPTER_MODES["LOITER"],
    land_mode=COPTER_MODES["LAND"],
    stream_before_mode=False,
    takeoff_by_command=True,
    arm_before_mode=False,
    needs_ekf_report=True,
    setpoint_timeout_s=3.0,
)

PX4 = Dialect(
    autopilot=Autopilot.PX4,
    flight_mode=PX4_OFFBOARD,
    hold_mode=PX4_HOLD,
    land_mode=PX4_LAND,
    stream_before_mode=True,
    takeoff_by_command=False,
    arm_before_mode=False,
    needs_ekf_report=False,
    setpoint_timeout_s=0.5,
)

DIALECTS = {"ardupilot": ARDUPILOT, "px4": PX4}


def detect(autopilot_field: int) -> Dialect | None:
    """The dialect of a vehicle HEARTBEAT's ``autopilot`` field, or None if unknown."""
    if autopilot_field == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    if autopilot_field == MAV_AUTOPILOT_PX4:
        return PX4
    return None


def is_vehicle_heartbeat(mav_type: int, autopilot_field: int) -> bool:
    """True for an autopilot's heartbeat (not a GCS, onboard computer or a bare component)."""
    return autopilot_field != MAV_AUTOPILOT_INVALID and mav_type not in (
        MAV_TYPE_GCS,
        MAV_TYPE_ONBOARD_CONTROLLER,
    )
