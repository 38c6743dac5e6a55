"""The identification's report: one line per axis, the data's header, the JSON document, the
plot of measured vs fitted response, and the vehicle built from the fits.

``rti-nmpc identify`` (:mod:`identify.cli`) prints and writes these; K is in (m/s or rad/s) per
unit of normalized input, tau and the delay in s.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from identify.fit import AXES, UNITS, AxisFit, UniformData
from sim.metrics import json_safe


def _fmt(x: float, spec: str = ".4g") -> str:
    return format(x, spec) if math.isfinite(x) else "nan"


def format_fit(f: AxisFit) -> str:
    """One line per axis."""
    if not f.ok and not math.isfinite(f.gain):
        return f"  {f.axis}: REFUSED: {f.reason}"

    def sd(v: float) -> str:
        return f" +/- {_fmt(v, '.2g')}" if math.isfinite(v) else ""

    head = "REFUSED: " + f.reason + "; fit was " if not f.ok else ""
    line = (
        f"  {f.axis}: {head}K = {_fmt(f.gain)}{sd(f.gain_sd)}, tau = {_fmt(f.tau_s)}"
        f"{sd(f.tau_sd)} s, delay = {_fmt(f.delay_s, '.3f')} s, R^2 = {_fmt(f.r2, '.4f')}, "
        f"rms = {_fmt(f.rms, '.3g')} {f.unit}; {f.samples} samples over {f.span_s:.1f} s "
        f"({f.segments} stretch{'es' if f.segments != 1 else ''}, t = "
        f"{_fmt(f.t_first_s, '.1f')}..{_fmt(f.t_last_s, '.1f')} s)"
    )
    for n in f.notes:
        line += f"\n     note: {n}"
    return line


def report_header(data: UniformData) -> str:
    """One line on the data: the log, its vehicle/telemetry/setpoints and the grid."""
    i = data.info
    bits = [f"{data.source}"]
    if i.get("kind") == "tlog":
        bits.append(
            f"vehicle sys {i.get('vehicle_system')} ({i.get('autopilot') or 'unknown autopilot'}), "
            f"{i.get('telemetry')} every {1e3 * float(i.get('telemetry_period_s') or 0):.0f} ms, "
            f"{i.get('setpoints_used')} setpoints "
            f"({', '.join(f'{k} x{v}' for k, v in (i.get('setpoint_frames') or {}).items())}), "
            f"vehicle clock x{float(i.get('clock_rate') or 1):.3g}"
        )
    elif i.get("kind") in ("dataflash", "ulog"):  # onboard logs (identify.dataflash/ulog)
        bits.append(
            f"{i.get('kind')} log of {i.get('firmware') or i.get('autopilot')}: "
            f"{i.get('telemetry')} every {1e3 * float(i.get('telemetry_period_s') or 0):.0f} ms, "
            f"{i.get('setpoints_used')} setpoints from {i.get('setpoints')}, autopilot clock"
        )
    else:
        bits.append(f"{i.get('samples')} samples every {i.get('sample_period_s')} s")
    bits.append(
        f"grid {data.dt * 1e3:.4g} ms x {data.t.size}, commanded for "
        f"{float(i.get('commanded_span_s', 0.0)):.1f} s"
    )
    return "; ".join(bits)


def plot_fits(path: str, data: UniformData, fits: list[AxisFit]) -> str | None:
    """Plot measured vs fitted response per axis to ``path``; a warning (no matplotlib) or None."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib is not installed: no plot (pip install 'rti-nmpc[plot]')"
    fig, axs = plt.subplots(len(fits), 1, figsize=(10, 2.4 * len(fits)), sharex=True, squeeze=False)
    t = data.t - data.t[0]
    for ax, f in zip(axs[:, 0], fits, strict=True):
        i = AXES.index(f.axis)
        ax.plot(t, data.measured[:, i], ".", ms=2, color="0.5", label="measured")
        ax.step(t, data.command[:, i], where="post", lw=0.8, color="tab:orange", label="setpoint")
        if f.simulated is not None:
            ax.plot(t, f.simulated, lw=1.2, color="tab:blue", label="first-order fit")
        title = (
            f"{f.axis}: K = {_fmt(f.gain)}, tau = {_fmt(f.tau_s)} s, delay = "
            f"{_fmt(f.delay_s, '.3f')} s, R^2 = {_fmt(f.r2, '.3f')}"
            if math.isfinite(f.gain)
            else f"{f.axis}: {f.reason}"
        )
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(UNITS[i])
        ax.grid(alpha=0.3)
    axs[0, 0].legend(fontsize=8, loc="upper right")
    axs[-1, 0].set_xlabel("t [s] from the start of the grid")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def build_vehicle(
    fits: list[AxisFit], base: Any, input_scale: tuple[float, ...], name: str, source: str
) -> Any:
    """The identified vehicle: fitted axes from ``fits``, the others from ``base``.

    Per fitted axis the vehicle gets K, tau and the fitted dead time (``delay_s``, rounded to
    the millisecond: the controller compensates it, ``NmpcConfig.dead_time = "auto"``); the
    axes not fitted keep the base vehicle's K, tau and delay. ``to_toml`` writes one delay
    when the four are equal, else four (u, v, w, r)."""
    from rti_nmpc import Vehicle

    gain, tau = list(base.gain), list(base.tau_s)
    delay = list(base.delays)
    for f in fits:
        i = AXES.index(f.axis)
        gain[i], tau[i] = float(f.gain), float(f.tau_s)
        if math.isfinite(f.delay_s):
            delay[i] = round(float(f.delay_s), 3)  # the dead time the controller compensates
    kept = [a for a in AXES if a not in {f.axis for f in fits}]
    desc = (
        f"identified from {source}: "
        + ", ".join(
            f"{f.axis} K {f.gain:.4g} tau {f.tau_s:.4g} s delay {f.delay_s:.3f} s R2 {f.r2:.4f}"
            for f in fits
        )
        + (f"; {', '.join(kept)} (K, tau, delay) kept from {base.name}" if kept else "")
    )
    return Vehicle(
        name,
        (gain[0], gain[1], gain[2], gain[3]),
        (tau[0], tau[1], tau[2], tau[3]),
        (input_scale[0], input_scale[1], input_scale[2], input_scale[3]),
        (delay[0], delay[1], delay[2], delay[3]),
        desc,
    )


