"""Read a MAVLink telemetry log (``.tlog``) for identification, into a :class:`Recording`.

``.tlog`` (ours, written by ``rti-nmpc fly --log/--tlog``, or any GCS's: 8-byte big-endian
microseconds + the raw frame, read with pymavlink):

* **Vehicle**: the system/component sending an autopilot HEARTBEAT and the telemetry
  (``--target-system`` picks one when the log holds several).
* **Clock**: measurements are placed at their own ``time_boot_ms`` (``time_usec`` for
  ODOMETRY), the vehicle's clock; everything else (setpoints, commands, heartbeats) by its tlog
  stamp (the recorder's wall clock), mapped to the vehicle clock through the newest telemetry
  received before it and the clock rate fitted over the log (so a SITL running faster than real
  time is handled). A vehicle reboot (its clock going back) starts a new, separate stretch.
* **Measured**: LOCAL_POSITION_NED velocity (NED) rotated into the body frame with the ATTITUDE
  yaw interpolated at its time, the yaw rate from ATTITUDE ``yawspeed`` (FRD body z rate, so
  level flight is assumed); or ODOMETRY (body FRD velocity when ``child_frame_id`` is a body
  frame, else local NED rotated with the quaternion's yaw).
* **Commanded**: SET_POSITION_TARGET_LOCAL_NED to the vehicle, honouring ``type_mask`` (velocity
  only if all three velocity bits are used and position/acceleration ignored; the yaw rate only
  if its bit is used and the yaw angle ignored: otherwise that part counts as "not commanded")
  and the frame (LOCAL_NED / LOCAL_OFFSET_NED: rotated into the body frame with the yaw at the
  setpoint's time; BODY_NED / BODY_OFFSET_NED / BODY_FRD: body already). Without any of them the
  vehicle's own POSITION_TARGET_LOCAL_NED reports are used (``setpoints='auto'``).
  A setpoint stays in force until the next one, at most ``3 x`` the median setpoint interval
  (and never longer than the autopilot's own setpoint timeout), and it ends at once at any
  mode/arming/take-off/landing command sent to the vehicle.
* **Mode**: with vehicle heartbeats, only the time between two heartbeats that both report
  the flight mode (ArduPilot GUIDED, PX4 OFFBOARD; an unknown autopilot: armed) and armed is
  used, or up to a mode command sent in between.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import dialect as dl
from bridge import frames
from bridge import setpoint as sp
from identify.recording import (
    LogError,
    Recording,
    hold_until,
    interp_gapped,
    median_interval,
    telemetry_period,
)
from identify.tlogscan import TlogRaw, holdings, pick_vehicle, scan_tlog
from identify.vehicleclock import VehicleClock

Array = NDArray[np.float64]

MAV_FRAME_BODY_FRD = 12
MAV_FRAME_LOCAL_FRD = 20
LOCAL_FRAMES = (sp.MAV_FRAME_LOCAL_NED, sp.MAV_FRAME_LOCAL_OFFSET_NED)
BODY_FRAMES = (sp.MAV_FRAME_BODY_NED, sp.MAV_FRAME_BODY_OFFSET_NED, MAV_FRAME_BODY_FRD)
FRAME_LABELS = {
    1: "LOCAL_NED",
    7: "LOCAL_OFFSET_NED",
    8: "BODY_NED",
    9: "BODY_OFFSET_NED",
    12: "BODY_FRD",
}
#: longest gap between measurements interpolated across (s)
MAX_GAP_S = 0.5


def _body_command(
    frame: int, mask: int, vx: float, vy: float, vz: float, yr: float, psi_enu: float
) -> tuple[Array | None, str]:
    """Body FLU (u, v, w, r) of one setpoint (NaN: not commanded) or (None, why skipped)."""
    if frame not in LOCAL_FRAMES and frame not in BODY_FRAMES:
        return None, f"frame {frame} not supported"
    cmd = np.full(4, np.nan)
    vel_bits = mask & sp.IGNORE_VELOCITY
    vel_used = vel_bits == 0
    if vel_bits not in (0, sp.IGNORE_VELOCITY):
        return None, "velocity on only some axes"
    pos_used = (mask & sp.IGNORE_POSITION) != sp.IGNORE_POSITION
    acc_used = (mask & sp.IGNORE_ACCEL) != sp.IGNORE_ACCEL
    yaw_rate_used = not (mask & sp.IGNORE_YAW_RATE) and bool(mask & sp.IGNORE_YAW)
    reason = ""
    if vel_used and (pos_used or acc_used):
        vel_used = False
        reason = "position/acceleration setpoints (velocity is only a feed-forward)"
    if vel_used and not all(math.isfinite(x) for x in (vx, vy, vz)):
        vel_used = False
    if vel_used:
        if frame in BODY_FRAMES:
            c = frames.body_frd_to_command(vx, vy, vz, 0.0)
            cmd[0:3] = c[0:3]
        else:
            cmd[2] = frames.local_ned_to_command(vx, vy, vz, 0.0, 0.0)[2]
            if math.isfinite(psi_enu):
                c = frames.local_ned_to_command(vx, vy, vz, 0.0, psi_enu)
                cmd[0:2] = c[0:2]
    if yaw_rate_used and math.isfinite(yr):
        cmd[3] = frames.yaw_rate_ned_to_enu(yr)
    if not np.isfinite(cmd).any():
        return None, reason or (
            "neither velocity nor yaw rate used (type_mask)"
            if not vel_used and not yaw_rate_used
            else "not usable"
        )
    return cmd, ""


def _mode_intervals(
    hbs: list[tuple[float, bool]], cuts: Array, period: float
) -> list[tuple[float, float]]:
    """Intervals obeying setpoints, from (time, ok) heartbeats (see the module docstring)."""
    out: list[tuple[float, float]] = []
    for (t0, ok0), (t1, ok1) in itertools.pairwise(hbs):
        if not ok0:
            continue
        if ok1:
            out.append((t0, t1))
        else:  # left the mode in between: usable up to a mode command, if one was sent
            inside = cuts[(cuts > t0) & (cuts < t1)]
            if inside.size:
                out.append((t0, float(inside[0])))
    if hbs and hbs[-1][1]:
        out.append((hbs[-1][0], hbs[-1][0] + 1.5 * period))
    merged: list[tuple[float, float]] = []
    for a, b in out:
        if merged and a <= merged[-1][1] + 1e-9:
            merged[-1] = (merged[-1][0], max(merged[-1][1], b))
        else:
            merged.append((a, b))
    return merged


# -- read_tlog in steps: scan, choose the vehicle, extract each stream, build the recording ----
@dataclass(frozen=True)
class _Vehicle:
    """The vehicle the log is read for: its system, component (None: any) and dialect."""

    sysid: int
    compid: int | None
    dialect: dl.Dialect | None

    def mine(self, rows: list[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
        """The rows (source system, component at [1], [2]) sent by the vehicle."""
        return [r for r in rows if r[1] == self.sysid and self.compid in (None, r[2])]

    def addressed(self, rows: list[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
        """The setpoint rows (target system, component at [3], [4]) sent to the vehicle."""
        return [
            r
            for r in rows
            if r[3] in (None, 0, self.sysid)
            and (r[4] in (None, 0) or self.compid is None or r[4] == self.compid)
            and not (r[1] == self.sysid and r[2] == self.compid)
        ]


@dataclass
class _Measured:
    """The measured streams: per axis (u, v, w, r) times and values, the telemetry times the
    grid follows, the ENU heading track (s, rad unwrapped) and the telemetry's label."""

    meas: list[tuple[Array, Array]]
    t_ref: Array
    yaw_t: Array
    yaw_enu: Array
    label: str


