"""What the plant stub sends: its heartbeat and the telemetry streams (see :mod:`bridge.stub`).

Functions of the stub (``self``), stamped with its simulated clock.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from . import dialect as dl
from . import frames

if TYPE_CHECKING:
    from .stub import PlantStub

MAV_SYS_STATUS_PREARM_CHECK = 0x10000000


def send_heartbeat(self: PlantStub) -> None:
    """HEARTBEAT: base mode (custom, stabilize, guided in flight mode, armed), mode, state."""
    base = dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | dl.MAV_MODE_FLAG_STABILIZE_ENABLED
    if self._in_flight_mode():
        base |= dl.MAV_MODE_FLAG_GUIDED_ENABLED
    if self.armed:
        base |= dl.MAV_MODE_FLAG_SAFETY_ARMED
    status = dl.MAV_STATE_ACTIVE if self.airborne else dl.MAV_STATE_STANDBY
    ap = dl.MAV_AUTOPILOT_PX4 if self.is_px4 else dl.MAV_AUTOPILOT_ARDUPILOTMEGA
    self.mav.heartbeat_send(dl.MAV_TYPE_QUADROTOR, ap, base, int(self.mode), status)


def send_stream(self: PlantStub, mid: int) -> None:
    """One message of stream ``mid`` stamped with the stub's clock (``time_boot_ms`` = t)."""
    tbm = round(self.t * 1000.0)
    x = self.plant.measure()
    tel = frames.ned_from_state(x)
    if mid == dl.MSG_ID_ATTITUDE:
        # sent first in a tick (ordered by id below), so LOCAL_POSITION_NED completes a sample
        self.mav.attitude_send(tbm, 0.0, 0.0, tel.yaw_ned, 0.0, 0.0, tel.yawspeed_frd)
    elif mid == dl.MSG_ID_LOCAL_POSITION_NED:
        self.mav.local_position_ned_send(tbm, *tel.pos_ned, *tel.vel_ned)
    elif mid == dl.MSG_ID_ODOMETRY:
        q = frames.quaternion_from_yaw(tel.yaw_ned)
        u, v, w, r = frames.flu_to_frd(float(x[4]), float(x[5]), float(x[6]), float(x[7]))
        nan_cov = [math.nan] + [0.0] * 20
        self.mav.odometry_send(
            round(self.t * 1e6),
            1,
            12,
            *tel.pos_ned,
            list(q),
            u,
            v,
            w,
            0.0,
            0.0,
            r,
            nan_cov,
            nan_cov,
        )
    elif mid == dl.MSG_ID_EKF_STATUS_REPORT:
        flags = dl.EKF_ATTITUDE | dl.EKF_VELOCITY_HORIZ | dl.EKF_VELOCITY_VERT | dl.EKF_POS_VERT_ABS
        if self.ekf_ready:
            flags |= (
                dl.EKF_POS_HORIZ_REL
                | dl.EKF_POS_HORIZ_ABS
                | dl.EKF_PRED_POS_HORIZ_REL
                | dl.EKF_PRED_POS_HORIZ_ABS
            )
        else:
            flags |= dl.EKF_CONST_POS_MODE
        self.mav.ekf_status_report_send(flags, 0.01, 0.01, 0.01, 0.01, 0.0)
    elif mid == dl.MSG_ID_SYS_STATUS:
        present = 0x3F | MAV_SYS_STATUS_PREARM_CHECK
        health = present if self.ekf_ready else present & ~MAV_SYS_STATUS_PREARM_CHECK
        self.mav.sys_status_send(present, present, health, 100, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
