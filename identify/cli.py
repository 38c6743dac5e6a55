"""``rti-nmpc identify``: fit each axis' gain K, time constant tau and delay (SPEC section 1).

Two sources, one fit:

* ``--log FILE``: a MAVLink ``.tlog`` (ours or any GCS's), an autopilot's onboard log
  (ArduPilot DataFlash ``.bin``: :mod:`identify.dataflash`; PX4 ULog ``.ulg``:
  :mod:`identify.ulog`) or our ``.npz`` / ``.csv`` log (:mod:`identify.logs`
  reads and resamples it);
* ``--connect URL``: fly a short, bounded excitation first (:mod:`identify.excite`), record it to
  a ``.tlog`` and fit that.

The fit (:mod:`identify.fit`) is output-error least squares of the first-order model with a
pure delay per axis. Every requested axis (``--axes``, default all four) must pass the
excitation and quality checks, or nothing is written (exit 2, one line saying which axis and
why). Each identified axis gets its K, tau and dead time (``delay_s``, ms; the controller
compensates it); axes not requested keep the ``--vehicle`` values (all three). The vehicle file
is the format every other command reads (``rti-nmpc fly --vehicle FILE``, a scenario's
``vehicle = "FILE"``). ``--connect`` keeps the flight's ``.tlog`` next to ``--out`` (or at
``--tlog``); without either it is temporary, removed after a fit, and never named.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bridge._simapi import HelpFormatter, check_output_file
from bridge.cli import add_link_arguments, link_options
from identify.fit import AXES, UNITS, AxisFit, FitSettings, IdentifyError, UniformData, fit_all
from sim.cliargs import nonneg_float, positive_float

EXIT_OK = 0
EXIT_REFUSED = 2

EPILOG = """exit codes:
  0    identified; the vehicle file was written (with --out)
  2    bad command line, unreadable log, or an axis refused (too little excitation, poor fit:
       R^2 < --min-r2, structured residuals, delay at --max-delay)
  1, 3, 4, 5, 8, 129, 130, 143   --connect: the flight's codes, as 'rti-nmpc fly' (3: someone
       else took control, 4: no heartbeat / link lost, 5: the vehicle refused, 8: two sources
       claim to be the vehicle, 129/130/143: SIGHUP/Ctrl-C/SIGTERM; held, then landed)
  6    --connect: the excitation was aborted (left the box, stale telemetry): held, then landed

examples:
  rti-nmpc identify --log flight.tlog --out my-quad.toml
  rti-nmpc identify --log flight.tlog --axes u,v --delay 0.3
  rti-nmpc identify --log 00000042.BIN --axes u,v,w --out my-quad.toml   (ArduPilot SD card)
  rti-nmpc identify --log log_7_2025-7-1-10-00-00.ulg --out my-quad.toml (PX4 SD card)
  rti-nmpc identify --connect tcp:127.0.0.1:5760 --out my-quad.toml      (ArduCopter SITL)
  rti-nmpc identify --connect udpin:127.0.0.1:14540 --out my-quad.toml   (PX4 offboard link)
  rti-nmpc fly --connect tcp:127.0.0.1:5760 --scenario circle --vehicle my-quad.toml
