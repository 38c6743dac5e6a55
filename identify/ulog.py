"""Read a PX4 ULog (onboard, SD-card) log (``.ulg``) for identification.

The file is read with pyulog (``pip install 'rti-nmpc[ulog]'``; no parser of ours). All times
are the autopilot's (ULog ``timestamp``, microseconds since boot). The result is the
:class:`identify.recording.Recording` of the ``.tlog`` reader, so the fit, the report, the
refusals, ``--start/--end`` and ``--axes`` are shared.

Topics read (PX4 v1.14+; checked against the PX4 SIH SITL's logs):

* **Commanded** (``setpoints='auto'`` / ``'sent'``): ``trajectory_setpoint`` ``velocity[3]``
  (local NED, m/s) and ``yawspeed`` (rad/s, NED: clockwise) in force while the vehicle is in
  OFFBOARD (the setpoints the offboard link sent, as PX4 received them; body-frame MAVLink
  setpoints are rotated to NED by PX4 before they are logged). NaN components are "not
  commanded" (e.g. a position setpoint); a velocity needs all three components. A setpoint
  stays in force until the next one, at most ``3 x`` the median setpoint interval (never
  longer than 0.5 s, PX4's offboard timeout), and ends at a change of ``nav_state``.
* **Commanded** (``setpoints='reported'``): the controller's setpoint
  ``vehicle_local_position_setpoint`` ``vx, vy, vz`` and ``vehicle_rates_setpoint.yaw``.
* **Measured**: ``vehicle_local_position`` ``vx, vy, vz`` (NED) rotated into the body frame with
  the yaw of ``vehicle_attitude`` ``q`` (else ``vehicle_local_position.heading``); the yaw rate
  from ``vehicle_angular_velocity`` ``xyz[2]`` (body FRD; level flight assumed).
* **When the setpoints count**: ``vehicle_status`` ``nav_state`` OFFBOARD (14) and
  ``arming_state`` ARMED (2), and, when the log has ``vehicle_land_detected``, not ``landed``.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import frames
from identify.recording import (
    LogError,
    Recording,
    body_velocity,
    check_nonempty,
    hold_until,
    interp_gapped,
    median_interval,
    telemetry_period,
)

Array = NDArray[np.float64]

NAV_STATE_OFFBOARD = 14
ARMING_STATE_ARMED = 2
OFFBOARD_TIMEOUT_S = 0.5
#: longest gap between measurements interpolated across (s)
MAX_GAP_S = 0.5
#: a setpoint topic logged this sparsely (s) is decimated by the logger (see _redate_decimated)
DECIMATED_S = 0.15
NAV_STATE_NAMES = {
    0: "MANUAL",
    1: "ALTCTL",
    2: "POSCTL",
    3: "AUTO_MISSION",
    4: "AUTO_LOITER",
    5: "AUTO_RTL",
    10: "ACRO",
    12: "DESCEND",
    13: "TERMINATION",
    14: "OFFBOARD",
    15: "STAB",
    17: "AUTO_TAKEOFF",
    18: "AUTO_LAND",
    19: "AUTO_FOLLOW_TARGET",
    20: "AUTO_PRECLAND",
    21: "ORBIT",
    22: "AUTO_VTOL_TAKEOFF",
}
TOPICS = (
    "trajectory_setpoint",
    "vehicle_local_position_setpoint",
    "vehicle_rates_setpoint",
    "vehicle_local_position",
    "vehicle_attitude",
    "vehicle_angular_velocity",
    "vehicle_status",
    "vehicle_land_detected",
    "offboard_control_mode",
)


def nav_state_name(n: int) -> str:
    """PX4 ``vehicle_status.nav_state`` as a name."""
    return NAV_STATE_NAMES.get(int(n), f"nav_state {int(n)}")


@dataclass
class UlogRaw:
    """Topic columns (times in autopilot seconds) the identification and the review use."""

    source: str
    topics: dict[str, dict[str, Array]] = field(default_factory=dict)
    counts: Counter[str] = field(default_factory=Counter)
    corrupt: bool = False
    firmware: str | None = None

    def has(self, topic: str, *cols: str) -> bool:
        d = self.topics.get(topic)
        return d is not None and d["t"].size > 0 and all(c in d for c in cols)

    def col(self, topic: str, name: str) -> Array:
        return self.topics[topic][name]


def _pyulog() -> Any:
    try:
        import pyulog
    except ImportError:
        raise LogError(
            "reading a PX4 ULog (.ulg) needs pyulog: pip install 'rti-nmpc[ulog]' "
            "(or pip install pyulog)"
        ) from None
    return pyulog


def scan(path: str | Path) -> UlogRaw:
    """Read the topics of :data:`TOPICS` with pyulog (one clear error for a damaged file)."""
    pyulog = _pyulog()
    p = Path(path)
    check_nonempty(p, "a ULog")
    with p.open("rb") as fh:
        head = fh.read(7)
    if head != b"ULog\x01\x12\x35":
        raise LogError(f"{p}: not a PX4 ULog (it does not start with the ULog magic bytes)")
    try:
        ulog = pyulog.ULog(str(p), list(TOPICS))
    except Exception as exc:  # pyulog raises many kinds on a damaged file
        raise LogError(f"{p}: pyulog cannot read it as a ULog: {exc!r}") from None
    raw = UlogRaw(source=str(p), corrupt=bool(getattr(ulog, "file_corruption", False)))
    try:
        ver = ulog.get_version_info_str()
        git = str(ulog.msg_info_dict.get("ver_sw", ""))[:8]
        raw.firmware = "PX4" + (f" {ver}" if ver else "") + (f" ({git})" if git else "")
    except Exception:  # version info is optional
        raw.firmware = "PX4"
    for d in ulog.data_list:
        if d.multi_id != 0 or d.name in raw.topics:
            continue
        cols = {k: np.asarray(v, dtype=float) for k, v in d.data.items()}
        ts = cols.get("timestamp")
        if ts is None:
            continue
        cols["t"] = ts * 1e-6
        raw.topics[d.name] = cols
        raw.counts[d.name] = int(ts.size)
    if not raw.topics:
        raise LogError(
            f"{p}: the ULog holds none of the topics identification needs ({', '.join(TOPICS)})"
            + (" (the file is damaged or truncated)" if raw.corrupt else "")
        )
    return raw


def _vec(raw: UlogRaw, topic: str, name: str) -> Array:
    """(n, 3) of ``name[0..2]`` (or ``name`` x/y/z columns ``vx, vy, vz``)."""
    d = raw.topics[topic]
    if f"{name}[0]" in d:
        return np.column_stack([d[f"{name}[{i}]"] for i in range(3)])
    return np.column_stack([d["vx"], d["vy"], d["vz"]])


def yaw_track(raw: UlogRaw) -> tuple[Array, Array, str]:
    """(times, unwrapped ENU yaw rad, label): vehicle_attitude q, else the local heading."""
    if raw.has("vehicle_attitude", "q[0]", "q[1]", "q[2]", "q[3]"):
        d = raw.topics["vehicle_attitude"]
        t = d["t"]
        yaw_ned = np.array(
            [
                frames.yaw_from_quaternion(w, x, y, z)
                for w, x, y, z in zip(d["q[0]"], d["q[1]"], d["q[2]"], d["q[3]"], strict=True)
            ]
        )
        label = "vehicle_attitude.q"
    elif raw.has("vehicle_local_position", "heading"):
        t = raw.col("vehicle_local_position", "t")
        yaw_ned = raw.col("vehicle_local_position", "heading")
        label = "vehicle_local_position.heading"
    else:
        return np.zeros(0), np.zeros(0), ""
    ok = np.isfinite(yaw_ned)
    order = np.argsort(t[ok], kind="stable")
    yaw_enu = np.array([frames.yaw_ned_to_enu(float(a)) for a in yaw_ned[ok][order]])
    return t[ok][order], np.unwrap(yaw_enu) if yaw_enu.size else yaw_enu, label


def valid_intervals(raw: UlogRaw, notes: list[str]) -> list[tuple[float, float]]:
    """Intervals in OFFBOARD, armed (and not landed, when the log says)."""
    if not raw.has("vehicle_status", "nav_state", "arming_state"):
        raise LogError(
            f"{raw.source}: no vehicle_status (nav_state, arming_state): cannot tell when the "
            "vehicle was in OFFBOARD and armed"
        )
    st = raw.topics["vehicle_status"]
    ok = (st["nav_state"] == NAV_STATE_OFFBOARD) & (st["arming_state"] == ARMING_STATE_ARMED)
    t = st["t"]
    changes = [(float(a), bool(b)) for a, b in zip(t, ok, strict=True)]
    if raw.has("vehicle_land_detected", "landed"):
        ld = raw.topics["vehicle_land_detected"]
        landed = [(float(a), bool(b)) for a, b in zip(ld["t"], ld["landed"], strict=True)]
    else:
        landed = []
        notes.append("no vehicle_land_detected: airborne is not checked")
    edges = sorted({c[0] for c in changes} | {c[0] for c in landed})
    last = max(
        float(np.nanmax(d["t"])) for d in raw.topics.values() if d["t"].size
    )  # the end of the log
    edges.append(max(last, edges[-1]))
    out: list[tuple[float, float]] = []
    ct = np.array([c[0] for c in changes])
    cv = np.array([c[1] for c in changes], dtype=bool)
    lt = np.array([c[0] for c in landed])
    lv = np.array([c[1] for c in landed], dtype=bool)
    for a, b in itertools.pairwise(edges):
        if b <= a:
            continue
        m = 0.5 * (a + b)
        i = int(np.searchsorted(ct, m, side="right")) - 1
        good = i >= 0 and bool(cv[i])
        if good and lt.size:
            j = int(np.searchsorted(lt, m, side="right")) - 1
            good = not (bool(lv[j]) if j >= 0 else True)
        if not good:
            continue
        if out and abs(out[-1][1] - a) < 1e-9:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


@dataclass
class _Measured:
    """The measured streams of a ULog: per axis (u, v, w, r) times (s) and values, the
    velocity times (s), the ENU heading track (s, rad unwrapped) and the telemetry's label."""

    meas: list[tuple[Array, Array]]
    t_v: Array
    yaw_t: Array
    yaw_enu: Array
    label: str


