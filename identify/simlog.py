"""Read our own per-sample logs for identification: ``.npz`` / ``.csv`` (:class:`sim.log.SimLog`).

Written by ``rti-nmpc fly --log`` and ``sim --out``: the ``measured`` body velocities and the
normalized ``input`` per sample (times the flight's ``input_scale`` when the log records it);
rows the bridge held on stale telemetry keep their zero command but not their (stale)
measurement. The result is the :class:`identify.recording.Recording` every reader produces.
"""

from __future__ import annotations

import csv
import math
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from identify.recording import LogError, Recording, count_gaps, median_interval
from sim.log import SimLog

Array = NDArray[np.float64]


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
    step = float(dt) if dt is not None and dt > 0 else median_interval(tt)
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
    n_gap, longest = count_gaps(tt, 1.5 * step)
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
    """A :class:`Recording` from our ``.npz`` log (:class:`sim.log.SimLog`; see the module doc)."""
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
    """A :class:`Recording` from our ``.csv`` log (no input_scale: K per unit of its input)."""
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


__all__ = ["read_csv", "read_npz", "recording_from_samples"]