@dataclass
class _Commands:
    """The usable setpoints on the vehicle clock: times (s), body FLU commands, the time each
    stops being in force, the mode-command cuts (s) and what the report says of them."""

    cmd_t: Array
    cmd: Array
    until: Array
    cuts: Array
    label: str
    messages: int
    frames_seen: dict[str, int]
    period_s: float
    hold_s: float


def _scan_checked(p: Path) -> TlogRaw:
    """:func:`scan_tlog`, refusing a file without a single MAVLink message."""
    raw = scan_tlog(p)
    if not raw.counts:
        raise LogError(
            f"{p}: no MAVLink message could be read: not a telemetry log (.tlog)"
            + (f" ({raw.bad} undecodable frame(s))" if raw.bad else "")
        )
    return raw


def _choose_vehicle(raw: TlogRaw, target_system: int | None, src: str) -> _Vehicle:
    sysid, compid, ap = pick_vehicle(raw, target_system, src)
    return _Vehicle(sysid, compid, dl.detect(int(ap)) if ap is not None else None)


def _choose_telemetry(raw: TlogRaw, veh: _Vehicle, telemetry: str, src: str) -> str:
    """``position`` or ``odometry``: the one asked for (refused when absent) or, for ``auto``,
    LOCAL_POSITION_NED unless ODOMETRY is more frequent."""
    lpn, odo = veh.mine(raw.lpn), veh.mine(raw.odo)
    if telemetry == "auto":
        telemetry = (
            "position" if lpn and len(lpn) >= len(odo) else ("odometry" if odo else "position")
        )
    if telemetry == "position" and not lpn:
        raise LogError(
            f"{src}: no LOCAL_POSITION_NED from the vehicle (system {veh.sysid})"
            + ("; it sends ODOMETRY: use --telemetry odometry" if odo else "")
            + f"; the log holds {holdings(raw)}"
        )
    if telemetry == "odometry" and not odo:
        raise LogError(
            f"{src}: no ODOMETRY from the vehicle (system {veh.sysid}); the log holds "
            f"{holdings(raw)}"
        )
    return telemetry