@dataclass
class _Setpoints:
    """One setpoint topic's samples: times (s), NED velocity (m/s) and NED yaw rate (rad/s),
    NaN where not commanded."""

    topic: str
    label: str
    t: Array
    vel_ned: Array
    yaw_rate_ned: Array


def _holdings(raw: UlogRaw) -> str:
    return ", ".join(f"{k} x{v}" for k, v in raw.counts.most_common(8)) or "none of them"


def _measured(raw: UlogRaw, notes: list[str]) -> _Measured:
    """vehicle_local_position velocities rotated into the body frame with the heading, the yaw
    rate from vehicle_angular_velocity; refused without a velocity or a heading."""
    src, have = raw.source, _holdings(raw)
    if not raw.has("vehicle_local_position", "vx", "vy", "vz"):
        raise LogError(
            f"{src}: no vehicle_local_position (vx, vy, vz): no measured velocity; the log "
            f"holds {have}"
        )
    yaw_t, yaw_enu, yaw_label = yaw_track(raw)
    if yaw_t.size == 0:
        raise LogError(
            f"{src}: no heading (vehicle_attitude or vehicle_local_position.heading); the log "
            f"holds {have}"
        )
    lp = raw.topics["vehicle_local_position"]
    order = np.argsort(lp["t"], kind="stable")
    t_v = lp["t"][order]
    v_ned = np.column_stack([lp["vx"], lp["vy"], lp["vz"]])[order]
    body = body_velocity(t_v, v_ned, yaw_t, yaw_enu, MAX_GAP_S)
    meas: list[tuple[Array, Array]] = [(t_v, body[:, 0]), (t_v, body[:, 1]), (t_v, body[:, 2])]
    label = f"vehicle_local_position + {yaw_label}"
    if raw.has("vehicle_angular_velocity", "xyz[2]"):
        av = raw.topics["vehicle_angular_velocity"]
        meas.append((av["t"], -av["xyz[2]"]))  # FRD z down -> FLU yaw rate CCW
        label += " + vehicle_angular_velocity.xyz[2]"
    else:
        empty = np.zeros(0)
        meas.append((empty, empty))
        notes.append("no vehicle_angular_velocity: the yaw rate r is not measured")
    return _Measured(meas, t_v, yaw_t, yaw_enu, label)