"""


def _nonneg_seconds(text: str) -> float:
    """argparse type: seconds >= 0 (inf allowed: never refuse)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if math.isnan(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give seconds >= 0")
    return v


def _unit(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number in [0, 1]") from None
    if not (0.0 <= v <= 1.0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a number in [0, 1]")
    return v


def parse_axes(text: str) -> tuple[str, ...]:
    """``u,v,w,r`` (any subset, any order, commas or none) -> axes in the order u, v, w, r."""
    raw = [a.strip().lower() for a in text.replace(" ", ",").split(",") if a.strip()]
    if len(raw) == 1 and len(raw[0]) > 1 and set(raw[0]) <= set(AXES):
        raw = list(raw[0])
    bad = [a for a in raw if a not in AXES]
    if bad or not raw:
        raise argparse.ArgumentTypeError(
            f"--axes {text!r}: give some of u, v, w, r separated by commas (e.g. u,v)"
        )
    return tuple(a for a in AXES if a in raw)


def parse_four(text: str, what: str) -> tuple[float, float, float, float]:
    """One positive number (all axes) or four (u, v, w, r)."""
    try:
        vals = [float(x) for x in text.replace(" ", ",").split(",") if x.strip()]
    except ValueError:
        vals = []
    if len(vals) == 1:
        vals = vals * 4
    if len(vals) != 4 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(
            f"{what} {text!r}: give one number > 0 or four (u, v, w, r) separated by commas"
        )
    return (vals[0], vals[1], vals[2], vals[3])


def parse_delay(text: str) -> float | None:
    if text.strip().lower() == "auto":
        return None
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"--delay {text!r}: give 'auto' or seconds >= 0")
    return v


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``identify``."""
    p = subparsers.add_parser(
        "identify",
        help="identify K/tau/delay per axis from a flight log or a guided step test",
        description="Fit the first-order velocity-command model of SPEC section 1 "
        "(v_dot = (-v + K u(t - delay)) / tau per body axis u, v, w, r) to a flight: a MAVLink "
        ".tlog (ours or any ground station's), an onboard log (DataFlash .bin, ULog .ulg) or "
        "our .npz/.csv log (--log), or a short bounded "
        "excitation flown now (--connect). Reports K, tau, delay, R^2, residual RMS and the data "
        "used per axis; writes a vehicle TOML that every other command reads.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.add_argument("log_positional", nargs="?", metavar="LOG", help="same as --log")
    src = p.add_argument_group("source (one of)")
    src.add_argument(
        "--log",
        default=None,
        metavar="FILE",
        help="a .tlog (MAVLink telemetry log), an onboard log (ArduPilot DataFlash .bin, PX4 "
        "ULog .ulg) or our .npz/.csv flight/simulation log",
    )
    src.add_argument(
        "--connect",
        default=None,
        metavar="URL",
        help="fly the excitation against this MAVLink endpoint (as 'rti-nmpc fly --connect')",
    )
    fit = p.add_argument_group("fit")
    fit.add_argument(
        "--axes",
        type=parse_axes,
        default=AXES,
        metavar="u,v,w,r",
        help="axes to identify (default all); the others keep the --vehicle values",
    )
    fit.add_argument(
        "--delay",
        type=parse_delay,
        default=None,
        metavar="auto|S",
        help="pure delay: 'auto' searches 0..--max-delay per axis (default), or fix it, s",
    )
    fit.add_argument(
        "--max-delay",
        type=nonneg_float,
        default=1.0,
        metavar="S",
        help="longest delay searched, s (default 1)",
    )
    fit.add_argument(
        "--vehicle",
        default="m100",
        metavar="NAME|PATH",
        help="base vehicle: its input_scale converts setpoints to the normalized input, and the "
        "axes not identified keep its K/tau (default m100)",
    )
    fit.add_argument(
        "--input-scale",
        type=lambda s: parse_four(s, "--input-scale"),
        default=None,
        metavar="S[,S,S,S]",
        help="physical setpoint per unit of normalized input (m/s, m/s, m/s, rad/s); "
        "default: the --vehicle's (m100: 1)",
    )
    fit.add_argument(
        "--dt",
        type=positive_float,
        default=None,
        metavar="S",
        help="grid period, s (default: the "
        "telemetry period of a .tlog, the sample period of an .npz/.csv)",
    )
    fit.add_argument(
        "--min-command-std",
        type=nonneg_float,
        default=0.05,
        metavar="X",
        help="refuse an axis whose setpoint std is below this, m/s or rad/s (default 0.05)",
    )
    fit.add_argument(
        "--min-response-std",
        type=nonneg_float,
        default=0.02,
        metavar="X",
        help="refuse an axis whose measured std is below this (default 0.02)",
    )
    fit.add_argument(
        "--min-samples",
        type=int,
        default=50,
        metavar="N",
        help="refuse an axis with fewer usable samples (default 50)",
    )
    fit.add_argument(
        "--min-r2",
        type=_unit,
        default=0.8,
        metavar="X",
        help="refuse a fit below this R^2 (default 0.8)",
    )
    fit.add_argument(
        "--max-shift",
        type=_nonneg_seconds,
        default=0.02,
        metavar="S",
        help="refuse a fit whose residuals are the fitted response shifted in time by more "
        "than S seconds (the response visibly lags or leads the fit; default 0.02; inf: "
        "never)",
    )
    out = p.add_argument_group("output")
    out.add_argument("--out", default=None, metavar="VEHICLE.toml", help="write the vehicle here")
    out.add_argument("--name", default="identified", help="name of the written vehicle")
    out.add_argument(
        "--json",
        dest="json_path",
        default=None,
        metavar="PATH",
        help="write the report as JSON (also when an axis is refused)",
    )
    out.add_argument(
        "--plot",
        default=None,
        metavar="PATH.png",
        help="plot measured vs fitted response per axis (needs matplotlib)",
    )
    lg = p.add_argument_group("--log options")
    lg.add_argument(
        "--target-system",
        type=int,
        default=None,
        metavar="ID",
        help="the vehicle's system id (a .tlog with several vehicles; --connect: as fly)",
    )
    lg.add_argument(
        "--telemetry",
        choices=("auto", "position", "odometry"),
        default="auto",
        help="measured velocities from LOCAL_POSITION_NED + ATTITUDE or ODOMETRY "
        "(default auto; --connect: position unless odometry)",
    )
    lg.add_argument(
        "--setpoints",
        choices=("auto", "sent", "reported"),
        default="auto",
        help="commands from SET_POSITION_TARGET_LOCAL_NED sent to the vehicle or its "
        "POSITION_TARGET_LOCAL_NED reports (default auto: sent if any); .bin: GUIP or "
        "'reported' PSCx.DV + RATE.YDes; .ulg: trajectory_setpoint or 'reported' "
        "vehicle_local_position_setpoint + vehicle_rates_setpoint",
    )
    lg.add_argument(
        "--start",
        type=nonneg_float,
        default=None,
        metavar="S",
        help="use the log from S seconds after its first measurement",
    )
    lg.add_argument(
        "--end", type=positive_float, default=None, metavar="S", help="... up to S seconds"
    )
    ex = p.add_argument_group("--connect options (the excitation flight)")
    ex.add_argument(
        "--amplitude",
        type=lambda s: parse_four(s, "--amplitude"),
        default=(0.5, 0.5, 0.5, 0.5),
        metavar="A[,A,A,A]",
        help="step size, physical: m/s for u, v, w and rad/s for r (default 0.5)",
    )
    ex.add_argument(
        "--box",
        type=positive_float,
        default=None,
        metavar="M",
        help="abort (hold, land) if the vehicle gets farther than M metres from where the "
        "excitation started on any axis; u/v/w steps are shortened to move at most 60 %% of "
        "it (default by autopilot: 3 on ArduPilot, 8 on PX4, whose position estimate wanders "
        "by metres during the test)",
    )
    ex.add_argument(
        "--altitude",
        type=positive_float,
        default=None,
        metavar="M",
        help="take-off / hover altitude above home, m (default by autopilot: 4 on ArduPilot, "
        "9 on PX4, at least box + 1; altitude - box must stay above 0.5 m)",
    )
    ex.add_argument(
        "--step", type=positive_float, default=3.0, metavar="S", help="step duration, s (default 3)"
    )
    ex.add_argument(
        "--hold",
        dest="hold_s",
        type=positive_float,
        default=2.0,
        metavar="S",
        help="zero setpoint after each step, s (default 2)",
    )
    ex.add_argument(
        "--tlog",
        default=None,
        metavar="PATH",
        help="keep the flight's .tlog here (default: next to --out, e.g. my-quad.tlog; "
        "without --out a temporary file, kept only on failure)",
    )
    ex.add_argument(
        "--log-dir",
        default=None,
        metavar="DIR",
        help="also write the flight's per-sample log (.npz/.csv) and .tlog here",
    )
    same = "as 'rti-nmpc fly'"
    ex.add_argument(
        "--frame",
        choices=("local", "body", "body-offset"),
        default="local",
        help=f"setpoint frame: LOCAL_NED (default), BODY_NED, BODY_OFFSET_NED ({same})",
    )
    ex.add_argument(
        "--on-exit",
        choices=("land", "loiter"),
        default="land",
        help="after the excitation (or an abort) and a 1 s zero-velocity hold (default land)",
    )
    add_link_arguments(
        ex, stale_help="telemetry older than this (vehicle s) aborts the excitation (default 0.25)"
    )
    ex.add_argument("--quiet", action="store_true", help="only warnings and errors from the flight")
    p.set_defaults(func=run)
    return p


# -- report ------------------------------------------------------------------------------------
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
    elif i.get("kind") in ("dataflash", "ulog"):  # onboard logs (identify.dataflash/_ulog)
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


def _plot(path: str, data: UniformData, fits: list[AxisFit]) -> str | None:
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


def _error(msg: object) -> int:
    print(f"rti-nmpc identify: error: {' '.join(str(msg).split())}", file=sys.stderr)
    return EXIT_REFUSED


# -- the live path -------------------------------------------------------------------------------
def _tlog_path(args: argparse.Namespace) -> tuple[str | None, bool]:
    """Where the flight's .tlog goes, and whether it is a temporary file (removed after a fit).

    ``--tlog PATH`` or ``--log-dir DIR`` (the bridge names it there); else next to ``--out``
    (``my-quad.toml`` -> ``my-quad.tlog``), so the vehicle file's provenance exists; else (no
    output file) a temporary file, removed after a successful fit and never named."""
    if args.tlog is not None or args.log_dir is not None:
        return args.tlog, False
    if args.out is not None:
        out = Path(args.out)
        tlog = out.with_suffix(".tlog")
        return str(tlog if tlog != out else out.with_name(out.name + ".tlog")), False
    return str(Path(tempfile.mkdtemp(prefix="rti-nmpc-identify-")) / "identify-flight.tlog"), True


def plan_for_dialects(
    args: argparse.Namespace, speed: tuple[float, float, float, float]
) -> tuple[Any, Any]:
    """(plan, by_dialect) of the excitation: one plan when --box and --altitude are both given,
    else a plan per autopilot (``--dialect`` or both), chosen once the heartbeat says which
    (defaults: :data:`identify.excite.DIALECT_DEFAULTS`). ValueError if a plan is impossible."""
    from identify.excite import DialectPlan, dialect_defaults, plan_excitation

    names = (args.dialect,) if args.dialect else ("ardupilot", "px4")
    plans: dict[str, Any] = {}
    for name in names:
        box, alt = dialect_defaults(name, args.box, args.altitude)
        try:
            plan, notes = plan_excitation(
                args.axes,
                args.amplitude,
                step_s=args.step,
                hold_s=args.hold_s,
                box_m=box,
                speed_per_setpoint=speed,
            )
        except ValueError as exc:
            if args.box is not None:
                raise
            raise ValueError(f"{exc} (on {name} the default --box is {box:g} m)") from None
        if alt - box < 0.5:
            raise ValueError(
                f"--altitude {alt:g} - --box {box:g} is below 0.5 m"
                + ("" if args.box is not None else f" (the {name} default box)")
                + ": the box must stay above the ground; raise --altitude or shrink --box"
            )
        given = [o for o, v in (("--box", args.box), ("--altitude", args.altitude)) if v]
        why = (
            ""
            if len(given) == 2
            else f"{name} defaults{'; ' + ' and '.join(given) + ' given' if given else ''}"
        )
        plans[name] = DialectPlan(plan, alt, tuple(notes), why)
    first = plans[names[0]]
    if args.box is not None and args.altitude is not None:
        return first, None  # the same everywhere: no choice to make after connecting
    return first, plans


def _fly_excitation(
    args: argparse.Namespace, base: Any, scale: tuple[float, float, float, float]
) -> tuple[int, str | None, Any, bool]:
    """Fly the excitation; (exit code, tlog path, (t_start, t_end) window, tlog is temporary)."""
    from bridge.flight import FlyOptions
    from identify.excite import ExcitationFlight

    speed = tuple(float(k) / float(s) for k, s in zip(base.gain, scale, strict=True))
    first, by_dialect = plan_for_dialects(args, speed)  # type: ignore[arg-type]
    tlog, temp = _tlog_path(args)
    opts = FlyOptions(
        connect=args.connect,
        takeoff_alt_m=first.altitude_m,
        log_dir=args.log_dir,
        tlog_path=tlog,
        frame=args.frame,
        on_exit=args.on_exit,
        telemetry="odometry" if args.telemetry == "odometry" else "position",
        **link_options(args),
    )
    flight = ExcitationFlight(
        opts, first.plan, replace(base, input_scale=scale), by_dialect=by_dialect
    )
    if by_dialect is None:
        for n in first.notes:
            flight.say(n)
    result = flight.run()
    path = result.files.get("tlog")
    if result.exit_code != 0 or flight.t0_vehicle_s is None:
        if path:
            print(
                f"[identify] the flight's .tlog is kept at {path} (fit what it holds with "
                "'rti-nmpc identify --log' and --axes)",
                file=sys.stderr,
            )
        return result.exit_code or 1, path, None, False
    t0 = float(flight.t0_vehicle_s)
    return 0, path, (t0 - 0.5, t0 + flight.plan.duration_s + 1.0), temp


# -- entry point -------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    from identify.logs import load_uniform, read_any, resample
    from rti_nmpc import RtiNmpcError, Vehicle, load_vehicle

    log_path = args.log or args.log_positional
    if args.log and args.log_positional:
        return _error("give the log once (--log FILE or a positional LOG, not both)")
    if (log_path is None) == (args.connect is None):
        return _error("give exactly one source: --log FILE or --connect URL")
    try:  # output paths are checked before the (possibly flown) identification
        for option, value in (("--out", args.out), ("--json", args.json_path)):
            if value:
                check_output_file(value, option)
        if args.plot:
            check_output_file(args.plot, "--plot")
    except ValueError as exc:
        return _error(exc)
    try:
        base = load_vehicle(args.vehicle)
    except (OSError, RtiNmpcError) as exc:
        return _error(f"--vehicle {args.vehicle}: {exc}")
    scale = args.input_scale or base.input_scale
    try:
        settings = FitSettings(
            delay_s=args.delay,
            max_delay_s=args.max_delay,
            min_command_std=args.min_command_std,
            min_response_std=args.min_response_std,
            min_r2=args.min_r2,
            max_shift_s=args.max_shift,
            min_samples=max(5, args.min_samples),
        )
    except ValueError as exc:
        return _error(exc)
    tmp_tlog = None
    tlog: str | None = None
    temp = False
    try:
        if args.connect is not None:
            code, tlog, window, temp = _fly_excitation(args, base, scale)
            if code != 0:
                return int(code)
            if tlog is None:
                return _error("the flight wrote no .tlog to fit")
            tmp_tlog = tlog if temp else None
            rec = read_any(tlog, target_system=args.target_system, telemetry=args.telemetry)
            data = resample(rec, dt=args.dt, window=window)
            if temp:  # removed after the fit: do not name it
                source = "excitation flight (its .tlog not kept: --tlog PATH or --out keeps it)"
                data = replace(data, source=source)
            else:
                near = args.out is not None and Path(tlog).parent == Path(args.out).parent
                source = f"excitation flight ({Path(tlog).name if near else tlog})"
        else:
            window = None
            if args.start is not None or args.end is not None:
                if args.start is not None and args.end is not None and args.end <= args.start:
                    return _error("--end must be after --start")
                window = (args.start, args.end)
            data = load_uniform(
                log_path,
                dt=args.dt,
                window=window,
                target_system=args.target_system,
                telemetry=args.telemetry,
                setpoints=args.setpoints,
            )
            source = Path(log_path).name
    except (IdentifyError, ValueError, OSError, RtiNmpcError) as exc:
        return _error(exc)

    fits = fit_all(data, args.axes, input_scale=scale, settings=settings)
    print(f"[identify] {report_header(data)}")
    for n in data.notes:
        print(f"[identify] note: {n}")
    scale_txt = ", ".join(f"{s:g}" for s in scale)
    print(
        f"[identify] first-order fit per axis (normalized input = setpoint / input_scale "
        f"[{scale_txt}]; K in (m/s or rad/s) per unit):"
    )
    for f in fits:
        print(format_fit(f))
    failed = [f for f in fits if not f.ok]
    veh = None
    if not failed:
        try:
            veh = build_vehicle(fits, base, scale, args.name, source)
        except RtiNmpcError as exc:
            return _error(f"the identified values do not make a vehicle: {exc}")
    doc = {
        "source": data.source,
        "info": data.info,
        "notes": list(data.notes),
        "input_scale": list(scale),
        "axes": [f.as_dict() for f in fits],
        "ok": not failed,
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
    if args.json_path:
        jp = Path(args.json_path)
        jp.parent.mkdir(parents=True, exist_ok=True)
        from bridge._simapi import json_safe

        jp.write_text(json.dumps(json_safe(doc), indent=2, default=_json_default) + "\n")
    if args.plot:
        warn = _plot(args.plot, data, fits)
        if warn:
            print(f"[identify] WARNING: {warn}", file=sys.stderr)
    if failed:
        f = failed[0]
        more = f" (and {len(failed) - 1} more axis/axes)" if len(failed) > 1 else ""
        ok_axes = ",".join(x.axis for x in fits if x.ok)
        hint = f" or identify only {ok_axes} with --axes {ok_axes}" if ok_axes else ""
        if tmp_tlog:
            hint += f"; the flight's .tlog is kept at {tmp_tlog}"
        return _error(
            f"axis {f.axis} refused{more}: {f.reason}; nothing written (fix the data{hint})"
        )
    assert veh is not None
    print(f"[identify] {written_summary(veh, fits, base)}")
    text = veh.to_toml()
    if args.out:
        out = Path(args.out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text)
            back = Vehicle.from_toml(out)
        except (OSError, RtiNmpcError) as exc:
            return _error(f"cannot write {out}: {exc}")
        if back != veh:  # pragma: no cover - to_toml/from_toml are exact
            return _error(f"{out} does not read back as the identified vehicle")
        print(f"[identify] wrote {out}; fly it with: rti-nmpc fly --connect URL --vehicle {out}")
        if args.connect is not None and tlog is not None and not temp:
            print(f"[identify] the excitation flight's .tlog: {tlog}")
    else:
        print("[identify] vehicle (write it with --out FILE):")
        print(text, end="")
    if tmp_tlog:
        _remove_temp(tmp_tlog)
    return EXIT_OK


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        v = o.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _remove_temp(path: str) -> None:
    p = Path(path)
    try:
        p.unlink(missing_ok=True)
        p.parent.rmdir()
    except OSError:
        pass