def _vehicle_clock(raw: TlogRaw, veh: _Vehicle, telemetry: str, notes: list[str]) -> VehicleClock:
    """The vehicle clock from the chosen telemetry's (tlog stamp, boot time) pairs."""
    rows = veh.mine(raw.odo) if telemetry == "odometry" else veh.mine(raw.lpn) + veh.mine(raw.att)
    wall = np.array([r[0] for r in rows])
    boot = np.array([r[3] for r in rows])
    return VehicleClock(wall, boot, notes)


def _own_times(clock: VehicleClock, rows: list[tuple[Any, ...]]) -> Array:
    """Telemetry rows' own boot times (at [3]) on the continuous vehicle clock (s)."""
    if not rows:
        return np.zeros(0)
    wall = np.array([r[0] for r in rows], dtype=float)
    return clock.own_time(wall, np.array([r[3] for r in rows], dtype=float))


def _measured_position(
    lpn: list[tuple[Any, ...]], att: list[tuple[Any, ...]], clock: VehicleClock, notes: list[str]
) -> _Measured:
    """LOCAL_POSITION_NED velocities rotated into the body frame with the ATTITUDE yaw; the yaw
    rate from ATTITUDE (without it only w is measured)."""
    t_l = _own_times(clock, lpn)
    vel = np.array([[r[4], r[5], r[6]] for r in lpn], dtype=float)
    if not att:
        notes.append(
            "no ATTITUDE: only w (vertical) can be measured (u, v need the yaw, r its rate)"
        )
        w_up = np.array([frames.ned_to_enu(*vv)[2] for vv in vel])
        empty = np.zeros(0)
        meas = [(empty, empty), (empty, empty), (t_l, w_up), (empty, empty)]
        return _Measured(meas, t_l, empty, empty, "LOCAL_POSITION_NED")
    t_a = _own_times(clock, att)
    order = np.argsort(t_a, kind="stable")
    t_a = t_a[order]
    yaw_ned = np.array([r[4] for r in att], dtype=float)[order]
    rate_frd = np.array([r[5] for r in att], dtype=float)[order]
    yaw_enu = np.unwrap(np.array([frames.yaw_ned_to_enu(float(a)) for a in yaw_ned]))
    psi = interp_gapped(t_a, yaw_enu, t_l, MAX_GAP_S)
    body = np.array(
        [
            frames.state_from_ned(
                frames.NedTelemetry((0.0, 0.0, 0.0), tuple(vv), frames.yaw_enu_to_ned(ps), 0.0)
            )[4:7]
            if math.isfinite(ps)
            else (math.nan, math.nan, frames.ned_to_enu(*vv)[2])
            for vv, ps in zip(vel, psi, strict=True)
        ],
        dtype=float,
    ).reshape(-1, 3)
    r_meas = np.array([frames.yaw_rate_ned_to_enu(float(x)) for x in rate_frd])
    meas = [(t_l, body[:, 0]), (t_l, body[:, 1]), (t_l, body[:, 2]), (t_a, r_meas)]
    return _Measured(meas, t_l, t_a, yaw_enu, "LOCAL_POSITION_NED + ATTITUDE")


