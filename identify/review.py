"""``rti-nmpc plot FLIGHT.tlog|.bin|.ulg`` (and our ``.npz``/``.csv`` with ``--review``): the
flight review.

One figure per log: the trajectory (top view, north/east, and the altitude over time), then per
body axis (u forward, v left, w up in m/s; r yaw rate CCW in rad/s) the commanded setpoint and
the measured response, with the flight modes shaded (the mode the setpoints act in, GUIDED /
OFFBOARD, in green). With ``--vehicle FILE`` the vehicle's first-order model (K, tau and dead
time per axis, SPEC section 1) is driven by the logged commands and drawn over the measurement,
with its RMS error per axis in the panel title: the check that an identified vehicle file
describes the flight.

The logs are read by the identification's readers (:mod:`identify.tlog`,
:mod:`identify.simlog`, :mod:`identify.dataflash`, :mod:`identify.ulog`), so the review shows
exactly the commands and measurements the fit uses, on the autopilot's clock; the time axis
counts from the log's first measurement. matplotlib is imported only when drawing.

The front door (``cli.main``) hands :func:`plot_command` to sim's ``plot`` (the simulator
never imports the bridge or identify).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import dialect as dl
from identify.fit import AXES, UNITS, UniformData
from identify.recording import LogError, Recording, resample
from identify.simlog import read_csv, read_npz

Array = NDArray[np.float64]

#: the shading colour of the mode the setpoints act in; other modes get the grey/blue cycle
FLIGHT_MODE_COLOUR = "tab:green"
OTHER_MODE_COLOURS = ("0.80", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink")


@dataclass
class Review:
    """What the review figure shows (times on the autopilot clock, s).

    Attributes:
        pos_t, pos_enu: position track, local ENU m (east, north, up) from the EKF origin.
        modes: (start, end, name) spans of the flight modes.
        flight_mode: the name of the mode the setpoints act in (shaded green).
        data: commanded vs measured per body axis on the identification's grid.
        rec: the identification's recording (raw measurement times).
    """

    source: str
    kind: str
    pos_t: Array
    pos_enu: Array
    modes: list[tuple[float, float, str]]
    flight_mode: str
    data: UniformData
    rec: Recording
    notes: list[str] = field(default_factory=list)


def _spans(changes: list[tuple[float, str]], end: float) -> list[tuple[float, float, str]]:
    """(start, end, name) spans from sorted (time, name) changes."""
    out: list[tuple[float, float, str]] = []
    for i, (t, name) in enumerate(changes):
        t1 = changes[i + 1][0] if i + 1 < len(changes) else end
        if out and out[-1][2] == name:
            out[-1] = (out[-1][0], t1, name)
        elif t1 > t:
            out.append((t, t1, name))
    return out


def _last_time(rec: Recording) -> float:
    ts = [float(np.max(m[0])) for m in rec.meas if m[0].size]
    return max(ts) if ts else 0.0


def _commands_or_reported(reader: Any, raw: Any) -> Recording:
    """The recording with the setpoints sent, else the autopilot's own targets."""
    try:
        rec: Recording = reader(raw, setpoints="auto", require_valid=False)
    except LogError as first:
        try:
            rec = reader(raw, setpoints="reported", require_valid=False)
        except LogError:
            raise first from None
        rec.notes.append(f"no setpoints sent ({first}); showing the autopilot's own targets")
    return rec


def review_dataflash(path: str | Path) -> Review:
    """The review of an ArduPilot DataFlash log (``.bin``)."""
    from identify.dataflash import ned_position, recording_from_raw, scan

    raw = scan(path)
    rec = _commands_or_reported(recording_from_raw, raw)
    t, ned = ned_position(raw)
    enu = np.column_stack([ned[:, 1], ned[:, 0], -ned[:, 2]]) if t.size else np.zeros((0, 3))
    d = dl.ARDUPILOT
    modes = _spans([(m[0], d.mode_name(m[1])) for m in sorted(raw.modes)], raw.last_s)
    return Review(
        str(path), "dataflash", t, enu, modes, d.mode_name(d.flight_mode), resample(rec), rec
    )