def _reported_setpoints(raw: UlogRaw) -> _Setpoints:
    """The controller's setpoints: vehicle_local_position_setpoint + vehicle_rates_setpoint."""
    topic = "vehicle_local_position_setpoint"
    if not raw.has(topic, "vx", "vy", "vz"):
        raise LogError(
            f"{raw.source}: --setpoints reported needs {topic}; the log holds {_holdings(raw)}"
        )
    sp = raw.topics[topic]
    t_sp = sp["t"]
    vel = np.column_stack([sp["vx"], sp["vy"], sp["vz"]])
    if raw.has("vehicle_rates_setpoint", "yaw"):
        rs = raw.topics["vehicle_rates_setpoint"]
        yr = interp_gapped(rs["t"], rs["yaw"], t_sp, 0.2)
    else:
        yr = np.full(t_sp.size, np.nan)
    label = "the controller's setpoints (vehicle_local_position_setpoint + vehicle_rates_setpoint)"
    return _Setpoints(topic, label, t_sp, vel, yr)


def _trajectory_setpoints(raw: UlogRaw, notes: list[str]) -> _Setpoints:
    """The offboard setpoints as PX4 received them (trajectory_setpoint); a velocity with a
    position, or a yaw rate with a yaw angle, is only a feed-forward: not commanded."""
    topic = "trajectory_setpoint"
    if not raw.has(topic, "velocity[0]", "velocity[1]", "velocity[2]"):
        raise LogError(
            f"{raw.source}: no trajectory_setpoint (velocity): identification needs the velocity "
            "setpoints of the offboard flight; use --setpoints reported for the "
            f"controller's own setpoints; the log holds {_holdings(raw)}"
        )
    sp = raw.topics[topic]
    t_sp = sp["t"]
    vel = _vec(raw, topic, "velocity")
    yr = sp["yawspeed"] if "yawspeed" in sp else np.full(t_sp.size, np.nan)
    if "yaw" in sp:  # a yaw-angle setpoint: the yaw rate is only a feed-forward
        yr = np.where(np.isfinite(sp["yaw"]), np.nan, yr)
    if "position[0]" in sp:  # a position setpoint: the velocity is only a feed-forward
        pos_used = np.isfinite(sp["position[0]"]) | np.isfinite(sp["position[2]"])
        n_pos = sum(
            int(np.sum(pos_used & (t_sp >= a) & (t_sp < b))) for a, b in valid_intervals(raw, [])
        )
        if n_pos:
            notes.append(
                f"{n_pos} trajectory_setpoint(s) in OFFBOARD with a position: their "
                "velocity is a feed-forward, not used"
            )
        vel = np.where(pos_used[:, None], np.nan, vel)
    return _Setpoints(topic, topic, t_sp, vel, yr)