def _odometry_body(r: tuple[Any, ...]) -> Array | None:
    """Body FLU (u, v, w, r) of one ODOMETRY row, None for an unsupported child frame."""
    q, child = r[6], r[5]
    if child in (MAV_FRAME_BODY_FRD, sp.MAV_FRAME_BODY_NED):
        x = frames.state_from_odometry((0.0, 0.0, 0.0), q, (r[7], r[8], r[9]), r[10])
        return np.asarray(x[4:8], dtype=float)
    if child in (sp.MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD):
        yaw_n = frames.yaw_from_quaternion(*q)
        x = frames.state_from_ned(
            frames.NedTelemetry((0.0, 0.0, 0.0), (r[7], r[8], r[9]), yaw_n, r[10])
        )
        return np.asarray(x[4:8], dtype=float)
    return None


def _measured_odometry(
    odo: list[tuple[Any, ...]], clock: VehicleClock, notes: list[str]
) -> _Measured:
    """ODOMETRY: body velocities (a body child frame) or local NED ones rotated with the
    quaternion's yaw; the heading track from the quaternion."""
    t_o = _own_times(clock, odo)
    rows = [_odometry_body(r) for r in odo]
    skipped = sum(x is None for x in rows)
    if skipped:
        notes.append(f"{skipped} ODOMETRY message(s) with an unsupported child_frame_id skipped")
    body = np.array(
        [x if x is not None else np.full(4, np.nan) for x in rows], dtype=float
    ).reshape(-1, 4)
    yaws = [frames.yaw_ned_to_enu(frames.yaw_from_quaternion(*r[6])) for r in odo]
    order = np.argsort(t_o, kind="stable")
    yaw_enu = np.unwrap(np.array(yaws, dtype=float)[order]) if yaws else np.zeros(0)
    meas = [(t_o, body[:, i]) for i in range(4)]
    return _Measured(meas, t_o, t_o[order], yaw_enu, "ODOMETRY")


def _setpoint_rows(
    raw: TlogRaw, veh: _Vehicle, setpoints: str, src: str, notes: list[str]
) -> tuple[list[tuple[Any, ...]], str]:
    """The setpoint messages to use and their label: the ones sent to the vehicle, else (or
    with ``setpoints='reported'``) the vehicle's own reports; refused when there are none."""
    sent = veh.addressed(raw.setpoints)
    reported = veh.mine(raw.reports)
    if setpoints == "sent" or (setpoints == "auto" and sent):
        rows, label = sent, "SET_POSITION_TARGET_LOCAL_NED"
    else:
        rows, label = reported, "POSITION_TARGET_LOCAL_NED (the vehicle's reports)"
        if reported and setpoints == "auto":
            notes.append("no setpoints sent to the vehicle in the log: using its reported targets")
    if not rows:
        other = len(raw.setpoints) - len(sent)
        nor = ", nor POSITION_TARGET_LOCAL_NED reports" if setpoints != "sent" else ""
        raise LogError(
            f"{src}: no velocity setpoints to the vehicle (SET_POSITION_TARGET_LOCAL_NED to system "
            f"{veh.sysid}{nor})"
            + (f"; {other} setpoint(s) to other systems ignored" if other else "")
            + f"; identification needs the commanded velocities; the log holds {holdings(raw)}"
        )
    return rows, label