def review_ulog(path: str | Path) -> Review:
    """The review of a PX4 ULog (``.ulg``)."""
    from identify.ulog import nav_state_name, recording_from_raw, scan

    raw = scan(path)
    rec = _commands_or_reported(recording_from_raw, raw)
    if raw.has("vehicle_local_position", "x", "y", "z"):
        lp = raw.topics["vehicle_local_position"]
        t = lp["t"]
        enu = np.column_stack([lp["y"], lp["x"], -lp["z"]])
    else:
        t, enu = np.zeros(0), np.zeros((0, 3))
    modes: list[tuple[float, float, str]] = []
    if raw.has("vehicle_status", "nav_state"):
        st = raw.topics["vehicle_status"]
        modes = _spans(
            [
                (float(a), nav_state_name(int(b)))
                for a, b in zip(st["t"], st["nav_state"], strict=True)
            ],
            _last_time(rec),
        )
    return Review(str(path), "ulog", t, enu, modes, "OFFBOARD", resample(rec), rec)


def review_tlog(path: str | Path, target_system: int | None = None) -> Review:
    """The review of a MAVLink telemetry log (``.tlog``): positions and heartbeat modes."""
    from bridge.mavlink_io import mavutil_v2
    from identify.tlog import read_tlog

    rec = read_tlog(path, target_system=target_system)
    sysid = rec.info.get("vehicle_system")
    ap = rec.info.get("autopilot")
    d = dl.DIALECTS.get(str(ap)) if ap else None
    mavutil = mavutil_v2()
    conn = mavutil.mavlogfile(str(path), robust_parsing=True)
    lpn: list[tuple[float, float, float, float, float]] = []
    hbs: list[tuple[float, int, bool]] = []
    try:
        for _ in range(50_000_000):
            try:
                m = conn.recv_msg()
            except Exception:  # a corrupt frame must not end the review
                continue
            if m is None:
                break
            mt = m.get_type()
            if m.get_srcSystem() != sysid:
                continue
            w = float(getattr(m, "_timestamp", math.nan))
            if mt == "LOCAL_POSITION_NED":
                lpn.append((w, m.time_boot_ms * 1e-3, m.x, m.y, m.z))
            elif mt == "HEARTBEAT" and dl.is_vehicle_heartbeat(m.type, m.autopilot):
                hbs.append(
                    (w, int(m.custom_mode), bool(m.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED))
                )
    finally:
        conn.close()
    a = np.array(lpn, dtype=float).reshape(-1, 5)
    t = a[:, 1]
    enu = np.column_stack([a[:, 3], a[:, 2], -a[:, 4]])
    modes: list[tuple[float, float, str]] = []
    if hbs and a.shape[0] >= 2:  # heartbeats carry no boot time: mapped through the telemetry
        tv = np.interp([h[0] for h in hbs], a[:, 0], a[:, 1])
        names = [
            (d.mode_name(h[1]) if d is not None else f"mode {h[1]}")
            + ("" if h[2] else " (disarmed)")
            for h in hbs
        ]
        modes = _spans(list(zip(tv.tolist(), names, strict=True)), _last_time(rec))
    flight = d.mode_name(d.flight_mode) if d is not None else "armed"
    return Review(str(path), "tlog", t, enu, modes, flight, resample(rec), rec)


def review_ours(path: str | Path) -> Review:
    """Our .npz (positions, reference, fallbacks) or .csv (commands and measurements only)."""
    p = Path(path)
    if p.suffix.lower() == ".npz":
        from sim.log import SimLog

        rec = read_npz(p)
        log = SimLog.load(p)
        t = np.asarray(log.t, dtype=float)
        enu = np.asarray(log.measured[:, 0:3], dtype=float)
        labels = [str(f) or "tracking" for f in log.fallback]
        modes = _spans(list(zip(t.tolist(), labels, strict=True)), float(t[-1]) if t.size else 0.0)
    else:
        rec = read_csv(p)
        t, enu, modes = np.zeros(0), np.zeros((0, 3)), []
    return Review(str(p), rec.kind, t, enu, modes, "tracking", resample(rec), rec)


