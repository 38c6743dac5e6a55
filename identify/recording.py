"""A flight as events on the vehicle clock (:class:`Recording`) and on a uniform grid.

Every log reader (:mod:`identify.tlog`, :mod:`identify.simlog`, :mod:`identify.dataflash`,
:mod:`identify.ulog`) ends in a :class:`Recording`: the physical velocity / yaw-rate setpoints
and the measured response per body axis (controller frame: u forward, v left, w up, r yaw rate
counter-clockwise; :mod:`bridge.frames` does every conversion) on the *vehicle's* clock (s).
:func:`resample` puts it on one uniform grid as :class:`identify.fit.UniformData`. The helpers
here (gapped interpolation, setpoint hold, telemetry period, body velocity) are shared by the
readers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import frames
from identify.fit import IdentifyError, UniformData

Array = NDArray[np.float64]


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


# -- helpers the readers share ---------------------------------------------------------------------
def check_nonempty(p: Path, what: str) -> None:
    """A :class:`LogError` if the file ``p`` cannot be opened or is empty (``what``: the format
    it should have been, e.g. "a ULog")."""
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise LogError(f"{p}: cannot open it ({exc.strerror or exc})") from None
    if size == 0:
        raise LogError(f"{p}: the file is empty: not {what}")


def median_interval(t: Array) -> float:
    """The median positive interval of the times ``t`` (s); NaN with fewer than two."""
    d = np.diff(np.asarray(t, dtype=float))
    d = d[d > 1e-9]
    return float(np.median(d)) if d.size else math.nan


def interp_gapped(t_src: Array, y_src: Array, t: Array, max_gap_s: float) -> Array:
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


def count_gaps(t: Array, limit: float) -> tuple[int, float]:
    """(number of gaps longer than ``limit``, longest interval) of sorted times ``t``."""
    d = np.diff(np.sort(np.asarray(t, dtype=float)))
    if d.size == 0:
        return 0, 0.0
    return int((d > limit).sum()), float(d.max())


def telemetry_period(t: Array, max_gap_s: float, notes: list[str]) -> float:
    """The median telemetry period of the sorted times ``t`` (s; NaN if unknown); a note goes
    to ``notes`` on the gaps longer than ``max_gap_s`` (s)."""
    period = median_interval(t)
    n_gap, longest = count_gaps(t, max_gap_s)
    if n_gap:
        notes.append(
            f"{n_gap} telemetry gap(s) longer than {max_gap_s:g} s (longest {longest:.2f} s)"
        )
    return period


def body_velocity(
    t_v: Array, v_ned: Array, yaw_t: Array, yaw_enu: Array, max_gap_s: float
) -> Array:
    """Body FLU velocities (u, v, w; m/s) at ``t_v`` from NED velocities ``v_ned`` (m/s) and the
    ENU heading track (``yaw_t`` s, ``yaw_enu`` rad) interpolated across gaps up to
    ``max_gap_s``; where the heading is unknown only w (= up) is set, u and v are NaN."""
    psi = interp_gapped(yaw_t, yaw_enu, t_v, max_gap_s)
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


def hold_until(cmd_t: Array, hold_max_s: float, cuts: Array, notes: list[str]) -> Array:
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


def interval_means(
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
    measured = np.column_stack([interp_gapped(mt, my, t, rec.max_gap_s) for mt, my in rec.meas])
    command = interval_means(rec.cmd_t, rec.cmd, rec.cmd_until, t, step)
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


__all__ = [
    "LogError",
    "Recording",
    "body_velocity",
    "check_nonempty",
    "count_gaps",
    "hold_until",
    "interp_gapped",
    "interval_means",
    "median_interval",
    "resample",
    "telemetry_period",
]
