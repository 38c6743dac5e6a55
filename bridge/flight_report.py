"""What a flight keeps per sample besides the log, and what it writes at the end.

Per-sample bridge diagnostics (:func:`new_samples`: packed float64 arrays, 8 bytes a value, so
a long flight's memory stays small), the loop statistics of
:class:`~bridge.options.FlightResult` (period, jitter, telemetry-to-setpoint latency, holds,
missed samples), the output files (``--log DIR``: .npz, .csv and the bridge's per-sample .npz;
``--json``) and the result itself (:func:`build_result`).
"""

from __future__ import annotations

import json
from array import array
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from bridge._simapi import Scenario, compute_metrics, json_safe
from bridge.control_loop import host_note
from bridge.mavlink_io import Link
from bridge.options import FlightResult

if TYPE_CHECKING:
    from bridge.flight import Flight

Array = NDArray[np.float64]
SAMPLE_KEYS = ("t", "vehicle_t", "telemetry_age_s", "latency_s", "send_wall_s", "clock_rate")


def new_samples() -> dict[str, Any]:
    """Empty per-sample diagnostics: one packed array per :data:`SAMPLE_KEYS` key (s, or a
    rate) and ``kind`` ("control" / "hold", interned strings)."""
    samples: dict[str, Any] = {k: array("d") for k in SAMPLE_KEYS}
    samples["kind"] = []
    return samples


def percentiles_ms(x: list[float] | Array) -> dict[str, float | None]:
    """p50, p99 and max of ``x`` (s) in ms (None when there is no finite value)."""
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(a, 50) * 1e3),
        "p99": float(np.percentile(a, 99) * 1e3),
        "max": float(np.max(a) * 1e3),
    }


def _periods(s: dict[str, Any], ctl: NDArray[np.bool_], dt: float) -> tuple[list[float], ...]:
    """Send-to-send periods of consecutive control samples (vehicle s) and their jitter."""
    sends = np.asarray(s["send_wall_s"], dtype=float)[ctl]
    rates = np.asarray(s["clock_rate"], dtype=float)[ctl]
    tk = np.asarray(s["t"], dtype=float)[ctl]
    jit: list[float] = []
    periods: list[float] = []
    for i in range(1, sends.size):
        if round((tk[i] - tk[i - 1]) / dt) != 1:
            continue
        per = (sends[i] - sends[i - 1]) * rates[i]
        periods.append(per)
        jit.append(abs(per - dt))
    return periods, jit


def loop_stats(s: dict[str, Any], dt: float) -> dict[str, Any]:
    """The loop statistics of the samples ``s`` of a flight with sample period ``dt`` (s)."""
    kinds = np.array(s["kind"], dtype=str)
    ctl = kinds == "control"
    periods, jit = _periods(s, ctl, dt)
    rates = np.asarray(s["clock_rate"], dtype=float)[ctl]
    lat = np.asarray(s["latency_s"], dtype=float)[ctl]
    tv = np.asarray(s["vehicle_t"], dtype=float)[ctl]
    t_all = np.asarray(s["t"], dtype=float)  # control and hold samples: gaps are missed
    missed = int(
        sum(max(0, round((t_all[i] - t_all[i - 1]) / dt) - 1) for i in range(1, t_all.size))
    )
    return {
        "samples": len(kinds),
        "control_samples": int(ctl.sum()),
        "hold_samples": int((kinds == "hold").sum()),
        "missed_samples": missed,
        "period_ms": percentiles_ms(periods),
        "period_jitter_ms": percentiles_ms(jit),
        "telemetry_to_setpoint_ms": percentiles_ms(lat),
        "vehicle_time_span_s": float(tv[-1] - tv[0]) if tv.size else None,
        "clock_rate": float(np.median(rates)) if rates.size else None,
    }


def link_doc(link: Link) -> dict[str, Any]:
    """The link's statistics, implausible telemetry and any heartbeat conflict."""
    doc: dict[str, Any] = dict(link.stats.as_dict())
    doc["implausible"] = dict(link.implausible)
    if link.conflict is not None:
        doc["conflict"] = link.conflict
    return doc


def write_outputs(
    result: FlightResult,
    sc: Scenario,
    samples: dict[str, Any],
    log_dir: str | None,
    json_path: str | None,
    tlog_path: str | None = None,
) -> None:
    """Write the log files (``log_dir``) and the JSON summary (``json_path``); their paths (and
    the link's ``tlog_path``) go into ``result.files``."""
    if result.log is not None and log_dir:
        d = Path(log_dir)
        d.mkdir(parents=True, exist_ok=True)
        base = d / f"{sc.name}-flight"
        result.files["npz"] = str(result.log.save(base.with_suffix(".npz")))
        result.files["csv"] = str(result.log.save_csv(base.with_suffix(".csv")))
        arrays: dict[str, Any] = {k: np.asarray(v) for k, v in samples.items()}
        np.savez_compressed(d / f"{sc.name}-flight-bridge.npz", **arrays)
        result.files["bridge_npz"] = str(d / f"{sc.name}-flight-bridge.npz")
    if tlog_path is not None:
        result.files["tlog"] = tlog_path
    if json_path:
        doc = {
            "scenario": sc.to_mapping(),
            "controller": sc.controller_mapping(),
            "metrics": result.metrics,
            "files": sorted(result.files.values()),
            "flight": result.summary(),
        }
        p = Path(json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(json_safe(doc), indent=2) + "\n")
        result.files["json"] = str(p)


def build_result(flight: Flight, code: int, message: str) -> FlightResult:
    """The flight's result (log, metrics, loop and link statistics), the files written, the
    link closed."""
    rec = flight.recorder
    log = rec.finish() if rec is not None and len(rec) else None
    d = flight.session.dialect.name if flight.session is not None else None
    result = FlightResult(code, message, log, dialect=d)
    if log is not None:
        result.metrics = compute_metrics(log)
    result.loop = loop_stats(flight.samples, flight.sc.dt_s)
    missed = int(result.loop.get("missed_samples") or 0)
    if missed:
        total = missed + int(result.loop.get("samples") or 0)
        note = host_note(flight.clock_rate(), flight.sc.dt_s)
        result.loop["missed_note"] = note
        flight.console.write(
            f"[fly] WARNING: missed {missed} of {total} control samples "
            f"({100.0 * missed / max(1, total):.0f} %): {note}\n"
        )
    result.fence = flight.fence.report
    result.landing = flight.landing
    link = flight.link
    if link is not None:
        result.link = link_doc(link)
        if link.stats.rx_implausible:
            flight.notice(link.implausible_text())
    tlog = str(link.tlog.path) if link is not None and link.tlog is not None else None
    o = flight.opts
    write_outputs(result, flight.sc, flight.samples, o.log_dir, o.json_path, tlog)
    if rec is not None:
        rec.discard_journal()  # the log is complete in memory (result.log) and on disk
    if link is not None:
        link.close()
    return result
