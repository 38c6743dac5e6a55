"""Read a flight for identification: a MAVLink ``.tlog`` or our per-sample ``.npz`` / ``.csv`` log.

(The autopilots' onboard logs, DataFlash ``.bin`` and ULog ``.ulg``, are read by
:mod:`identify.dataflash` and :mod:`identify.ulog` into the same
:class:`Recording`; :func:`read_any` dispatches.)

Everything ends as :class:`identify.fit.UniformData`: the physical velocity / yaw-rate
setpoint and the measured response per body axis (controller frame: u forward, v left, w up,
r yaw rate counter-clockwise; :mod:`bridge.frames` does every conversion) on one uniform grid
of the *vehicle's* clock.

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

``.npz`` / ``.csv`` (:class:`sim.log.SimLog`, written by ``fly --log`` and ``sim --out``): the
``measured`` body velocities and the normalized ``input`` per sample (times the flight's
``input_scale`` when the log records it); rows the bridge held on stale telemetry keep their
zero command but not their (stale) measurement.
"""

from __future__ import annotations

import csv
import itertools
import math
import zipfile
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import dialect as dl
from bridge import frames
from bridge import setpoint as sp
from identify.fit import AXES, IdentifyError, UniformData

Array = NDArray[np.float64]

#: commands that change who flies the vehicle: a setpoint stops being in force at them
MODE_COMMANDS = {
    17: "NAV_LOITER_UNLIM",
    20: "NAV_RETURN_TO_LAUNCH",
    21: "NAV_LAND",
    22: "NAV_TAKEOFF",
    176: "DO_SET_MODE",
    192: "DO_REPOSITION",
    300: "MISSION_START",
    400: "COMPONENT_ARM_DISARM",
}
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
UNSUPPORTED_SUFFIXES = {
    ".px4log": "a PX4 onboard log of the old (pre-ULog) format",
}
#: onboard logs, read by their own modules (identify.dataflash, identify.ulog;
#: same Recording), imported when such a log is read
ONBOARD_SUFFIXES = (".bin", ".ulg")
ULOG_MAGIC = b"ULog\x01\x12\x35"


class LogError(IdentifyError):
    """The file cannot be read as a flight for identification (the message says why)."""


@dataclass
class Recording:
    """A flight as events on the vehicle clock (s), before resampling.

    Attributes:
        cmd_t: setpoint times (sorted).
        cmd: physical body FLU setpoints (m/s, rad/s), NaN where an axis is not commanded.
        cmd_until: the time each setpoint stops being in force.
        meas: per axis (u, v, w, r) the measurement times and values.
        valid: intervals in which the vehicle obeyed setpoints (mode, armed); None: unknown
            (always).
        grid_dt: natural grid period (the telemetry period, or the log's sample period).
        grid_t0: a time the grid should pass through (a telemetry sample), or None.
        max_gap_s: longest gap between measurements that is interpolated across.
    """

    cmd_t: Array
    cmd: Array
    cmd_until: Array
    meas: list[tuple[Array, Array]]
    valid: list[tuple[float, float]] | None
    grid_dt: float
    source: str
    kind: str
    grid_t0: float | None = None
    max_gap_s: float = 0.5
    notes: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_log(
        cls,
        cmd_t: Array,
        cmd: Array,
        cmd_until: Array,
        meas: list[tuple[Array, Array]],
        valid: list[tuple[float, float]] | None,
        *,
        period_s: float,
        fallback_dt_s: float,
        min_dt_s: float,
        grid_t0: float | None,
        max_gap_s: float,
        source: str,
        kind: str,
        notes: list[str],
        info: dict[str, Any],
    ) -> Recording:
        """A log reader's recording; ``grid_dt`` is the telemetry period ``period_s`` (s), or
        ``fallback_dt_s`` when that is not finite, clamped to [``min_dt_s``, 0.2] s and rounded
        to 1 us."""
        dt = period_s if math.isfinite(period_s) else fallback_dt_s
        return cls(
            cmd_t=cmd_t,
            cmd=cmd,
            cmd_until=cmd_until,
            meas=meas,
            valid=valid,
            grid_dt=round(min(max(dt, min_dt_s), 0.2), 6),
            grid_t0=grid_t0,
            max_gap_s=max_gap_s,
            source=source,
            kind=kind,
            notes=notes,
            info=info,
        )


# -- generic helpers ---------------------------------------------------------------------------
def _check_nonempty(p: Path, what: str) -> None:
    """A :class:`LogError` if the file ``p`` cannot be opened or is empty (``what``: the format
    it should have been, e.g. "a ULog")."""
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise LogError(f"{p}: cannot open it ({exc.strerror or exc})") from None
    if size == 0:
        raise LogError(f"{p}: the file is empty: not {what}")


def _median_interval(t: Array) -> float:
    d = np.diff(np.asarray(t, dtype=float))
    d = d[d > 1e-9]
    return float(np.median(d)) if d.size else math.nan


