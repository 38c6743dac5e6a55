"""Every frame conversion of the MAVLink bridge, in one small pure module.

Conventions
-----------
*Controller frame* (``rti_nmpc``, SPEC section 1): right-handed, z up. The bridge fixes it
to **ENU**: ``x = east``, ``y = north``, ``z = up`` (metres), yaw ``psi`` measured from east,
counter-clockwise positive (rad). The controller's body frame is **FLU** rotated by yaw
only: ``u`` forward, ``v`` left, ``w`` up (m/s), ``r`` yaw rate counter-clockwise (rad/s).

*MAVLink frames*: local positions/velocities are **NED** (``x = north``, ``y = east``,
``z = down``), yaw from north, clockwise positive; body rates and body setpoints are **FRD**
(forward, right, down).

    x_enu = y_ned (east),  y_enu = x_ned (north),  z_enu = -z_ned
    psi_enu = pi/2 - psi_ned (wrapped to (-pi, pi]),  r_enu = -r_ned
    FLU <-> FRD: u = u,  v_left = -v_right,  w_up = -w_down,  r_ccw = -r_cw

The *scenario frame* of a flight is the controller frame shifted and rotated about z so that
the scenario's initial pose coincides with the vehicle's pose when control starts
(:class:`Anchor`); body quantities are the same in both.

Nothing here does I/O; every function is its own inverse's inverse (round-trip tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
HALF_PI = 0.5 * math.pi
TWO_PI = 2.0 * math.pi


def wrap_pi(a: float) -> float:
    """Wrap an angle to (-pi, pi], rad."""
    w = math.fmod(a + math.pi, TWO_PI)
    if w <= 0.0:
        w += TWO_PI
    return w - math.pi


# -- local frame: NED <-> ENU ----------------------------------------------------------------
def ned_to_enu(n: float, e: float, d: float) -> tuple[float, float, float]:
    """A position or velocity vector NED -> ENU (the same map both ways)."""
    return (e, n, -d)


def enu_to_ned(x: float, y: float, z: float) -> tuple[float, float, float]:
    """A position or velocity vector ENU -> NED."""
    return (y, x, -z)


def yaw_ned_to_enu(psi_ned: float) -> float:
    """Heading from north clockwise -> yaw from east counter-clockwise, wrapped."""
    return wrap_pi(HALF_PI - psi_ned)


def yaw_enu_to_ned(psi_enu: float) -> float:
    """Yaw from east counter-clockwise -> heading from north clockwise, wrapped."""
    return wrap_pi(HALF_PI - psi_enu)


def yaw_rate_ned_to_enu(r_ned: float) -> float:
    """Yaw rate about down -> about up (also FRD body z rate -> FLU)."""
    return -r_ned


def yaw_rate_enu_to_ned(r_enu: float) -> float:
    """Yaw rate about up -> about down."""
    return -r_enu


# -- body frame: FRD <-> FLU -----------------------------------------------------------------
def frd_to_flu(u: float, v: float, w: float, r: float) -> tuple[float, float, float, float]:
    """Body velocities + yaw rate FRD -> FLU (self-inverse)."""
    return (u, -v, -w, -r)


def flu_to_frd(u: float, v: float, w: float, r: float) -> tuple[float, float, float, float]:
    """Body velocities + yaw rate FLU -> FRD (self-inverse)."""
    return (u, -v, -w, -r)


# -- body <-> local, rotation by yaw only (SPEC section 1, R(psi)) ---------------------------
def body_to_local(u: float, v: float, psi: float) -> tuple[float, float]:
    """Horizontal body velocity (forward, left) -> ENU (x, y) velocity for yaw ``psi`` (ENU)."""
    c, s = math.cos(psi), math.sin(psi)
    return (c * u - s * v, s * u + c * v)


def local_to_body(vx: float, vy: float, psi: float) -> tuple[float, float]:
    """ENU (x, y) velocity -> horizontal body velocity (forward, left) for yaw ``psi``."""
    c, s = math.cos(psi), math.sin(psi)
    return (c * vx + s * vy, -s * vx + c * vy)


# -- whole controller state <-> MAVLink telemetry --------------------------------------------
@dataclass(frozen=True)
class NedTelemetry:
    """What LOCAL_POSITION_NED + ATTITUDE carry for the controller state.

    Attributes:
        pos_ned: (north, east, down) m.
        vel_ned: (v_north, v_east, v_down) m/s, local frame.
        yaw_ned: heading rad (from north, clockwise).
        yawspeed_frd: body z rate rad/s (FRD, positive clockwise seen from above).
    """

    pos_ned: tuple[float, float, float]
    vel_ned: tuple[float, float, float]
    yaw_ned: float
    yawspeed_frd: float


def state_from_ned(t: NedTelemetry) -> Array:
    """Controller state ``[x, y, z, psi, u, v, w, r]`` (ENU, body FLU) from NED telemetry.

    The yaw rate is taken from the body z rate (exact for level flight, which is what a
    velocity-command model assumes).
    """
    x, y, z = ned_to_enu(*t.pos_ned)
    vx, vy, vz = ned_to_enu(*t.vel_ned)
    psi = yaw_ned_to_enu(t.yaw_ned)
    u, v = local_to_body(vx, vy, psi)
    return np.array([x, y, z, psi, u, v, vz, yaw_rate_ned_to_enu(t.yawspeed_frd)])


def ned_from_state(x: Array) -> NedTelemetry:
    """Inverse of :func:`state_from_ned`: what an autopilot would report for state ``x``."""
    psi = float(x[3])
    vx, vy = body_to_local(float(x[4]), float(x[5]), psi)
    return NedTelemetry(
        pos_ned=enu_to_ned(float(x[0]), float(x[1]), float(x[2])),
        vel_ned=enu_to_ned(vx, vy, float(x[6])),
        yaw_ned=yaw_enu_to_ned(psi),
        yawspeed_frd=yaw_rate_enu_to_ned(float(x[7])),
    )


def yaw_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Heading (NED, rad) of the attitude quaternion ``q = [w, x, y, z]`` (NED -> body FRD)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw_ned: float) -> tuple[float, float, float, float]:
    """Level attitude quaternion ``[w, x, y, z]`` with heading ``yaw_ned``."""
    return (math.cos(0.5 * yaw_ned), 0.0, 0.0, math.sin(0.5 * yaw_ned))


def state_from_odometry(
    pos_ned: tuple[float, float, float],
    q: tuple[float, float, float, float],
    vel_body_frd: tuple[float, float, float],
    yawspeed_frd: float,
) -> Array:
    """Controller state from ODOMETRY (frame_id LOCAL_NED, child_frame_id BODY_FRD)."""
    x, y, z = ned_to_enu(*pos_ned)
    psi = yaw_ned_to_enu(yaw_from_quaternion(*q))
    u, v, w, r = frd_to_flu(vel_body_frd[0], vel_body_frd[1], vel_body_frd[2], yawspeed_frd)
    return np.array([x, y, z, psi, u, v, w, r])


# -- velocity + yaw-rate setpoints -----------------------------------------------------------
def command_to_local_ned(cmd_flu: Array, psi_enu: float) -> tuple[float, float, float, float]:
    """Body FLU command ``[u, v, w, r]`` (m/s, rad/s) -> (vx_n, vy_e, vz_d, yaw_rate) in LOCAL_NED.

    The body command is rotated into the local frame by the vehicle's current yaw.
    """
    ve, vn = body_to_local(float(cmd_flu[0]), float(cmd_flu[1]), psi_enu)
    n, e, d = enu_to_ned(ve, vn, float(cmd_flu[2]))
    return (n, e, d, yaw_rate_enu_to_ned(float(cmd_flu[3])))


def command_to_body_frd(cmd_flu: Array) -> tuple[float, float, float, float]:
    """Body FLU command -> (forward, right, down, yaw_rate) for BODY_NED / BODY_OFFSET_NED."""
    return flu_to_frd(float(cmd_flu[0]), float(cmd_flu[1]), float(cmd_flu[2]), float(cmd_flu[3]))


def local_ned_to_command(vx: float, vy: float, vz: float, yaw_rate: float, psi_enu: float) -> Array:
    """Inverse of :func:`command_to_local_ned` (the plant stub's view of a LOCAL_NED setpoint)."""
    ve, vn, vu = ned_to_enu(vx, vy, vz)
    u, v = local_to_body(ve, vn, psi_enu)
    return np.array([u, v, vu, yaw_rate_ned_to_enu(yaw_rate)])


def body_frd_to_command(vx: float, vy: float, vz: float, yaw_rate: float) -> Array:
    """Inverse of :func:`command_to_body_frd`."""
    return np.array(frd_to_flu(vx, vy, vz, yaw_rate))


# -- scenario frame <-> vehicle local frame --------------------------------------------------
@dataclass(frozen=True)
class Anchor:
    """Rigid map scenario frame -> vehicle local ENU frame: ``p_L = R(yaw) p_S + offset``.

    ``psi_L = psi_S + yaw``; body velocities and yaw rate are unchanged. The identity anchor
    flies the scenario in the vehicle's local coordinates.
    """

    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0

    @classmethod
    def identity(cls) -> Anchor:
        return cls()

    @classmethod
    def from_poses(cls, scenario_x0: Array, vehicle_x: Array, rotate: bool = True) -> Anchor:
        """The anchor that maps the scenario's initial pose onto the vehicle's current pose."""
        yaw = wrap_pi(float(vehicle_x[3]) - float(scenario_x0[3])) if rotate else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        px, py = float(scenario_x0[0]), float(scenario_x0[1])
        off = (
            float(vehicle_x[0]) - (c * px - s * py),
            float(vehicle_x[1]) - (s * px + c * py),
            float(vehicle_x[2]) - float(scenario_x0[2]),
        )
        return cls(off, yaw)

    def to_scenario(self, x_local: Array) -> Array:
        """Vehicle-local state -> scenario-frame state (8,)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        dx = float(x_local[0]) - self.offset_m[0]
        dy = float(x_local[1]) - self.offset_m[1]
        out = np.array(x_local, dtype=float, copy=True)
        out[0] = c * dx + s * dy
        out[1] = -s * dx + c * dy
        out[2] = float(x_local[2]) - self.offset_m[2]
        out[3] = float(x_local[3]) - self.yaw_rad
        return out

    def to_local(self, x_scenario: Array) -> Array:
        """Scenario-frame state -> vehicle-local state (8,)."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        px, py = float(x_scenario[0]), float(x_scenario[1])
        out = np.array(x_scenario, dtype=float, copy=True)
        out[0] = c * px - s * py + self.offset_m[0]
        out[1] = s * px + c * py + self.offset_m[1]
        out[2] = float(x_scenario[2]) + self.offset_m[2]
        out[3] = float(x_scenario[3]) + self.yaw_rad
        return out