def load_review(path: str | Path, target_system: int | None = None) -> Review:
    """The review of one log, by its suffix (or first bytes for an onboard log)."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    suffix = p.suffix.lower()
    with p.open("rb") as fh:
        head = fh.read(8)
    if suffix == ".bin" or head[:2] == b"\xa3\x95":
        return review_dataflash(p)
    if suffix == ".ulg" or head[:7] == b"ULog\x01\x12\x35":
        return review_ulog(p)
    if suffix in (".npz", ".csv"):
        return review_ours(p)
    return review_tlog(p, target_system)


# -- the model's response ----------------------------------------------------------------------
def model_response(
    data: UniformData, axis: int, gain: float, tau_s: float, delay_s: float, scale: float
) -> Array:
    """The first-order model with dead time driven by the logged command (exact zero-order-hold
    discretization, :mod:`identify.fit`), restarted from the measurement at the start of
    each stretch with a command; NaN elsewhere."""
    u = data.command[:, axis] / scale
    y = data.measured[:, axis]
    n = u.size
    out = np.full(n, np.nan)
    dt = data.dt
    m = math.floor(delay_s / dt + 1e-9)
    f = delay_s / dt - m
    a = math.exp(-dt / tau_s)
    a1 = math.exp(-(1.0 - f) * dt / tau_s)
    c1, c2 = gain * (1.0 - a1), gain * (a1 - a)
    ok = np.isfinite(u)
    k = 0
    while k < n:
        if not ok[k]:
            k += 1
            continue
        s0 = k
        while k < n and ok[k]:
            k += 1
        v = float(y[s0]) if math.isfinite(y[s0]) else 0.0
        out[s0] = v
        for j in range(s0, k - 1):
            i1, i2 = j - m, j - m - 1
            u1 = u[i1] if i1 >= s0 else u[s0]
            u2 = u[i2] if i2 >= s0 else u[s0]
            v = a * v + c1 * u1 + c2 * u2
            out[j + 1] = v
    return out


# -- drawing -----------------------------------------------------------------------------------
def _mode_colours(rv: Review) -> dict[str, Any]:
    """A shading colour per flight mode: green for the one the setpoints act in."""
    colours: dict[str, Any] = {}
    for _, _, name in rv.modes:
        if name not in colours:
            colours[name] = (
                FLIGHT_MODE_COLOUR
                if name == rv.flight_mode
                else OTHER_MODE_COLOURS[(len(colours)) % len(OTHER_MODE_COLOURS)]
            )
    return colours


def _shade(ax: Any, rv: Review, colours: dict[str, Any], t_ref: float) -> None:
    for a, b, name in rv.modes:
        ax.axvspan(a - t_ref, b - t_ref, color=colours[name], alpha=0.15, lw=0)


def _draw_trajectory(
    ax_xy: Any, ax_alt: Any, rv: Review, colours: dict[str, Any], t_ref: float
) -> None:
    """The top view (east/north, m; in the flight mode in green) and the altitude (m) over
    time (s from ``t_ref``)."""
    if rv.pos_t.size:
        in_mode = np.zeros(rv.pos_t.size, dtype=bool)
        for a, b, name in rv.modes:
            if name == rv.flight_mode:
                in_mode |= (rv.pos_t >= a) & (rv.pos_t < b)
        ax_xy.plot(rv.pos_enu[:, 0], rv.pos_enu[:, 1], color="0.6", lw=0.8, label="whole log")
        ax_xy.plot(
            np.where(in_mode, rv.pos_enu[:, 0], np.nan),
            np.where(in_mode, rv.pos_enu[:, 1], np.nan),
            color=FLIGHT_MODE_COLOUR,
            lw=1.4,
            label=rv.flight_mode,
        )
        ax_xy.plot(rv.pos_enu[0, 0], rv.pos_enu[0, 1], "k^", ms=6, label="start")
        ax_xy.set_aspect("equal", adjustable="datalim")
        ax_xy.legend(fontsize=7, loc="best")
        _shade(ax_alt, rv, colours, t_ref)
        ax_alt.plot(rv.pos_t - t_ref, rv.pos_enu[:, 2], color="k", lw=1.0)
    else:
        ax_xy.text(0.5, 0.5, "no position in the log", ha="center", va="center")
    ax_xy.set_xlabel("east [m]")
    ax_xy.set_ylabel("north [m]")
    ax_xy.set_title("trajectory (top view)", fontsize=9)
    ax_xy.grid(alpha=0.3)
    ax_alt.set_ylabel("up [m]")
    ax_alt.set_title("altitude above the origin", fontsize=9)
    ax_alt.grid(alpha=0.3)


_AXIS_TITLES = ("u forward", "v left", "w up", "r yaw rate (CCW)")


def _draw_axis(ax: Any, i: int, rv: Review, t_ref: float, vehicle: Any | None) -> str | None:
    """Body axis ``i``: measured, commanded and (with ``vehicle``) the model's response; the
    model's summary line, or None."""
    data = rv.data
    tg = data.t - t_ref
    mt, my = rv.rec.meas[i]
    if mt.size:
        ax.plot(mt - t_ref, my, color="k", lw=0.8, label="measured")
    ax.step(tg, data.command[:, i], where="post", color="tab:red", lw=1.0, label="commanded")
    title = _AXIS_TITLES[i]
    line = None
    if vehicle is not None and np.isfinite(data.command[:, i]).any():
        delays = tuple(getattr(vehicle, "delays", (0.0,) * 4))
        sim = model_response(
            data,
            i,
            float(vehicle.gain[i]),
            float(vehicle.tau_s[i]),
            float(delays[i]),
            float(vehicle.input_scale[i]),
        )
        err = sim - data.measured[:, i]
        ok = np.isfinite(err)
        rms = float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else math.nan
        ax.plot(tg, sim, color="tab:blue", lw=1.1, label=f"model ({vehicle.name})")
        title += (
            f": model K {vehicle.gain[i]:.3g}, tau {vehicle.tau_s[i]:.3g} s, delay "
            f"{delays[i]:.3f} s; rms error {rms:.3g} {UNITS[i]}"
        )
        line = f"{AXES[i]}: model rms error {rms:.3g} {UNITS[i]} over {int(ok.sum())} samples"
    ax.set_title(title, fontsize=9)
    ax.set_ylabel(UNITS[i])
    ax.grid(alpha=0.3)
    return line