def _interp_gapped(t_src: Array, y_src: Array, t: Array, max_gap_s: float) -> Array:
    """Linear interpolation of (t_src, y_src) at ``t``; NaN outside or across longer gaps."""
    ts = np.asarray(t_src, dtype=float)
    ys = np.asarray(y_src, dtype=float)
    ok = np.isfinite(ts) & np.isfinite(ys)
    ts, ys = ts[ok], ys[ok]
    out = np.full(np.shape(t), np.nan)
    if ts.size == 0:
        return out
    order = np.argsort(ts, kind="stable")
    ts, ys = ts[order], ys[order]
    keep = np.concatenate(([True], np.diff(ts) > 1e-9))  # same time twice: keep the first
    ts, ys = ts[keep], ys[keep]
    tt = np.asarray(t, dtype=float)
    if ts.size == 1:
        out[np.abs(tt - ts[0]) < 1e-9] = ys[0]
        return out
    i = np.searchsorted(ts, tt, side="right") - 1
    inside = (i >= 0) & (i < ts.size) & (tt <= ts[-1] + 1e-9)
    i = np.clip(i, 0, ts.size - 2)
    exact = np.abs(tt - ts[np.clip(i + 1, 0, ts.size - 1)]) < 1e-9
    gap = ts[i + 1] - ts[i]
    ok = inside & ((gap <= max_gap_s + 1e-9) | exact | (np.abs(tt - ts[i]) < 1e-9))
    vals = np.interp(tt, ts, ys)
    out[ok] = vals[ok]
    return out


def _gaps(t: Array, limit: float) -> tuple[int, float]:
    """(number of gaps longer than ``limit``, longest interval) of sorted times ``t``."""
    d = np.diff(np.sort(np.asarray(t, dtype=float)))
    if d.size == 0:
        return 0, 0.0
    return int((d > limit).sum()), float(d.max())


def _telemetry_period(t: Array, max_gap_s: float, notes: list[str]) -> float:
    """The median telemetry period of the sorted times ``t`` (s; NaN if unknown); a note goes
    to ``notes`` on the gaps longer than ``max_gap_s`` (s)."""
    period = _median_interval(t)
    n_gap, longest = _gaps(t, max_gap_s)
    if n_gap:
        notes.append(
            f"{n_gap} telemetry gap(s) longer than {max_gap_s:g} s (longest {longest:.2f} s)"
        )
    return period


def _body_velocity(
    t_v: Array, v_ned: Array, yaw_t: Array, yaw_enu: Array, max_gap_s: float
) -> Array:
    """Body FLU velocities (u, v, w; m/s) at ``t_v`` from NED velocities ``v_ned`` (m/s) and the
    ENU heading track (``yaw_t`` s, ``yaw_enu`` rad) interpolated across gaps up to
    ``max_gap_s``; where the heading is unknown only w (= up) is set, u and v are NaN."""
    psi = _interp_gapped(yaw_t, yaw_enu, t_v, max_gap_s)
    body = np.full((t_v.size, 3), np.nan)
    for i in range(t_v.size):
        vn, ve, vd = v_ned[i]
        if math.isfinite(psi[i]):
            x = frames.state_from_ned(
                frames.NedTelemetry(
                    (0.0, 0.0, 0.0), (vn, ve, vd), frames.yaw_enu_to_ned(psi[i]), 0.0
                )
            )
            body[i] = x[4:7]
        else:
            body[i, 2] = -vd
    return body


def _hold_until(cmd_t: Array, hold_max_s: float, cuts: Array, notes: list[str]) -> Array:
    """When each setpoint at the sorted times ``cmd_t`` (s) stops being in force: at the next
    setpoint, after ``hold_max_s`` (s), or at the next of the sorted mode-change times ``cuts``
    (s), whichever comes first; a note goes to ``notes`` on the breaks this leaves."""
    until = np.minimum(np.append(cmd_t[1:], np.inf), cmd_t + hold_max_s)
    if cuts.size:
        nxt = np.searchsorted(cuts, cmd_t, side="right")
        has = nxt < cuts.size
        until[has] = np.minimum(until[has], cuts[np.clip(nxt[has], 0, cuts.size - 1)])
    n_cgap = int(np.sum(cmd_t[1:] - until[:-1] > 1e-9)) if cmd_t.size > 1 else 0
    if n_cgap:
        notes.append(f"{n_cgap} break(s) in the setpoint stream (no setpoint in force)")
    return until