def _setpoint_commands(
    rows: list[tuple[Any, ...]], label: str, t_sp: Array, psi_sp: Array, src: str, notes: list[str]
) -> tuple[Array, Array, dict[str, int]]:
    """(sorted times, body commands, frames seen) of the usable setpoint rows at vehicle times
    ``t_sp`` with the heading ``psi_sp`` (rad ENU) there; refused when none is usable."""
    cmds: list[Array] = []
    times: list[float] = []
    skipped_why: Counter[str] = Counter()
    no_yaw = 0
    frames_seen: Counter[str] = Counter()
    for r, ts, ps in zip(rows, t_sp, psi_sp, strict=True):
        c, why = _body_command(r[5], r[6], r[7], r[8], r[9], r[10], float(ps))
        if c is None:
            skipped_why[why] += 1
            continue
        no_yaw += int(r[5] in LOCAL_FRAMES and not math.isfinite(ps))
        frames_seen[FRAME_LABELS.get(r[5], str(r[5]))] += 1
        cmds.append(c)
        times.append(ts)
    if skipped_why:
        notes.append("setpoints skipped: " + "; ".join(f"{n} {w}" for w, n in skipped_why.items()))
    if no_yaw:
        notes.append(
            f"{no_yaw} local-frame setpoint(s) without a yaw measurement near them: their u, v "
            "are unknown"
        )
    if not cmds:
        raise LogError(
            f"{src}: {len(rows)} {label} message(s), none usable as a velocity/yaw-rate "
            "command (" + "; ".join(f"{n}: {why}" for why, n in skipped_why.items()) + ")"
        )
    order = np.argsort(np.array(times), kind="stable")
    return np.array(times)[order], np.array(cmds)[order], dict(frames_seen)


def _commands(
    raw: TlogRaw,
    veh: _Vehicle,
    clock: VehicleClock,
    measured: _Measured,
    setpoints: str,
    src: str,
    notes: list[str],
) -> _Commands:
    """The setpoint stream on the vehicle clock, each held until the next one, at most 3 x the
    median interval (and the autopilot's setpoint timeout), cut at mode commands."""
    rows, label = _setpoint_rows(raw, veh, setpoints, src, notes)
    t_sp = clock.to_vehicle(np.array([r[0] for r in rows], dtype=float))
    psi_sp = (
        interp_gapped(measured.yaw_t, measured.yaw_enu, t_sp, MAX_GAP_S)
        if measured.yaw_t.size
        else np.full(t_sp.size, np.nan)
    )
    cmd_t, cmd, frames_seen = _setpoint_commands(rows, label, t_sp, psi_sp, src, notes)
    sp_period = median_interval(cmd_t)
    timeout = veh.dialect.setpoint_timeout_s if veh.dialect is not None else 3.0
    hold_max = min(timeout, max(0.3, 3.0 * sp_period)) if math.isfinite(sp_period) else timeout
    cut_wall = np.array([c[0] for c in raw.mode_cmds if c[1] in (0, veh.sysid)], dtype=float)
    cuts = np.sort(clock.to_vehicle(cut_wall))
    until = hold_until(cmd_t, hold_max, cuts, notes)
    return _Commands(cmd_t, cmd, until, cuts, label, len(rows), frames_seen, sp_period, hold_max)


