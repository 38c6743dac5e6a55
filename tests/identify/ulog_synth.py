"""Synthetic PX4 ULog files written with pyulog's own writer (``ULog.write_ulog``).

pyulog builds a :class:`pyulog.ULog` only by parsing a file, so a log is assembled here from
pyulog's own record classes (format, subscription and data records, as its parser makes them)
and written by ``write_ulog``; reading it back with ``pyulog.ULog`` is what the tests check.

:func:`offboard_flight` makes a flight of a first-order plant with a pure delay per body axis
(the model of SPEC section 1) flown in OFFBOARD with velocity + yaw-rate setpoints, logged as
PX4 logs it: ``trajectory_setpoint`` (local NED), ``vehicle_local_position`` (NED),
``vehicle_attitude`` (q), ``vehicle_angular_velocity`` (body FRD), ``vehicle_status``
(nav_state, arming_state) and ``vehicle_land_detected``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from pyulog import ULog

from bridge import frames

Array = NDArray[np.float64]

_TYPES = {
    "uint64_t": np.uint64,
    "float": np.float32,
    "uint8_t": np.uint8,
    "bool": np.int8,
}


def write_ulog(
    path: str | Path,
    topics: Mapping[str, Sequence[tuple[str, str, Array]]],
    *,
    start_us: int = 0,
) -> None:
    """Write ``topics`` (name -> [(type, field, values)], the first field ``timestamp`` in
    microseconds) as a ULog file with pyulog's writer."""
    ulog = ULog(None)
    ulog._file_version = 1
    ulog._start_timestamp = int(start_us)
    for msg_id, (name, fields) in enumerate(topics.items()):
        spec = "".join(f"{typ} {fname};" for typ, fname, _ in fields)
        ulog._message_formats[name] = ULog.MessageFormat(f"{name}:{spec}".encode(), None)
        add = ULog._MessageAddLogged(
            struct.pack("<BH", 0, msg_id) + name.encode(), None, ulog._message_formats
        )
        n = len(fields[0][2])
        rec = np.zeros(n, dtype=add.dtype)
        for typ, fname, values in fields:
            rec[fname] = np.asarray(values).astype(_TYPES[typ])
        add.buffer = bytearray(rec.tobytes())
        ulog._data_list.append(ULog.Data(add))
    ulog._msg_info_dict["sys_name"] = "PX4"
    ulog._msg_info_dict_types["sys_name"] = "char[3]"
    ulog.write_ulog(str(path))


@dataclass(frozen=True)
class AxisTruth:
    """The plant of one axis: v' = (-v + K u(t - delay)) / tau."""

    gain: float
    tau_s: float
    delay_s: float


def _first_order(t: Array, u: Array, ax: AxisTruth) -> Array:
    """Exact response on the fine grid ``t`` to the zero-order-hold command ``u`` delayed."""
    dt = float(t[1] - t[0])
    shift = round(ax.delay_s / dt)
    ud = np.concatenate([np.full(shift, u[0]), u[: u.size - shift]])
    a = math.exp(-dt / ax.tau_s)
    y = np.zeros(t.size)
    for k in range(1, t.size):
        y[k] = a * y[k - 1] + ax.gain * (1.0 - a) * ud[k - 1]
    return y