def _body_commands(sp: _Setpoints, measured: _Measured, src: str) -> tuple[Array, Array]:
    """(times, body FLU commands) of the setpoints with a velocity or a yaw rate, rotated into
    the body frame with the heading at their time; refused when there is none."""
    order = np.argsort(sp.t, kind="stable")
    t_sp, vel, yr = sp.t[order], sp.vel_ned[order], sp.yaw_rate_ned[order]
    psi_sp = interp_gapped(measured.yaw_t, measured.yaw_enu, t_sp, MAX_GAP_S)
    cmd = np.full((t_sp.size, 4), np.nan)
    for i in range(t_sp.size):
        vn, ve, vd = vel[i]
        if math.isfinite(vd):
            cmd[i, 2] = -vd
        if math.isfinite(vn) and math.isfinite(ve) and math.isfinite(psi_sp[i]):
            cmd[i, 0:2] = frames.local_ned_to_command(vn, ve, 0.0, 0.0, psi_sp[i])[0:2]
        if math.isfinite(yr[i]):
            cmd[i, 3] = frames.yaw_rate_ned_to_enu(float(yr[i]))
    keep = np.isfinite(cmd).any(axis=1)
    if not keep.any():
        raise LogError(
            f"{src}: {t_sp.size} {sp.topic} message(s), none with a velocity or yaw-rate setpoint"
        )
    return t_sp[keep], cmd[keep]