def _interval_means(
    cmd_t: Array, cmd: Array, until: Array, t: Array, step: float, tol_s: float = 1e-6
) -> Array:
    """Mean of the piecewise-constant setpoint over each grid interval ``[t_k, t_k + step)``.

    A setpoint ``i`` is in force over ``[cmd_t[i], until[i])``; an interval any part of which
    (beyond ``tol_s``) has no setpoint in force, or a NaN axis, is NaN on that axis. The mean
    is exact for setpoints that change anywhere inside an interval (no rounding of their times
    to the grid, hence no bias of the delay by up to a grid step)."""
    nxt = np.append(cmd_t[1:], np.inf)
    bps: list[float] = []
    vals: list[Array] = []
    nan4 = np.full(cmd.shape[1], np.nan)
    for i in range(cmd_t.size):
        bps.append(float(cmd_t[i]))
        vals.append(cmd[i])
        if until[i] < nxt[i]:
            bps.append(float(until[i]))
            vals.append(nan4)
    b = np.asarray(bps)
    v = np.asarray(vals, dtype=float).reshape(-1, cmd.shape[1])
    known = np.isfinite(v)
    v0 = np.where(known, v, 0.0)
    seg = np.diff(b)  # the last piece (NaN or the open-ended last setpoint) has no end
    c_val = np.vstack([np.zeros((1, v.shape[1])), np.cumsum(v0[:-1] * seg[:, None], axis=0)])
    c_unk = np.vstack([np.zeros((1, v.shape[1])), np.cumsum((~known[:-1]) * seg[:, None], axis=0)])

    def cum(x: Array) -> tuple[Array, Array]:
        j = np.searchsorted(b, x, side="right") - 1
        before = j < 0
        jj = np.clip(j, 0, b.size - 1)
        dtj = (x - b[jj])[:, None]
        val = c_val[jj] + v0[jj] * dtj
        unk = c_unk[jj] + (~known[jj]) * dtj
        # before the first setpoint: unknown, counted from far back
        unk[before] = (b[0] - x[before])[:, None] + 1e9
        val[before] = 0.0
        return val, unk

    va, ua = cum(t)
    vb, ub = cum(t + step)
    mean = (vb - va) / step
    mean[(ub - ua) > tol_s] = np.nan
    return mean


def resample(
    rec: Recording,
    *,
    dt: float | None = None,
    window: tuple[float | None, float | None] | None = None,
) -> UniformData:
    """The recording on a uniform grid: measurements interpolated (not across gaps longer than
    ``rec.max_gap_s``), the zero-order-hold setpoint averaged over each grid interval (so a
    setpoint arriving anywhere inside an interval is not moved to the grid), NaN where no
    setpoint is in force or the vehicle was not obeying them.

    ``window`` restricts the grid to ``[start, end]`` (vehicle-clock seconds, None: open)."""
    step = float(dt) if dt is not None else rec.grid_dt
    if not (math.isfinite(step) and step > 0):
        raise LogError(f"{rec.source}: cannot choose a grid period (give --dt)")
    t_meas = [m[0] for m in rec.meas if m[0].size]
    if rec.cmd_t.size == 0 or not t_meas:
        raise LogError(f"{rec.source}: no setpoints or no measurements to identify from")
    lo = max(float(rec.cmd_t[0]), min(float(np.min(t)) for t in t_meas))
    hi = max(float(np.max(t)) for t in t_meas)
    if window is not None:
        if window[0] is not None:
            lo = max(lo, float(window[0]))
        if window[1] is not None:
            hi = min(hi, float(window[1]))
    if not hi > lo + step:
        raise LogError(
            f"{rec.source}: no time with both setpoints and measurements"
            + (" inside --start/--end" if window is not None else "")
        )
    if rec.grid_t0 is not None:
        k0 = math.ceil((lo - rec.grid_t0) / step - 1e-6)
        t0 = rec.grid_t0 + k0 * step
    else:
        t0 = lo
    n = math.floor((hi - t0) / step + 1e-6) + 1
    if n > 5_000_000:
        raise LogError(f"{rec.source}: {n} grid samples at {step:g} s is too many (give --dt)")
    t: Array = t0 + step * np.arange(n, dtype=float)
    measured = np.column_stack([_interp_gapped(mt, my, t, rec.max_gap_s) for mt, my in rec.meas])
    command = _interval_means(rec.cmd_t, rec.cmd, rec.cmd_until, t, step)
    if rec.valid is not None:
        in_valid = np.zeros(n, dtype=bool)
        for a, b in rec.valid:
            in_valid |= (t >= a - 1e-9) & (t + step <= b + 1e-9)
        command[~in_valid] = np.nan
    info = dict(rec.info)
    info.update(grid_dt_s=step, grid_t0_s=float(t[0]), grid_samples=int(n))
    notes = list(rec.notes)
    cmd_ok = np.isfinite(command).any(axis=1)
    if cmd_ok.any():
        info["commanded_span_s"] = float(cmd_ok.sum() * step)
    return UniformData(
        t=t,
        dt=step,
        command=command,
        measured=measured,
        source=rec.source,
        notes=tuple(notes),
        info=info,
    )


