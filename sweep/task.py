"""What a worker runs: rows of a sweep, each the same closed loop as ``rti-nmpc sim``.

A row is the base scenario file with the row's keys set, through the strict loader
(:func:`sim.overrides.scenario_with_keys`), simulated by :func:`sim.simulation.run` and measured by
:func:`sim.metrics.compute_metrics`. A row that raises is recorded (``status = "error"`` and the
error's text); the batch goes on. This module imports no Dask: the engine ships its functions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

from rti_nmpc.errors import RtiNmpcError
from sim.metrics import compute_metrics, max_error_in_wind_m
from sim.simulation import run

from .spec import BaseScenario

#: metric columns, in table order, with their type (``None`` when a metric has no value)
METRIC_COLUMNS: tuple[tuple[str, str], ...] = (
    ("rmse_pos_m", "float"),
    ("rmse_pos_tail_m", "float"),
    ("converge_time_s", "float"),
    ("max_pos_error_m", "float"),
    ("final_pos_error_m", "float"),
    ("max_error_in_wind_m", "float"),
    ("max_abs_u", "float"),
    ("max_abs_u_u", "float"),
    ("max_abs_u_v", "float"),
    ("max_abs_u_w", "float"),
    ("max_abs_u_r", "float"),
    ("mean_abs_u", "float"),
    ("mean_abs_du", "float"),
    ("saturation_fraction", "float"),
    ("diverged", "bool"),
    ("min_obstacle_clearance_m", "float"),
    ("collided", "bool"),
    ("fallback_steps", "int"),
    ("stability_row_infeasible_steps", "int"),
    ("stability_row_active_steps", "int"),
    ("qp_iterations_median", "float"),
    ("samples", "int"),
    ("t_end_s", "float"),
)
#: wall-clock columns: measured, so they differ from one execution to the next
TIMING_COLUMNS: tuple[tuple[str, str], ...] = (
    ("step_time_median_ms", "float"),
    ("step_time_p99_ms", "float"),
    ("step_time_max_ms", "float"),
    ("run_time_s", "float"),
)
#: keys of :func:`sim.metrics.compute_metrics` that are spread over several columns
_SPREAD = {"max_abs_u_per_axis", "step_time_ms"}

Row = dict[str, Any]


def _float(v: Any) -> float | None:
    return None if v is None else float(v)


def flatten_metrics(m: Mapping[str, Any]) -> Row:
    """``compute_metrics``' dict as the table's metric and timing columns."""
    out: Row = {}
    for name, kind in METRIC_COLUMNS:
        if name.startswith("max_abs_u_") and len(name) == len("max_abs_u_u"):
            axes = m.get("max_abs_u_per_axis")
            i = "uvwr".index(name[-1])
            out[name] = None if axes is None else float(axes[i])
            continue
        v = m.get(name)
        if kind == "float":
            out[name] = _float(v)
        elif kind == "int":
            out[name] = None if v is None else int(v)
        else:
            out[name] = None if v is None else bool(v)
    st = m.get("step_time_ms") or {}
    out["step_time_median_ms"] = _float(st.get("median"))
    out["step_time_p99_ms"] = _float(st.get("p99"))
    out["step_time_max_ms"] = _float(st.get("max"))
    return out


def covered_metric_keys() -> set[str]:
    """The ``compute_metrics`` keys the table holds (a test keeps this complete)."""
    return (
        {n for n, _ in METRIC_COLUMNS if not n.startswith("max_abs_u_")} | _SPREAD | {"max_abs_u"}
    )


def success(row: Mapping[str, Any]) -> bool:
    """A run succeeded: it ran, converged (error stays below 0.1 m), did not diverge and did not
    collide."""
    return bool(
        row.get("status") == "ok"
        and row.get("converge_time_s") is not None
        and not row.get("diverged")
        and not row.get("collided")
    )


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    name = type(exc).__name__
    return text if isinstance(exc, RtiNmpcError) and text else f"{name}: {text}"


def run_row(base: BaseScenario, keys: Sequence[tuple[str, Any]]) -> Row:
    """One row's status, error, metrics and timings (never raises for a bad run)."""
    t0 = time.perf_counter()
    try:
        sc = base.scenario(keys)
        log = run(sc)
        m = compute_metrics(log)
        m["max_error_in_wind_m"] = max_error_in_wind_m(log)
    except Exception as exc:  # recorded: the sweep goes on
        row: Row = {name: None for name, _ in METRIC_COLUMNS + TIMING_COLUMNS}
        row.update(status="error", error=_one_line(exc), success=False)
        row["run_time_s"] = time.perf_counter() - t0
        return row
    row = flatten_metrics(m)
    row["run_time_s"] = time.perf_counter() - t0
    row.update(status="ok", error=None)
    for name, kind in METRIC_COLUMNS:  # non-finite floats are kept (inf = diverged)
        if kind == "float" and row[name] is not None and math.isnan(row[name]):
            row[name] = None
    row["success"] = success(row)
    return row


#: one task's work: (run, controller index, scenario index, keys)
TaskRow = tuple[int, int, int, tuple[tuple[str, Any], ...]]


def run_batch(rows: Sequence[TaskRow], bases: Sequence[BaseScenario]) -> list[Row]:
    """Run a batch of rows; each result carries ``run`` and ``controller_index``."""
    out: list[Row] = []
    for run_i, ci, si, keys in rows:
        r = run_row(bases[si], keys)
        r["run"] = run_i
        r["controller_index"] = ci
        out.append(r)
    return out


def warm_up(bases: Sequence[BaseScenario], samples: Sequence[tuple[int, Sequence[Any]]]) -> float:
    """Run each ``(scenario index, keys)`` for three samples, so that the compiled kernels
    (numba) and every module are loaded before the first row; returns the time it took, s.

    Errors are ignored here: the row that hits them records them."""
    t0 = time.perf_counter()
    for si, keys in samples:
        try:
            sc = bases[si].scenario(keys)
            run(sc.with_overrides(duration_s=min(sc.duration_s, 3 * sc.dt_s)))
        except Exception:  # reported by the row itself
            continue
    return time.perf_counter() - t0


def worker_info() -> dict[str, Any]:
    """What a worker can run with (versions; checked before a sweep on a remote cluster)."""
    import rti_nmpc

    try:
        import numba

        numba_version: str | None = numba.__version__
    except ImportError:
        numba_version = None
    return {
        "rti_nmpc": rti_nmpc.__version__,
        "numba": numba_version,
    }


def peak_rss_bytes() -> int:
    """This process's peak resident set size, bytes (Linux/macOS ``ru_maxrss``)."""
    import resource
    import sys

    v = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(v if sys.platform == "darwin" else v * 1024)