def _redate_decimated(
    cmd_t: Array, cmd: Array, arrivals: Array, sp_period: float, topic: str, notes: list[str]
) -> Array:
    """The setpoint times with each change of a decimated stream moved to when it happened.

    PX4's logger writes trajectory_setpoint at most every 200 ms (default profile): a change
    logged at t_i happened at one of the setpoint messages that arrived in (t_{i-1}, t_i]
    (offboard_control_mode is published for each, ``arrivals``): their mean time is the unbiased
    guess (as logged, every change would look late and the delay short); without the arrivals,
    the midpoint. A fully logged stream has one arrival there: unchanged."""
    decimated = math.isfinite(sp_period) and sp_period >= DECIMATED_S
    if not (arrivals.size or decimated) or cmd_t.size <= 1:
        return cmd_t
    prev = cmd[:-1]
    same = np.all((prev == cmd[1:]) | (np.isnan(prev) & np.isnan(cmd[1:])), axis=1)
    moved = np.flatnonzero(~same) + 1
    moved = moved[(cmd_t[moved] - cmd_t[moved - 1]) <= 1.5 * sp_period]
    cmd_t = cmd_t.copy()
    n_arr = n_mid = 0
    for i in moved:
        lo = np.searchsorted(arrivals, cmd_t[i - 1] + 1e-3, side="right")
        hi = np.searchsorted(arrivals, cmd_t[i] + 1e-3, side="right")
        if hi > lo:
            t_new = float(np.mean(arrivals[lo:hi]))
            n_arr += int(abs(t_new - cmd_t[i]) > 1e-6)
        elif decimated:
            t_new = 0.5 * (cmd_t[i - 1] + cmd_t[i])
            n_mid += 1
        else:
            continue
        cmd_t[i] = t_new
    if n_arr or n_mid:
        how = []
        if n_arr:
            how.append(
                f"{n_arr} at the mean arrival time of the setpoint messages "
                "(offboard_control_mode) between the two logged samples around it"
            )
        if n_mid:
            how.append(f"{n_mid} halfway between the two logged samples around it")
        notes.append(
            f"{topic} is logged every {1e3 * sp_period:.0f} ms (PX4's logger rate, not the "
            f"setpoint rate): of its {moved.size} change(s), {' and '.join(how)}; the .tlog "
            "of the flight (or logging the topic at full rate) dates them exactly"
        )
    return cmd_t


def _nav_state_changes(raw: UlogRaw) -> Array:
    """The times (s) nav_state changes: no setpoint stays in force across one."""
    st = raw.topics.get("vehicle_status")
    if st is not None and "nav_state" in st and st["t"].size > 1:
        return st["t"][1:][np.diff(st["nav_state"]) != 0]
    return np.zeros(0)


def recording_from_raw(
    raw: UlogRaw, *, setpoints: str = "auto", require_valid: bool = True
) -> Recording:
    """The :class:`Recording` of a scanned ULog (see the module docstring)."""
    src = raw.source
    notes: list[str] = []
    if raw.corrupt:
        notes.append("pyulog reports the file as damaged/truncated: what could be read is used")
    measured = _measured(raw, notes)
    period = telemetry_period(measured.t_v, MAX_GAP_S, notes)
    sp = _reported_setpoints(raw) if setpoints == "reported" else _trajectory_setpoints(raw, notes)
    cmd_t, cmd = _body_commands(sp, measured, src)
    sp_period = median_interval(cmd_t)
    arrivals = (
        np.sort(raw.col("offboard_control_mode", "t"))
        if raw.has("offboard_control_mode") and setpoints != "reported"
        else np.zeros(0)
    )
    cmd_t = _redate_decimated(cmd_t, cmd, arrivals, sp_period, sp.topic, notes)
    hold_max = (
        min(OFFBOARD_TIMEOUT_S, max(0.1, 3.0 * sp_period))
        if math.isfinite(sp_period)
        else OFFBOARD_TIMEOUT_S
    )
    until = hold_until(cmd_t, hold_max, _nav_state_changes(raw), notes)
    valid = valid_intervals(raw, notes)
    if not valid and require_valid:
        seen = sorted({nav_state_name(int(n)) for n in raw.col("vehicle_status", "nav_state")})
        raise LogError(
            f"{src}: the vehicle was never in OFFBOARD and armed in this log (nav_state: "
            f"{', '.join(seen)}): it never obeyed offboard setpoints"
        )
    info = {
        "kind": "ulog",
        "autopilot": "px4",
        "firmware": raw.firmware,
        "telemetry": measured.label,
        "telemetry_period_s": period,
        "setpoints": sp.label,
        "setpoints_used": int(cmd_t.size),
        "setpoint_period_s": sp_period,
        "setpoint_hold_s": hold_max,
        "offboard_s": float(sum(b - a for a, b in valid)),
        "topic_counts": dict(raw.counts),
    }
    return Recording.from_log(
        cmd_t,
        cmd,
        until,
        measured.meas,
        valid,
        period_s=period,
        fallback_dt_s=0.02,
        min_dt_s=0.004,
        grid_t0=float(measured.t_v[0]),
        max_gap_s=MAX_GAP_S,
        source=src,
        kind="ulog",
        notes=notes,
        info=info,
    )


def read_ulog(path: str | Path, *, setpoints: str = "auto") -> Recording:
    """A :class:`Recording` from a PX4 ULog (see the module docstring)."""
    return recording_from_raw(scan(path), setpoints=setpoints)


__all__ = [
    "UlogRaw",
    "nav_state_name",
    "read_ulog",
    "recording_from_raw",
    "scan",
    "valid_intervals",
]