def _mode_validity(
    raw: TlogRaw, veh: _Vehicle, clock: VehicleClock, cuts: Array, src: str, notes: list[str]
) -> list[tuple[float, float]] | None:
    """The intervals the vehicle's heartbeats report the flight mode and armed (None: no
    heartbeat, not checked); refused when there is none."""
    d = veh.dialect
    hb = [r for r in veh.mine(raw.heartbeats) if dl.is_vehicle_heartbeat(r[3], r[4])]
    if not hb:
        notes.append("no vehicle HEARTBEAT in the log: the flight mode is not checked")
        return None
    t_hb = clock.to_vehicle(np.array([r[0] for r in hb], dtype=float))
    states = [
        bool(r[5] & dl.MAV_MODE_FLAG_SAFETY_ARMED)
        and (d.same_mode(int(r[6]), d.flight_mode) if d is not None else True)
        for r in hb
    ]
    hb_period = median_interval(t_hb)
    valid = _mode_intervals(
        list(zip(t_hb.tolist(), states, strict=True)),
        cuts,
        hb_period if math.isfinite(hb_period) else 1.0,
    )
    if d is None:
        notes.append("autopilot not ArduPilot/PX4: the flight mode is not checked (armed only)")
    if not valid:
        mode = d.mode_name(d.flight_mode) if d is not None else "an armed state"
        raise LogError(
            f"{src}: the vehicle's heartbeats never report {mode} "
            "(armed) for two heartbeats in a row: it never obeyed the setpoints"
        )
    return valid


def read_tlog(
    path: str | Path,
    *,
    target_system: int | None = None,
    telemetry: str = "auto",
    setpoints: str = "auto",
) -> Recording:
    """A :class:`Recording` from a MAVLink telemetry log (see the module docstring).

    ``telemetry``: ``auto`` | ``position`` (LOCAL_POSITION_NED + ATTITUDE) | ``odometry``;
    ``setpoints``: ``auto`` | ``sent`` (SET_POSITION_TARGET_LOCAL_NED) | ``reported``
    (the vehicle's POSITION_TARGET_LOCAL_NED).
    """
    p = Path(path)
    src = str(p)
    raw = _scan_checked(p)
    veh = _choose_vehicle(raw, target_system, src)
    notes: list[str] = []
    telemetry = _choose_telemetry(raw, veh, telemetry, src)
    clock = _vehicle_clock(raw, veh, telemetry, notes)
    if telemetry == "position":
        measured = _measured_position(veh.mine(raw.lpn), veh.mine(raw.att), clock, notes)
    else:
        measured = _measured_odometry(veh.mine(raw.odo), clock, notes)
    period = telemetry_period(measured.t_ref, MAX_GAP_S, notes)
    cmds = _commands(raw, veh, clock, measured, setpoints, src, notes)
    valid = _mode_validity(raw, veh, clock, cmds.cuts, src, notes)
    d = veh.dialect
    info = {
        "kind": "tlog",
        "vehicle_system": veh.sysid,
        "vehicle_component": veh.compid,
        "autopilot": d.name if d is not None else None,
        "telemetry": measured.label,
        "telemetry_period_s": period,
        "setpoints": cmds.label,
        "setpoint_messages": cmds.messages,
        "setpoints_used": int(cmds.cmd_t.size),
        "setpoint_frames": cmds.frames_seen,
        "setpoint_period_s": cmds.period_s,
        "setpoint_hold_s": cmds.hold_s,
        "clock_rate": clock.rate,
        "undecodable_frames": raw.bad,
        "message_counts": dict(raw.counts),
    }
    return Recording.from_log(
        cmds.cmd_t,
        cmds.cmd,
        cmds.until,
        measured.meas,
        valid,
        period_s=period,
        fallback_dt_s=0.02,
        min_dt_s=0.005,
        grid_t0=float(np.min(measured.t_ref)) if measured.t_ref.size else None,
        max_gap_s=MAX_GAP_S,
        source=src,
        kind="tlog",
        notes=notes,
        info=info,
    )


__all__ = ["read_tlog"]
