"""The state the flight reads from the link's telemetry: one typed sample.

``LOCAL_POSITION_NED`` + ``ATTITUDE`` (or ``ODOMETRY``) become :class:`TelemetrySample`: the
state in the vehicle's local ENU frame, the vehicle time it was measured at and when it
arrived, so that the type of what reaches the controller's ``feedback`` is known end to end.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from bridge import frames

if TYPE_CHECKING:  # (bridge.procedures imports this module while the link module loads)
    from bridge.vehicle_state import VehicleState

Array = NDArray[np.float64]


class TelemetrySample(NamedTuple):
    """One measurement of the vehicle.

    Attributes:
        x_local: state (8,) ``[x, y, z, psi, u, v, w, r]`` in the vehicle's local ENU frame
            (m, rad, body FLU velocities m/s, yaw rate rad/s).
        t_meas: vehicle time of the measurement, s (``time_boot_ms`` / ``time_usec``).
        wall_in: when it arrived, s of the flight's clock (the newer of the two messages).
    """

    x_local: Array
    t_meas: float
    wall_in: float


def local_state(st: VehicleState, telemetry: str) -> TelemetrySample | None:
    """The newest sample from ``st`` (``telemetry``: "position" or "odometry"), or None."""
    if telemetry == "odometry":
        od = st.odometry
        if od is None:
            return None
        m = od.msg
        x = frames.state_from_odometry((m.x, m.y, m.z), tuple(m.q), (m.vx, m.vy, m.vz), m.yawspeed)
        return TelemetrySample(x, m.time_usec * 1e-6, od.wall_s)
    lp, at = st.local_position, st.attitude
    if lp is None or at is None:
        return None
    tel = frames.NedTelemetry(
        (lp.msg.x, lp.msg.y, lp.msg.z),
        (lp.msg.vx, lp.msg.vy, lp.msg.vz),
        at.msg.yaw,
        at.msg.yawspeed,
    )
    return TelemetrySample(
        frames.state_from_ned(tel), lp.msg.time_boot_ms * 1e-3, max(lp.wall_s, at.wall_s)
    )


def sample_time(st: VehicleState, telemetry: str, telemetry_hz: float) -> float | None:
    """Vehicle time (s) of the newest complete sample (the older of the needed messages)."""
    if telemetry == "odometry":
        return None if st.odometry is None else st.odometry.msg.time_usec * 1e-6
    if st.local_position is None or st.attitude is None:
        return None
    t_pos = st.local_position.msg.time_boot_ms * 1e-3
    t_att = st.attitude.msg.time_boot_ms * 1e-3
    # position drives the sample; the attitude may lag by up to one telemetry period
    return min(t_pos, t_att + 1.0 / telemetry_hz)


def telemetry_names(telemetry: str) -> str:
    """The messages a sample is made of, for messages."""
    return "ODOMETRY" if telemetry == "odometry" else "LOCAL_POSITION_NED and ATTITUDE"