# -- our per-sample logs -----------------------------------------------------------------------
def recording_from_samples(
    t: Array,
    measured_body: Array,
    input_norm: Array,
    hold: NDArray[np.bool_],
    *,
    input_scale: Sequence[float] | None,
    dt: float | None,
    source: str,
    kind: str,
) -> Recording:
    """A :class:`Recording` from per-sample rows (``measured_body`` (n, 4) = u, v, w, r)."""
    tt = np.asarray(t, dtype=float)
    if tt.size < 2:
        raise LogError(f"{source}: the log has {tt.size} sample(s); nothing to identify")
    order = np.argsort(tt, kind="stable")
    tt = tt[order]
    y = np.asarray(measured_body, dtype=float)[order]
    u = np.asarray(input_norm, dtype=float)[order]
    held = np.asarray(hold, dtype=bool)[order]
    notes = []
    step = float(dt) if dt is not None and dt > 0 else _median_interval(tt)
    if not math.isfinite(step):
        raise LogError(f"{source}: cannot tell the sample period")
    if input_scale is None:
        scale = np.ones(4)
        notes.append(
            "the log does not record the flight's input_scale: its normalized input is taken "
            "as is (K is per unit of that input)"
        )
    else:
        scale = np.asarray(input_scale, dtype=float)
    cmd = u * scale
    until = np.minimum(np.append(tt[1:], np.inf), tt + 3.0 * step)
    y = np.where(held[:, None], np.nan, y)  # stale-telemetry rows repeat an old measurement
    if held.any():
        notes.append(f"{int(held.sum())} hold row(s): zero command kept, stale measurement dropped")
    n_gap, longest = _gaps(tt, 1.5 * step)
    if n_gap:
        notes.append(f"{n_gap} gap(s) between samples (longest {longest:.2f} s)")
    meas = [(tt, y[:, i]) for i in range(4)]
    return Recording(
        cmd_t=tt,
        cmd=cmd,
        cmd_until=until,
        meas=meas,
        valid=None,
        grid_dt=step,
        grid_t0=float(tt[0]),
        max_gap_s=1.5 * step,
        source=source,
        kind=kind,
        notes=notes,
        info={"kind": kind, "samples": int(tt.size), "sample_period_s": step},
    )


def _scale_from_meta(meta: dict[str, Any]) -> list[float] | None:
    s = meta.get("input_scale")
    if s is None:
        ctrl = meta.get("controller")
        veh = ctrl.get("vehicle") if isinstance(ctrl, dict) else None
        s = veh.get("input_scale") if isinstance(veh, dict) else None
    try:
        vals = [float(v) for v in s] if s is not None else None
    except (TypeError, ValueError):
        return None
    return vals if vals is not None and len(vals) == 4 else None


def read_npz(path: str | Path) -> Recording:
    from bridge._simapi import SimLog

    p = Path(path)
    try:
        log = SimLog.load(p)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        why = str(exc).removeprefix(f"{p}: ")  # SimLog.load names the file itself
        raise LogError(
            f"{p}: not a log written by 'rti-nmpc fly --log' / 'sim --out': {why}"
        ) from None
    hold = np.array([str(f) == "hold" for f in log.fallback], dtype=bool)
    return recording_from_samples(
        log.t,
        log.measured[:, 4:8],
        log.input,
        hold,
        input_scale=_scale_from_meta(log.meta),
        dt=float(log.meta.get("dt_s", 0.0)) or None,
        source=str(p),
        kind="npz",
    )


_CSV_MEAS = ("u_meas", "v_meas", "w_meas", "r_meas")
_CSV_INPUT = ("u_x", "u_y", "u_z", "u_psi")


def read_csv(path: str | Path) -> Recording:
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise LogError(f"{p}: cannot read it as CSV: {exc}") from None
    need = ("t_s", *_CSV_MEAS, *_CSV_INPUT)
    if not rows or any(k not in rows[0] for k in need):
        have = ", ".join(list(rows[0])[:12]) if rows else "no rows"
        raise LogError(
            f"{p}: not a log CSV written by 'rti-nmpc fly --log' / 'sim --out' (needs the columns "
            f"{', '.join(need)}; has {have})"
        )

    def num(v: str | None) -> float:
        # None: a row cut mid-line (a killed run's last line) lacks the later columns
        if v is None:
            return math.nan
        try:
            return float(v)
        except ValueError:
            return math.nan

    t = np.array([num(r["t_s"]) for r in rows])
    y = np.array([[num(r[k]) for k in _CSV_MEAS] for r in rows])
    u = np.array([[num(r[k]) for k in _CSV_INPUT] for r in rows])
    hold = np.array([r.get("fallback", "") == "hold" for r in rows], dtype=bool)
    ok = np.isfinite(t)
    return recording_from_samples(
        t[ok], y[ok], u[ok], hold[ok], input_scale=None, dt=None, source=str(p), kind="csv"
    )


# -- MAVLink telemetry logs ----------------------------------------------------------------------
@dataclass
class _Raw:
    counts: Counter[str] = field(default_factory=Counter)
    heartbeats: list[tuple[float, int, int, int, int, int, int]] = field(default_factory=list)
    lpn: list[tuple[float, int, int, float, float, float, float]] = field(default_factory=list)
    att: list[tuple[float, int, int, float, float, float]] = field(default_factory=list)
    odo: list[tuple[Any, ...]] = field(default_factory=list)
    setpoints: list[tuple[Any, ...]] = field(default_factory=list)
    reports: list[tuple[Any, ...]] = field(default_factory=list)
    mode_cmds: list[tuple[float, int, str]] = field(default_factory=list)
    bad: int = 0


