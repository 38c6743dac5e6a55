"""Closed-loop metrics computed from a :class:`~sim.log.SimLog` only (simulation or flight).

All position quantities use the log's ``state`` (the true state in simulation) against
its ``reference`` at the same sample times.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .log import SimLog

Array = NDArray[np.float64]

CONVERGE_TOL_M = 0.1
DIVERGE_TOL_M = 5.0
TAIL_FRACTION = 0.25
SATURATION_RTOL = 1e-3


def converge_time(t: ArrayLike, err: ArrayLike, tol: float = CONVERGE_TOL_M) -> float | None:
    """First time after which ``err`` stays below ``tol`` (None if the last sample is not)."""
    t = np.asarray(t, dtype=float)
    err = np.asarray(err, dtype=float)
    if err.size == 0 or not np.isfinite(err[-1]) or err[-1] >= tol:
        return None
    above = np.flatnonzero(~(err < tol))
    if above.size == 0:
        return float(t[0])
    return float(t[above[-1] + 1])


def _segment_clearance(p: Array, center: tuple[float, float], radius: float) -> float:
    """Minimum of ``|q - c| - r`` over the polyline through the points ``p`` (M, 2)."""
    c = np.asarray(center, dtype=float)
    if p.shape[0] == 1:
        return float(np.linalg.norm(p[0] - c) - radius)
    a, b = p[:-1], p[1:]
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    s = np.where(den > 0, np.einsum("ij,ij->i", c - a, ab) / np.where(den > 0, den, 1.0), 0.0)
    q = a + np.clip(s, 0.0, 1.0)[:, None] * ab
    return float(np.min(np.linalg.norm(q - c, axis=1)) - radius)


def obstacle_clearance(log: SimLog) -> float | None:
    """Minimum signed horizontal distance to any collision region (``d - r_s``), m.

    Evaluated on the straight segments between samples (so a fast pass between two
    samples is not missed); None without obstacles; -inf if the state is non-finite.
    """
    obs = log.obstacles
    if not obs:
        return None
    p = log.state[:, :2]
    if p.shape[0] == 0:
        return None
    if not np.all(np.isfinite(p)):
        p = p[: int(np.argmax(~np.all(np.isfinite(p), axis=1)))]
        if p.shape[0] == 0:
            return -math.inf
    return min(_segment_clearance(p, c, r) for c, r in obs)


def _stats_ms(x: Array) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"median": None, "p99": None, "max": None}
    return {
        "median": float(np.median(x) * 1e3),
        "p99": float(np.percentile(x, 99) * 1e3),
        "max": float(np.max(x) * 1e3),
    }


def compute_metrics(log: SimLog) -> dict[str, Any]:
    """The metrics of a run (JSON-ready; see the keys below).

    ``rmse_pos_m``, ``rmse_pos_tail_m`` (last 25 % of the samples), ``converge_time_s``
    (first time after which the position error stays below 0.1 m; None if never),
    ``max_abs_u``, ``saturation_fraction`` (samples with some ``|u_i| >= u_max (1 - 1e-3)``),
    ``diverged`` (position error above 5 m or a non-finite state), ``min_obstacle_clearance_m``
    (None without obstacles), ``collided``, ``fallback_steps``,
    ``stability_row_infeasible_steps`` (row enabled but infeasible in the box),
    ``step_time_ms`` {median, p99, max} of the controller's total step time, plus a few
    extras (final and maximal error, row activity, QP iterations, time span).
    """
    n = len(log)
    t = log.t
    err = log.position_error
    finite_state = bool(np.all(np.isfinite(log.state)))
    ferr = err[np.isfinite(err)]
    if n == 0:
        rmse = tail = math.nan
    else:
        rmse = float(np.sqrt(np.mean(err**2))) if finite_state else math.inf
        k0 = min(n - 1, math.floor((1.0 - TAIL_FRACTION) * n))
        et = err[k0:]
        tail = float(np.sqrt(np.mean(et**2))) if np.all(np.isfinite(et)) else math.inf
    u = log.input
    finite_u = u[np.all(np.isfinite(u), axis=1)] if n else u
    umax = log.u_max
    sat = (
        np.any(np.abs(finite_u) >= umax * (1.0 - SATURATION_RTOL), axis=1)
        if finite_u.size
        else np.zeros(0)
    )
    clearance = obstacle_clearance(log)
    diverged = (not finite_state) or bool(ferr.size and float(ferr.max()) > DIVERGE_TOL_M)
    return {
        "rmse_pos_m": rmse,
        "rmse_pos_tail_m": tail,
        "converge_time_s": converge_time(t, err),
        "max_abs_u": float(np.max(np.abs(finite_u))) if finite_u.size else None,
        "max_abs_u_per_axis": [float(v) for v in np.max(np.abs(finite_u), axis=0)]
        if finite_u.size
        else None,
        "mean_abs_u": float(np.mean(np.abs(finite_u))) if finite_u.size else None,
        "mean_abs_du": float(np.mean(np.abs(np.diff(finite_u, axis=0))))
        if finite_u.shape[0] > 1
        else None,
        "saturation_fraction": float(np.mean(sat)) if sat.size else 0.0,
        "diverged": diverged,
        "min_obstacle_clearance_m": clearance,
        "collided": bool(clearance is not None and clearance < 0.0),
        "fallback_steps": int(np.sum((log.fallback != "none") & (log.fallback != ""))),
        "stability_row_infeasible_steps": int(np.sum(log.stab_enabled & ~log.stab_feasible)),
        "stability_row_active_steps": int(np.sum(log.stab_active)),
        "step_time_ms": _stats_ms(log.total_s),
        "final_pos_error_m": float(err[-1]) if n else None,
        "max_pos_error_m": float(ferr.max()) if ferr.size else None,
        "qp_iterations_median": float(np.median(log.qp_iterations)) if n else None,
        "samples": n,
        "t_end_s": float(t[-1]) if n else None,
    }


def max_error_in_wind_m(log: SimLog) -> float | None:
    """Largest position error over the samples where the logged wind is non-zero, m (None
    without wind)."""
    w = np.nan_to_num(np.abs(log.wind))
    on = np.any(w > 1e-9, axis=1)
    if not np.any(on):
        return None
    return float(np.nanmax(log.position_error[on]))


def disturbance_error_m_s(log: SimLog, t_from_s: float = 0.0) -> float | None:
    """Largest ``|d_i - wind_i|`` over x, y, z from ``t_from_s`` on, m/s: the controller's
    disturbance estimate against the true wind (None without an estimate or a logged wind)."""
    d = log.disturbance
    if d is None or not np.any(np.isfinite(d[:, :3])) or not np.any(np.isfinite(log.wind)):
        return None
    sel = log.t >= t_from_s
    return float(np.nanmax(np.abs(d[sel, :3] - log.wind[sel])))


def json_safe(obj: Any) -> Any:
    """Replace non-finite floats by None / strings so ``json.dump`` writes strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    return obj