def written_summary(veh: Any, fits: list[AxisFit], base: Any) -> str:
    """One line: the vehicle's K, tau and dead time per axis and which axes kept the base's."""

    def four(v: tuple[float, ...], spec: str) -> str:
        return "[" + ", ".join(format(x, spec) for x in v) + "]"

    kept = [a for a in AXES if a not in {f.axis for f in fits}]
    return (
        f"vehicle (u, v, w, r): K {four(veh.gain, '.4g')}, tau {four(veh.tau_s, '.4g')} s, "
        f"dead time delay_s {four(veh.delays, '.3f')} s (the controller compensates it)"
        + (f"; {','.join(kept)} kept from {base.name}" if kept else "")
    )


def report_doc(
    data: UniformData, fits: list[AxisFit], scale: tuple[float, ...], veh: Any
) -> dict[str, Any]:
    """The JSON report: the data's source, info and notes, the fit per axis and the vehicle
    (None when an axis was refused)."""
    return {
        "source": data.source,
        "info": data.info,
        "notes": list(data.notes),
        "input_scale": list(scale),
        "axes": [f.as_dict() for f in fits],
        "ok": all(f.ok for f in fits),
        "vehicle": None
        if veh is None
        else {
            "name": veh.name,
            "gain": list(veh.gain),
            "tau_s": list(veh.tau_s),
            "input_scale": list(veh.input_scale),
            "delay_s": list(veh.delays),
        },
    }


def write_json(path: str, doc: dict[str, Any]) -> None:
    """Write the report ``doc`` to ``path`` (NaN -> null, numpy numbers as numbers)."""
    jp = Path(path)
    jp.parent.mkdir(parents=True, exist_ok=True)
    jp.write_text(json.dumps(json_safe(doc), indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        v = o.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


__all__ = [
    "build_vehicle",
    "format_fit",
    "plot_fits",
    "report_doc",
    "report_header",
    "write_json",
    "written_summary",
]
