"""Autopilot dialects: how ArduPilot (Copter) and PX4 name modes and what they require.

The rules of each family (modes, and the procedures that connect, arm, take off and land
with them: :mod:`bridge.procedures`); the MAVLink values and encoders live in
:mod:`bridge.mavdefs` and are re-exported here. Pure data and encoders, no I/O.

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

from dataclasses import dataclass

from bridge import mavdefs as md
from bridge.mavdefs import *  # noqa: F403  (re-exported: dl.MAV_RESULT_ACCEPTED, dl.arm_command, ...)
from bridge.procedures import ARDUPILOT_PROCEDURES, PX4_PROCEDURES, Procedures


@dataclass(frozen=True)
class Dialect:
    """What the bridge needs to know about one autopilot family."""

    autopilot: md.Autopilot
    flight_mode: int  # custom_mode the controller flies in (GUIDED / OFFBOARD)
    hold_mode: int  # LOITER / AUTO.LOITER (Hold)
    land_mode: int  # LAND / AUTO.LAND
    setpoint_timeout_s: float  # the vehicle's own setpoint-loss timeout (documented value)
    #: how the bridge connects, requests streams, waits, arms and takes off with this family
    #: (ArduPilot: EKF wait, GUIDED, arm, NAV_TAKEOFF; PX4: setpoint stream, arm, OFFBOARD,
    #: climb by velocity setpoints)
    procedures: Procedures

    @property
    def name(self) -> str:
        return self.autopilot.value

    def mode_name(self, custom_mode: int) -> str:
        if self.autopilot is md.Autopilot.ARDUPILOT:
            return md.COPTER_MODE_NAMES.get(int(custom_mode), f"MODE{int(custom_mode)}")
        return md.px4_mode_name(custom_mode)

    def set_mode_command(self, custom_mode: int) -> md.Command:
        """MAV_CMD_DO_SET_MODE for ``custom_mode`` (the HEARTBEAT encoding of the mode)."""
        if self.autopilot is md.Autopilot.ARDUPILOT:
            return md.make_command(
                md.MAV_CMD_DO_SET_MODE, md.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(custom_mode)
            )
        main, sub = md.px4_split(custom_mode)
        return md.make_command(
            md.MAV_CMD_DO_SET_MODE, md.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, float(main), float(sub)
        )

    def custom_mode_from_command(self, params: tuple[float, ...]) -> int:
        """Inverse of :meth:`set_mode_command` (used by the stub)."""
        if self.autopilot is md.Autopilot.ARDUPILOT:
            return int(params[1])
        return md.px4_custom_mode(int(params[1]), int(params[2]))

    def same_mode(self, a: int, b: int) -> bool:
        if self.autopilot is md.Autopilot.PX4:
            ma, sa = md.px4_split(a)
            mb, sb = md.px4_split(b)
            # PX4 ignores the sub mode outside AUTO
            return ma == mb and (sa == sb or ma != md.PX4_MAIN["AUTO"])
        return int(a) == int(b)

    def exit_mode(self, action: str) -> int | None:
        """Mode for the end-of-run action ``land`` / ``loiter``; ``None`` for ``hold`` (stay)."""
        if action == "land":
            return self.land_mode
        if action == "loiter":
            return self.hold_mode
        return None


ARDUPILOT = Dialect(
    autopilot=md.Autopilot.ARDUPILOT,
    flight_mode=md.COPTER_MODES["GUIDED"],
    hold_mode=md.COPTER_MODES["LOITER"],
    land_mode=md.COPTER_MODES["LAND"],
    setpoint_timeout_s=3.0,
    procedures=ARDUPILOT_PROCEDURES,
)

PX4 = Dialect(
    autopilot=md.Autopilot.PX4,
    flight_mode=md.PX4_OFFBOARD,
    hold_mode=md.PX4_HOLD,
    land_mode=md.PX4_LAND,
    setpoint_timeout_s=0.5,
    procedures=PX4_PROCEDURES,
)

DIALECTS = {"ardupilot": ARDUPILOT, "px4": PX4}


def detect(autopilot_field: int) -> Dialect | None:
    """The dialect of a vehicle HEARTBEAT's ``autopilot`` field, or None if unknown."""
    if autopilot_field == md.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    if autopilot_field == md.MAV_AUTOPILOT_PX4:
        return PX4
    return None


def is_vehicle_heartbeat(mav_type: int, autopilot_field: int) -> bool:
    """True for an autopilot's heartbeat (not a GCS, onboard computer or a bare component)."""
    return autopilot_field != md.MAV_AUTOPILOT_INVALID and mav_type not in (
        md.MAV_TYPE_GCS,
        md.MAV_TYPE_ONBOARD_CONTROLLER,
    )