def _scan_tlog(path: Path) -> _Raw:
    from bridge.mavlink_io import mavutil_v2

    mavutil = mavutil_v2()
    raw = _Raw()
    try:
        conn = mavutil.mavlogfile(str(path), robust_parsing=True)
    except OSError as exc:
        raise LogError(f"{path}: cannot open it ({exc.strerror or exc})") from None
    try:
        for _ in range(50_000_000):
            try:
                msg = conn.recv_msg()
            except Exception:  # a corrupt frame must not end the read
                raw.bad += 1
                continue
            if msg is None:
                break
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                raw.bad += 1
                continue
            raw.counts[mtype] += 1
            w = float(getattr(msg, "_timestamp", math.nan))
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if mtype == "HEARTBEAT":
                raw.heartbeats.append(
                    (w, src, comp, msg.type, msg.autopilot, msg.base_mode, msg.custom_mode)
                )
            elif mtype == "LOCAL_POSITION_NED":
                raw.lpn.append((w, src, comp, msg.time_boot_ms * 1e-3, msg.vx, msg.vy, msg.vz))
            elif mtype == "ATTITUDE":
                raw.att.append((w, src, comp, msg.time_boot_ms * 1e-3, msg.yaw, msg.yawspeed))
            elif mtype == "ODOMETRY":
                raw.odo.append(
                    (
                        w,
                        src,
                        comp,
                        msg.time_usec * 1e-6,
                        int(msg.frame_id),
                        int(msg.child_frame_id),
                        tuple(msg.q),
                        msg.vx,
                        msg.vy,
                        msg.vz,
                        msg.yawspeed,
                    )
                )
            elif mtype in ("SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED"):
                tsys = getattr(msg, "target_system", None)
                tcomp = getattr(msg, "target_component", None)
                row = (
                    w,
                    src,
                    comp,
                    tsys,
                    tcomp,
                    int(msg.coordinate_frame),
                    int(msg.type_mask),
                    msg.vx,
                    msg.vy,
                    msg.vz,
                    msg.yaw_rate,
                )
                (raw.setpoints if mtype.startswith("SET_") else raw.reports).append(row)
            elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
                c = int(msg.command)
                if c in MODE_COMMANDS:
                    raw.mode_cmds.append((w, int(msg.target_system), MODE_COMMANDS[c]))
            elif mtype == "SET_MODE":
                raw.mode_cmds.append((w, int(msg.target_system), "SET_MODE"))
    finally:
        conn.close()
    return raw


def _holdings(raw: _Raw) -> str:
    if not raw.counts:
        return "nothing"
    top = raw.counts.most_common(8)
    more = len(raw.counts) - len(top)
    return ", ".join(f"{k} x{v}" for k, v in top) + (f" and {more} other type(s)" if more else "")


def _pick_vehicle(raw: _Raw, target_system: int | None, source: str) -> tuple[int, int | None, Any]:
    """(system, component or None, HEARTBEAT autopilot field or None) of the vehicle."""
    tel = Counter((r[1], r[2]) for r in (*raw.lpn, *raw.att, *raw.odo))
    if target_system is not None:
        tel = Counter({k: v for k, v in tel.items() if k[0] == target_system})
    if not tel:
        extra = f" from system {target_system}" if target_system is not None else ""
        raise LogError(
            f"{source}: no vehicle telemetry{extra} (LOCAL_POSITION_NED + ATTITUDE, or ODOMETRY); "
            f"the log holds {_holdings(raw)}"
        )
    vehicles: dict[tuple[int, int], int] = {}
    for _, s, c, mtype, ap, _, _ in raw.heartbeats:
        if dl.is_vehicle_heartbeat(mtype, ap) and (s, c) in tel:
            vehicles[(s, c)] = ap
    systems = sorted({k[0] for k in (vehicles or tel)})
    if len(systems) > 1:
        raise LogError(
            f"{source}: telemetry from several vehicles (systems {', '.join(map(str, systems))}); "
            "choose one with --target-system"
        )
    if vehicles:
        (s, c), ap = max(vehicles.items(), key=lambda kv: tel[kv[0]])
        return s, c, ap
    (s, c), _ = tel.most_common(1)[0]
    return s, c, None


