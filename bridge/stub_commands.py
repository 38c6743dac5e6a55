"""How the plant stub answers COMMAND_LONG: arming, modes, take-off (see :mod:`bridge.stub`).

Functions of the stub (``self``), with the dialect's rules (ArduPilot / PX4).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from . import dialect as dl

if TYPE_CHECKING:
    from .stub import PlantStub

_SUPPORTED_STREAMS = (
    dl.MSG_ID_SYS_STATUS,
    dl.MSG_ID_ATTITUDE,
    dl.MSG_ID_LOCAL_POSITION_NED,
    dl.MSG_ID_EKF_STATUS_REPORT,
    dl.MSG_ID_ODOMETRY,
)
_ARDU_MODES_OK = {
    dl.COPTER_MODES[m]
    for m in ("STABILIZE", "ALT_HOLD", "GUIDED", "LOITER", "LAND", "BRAKE", "POSHOLD", "RTL")
}


def command(self: PlantStub, msg: Any) -> None:
    """COMMAND_LONG: message intervals, arm/disarm, mode, take-off, land; each ACKed."""
    c = int(msg.command)
    p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    if c == dl.MAV_CMD_SET_MESSAGE_INTERVAL:
        mid = int(p[0])
        if self.config.refuse_message_interval:
            self._ack(msg, dl.MAV_RESULT_UNSUPPORTED)
        elif mid not in _SUPPORTED_STREAMS:
            self._ack(msg, dl.MAV_RESULT_DENIED)
        else:
            us = p[1]
            if us < 0:
                self._set_stream(mid, 0.0)
            elif us > 0:
                self._set_stream(mid, 1e6 / us)
            self._ack(msg, dl.MAV_RESULT_ACCEPTED)
    elif c == dl.MAV_CMD_COMPONENT_ARM_DISARM:
        arm_command(self, msg, p[0] >= 0.5)
    elif c == dl.MAV_CMD_DO_SET_MODE:
        if not int(p[0]) & dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._ack(msg, dl.MAV_RESULT_UNSUPPORTED, "only custom modes are supported")
            return
        result, text = try_mode(self, self.dialect.custom_mode_from_command(p))
        self._ack(msg, result, text)
    elif c == dl.MAV_CMD_NAV_TAKEOFF:
        takeoff(self, msg, p[6])
    elif c == dl.MAV_CMD_NAV_LAND:
        self._enter_mode(self.dialect.land_mode)
        self._ack(msg, dl.MAV_RESULT_ACCEPTED)
    else:
        self._ack(msg, dl.MAV_RESULT_UNSUPPORTED)


def arm_command(self: PlantStub, msg: Any, arm: bool) -> None:
    """Arm (refused until the simulated EKF is ready) or disarm (refused while flying)."""
    if not arm:
        if self.airborne and self.mode != self.dialect.land_mode:
            self._ack(msg, dl.MAV_RESULT_DENIED, "Disarm denied: flying")
            return
        self.armed = False
        self._event("disarmed")
        self._ack(msg, dl.MAV_RESULT_ACCEPTED)
        return
    if not self.ekf_ready:
        text = (
            "Arming denied: no position estimate"
            if self.is_px4
            else "PreArm: Need Position Estimate"
        )
        self._ack(
            msg,
            dl.MAV_RESULT_TEMPORARILY_REJECTED if self.is_px4 else dl.MAV_RESULT_FAILED,
            text,
        )
        return
    self.armed = True
    self._event("armed")
    self._ack(msg, dl.MAV_RESULT_ACCEPTED)


def try_mode(self: PlantStub, mode: int) -> tuple[int, str | None]:
    """Enter ``mode`` if the dialect's rules allow it; (MAV_RESULT, refusal text or None)."""
    d = self.dialect
    if self.is_px4:
        if d.same_mode(mode, dl.PX4_OFFBOARD):
            if self.config.refuse_offboard:
                self._event("OFFBOARD refused (fault switch)")
                return dl.MAV_RESULT_DENIED, "Switching to Offboard is currently not available"
            if not self._stream_alive(self.config.offboard_stream_min_s):
                self._event("OFFBOARD refused: no setpoint stream")
                return dl.MAV_RESULT_DENIED, "Offboard: no setpoint stream, mode not available"
            if not self.ekf_ready:
                return dl.MAV_RESULT_DENIED, "Offboard: no position estimate"
        elif dl.px4_split(mode)[0] not in (
            dl.PX4_MAIN["POSCTL"],
            dl.PX4_MAIN["AUTO"],
            dl.PX4_MAIN["ALTCTL"],
        ):
            return dl.MAV_RESULT_UNSUPPORTED, f"mode {d.mode_name(mode)} not simulated"
    else:
        if mode not in _ARDU_MODES_OK:
            return dl.MAV_RESULT_UNSUPPORTED, f"mode {d.mode_name(mode)} not simulated"
        if mode == d.flight_mode and not self.ekf_ready:
            return dl.MAV_RESULT_FAILED, "Flight mode change failed: Need Position Estimate"
    self._enter_mode(mode)
    return dl.MAV_RESULT_ACCEPTED, None


def takeoff(self: PlantStub, msg: Any, alt: float) -> None:
    """NAV_TAKEOFF to ``alt`` m (PX4: 2.5 m if none): armed, on the ground, GUIDED (ArduPilot)."""
    if not self.armed:
        self._ack(msg, dl.MAV_RESULT_FAILED, "Takeoff: not armed")
        return
    if not self.is_px4 and self.mode != self.dialect.flight_mode:
        self._ack(msg, dl.MAV_RESULT_FAILED, "Takeoff: GUIDED mode required")
        return
    if self.airborne:
        self._ack(msg, dl.MAV_RESULT_FAILED, "Takeoff: already flying")
        return
    if not math.isfinite(alt) or alt <= 0:
        if self.is_px4:
            alt = 2.5  # MIS_TAKEOFF_ALT default
        else:
            self._ack(msg, dl.MAV_RESULT_DENIED, "Takeoff: give the altitude in param7")
            return
    if self.is_px4:
        self._enter_mode(dl.PX4_TAKEOFF)
    self.takeoff_target = float(alt)
    self.airborne = True
    self._event(f"takeoff to {alt:g} m")
    self._ack(msg, dl.MAV_RESULT_ACCEPTED)