def offboard_flight(
    path: str | Path,
    truth: Sequence[AxisTruth],
    *,
    amplitude: Sequence[float] = (0.5, 0.5, 0.5, 0.5),
    step_s: float = 3.0,
    hold_s: float = 2.0,
    yaw_ned_rad: float = 0.6,
    setpoint_hz: float = 20.0,
    telemetry_hz: float = 50.0,
    noise: float = 0.01,
    seed: int = 1,
    offboard_from_s: float = 5.0,
    boot_s: float = 30.0,
    setpoint_log_every_s: float | None = None,
    log_phase_s: float = 0.013,
    log_arrivals: bool = True,
) -> dict[str, float]:
    """Write an OFFBOARD step-test flight of the plant ``truth`` (u, v, w, r) to ``path``.

    Steps of +A then -A per axis (``step_s`` each, ``hold_s`` of zero after each) while
    OFFBOARD and armed; before that ``offboard_from_s`` of POSCTL, armed (not counted). The
    heading turns with the yaw-rate response (it starts at ``yaw_ned_rad``). Measurements
    carry white noise of ``noise`` (m/s, rad/s). Returns the offboard start/end (autopilot s).

    ``setpoint_log_every_s``: log ``trajectory_setpoint`` as PX4's logger does (its default
    profile: at most every 200 ms, the newest sample at each poll, with that sample's own
    timestamp; the polls at ``log_phase_s`` after the OFFBOARD start + k x the interval)
    instead of every setpoint; ``log_arrivals`` then also logs
    ``offboard_control_mode`` at every setpoint's arrival (as PX4 does)."""
    rng = np.random.default_rng(seed)
    fine = 0.001
    plan: list[tuple[int, float, float]] = []  # (axis, start, value)
    t = offboard_from_s + 1.0
    for i in range(4):
        for sign in (1.0, -1.0):
            plan.append((i, t, sign * amplitude[i]))
            t += step_s
            plan.append((i, t, 0.0))
            t += hold_s
    t_end = t + 1.0
    tf = np.arange(0.0, t_end, fine)
    cmd_fine = np.zeros((tf.size, 4))
    for i, t0, val in plan:
        cmd_fine[tf >= t0, i] = val
    # setpoints are sampled at setpoint_hz: the plant sees the held samples
    t_sp = np.arange(offboard_from_s, t_end, 1.0 / setpoint_hz)
    idx = np.searchsorted(tf, t_sp)
    held = np.zeros_like(cmd_fine)
    for k, j in enumerate(idx):
        nxt = idx[k + 1] if k + 1 < idx.size else tf.size
        held[j:nxt] = cmd_fine[j]
    body = np.column_stack([_first_order(tf, held[:, i], truth[i]) for i in range(4)])
    yaw_enu = frames.yaw_ned_to_enu(yaw_ned_rad) + np.cumsum(body[:, 3]) * fine
    # telemetry (NED, FRD) at telemetry_hz
    t_tel = np.arange(0.0, t_end, 1.0 / telemetry_hz)
    j = np.minimum(np.round(t_tel / fine).astype(int), tf.size - 1)
    vn, ve, vd, yaw_ned, r_frd = [], [], [], [], []
    for k in j:
        psi = float(yaw_enu[k])
        x, y = frames.body_to_local(float(body[k, 0]), float(body[k, 1]), psi)
        n_, e_, d_ = frames.enu_to_ned(x, y, float(body[k, 2]))
        vn.append(n_)
        ve.append(e_)
        vd.append(d_)
        yaw_ned.append(frames.yaw_enu_to_ned(psi))
        r_frd.append(frames.yaw_rate_enu_to_ned(float(body[k, 3])))
    m = t_tel.size

    def noisy(v: list[float]) -> Array:
        return np.asarray(v) + noise * rng.standard_normal(m)

    q = np.array([frames.quaternion_from_yaw(float(a)) for a in yaw_ned])
    # setpoints in local NED, rotated with the yaw at the setpoint's time (as PX4 logs them)
    jsp = np.minimum(np.round(t_sp / fine).astype(int), tf.size - 1)
    sp_n, sp_e, sp_d, sp_r = [], [], [], []
    for k in jsp:
        c = frames.command_to_local_ned(cmd_fine[k], float(yaw_enu[k]))
        sp_n.append(c[0])
        sp_e.append(c[1])
        sp_d.append(c[2])
        sp_r.append(c[3])
    arrivals = t_sp
    if setpoint_log_every_s is not None:  # the newest setpoint at each logger poll
        polls = np.arange(offboard_from_s + log_phase_s, t_end, setpoint_log_every_s)
        pick = np.unique(np.searchsorted(t_sp, polls, side="right") - 1)
        pick = pick[pick >= 0]
        t_sp = t_sp[pick]
        sp_n, sp_e, sp_d, sp_r = (list(np.asarray(x)[pick]) for x in (sp_n, sp_e, sp_d, sp_r))
    nan = np.full(t_sp.size, np.nan)
    us = 1e6

    def stamp(tt: Array) -> Array:
        return np.round((tt + boot_s) * us)

    t_status = np.array([0.0, offboard_from_s, t_end - 0.5])
    topics = {
        "vehicle_status": [
            ("uint64_t", "timestamp", stamp(t_status)),
            ("uint8_t", "arming_state", np.array([2, 2, 1])),
            ("uint8_t", "nav_state", np.array([2, 14, 18])),
        ],
        "vehicle_land_detected": [
            ("uint64_t", "timestamp", stamp(np.array([0.0, t_end - 0.5]))),
            ("bool", "landed", np.array([0, 1])),
        ],
        "trajectory_setpoint": [
            ("uint64_t", "timestamp", stamp(t_sp)),
            *[("float", f"position[{i}]", nan) for i in range(3)],
            ("float", "velocity[0]", np.asarray(sp_n)),
            ("float", "velocity[1]", np.asarray(sp_e)),
            ("float", "velocity[2]", np.asarray(sp_d)),
            ("float", "yaw", nan),
            ("float", "yawspeed", np.asarray(sp_r)),
        ],
        "vehicle_local_position": [
            ("uint64_t", "timestamp", stamp(t_tel)),
            ("float", "vx", noisy(vn)),
            ("float", "vy", noisy(ve)),
            ("float", "vz", noisy(vd)),
            ("float", "heading", np.asarray(yaw_ned)),
        ],
        "vehicle_attitude": [
            ("uint64_t", "timestamp", stamp(t_tel)),
            *[("float", f"q[{i}]", q[:, i]) for i in range(4)],
        ],
        "vehicle_angular_velocity": [
            ("uint64_t", "timestamp", stamp(t_tel)),
            ("float", "xyz[0]", np.zeros(m)),
            ("float", "xyz[1]", np.zeros(m)),
            ("float", "xyz[2]", noisy(r_frd)),
        ],
    }
    if setpoint_log_every_s is not None and log_arrivals:
        topics["offboard_control_mode"] = [
            ("uint64_t", "timestamp", stamp(arrivals)),
            ("bool", "velocity", np.ones(arrivals.size)),
        ]
    write_ulog(path, topics, start_us=int(boot_s * us))
    return {"offboard_from_s": offboard_from_s + boot_s, "end_s": t_end + boot_s}