class _Clock:
    """Wall stamp -> continuous vehicle time, from the vehicle's telemetry (see module doc)."""

    def __init__(self, wall: Array, vehicle: Array, notes: list[str]) -> None:
        order = np.argsort(wall, kind="stable")
        w = np.asarray(wall, dtype=float)[order]
        v = np.asarray(vehicle, dtype=float)[order]
        self.w = w
        self.resets = 0
        self.usable = bool(
            w.size >= 2
            and np.all(np.isfinite(v))
            and np.ptp(v) > 0
            and np.mean(np.diff(v) >= 0) > 0.5
        )
        if not self.usable:
            notes.append(
                "the telemetry carries no usable boot time: the log's own stamps are used as "
                "the vehicle clock (rate 1)"
            )
            self.v = w.copy()
            self.offsets = w - v if v.size else np.zeros(0)
            self.rate = 1.0
            return
        # a reboot (the clock going back by more than 1 s) starts a new stretch, 1000 s later
        offsets = np.zeros(v.size)
        offset, vmax = 0.0, v[0]
        for i in range(1, v.size):
            if v[i] < vmax - 1.0:
                offset += vmax - v[i] + 1000.0
                vmax = v[i]
                self.resets += 1
            vmax = max(vmax, v[i])
            offsets[i] = offset
        if self.resets:
            notes.append(
                f"the vehicle clock went back {self.resets} time(s) (reboot): separate stretches"
            )
        self.offsets = offsets
        self.v = np.maximum.accumulate(v + offsets)
        # vehicle seconds per wall second over the log (jumps at reboots left out)
        dv, dw = np.diff(self.v), np.diff(w)
        ok = (dv >= 0) & (dv < 100.0) & (dw >= 0)
        sw = float(dw[ok].sum())
        rate = float(dv[ok].sum()) / sw if sw > 0.2 else 1.0
        self.rate = float(min(max(rate, 0.01), 1000.0)) if rate > 0 else 1.0

    def _index(self, wall: Array) -> Array:
        return np.clip(np.searchsorted(self.w, wall, side="right") - 1, 0, self.w.size - 1)

    def to_vehicle(self, wall: Array) -> Array:
        """Vehicle time at recorder wall times: the newest telemetry before + rate * elapsed."""
        ww = np.asarray(wall, dtype=float)
        if self.w.size == 0:
            return ww.copy()
        i = self._index(ww)
        return self.v[i] + self.rate * (ww - self.w[i])

    def own_time(self, wall: Array, boot_s: Array) -> Array:
        """A telemetry message's own boot time on the continuous clock (its stretch's offset)."""
        if not self.usable:
            return self.to_vehicle(wall)
        b = np.asarray(boot_s, dtype=float)
        if not self.resets:
            return b.copy()
        return b + self.offsets[self._index(np.asarray(wall, dtype=float))]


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
    raw = _scan_tlog(p)
    if not raw.counts:
        raise LogError(
            f"{src}: no MAVLink message could be read: not a telemetry log (.tlog)"
            + (f" ({raw.bad} undecodable frame(s))" if raw.bad else "")
        )
    sysid, compid, ap = _pick_vehicle(raw, target_system, src)
    d = dl.detect(int(ap)) if ap is not None else None
    notes: list[str] = []

    def mine(rows: list[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
        return [r for r in rows if r[1] == sysid and (compid is None or r[2] == compid)]

    lpn, att, odo = mine(raw.lpn), mine(raw.att), mine(raw.odo)
    if telemetry == "auto":
        telemetry = (
            "position" if lpn and len(lpn) >= len(odo) else ("odometry" if odo else "position")
        )
    if telemetry == "position" and not lpn:
        raise LogError(
            f"{src}: no LOCAL_POSITION_NED from the vehicle (system {sysid})"
            + ("; it sends ODOMETRY: use --telemetry odometry" if odo else "")
            + f"; the log holds {_holdings(raw)}"
        )
    if telemetry == "odometry" and not odo:
        raise LogError(
            f"{src}: no ODOMETRY from the vehicle (system {sysid}); the log holds {_holdings(raw)}"
        )

    # --- the vehicle clock --------------------------------------------------------------------
    tel_rows = [(r[0], r[3]) for r in ((*lpn, *att) if telemetry == "position" else odo)]
    tel_w = np.array([r[0] for r in tel_rows])
    tel_v = np.array([r[1] for r in tel_rows])
    clock = _Clock(tel_w, tel_v, notes)

    def vtime(rows: list[tuple[Any, ...]], own_time: bool) -> Array:
        if not rows:
            return np.zeros(0)
        w = np.array([r[0] for r in rows], dtype=float)
        if own_time:
            return clock.own_time(w, np.array([r[3] for r in rows], dtype=float))
        return clock.to_vehicle(w)

    # --- measured body velocities ---------------------------------------------------------------
    max_gap = 0.5
    yaw_t = np.zeros(0)
    yaw_enu = np.zeros(0)
    if telemetry == "position":
        t_l = vtime(lpn, True)
        vel = np.array([[r[4], r[5], r[6]] for r in lpn], dtype=float)
        if att:
            t_a = vtime(att, True)
            yaw_ned = np.array([r[4] for r in att], dtype=float)
            order = np.argsort(t_a, kind="stable")
            t_a, yaw_ned = t_a[order], yaw_ned[order]
            rate_frd = np.array([r[5] for r in att], dtype=float)[order]
            yaw_enu = np.unwrap(np.array([frames.yaw_ned_to_enu(float(a)) for a in yaw_ned]))
            yaw_t = t_a
            psi = _interp_gapped(t_a, yaw_enu, t_l, max_gap)
            body = np.array(
                [
                    frames.state_from_ned(
                        frames.NedTelemetry(
                            (0.0, 0.0, 0.0), tuple(vv), frames.yaw_enu_to_ned(ps), 0.0
                        )
                    )[4:7]
                    if math.isfinite(ps)
                    else (math.nan, math.nan, frames.ned_to_enu(*vv)[2])
                    for vv, ps in zip(vel, psi, strict=True)
                ],
                dtype=float,
            ).reshape(-1, 3)
            r_meas = np.array([frames.yaw_rate_ned_to_enu(float(x)) for x in rate_frd])
            meas = [(t_l, body[:, 0]), (t_l, body[:, 1]), (t_l, body[:, 2]), (t_a, r_meas)]
        else:
            notes.append(
                "no ATTITUDE: only w (vertical) can be measured (u, v need the yaw, r its rate)"
            )
            w_up = np.array([frames.ned_to_enu(*vv)[2] for vv in vel])
            empty = np.zeros(0)
            meas = [(empty, empty), (empty, empty), (t_l, w_up), (empty, empty)]
        t_ref = t_l
        tel_label = "LOCAL_POSITION_NED + ATTITUDE" if att else "LOCAL_POSITION_NED"
    else:
        t_o = vtime(odo, True)
        body_rows, yaws = [], []
        skipped = 0
        for r in odo:
            q = r[6]
            child = r[5]
            yaw_n = frames.yaw_from_quaternion(*q)
            yaws.append(frames.yaw_ned_to_enu(yaw_n))
            if child in (MAV_FRAME_BODY_FRD, sp.MAV_FRAME_BODY_NED):
                x = frames.state_from_odometry((0.0, 0.0, 0.0), q, (r[7], r[8], r[9]), r[10])
                body_rows.append(x[4:8])
            elif child in (sp.MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD):
                x = frames.state_from_ned(
                    frames.NedTelemetry((0.0, 0.0, 0.0), (r[7], r[8], r[9]), yaw_n, r[10])
                )
                body_rows.append(x[4:8])
            else:
                skipped += 1
                body_rows.append(np.full(4, np.nan))
        if skipped:
            notes.append(
                f"{skipped} ODOMETRY message(s) with an unsupported child_frame_id skipped"
            )
        body = np.array(body_rows, dtype=float).reshape(-1, 4)
        meas = [(t_o, body[:, i]) for i in range(4)]
        order = np.argsort(t_o, kind="stable")
        yaw_t = t_o[order]
        yaw_enu = np.unwrap(np.array(yaws, dtype=float)[order]) if yaws else np.zeros(0)
        t_ref = t_o
        tel_label = "ODOMETRY"
    period = _telemetry_period(t_ref, max_gap, notes)

    # --- setpoints --------------------------------------------------------------------------
    def to_vehicle(rows: list[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
        return [
            r
            for r in rows
            if r[3] in (None, 0, sysid)
            and (r[4] in (None, 0) or compid is None or r[4] == compid)
            and not (r[1] == sysid and r[2] == compid)
        ]

    sent = to_vehicle(raw.setpoints)
    reported = mine(raw.reports)
    if setpoints == "sent" or (setpoints == "auto" and sent):
        rows, sp_label = sent, "SET_POSITION_TARGET_LOCAL_NED"
    else:
        rows, sp_label = reported, "POSITION_TARGET_LOCAL_NED (the vehicle's reports)"
        if reported and setpoints == "auto":
            notes.append("no setpoints sent to the vehicle in the log: using its reported targets")
    if not rows:
        other = len(raw.setpoints) - len(sent)
        raise LogError(
            f"{src}: no velocity setpoints to the vehicle (SET_POSITION_TARGET_LOCAL_NED to system "
            f"{sysid}{', nor POSITION_TARGET_LOCAL_NED reports' if setpoints != 'sent' else ''})"
            + (f"; {other} setpoint(s) to other systems ignored" if other else "")
            + f"; identification needs the commanded velocities; the log holds {_holdings(raw)}"
        )
    t_sp = clock.to_vehicle(np.array([r[0] for r in rows], dtype=float))
    psi_sp = (
        _interp_gapped(yaw_t, yaw_enu, t_sp, max_gap) if yaw_t.size else np.full(t_sp.size, np.nan)
    )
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
        if r[5] in LOCAL_FRAMES and not math.isfinite(ps):
            no_yaw += 1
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
            f"{src}: {len(rows)} {sp_label} message(s), none usable as a velocity/yaw-rate "
            "command (" + "; ".join(f"{n}: {why}" for why, n in skipped_why.items()) + ")"
        )
    order = np.argsort(np.array(times), kind="stable")
    cmd_t = np.array(times)[order]
    cmd = np.array(cmds)[order]
    sp_period = _median_interval(cmd_t)
    timeout = d.setpoint_timeout_s if d is not None else 3.0
    hold_max = min(timeout, max(0.3, 3.0 * sp_period)) if math.isfinite(sp_period) else timeout
    cuts = np.sort(
        clock.to_vehicle(np.array([c[0] for c in raw.mode_cmds if c[1] in (0, sysid)], dtype=float))
    )
    until = _hold_until(cmd_t, hold_max, cuts, notes)

    # --- flight mode from the vehicle's heartbeats --------------------------------------------
    hb = [
        r
        for r in raw.heartbeats
        if r[1] == sysid
        and (compid is None or r[2] == compid)
        and dl.is_vehicle_heartbeat(r[3], r[4])
    ]
    valid: list[tuple[float, float]] | None
    if hb:
        t_hb = clock.to_vehicle(np.array([r[0] for r in hb], dtype=float))
        states = []
        for r in hb:
            armed = bool(r[5] & dl.MAV_MODE_FLAG_SAFETY_ARMED)
            ok = armed and (d.same_mode(int(r[6]), d.flight_mode) if d is not None else True)
            states.append(ok)
        hb_period = _median_interval(t_hb)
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
    else:
        valid = None
        notes.append("no vehicle HEARTBEAT in the log: the flight mode is not checked")
    info = {
        "kind": "tlog",
        "vehicle_system": sysid,
        "vehicle_component": compid,
        "autopilot": d.name if d is not None else None,
        "telemetry": tel_label,
        "telemetry_period_s": period,
        "setpoints": sp_label,
        "setpoint_messages": len(rows),
        "setpoints_used": int(cmd_t.size),
        "setpoint_frames": dict(frames_seen),
        "setpoint_period_s": sp_period,
        "setpoint_hold_s": hold_max,
        "clock_rate": clock.rate,
        "undecodable_frames": raw.bad,
        "message_counts": dict(raw.counts),
    }
    return Recording.from_log(
        cmd_t,
        cmd,
        until,
        meas,
        valid,
        period_s=period,
        fallback_dt_s=0.02,
        min_dt_s=0.005,
        grid_t0=float(np.min(t_ref)) if t_ref.size else None,
        max_gap_s=max_gap,
        source=src,
        kind="tlog",
        notes=notes,
        info=info,
    )


def read_any(
    path: str | Path,
    *,
    target_system: int | None = None,
    telemetry: str = "auto",
    setpoints: str = "auto",
) -> Recording:
    """Dispatch on the file: ``.npz``, ``.csv``, an onboard log (``.bin`` DataFlash:
    :mod:`identify.dataflash`; ``.ulg`` ULog: :mod:`identify.ulog`; also when
    misnamed, by their first bytes), otherwise a MAVLink telemetry log."""
    p = Path(path)
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix in UNSUPPORTED_SUFFIXES:
        raise LogError(
            f"{p}: {UNSUPPORTED_SUFFIXES[suffix]} is not supported; use the telemetry log "
            "(.tlog) of the flight (MAVProxy, QGroundControl, Mission Planner or 'rti-nmpc fly "
            "--tlog') or our .npz/.csv log"
        )
    if suffix == ".npz":
        return read_npz(p)
    if suffix == ".csv":
        return read_csv(p)
    with p.open("rb") as fh:
        head = fh.read(8)
    if suffix not in ONBOARD_SUFFIXES:  # a misnamed onboard log: read it for what it is
        if head[:2] == b"\xa3\x95":
            suffix = ".bin"
        elif head[:7] == ULOG_MAGIC:
            suffix = ".ulg"
    if suffix == ".bin":
        from identify.dataflash import read_dataflash  # they import this module

        return read_dataflash(p, setpoints=setpoints)
    if suffix == ".ulg":
        from identify.ulog import read_ulog

        return read_ulog(p, setpoints=setpoints)
    return read_tlog(p, target_system=target_system, telemetry=telemetry, setpoints=setpoints)


def load_uniform(
    path: str | Path,
    *,
    dt: float | None = None,
    window: tuple[float | None, float | None] | None = None,
    relative_window: bool = True,
    target_system: int | None = None,
    telemetry: str = "auto",
    setpoints: str = "auto",
) -> UniformData:
    """Read ``path`` (:func:`read_any`) and resample it (:func:`resample`).

    With ``relative_window`` the window's times count from the log's first measurement."""
    rec = read_any(path, target_system=target_system, telemetry=telemetry, setpoints=setpoints)
    win = window
    if window is not None and relative_window:
        firsts = [float(m[0].min()) for m in rec.meas if m[0].size]
        t_first = min(firsts) if firsts else 0.0
        win = (
            None if window[0] is None else t_first + window[0],
            None if window[1] is None else t_first + window[1],
        )
    return resample(rec, dt=dt, window=win)


__all__ = [
    "AXES",
    "LogError",
    "Recording",
    "load_uniform",
    "read_any",
    "read_csv",
    "read_npz",
    "read_tlog",
    "resample",
]
