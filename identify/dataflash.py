"""Read an ArduPilot DataFlash (onboard, SD-card) log (``.bin``) for identification.

The file is read with pymavlink's own DataFlash reader (:mod:`identify.dataflashscan`; no
parser of ours). Everything is placed on the autopilot's clock (``TimeUS``, microseconds
since boot) and ends as the :class:`identify.recording.Recording` that the ``.tlog`` reader
produces, so the fit, the report, the refusals, ``--start/--end`` and ``--axes`` are shared.

Messages read (ArduCopter 4.x; checked against the ArduCopter 4.7 SITL's logs):

* **Commanded** (``setpoints='auto'`` / ``'sent'``): ``GUIP`` (guided-mode target, written
  for every velocity setpoint GUIDED accepts): ``Type`` 4 (velocity submode) with ``vX, vY``
  north/east and ``vZ`` *up* (m/s; older firmware logs cm/s, told by the ``FMTU`` units).
  Rotated into the body frame with the ``ATT`` heading at the setpoint's time. ArduCopter does
  not log the yaw-rate part of a velocity setpoint: r is *not commanded* from ``GUIP`` (fit it
  from the ``.tlog``, or with ``setpoints='reported'``). A setpoint stays in force until the
  next one, at most ``3 x`` the median setpoint interval (never longer than GUID_TIMEOUT, 3 s),
  and ends at a mode change or at a mode/arming/take-off/landing command (``MAVC``).
* **Commanded** (``setpoints='reported'``): the autopilot's own targets: the position
  controller's desired velocities ``PSCN.DVN``, ``PSCE.DVE``, ``PSCD.DVD`` (after its jerk
  limiting) and the rate controller's yaw-rate target ``RATE.YDes`` (deg/s, after input
  shaping and with the heading correction): the fit then describes the inner loops only.
* **Measured**: ``PSCN.VN``, ``PSCE.VE``, ``PSCD.VD`` (the EKF velocity the position controller
  uses; LOG_BITMASK bit 5, NTUN), else ``XKF1.VN/VE/VD`` of EKF core 0; heading ``ATT.Yaw``
  (else ``XKF1.Yaw``); yaw rate ``RATE.Y`` (deg/s, body z down; LOG_BITMASK bit 1,
  ATTITUDE_MED, or bit 0, ATTITUDE_FAST). Level flight is assumed for the yaw rate.
* **When the setpoints count**: only while the vehicle is in GUIDED (``MODE``), armed
  (``ARM.ArmState``, events ``EV`` 10/11; the log of an armed flight starts armed) and airborne
  (events ``EV`` 28 NOT_LANDED / 18 LAND_COMPLETE).

ArduCopter logs these at 10 Hz with the default LOG_BITMASK (ATTITUDE_FAST logs ``ATT``/``RATE``
at the loop rate), so the fit's grid is 0.1 s: the delay is still fitted between samples, but
a time constant much below 0.1 s (the yaw rate) is not well resolved.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import dialect as dl
from bridge import frames
from identify.dataflashscan import GUIP_VELOCITY, DataFlashRaw, holdings, scan
from identify.recording import (
    LogError,
    Recording,
    body_velocity,
    hold_until,
    interp_gapped,
    median_interval,
    telemetry_period,
)

Array = NDArray[np.float64]

#: which LOG_BITMASK bit enables a message (ArduCopter)
BITMASK_HINT = {
    "PSCN": "LOG_BITMASK bit 5 (NTUN, +32)",
    "RATE": "LOG_BITMASK bit 1 (ATTITUDE_MED, +2) or bit 0 (ATTITUDE_FAST, +1)",
    "ATT": "LOG_BITMASK bit 1 (ATTITUDE_MED, +2) or bit 0 (ATTITUDE_FAST, +1)",
    "XKF1": "EK3_LOG_LEVEL 0 or 1",
}
#: longest gap between measurements interpolated across (s)
MAX_GAP_S = 0.5


def _sorted(rows: list[tuple[Any, ...]]) -> NDArray[Any]:
    a = np.array(rows, dtype=float).reshape(len(rows), -1) if rows else np.zeros((0, 1))
    return a[np.argsort(a[:, 0], kind="stable")] if a.size else a


def _state_at(events: list[tuple[float, bool]], t: Array, before_first: bool) -> NDArray[np.bool_]:
    """Boolean state at times ``t`` from (time, state) events; before the first event:
    ``before_first``."""
    if not events:
        return np.full(t.shape, before_first)
    ev = sorted(events)
    et = np.array([e[0] for e in ev])
    es = np.array([e[1] for e in ev], dtype=bool)
    i = np.searchsorted(et, t, side="right") - 1
    out = np.where(i >= 0, es[np.clip(i, 0, es.size - 1)], before_first)
    return np.asarray(out, dtype=bool)


def valid_intervals(
    raw: DataFlashRaw, flight_mode: int, notes: list[str]
) -> list[tuple[float, float]]:
    """Intervals in the flight mode, armed and airborne (see the module docstring)."""
    if not raw.modes:
        raise LogError(f"{raw.source}: no MODE message: cannot tell when the vehicle was in GUIDED")
    t0, t1 = raw.first_s, raw.last_s
    cuts = sorted(
        {t0, t1}
        | {e[0] for e in raw.modes}
        | {e[0] for e in raw.armed}
        | {e[0] for e in raw.airborne}
    )
    edges = np.array([c for c in cuts if t0 <= c <= t1])
    if edges.size < 2:
        return []
    mid = 0.5 * (edges[:-1] + edges[1:])
    modes = sorted(raw.modes)
    mt = np.array([m[0] for m in modes])
    mv = np.array([m[1] for m in modes])
    j = np.searchsorted(mt, mid, side="right") - 1
    in_mode = (j >= 0) & (mv[np.clip(j, 0, mv.size - 1)] == flight_mode)
    # a log of an armed flight starts armed (LOG_DISARMED=0): before the first arming event
    # the state is the opposite of that event's
    armed0 = not sorted(raw.armed)[0][1] if raw.armed else True
    if not raw.armed:
        notes.append("no ARM message or arming event: the whole log is taken as armed")
    armed = _state_at(raw.armed, mid, armed0)
    air0 = not sorted(raw.airborne)[0][1] if raw.airborne else True
    if not raw.airborne:
        notes.append("no landed/not-landed event (EV 18/28): airborne is not checked")
    air = _state_at(raw.airborne, mid, air0)
    ok = in_mode & armed & air
    out: list[tuple[float, float]] = []
    for a, b, k in zip(edges[:-1], edges[1:], ok, strict=True):
        if not k:
            continue
        if out and abs(out[-1][1] - a) < 1e-9:
            out[-1] = (out[-1][0], float(b))
        else:
            out.append((float(a), float(b)))
    return out


def _yaw_track(raw: DataFlashRaw) -> tuple[Array, Array, str]:
    """(times, unwrapped ENU yaw, label) of the heading."""
    if raw.att:
        a = _sorted(raw.att)
        label = "ATT.Yaw"
    elif raw.xkf1:
        a = _sorted([(r[0], r[1]) for r in raw.xkf1])
        label = "XKF1.Yaw"
    else:
        return np.zeros(0), np.zeros(0), ""
    yaw_enu = np.unwrap(np.array([frames.yaw_ned_to_enu(float(y)) for y in a[:, 1]]))
    return a[:, 0], yaw_enu, label


def ned_velocity(raw: DataFlashRaw) -> tuple[Array, Array, str]:
    """(times, (n, 3) NED velocity m/s, label) from PSCx, else XKF1 core 0."""
    if raw.psc["N"] and raw.psc["E"] and raw.psc["D"]:
        n, e, d = (_sorted(raw.psc[k]) for k in "NED")
        t = n[:, 0]
        ve = interp_gapped(e[:, 0], e[:, 2], t, 0.5)
        vd = interp_gapped(d[:, 0], d[:, 2], t, 0.5)
        return t, np.column_stack([n[:, 2], ve, vd]), "PSCN.VN/PSCE.VE/PSCD.VD"
    if raw.xkf1:
        x = _sorted(raw.xkf1)
        return x[:, 0], x[:, 2:5], "XKF1.VN/VE/VD (EKF core 0)"
    return np.zeros(0), np.zeros((0, 3)), ""


def ned_position(raw: DataFlashRaw) -> tuple[Array, Array]:
    """(times, (n, 3) NED position m from the EKF origin), PSCx else XKF1."""
    if raw.psc["N"] and raw.psc["E"] and raw.psc["D"]:
        n, e, d = (_sorted(raw.psc[k]) for k in "NED")
        t = n[:, 0]
        pe = interp_gapped(e[:, 0], e[:, 3], t, 0.5)
        pd = interp_gapped(d[:, 0], d[:, 3], t, 0.5)
        return t, np.column_stack([n[:, 3], pe, pd])
    if raw.xkf1:
        x = _sorted(raw.xkf1)
        return x[:, 0], x[:, 5:8]
    return np.zeros(0), np.zeros((0, 3))


@dataclass
class _Measured:
    """The measured streams of a DataFlash log: per axis (u, v, w, r) times (s) and values,
    the velocity times (s), the ENU heading track (s, rad unwrapped) and the labels."""

    meas: list[tuple[Array, Array]]
    t_v: Array
    yaw_t: Array
    yaw_enu: Array
    label: str


def _measured(raw: DataFlashRaw, notes: list[str]) -> _Measured:
    """The body velocities (PSCx, else XKF1, rotated with the heading) and the yaw rate
    (RATE.Y); refused without a velocity or a heading."""
    src = raw.source
    t_v, v_ned, vel_label = ned_velocity(raw)
    if t_v.size == 0:
        raise LogError(
            f"{src}: no measured velocity: the log has neither PSCN/PSCE/PSCD (enable them with "
            f"{BITMASK_HINT['PSCN']}) nor XKF1 ({BITMASK_HINT['XKF1']}); it holds {holdings(raw)}"
        )
    yaw_t, yaw_enu, yaw_label = _yaw_track(raw)
    if yaw_t.size == 0:
        raise LogError(
            f"{src}: no heading (ATT or XKF1): the body-frame velocities need it (enable ATT with "
            f"{BITMASK_HINT['ATT']}); it holds {holdings(raw)}"
        )
    body = body_velocity(t_v, v_ned, yaw_t, yaw_enu, MAX_GAP_S)
    meas: list[tuple[Array, Array]] = [(t_v, body[:, 0]), (t_v, body[:, 1]), (t_v, body[:, 2])]
    rate = _sorted(raw.rate)
    label = f"{vel_label} + {yaw_label}"
    if rate.size:
        meas.append((rate[:, 0], -rate[:, 2]))  # FRD z (down) -> FLU yaw rate CCW
        label += " + RATE.Y"
    else:
        empty = np.zeros(0)
        meas.append((empty, empty))
        notes.append(
            "no RATE message: the yaw rate r is not measured (enable it with "
            f"{BITMASK_HINT['RATE']})"
        )
    return _Measured(meas, t_v, yaw_t, yaw_enu, label)


def _guip_velocities(raw: DataFlashRaw) -> list[tuple[float, int, float, float, float]]:
    """The GUIP velocity targets (sorted); refused when there is none."""
    guip = sorted(raw.guip)
    vel = [g for g in guip if g[1] == GUIP_VELOCITY]
    if vel:
        return vel
    other = Counter(g[1] for g in guip)
    why = (
        f"its {len(guip)} GUIP target(s) are not velocity targets (types "
        + ", ".join(f"{k} x{v}" for k, v in sorted(other.items()))
        + ")"
        if guip
        else "no GUIP (guided-mode target) message"
    )
    raise LogError(
        f"{raw.source}: no velocity setpoints: {why}; identification needs the velocity "
        "setpoints that GUIDED received (GUIP Type 4); use the flight's .tlog, or "
        f"--setpoints reported for the autopilot's own targets; it holds {holdings(raw)}"
    )


def _guip_commands(
    raw: DataFlashRaw, yaw_t: Array, yaw_enu: Array, notes: list[str]
) -> tuple[Array, Array, str, float]:
    """(times, body commands, label, median period) of the GUIP velocity targets, rotated
    into the body frame with the heading at their time (r is not commanded)."""
    vel = _guip_velocities(raw)
    skipped = len(raw.guip) - len(vel)
    if skipped:
        notes.append(f"{skipped} GUIP target(s) of other guided submodes skipped")
    cmd_t = np.array([g[0] for g in vel])
    psi_sp = interp_gapped(yaw_t, yaw_enu, cmd_t, MAX_GAP_S)
    cmd = np.full((cmd_t.size, 4), np.nan)
    no_yaw = 0
    for i, g in enumerate(vel):
        cmd[i, 2] = frames.local_ned_to_command(g[2], g[3], g[4], 0.0, 0.0)[2]
        if math.isfinite(psi_sp[i]):
            cmd[i, 0:2] = frames.local_ned_to_command(g[2], g[3], g[4], 0.0, psi_sp[i])[0:2]
        else:
            no_yaw += 1
    if no_yaw:
        notes.append(f"{no_yaw} setpoint(s) without a heading near them: their u, v are unknown")
    notes.append(
        "ArduCopter's DataFlash log has no yaw-rate setpoint (GUIP holds velocities only): "
        "r is not commanded here; fit r from the flight's .tlog, or with --setpoints "
        "reported against the rate controller's target RATE.YDes"
    )
    label = "GUIP (velocity targets received in GUIDED)"
    return cmd_t, cmd, label, median_interval(cmd_t)


def recording_from_raw(
    raw: DataFlashRaw, *, setpoints: str = "auto", require_valid: bool = True
) -> Recording:
    """The :class:`Recording` of a scanned DataFlash log (see the module docstring)."""
    src = raw.source
    notes: list[str] = []
    d = dl.ARDUPILOT
    if raw.firmware and not raw.firmware.startswith("ArduCopter"):
        notes.append(f"firmware {raw.firmware!r}: read as ArduCopter (GUIDED = mode 4)")
    measured = _measured(raw, notes)
    period = telemetry_period(measured.t_v, MAX_GAP_S, notes)
    mode_cuts = sorted({m[0] for m in raw.modes} | {c[0] for c in raw.cuts})
    if setpoints == "reported":
        cmd_t, cmd, sp_label, sp_period = _reported_commands(
            raw, measured.yaw_t, measured.yaw_enu, src
        )
        hold_max = max(0.3, 3.0 * sp_period) if math.isfinite(sp_period) else 0.3
    else:
        cmd_t, cmd, sp_label, sp_period = _guip_commands(
            raw, measured.yaw_t, measured.yaw_enu, notes
        )
        timeout = d.setpoint_timeout_s
        hold_max = min(timeout, max(0.3, 3.0 * sp_period)) if math.isfinite(sp_period) else timeout
    until = hold_until(cmd_t, hold_max, np.array(mode_cuts), notes)
    valid = valid_intervals(raw, d.flight_mode, notes)
    if not valid and require_valid:
        raise LogError(
            f"{src}: the vehicle was never in GUIDED, armed and airborne in this log (modes: "
            + ", ".join(sorted({d.mode_name(m[1]) for m in raw.modes}))
            + "): it never obeyed the setpoints"
        )
    info = {
        "kind": "dataflash",
        "autopilot": "ardupilot",
        "firmware": raw.firmware,
        "telemetry": measured.label,
        "telemetry_period_s": period,
        "setpoints": sp_label,
        "setpoints_used": int(cmd_t.size),
        "setpoint_period_s": sp_period,
        "setpoint_hold_s": hold_max,
        "guided_s": float(sum(b - a for a, b in valid)),
        "log_bitmask": raw.params.get("LOG_BITMASK"),
        "message_counts": dict(raw.counts),
    }
    return Recording.from_log(
        cmd_t,
        cmd,
        until,
        measured.meas,
        valid,
        period_s=period,
        fallback_dt_s=0.1,
        min_dt_s=0.0025,
        grid_t0=float(measured.t_v[0]),
        max_gap_s=MAX_GAP_S,
        source=src,
        kind="dataflash",
        notes=notes,
        info=info,
    )


def _reported_commands(
    raw: DataFlashRaw, yaw_t: Array, yaw_enu: Array, src: str
) -> tuple[Array, Array, str, float]:
    """The autopilot's own targets (PSCx desired velocity, RATE.YDes) as commands."""
    have_psc = bool(raw.psc["N"] and raw.psc["E"] and raw.psc["D"])
    if not have_psc and not raw.rate:
        raise LogError(
            f"{src}: --setpoints reported needs PSCN/PSCE/PSCD ({BITMASK_HINT['PSCN']}) or RATE "
            f"({BITMASK_HINT['RATE']}); it holds {holdings(raw)}"
        )
    rows: list[tuple[float, Array]] = []
    if have_psc:
        n, e, dd = (_sorted(raw.psc[k]) for k in "NED")
        t = n[:, 0]
        dve = interp_gapped(e[:, 0], e[:, 1], t, 0.5)
        dvd = interp_gapped(dd[:, 0], dd[:, 1], t, 0.5)
        psi = interp_gapped(yaw_t, yaw_enu, t, 0.5)
        for i in range(t.size):
            c = np.full(4, np.nan)
            if math.isfinite(dvd[i]):
                c[2] = -dvd[i]
            if math.isfinite(psi[i]) and math.isfinite(dve[i]):
                c[0:2] = frames.local_ned_to_command(n[i, 1], dve[i], 0.0, 0.0, psi[i])[0:2]
            rows.append((float(t[i]), c))
    if raw.rate:
        rt = _sorted(raw.rate)
        for i in range(rt.shape[0]):
            c = np.full(4, np.nan)
            c[3] = -rt[i, 1]
            rows.append((float(rt[i, 0]), c))
    rows.sort(key=lambda r: r[0])
    # merge the two streams: each axis holds its latest value (zero-order hold per stream)
    t_all = np.array([r[0] for r in rows])
    cmd = np.array([r[1] for r in rows])
    last = np.full(4, np.nan)
    last_t = np.full(4, -np.inf)
    period = median_interval(t_all)
    hold = max(0.3, 3.0 * period) if math.isfinite(period) else 0.3
    for i in range(t_all.size):
        known = np.isfinite(cmd[i])
        last[known] = cmd[i][known]
        last_t[known] = t_all[i]
        fresh = (t_all[i] - last_t) <= hold
        cmd[i] = np.where(fresh, last, np.nan)
    sp_period = min(
        median_interval(_sorted(raw.psc["N"])[:, 0]) if have_psc else math.inf,
        median_interval(_sorted(raw.rate)[:, 0]) if raw.rate else math.inf,
    )
    label = (
        "the autopilot's targets ("
        + " + ".join(x for x, ok in (("PSCx.DV", have_psc), ("RATE.YDes", bool(raw.rate))) if ok)
        + ")"
    )
    return t_all, cmd, label, sp_period


def read_dataflash(path: str | Path, *, setpoints: str = "auto") -> Recording:
    """A :class:`Recording` from an ArduPilot DataFlash log (see the module docstring).

    ``setpoints``: ``auto``/``sent`` (GUIP, the setpoints GUIDED received) or ``reported``
    (the autopilot's own targets PSCx.DV and RATE.YDes)."""
    return recording_from_raw(scan(path), setpoints=setpoints)


__all__ = ["DataFlashRaw", "read_dataflash", "recording_from_raw", "scan", "valid_intervals"]