def _draw_notes(ax_note: Any, rv: Review, colours: dict[str, Any]) -> None:
    """The flight modes' legend and what the commands and measurements are (and notes)."""
    from matplotlib.patches import Patch

    handles = [Patch(color=c, alpha=0.3, label=n) for n, c in colours.items()]
    if handles:
        ax_note.legend(
            handles=handles,
            loc="upper left",
            ncol=min(6, len(handles)),
            fontsize=8,
            title="flight modes",
            title_fontsize=8,
            frameon=False,
        )
    text = "\n".join(
        [
            f"commands: {rv.rec.info.get('setpoints', rv.rec.kind)}",
            f"measured: {rv.rec.info.get('telemetry', rv.rec.kind)}",
            *[f"note: {n}" for n in rv.rec.notes[:4]],
        ]
    )
    ax_note.text(0.0, 0.35, text, fontsize=7, va="top", family="monospace", wrap=True)


def draw(rv: Review, out: Path, vehicle: Any | None = None) -> tuple[Path, list[str]]:
    """Draw and save the review figure; returns (path, one summary line per model axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    firsts = [float(np.min(m[0])) for m in rv.rec.meas if m[0].size]
    t_ref = min(firsts) if firsts else float(rv.data.t[0])
    fig = plt.figure(figsize=(11, 15))
    gs = fig.add_gridspec(6, 2, height_ratios=[2.2, 1, 1, 1, 1, 1], hspace=0.45, wspace=0.25)
    ax_xy = fig.add_subplot(gs[0, 0])
    ax_alt = fig.add_subplot(gs[0, 1])
    axes = [fig.add_subplot(gs[i + 1, :]) for i in range(4)]
    ax_note = fig.add_subplot(gs[5, :])
    ax_note.axis("off")
    for ax in axes[1:]:
        ax.sharex(axes[0])
    ax_alt.sharex(axes[0])
    colours = _mode_colours(rv)
    _draw_trajectory(ax_xy, ax_alt, rv, colours, t_ref)
    lines: list[str] = []
    for i, ax in enumerate(axes):
        _shade(ax, rv, colours, t_ref)
        line = _draw_axis(ax, i, rv, t_ref, vehicle)
        if line is not None:
            lines.append(line)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel(f"t [s] from the log's first measurement (autopilot clock {t_ref:.2f} s)")
    _draw_notes(ax_note, rv, colours)
    fig.suptitle(f"flight review: {Path(rv.source).name} ({rv.kind})", fontsize=11)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out, lines


def plot_command(args: argparse.Namespace) -> int:
    """``rti-nmpc plot`` of flight logs (see the module docstring); 0, or raises ValueError /
    OSError (one line, exit 2, in the front door ``cli.main``)."""
    vehicle = None
    if getattr(args, "vehicle", None):
        from rti_nmpc import load_vehicle

        vehicle = load_vehicle(args.vehicle)
    fmt = getattr(args, "format", "png")
    for p in args.logs:
        rv = load_review(p)
        out_dir = Path(args.out) if args.out else Path(p).parent
        name = (args.prefix + "-" if args.prefix else "") + Path(p).stem + f"-review.{fmt}"
        path, lines = draw(rv, out_dir / name, vehicle)
        spans: dict[str, float] = {}
        for a, b, n in rv.modes:
            spans[n] = spans.get(n, 0.0) + (b - a)
        mode_txt = ", ".join(f"{n} {s:.1f} s" for n, s in spans.items())
        print(f"{Path(p).name} ({rv.kind}): {mode_txt or 'no mode information'}")
        for line in lines:
            print(f"  {line}")
        print(f"wrote {path}")
    return 0


__all__ = ["Review", "draw", "load_review", "model_response", "plot_command"]
