"""``rti-nmpc identify``: fit each axis' gain K, time constant tau and delay (SPEC section 1).

Two sources, one fit:

* ``--log FILE``: a MAVLink ``.tlog`` (ours or any GCS's), an autopilot's onboard log
  (ArduPilot DataFlash ``.bin``: :mod:`identify.dataflash`; PX4 ULog ``.ulg``:
  :mod:`identify.ulog`) or our ``.npz`` / ``.csv`` log (:mod:`identify.simlog`;
  :mod:`identify.logs` dispatches and resamples);
* ``--connect URL``: fly a short, bounded excitation first (:mod:`identify.connect`,
  :mod:`identify.excite`), record it to a ``.tlog`` and fit that.

The fit (:mod:`identify.fit`) is output-error least squares of the first-order model with a
pure delay per axis. Every requested axis (``--axes``, default all four) must pass the
excitation and quality checks, or nothing is written (exit 2, one line saying which axis and
why). Each identified axis gets its K, tau and dead time (``delay_s``, ms; the controller
compensates it); axes not requested keep the ``--vehicle`` values (all three). The vehicle file
is the format every other command reads (``rti-nmpc fly --vehicle FILE``, a scenario's
``vehicle = "FILE"``). ``--connect`` keeps the flight's ``.tlog`` next to ``--out`` (or at
``--tlog``); without either it is temporary, removed after a fit, and never named. The report
and the vehicle built from the fits: :mod:`identify.report`.

Bad input raises :class:`~rti_nmpc.errors.UsageError`, an unusable log or a refused axis
:class:`~identify.fit.IdentifyError`; the front door (:mod:`cli.main`) prints either as one line
``rti-nmpc: error: ...`` and exits 2.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.cli import add_link_arguments
from identify.fit import AXES, AxisFit, FitSettings, IdentifyError, UniformData, fit_all
from identify.report import (
    build_vehicle,
    format_fit,
    plot_fits,
    report_doc,
    report_header,
    write_json,
    written_summary,
)
from rti_nmpc import RtiNmpcError, Vehicle, load_vehicle
from rti_nmpc.errors import UsageError
from sim.cliargs import nonneg_float, positive_float
from sim.textfmt import HelpFormatter, check_output_file

if TYPE_CHECKING:
    from identify.connect import Flown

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
    """``--delay``: 'auto' (None: searched) or seconds >= 0."""
    if text.strip().lower() == "auto":
        return None
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"--delay {text!r}: give 'auto' or seconds >= 0")
    return v


def add_subcommands(subparsers: Any) -> None:
    """Register ``identify`` (its handler: :func:`run`)."""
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
    _add_source_arguments(p.add_argument_group("source (one of)"))
    _add_fit_arguments(p.add_argument_group("fit"))
    _add_output_arguments(p.add_argument_group("output"))
    _add_log_arguments(p.add_argument_group("--log options"))
    _add_excitation_arguments(p.add_argument_group("--connect options (the excitation flight)"))
    p.set_defaults(func=run)


def _add_source_arguments(src: Any) -> None:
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


def _add_fit_arguments(fit: Any) -> None:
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
    _add_threshold_arguments(fit)


def _add_threshold_arguments(fit: Any) -> None:
    """The acceptance thresholds of the fit (FitSettings)."""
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


def _add_output_arguments(out: Any) -> None:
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


def _add_log_arguments(lg: Any) -> None:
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


def _add_excitation_arguments(ex: Any) -> None:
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


# -- entry point -------------------------------------------------------------------------------
def _log_source(args: argparse.Namespace) -> str | None:
    """The ``--log`` file (or the positional LOG), None with ``--connect``; exactly one."""
    if args.log and args.log_positional:
        raise UsageError("give the log once (--log FILE or a positional LOG, not both)")
    log_path: str | None = args.log or args.log_positional
    if (log_path is None) == (args.connect is None):
        raise UsageError("give exactly one source: --log FILE or --connect URL")
    return log_path


def _check_outputs(args: argparse.Namespace) -> None:
    """The output paths, checked before the (possibly flown) identification."""
    try:
        for option, value in (("--out", args.out), ("--json", args.json_path)):
            if value:
                check_output_file(value, option)
        if args.plot:
            check_output_file(args.plot, "--plot")
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _base_vehicle(args: argparse.Namespace) -> Vehicle:
    try:
        return load_vehicle(args.vehicle)
    except (OSError, RtiNmpcError) as exc:
        raise UsageError(f"--vehicle {args.vehicle}: {exc}") from exc


def _fit_settings(args: argparse.Namespace) -> FitSettings:
    try:
        return FitSettings(
            delay_s=args.delay,
            max_delay_s=args.max_delay,
            min_command_std=args.min_command_std,
            min_response_std=args.min_response_std,
            min_r2=args.min_r2,
            max_shift_s=args.max_shift,
            min_samples=max(5, args.min_samples),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _read_log(args: argparse.Namespace, log_path: str) -> UniformData:
    """The ``--log`` file on the fit's grid, inside ``--start``/``--end`` (s from its first
    measurement)."""
    window = None
    if args.start is not None or args.end is not None:
        if args.start is not None and args.end is not None and args.end <= args.start:
            raise UsageError("--end must be after --start")
        window = (args.start, args.end)
    from identify.logs import load_uniform

    return load_uniform(
        log_path,
        dt=args.dt,
        window=window,
        target_system=args.target_system,
        telemetry=args.telemetry,
        setpoints=args.setpoints,
    )


def _print_report(data: UniformData, fits: list[AxisFit], scale: tuple[float, ...]) -> None:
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


def _refusal(fits: list[AxisFit], kept_tlog: str | None) -> IdentifyError:
    """The one error of the first refused axis (and how many more), with what to do."""
    failed = [f for f in fits if not f.ok]
    f = failed[0]
    more = f" (and {len(failed) - 1} more axis/axes)" if len(failed) > 1 else ""
    ok_axes = ",".join(x.axis for x in fits if x.ok)
    hint = f" or identify only {ok_axes} with --axes {ok_axes}" if ok_axes else ""
    if kept_tlog:
        hint += f"; the flight's .tlog is kept at {kept_tlog}"
    return IdentifyError(
        f"axis {f.axis} refused{more}: {f.reason}; nothing written (fix the data{hint})"
    )


def _write_vehicle(args: argparse.Namespace, veh: Vehicle, flown: Flown | None) -> None:
    """Write ``--out`` (checked to read back as ``veh``), else print the vehicle file."""
    text = veh.to_toml()
    if not args.out:
        print("[identify] vehicle (write it with --out FILE):")
        print(text, end="")
        return
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        back = Vehicle.from_toml(out)
    except (OSError, RtiNmpcError) as exc:
        raise UsageError(f"cannot write {out}: {exc}") from exc
    if back != veh:  # pragma: no cover - to_toml/from_toml are exact
        raise UsageError(f"{out} does not read back as the identified vehicle")
    print(f"[identify] wrote {out}; fly it with: rti-nmpc fly --connect URL --vehicle {out}")
    if flown is not None and not flown.temporary:
        print(f"[identify] the excitation flight's .tlog: {flown.tlog}")


def run(args: argparse.Namespace) -> int:
    """``rti-nmpc identify``: fit, report, write the vehicle; the exit code (0, or the flight's
    with ``--connect``). Bad input raises :class:`UsageError`, a refused axis or an unusable
    log :class:`IdentifyError` (exit 2 through the front door)."""
    log_path = _log_source(args)
    _check_outputs(args)
    base = _base_vehicle(args)
    scale = args.input_scale or base.input_scale
    settings = _fit_settings(args)
    flown: Flown | None = None
    try:
        if log_path is None:
            from identify.connect import fly_and_read

            got = fly_and_read(args, base, scale)
            if isinstance(got, int):
                return got
            flown, data, source = got, got.data, got.source
        else:
            data, source = _read_log(args, log_path), Path(log_path).name
    except (IdentifyError, UsageError):
        raise
    except (ValueError, OSError, RtiNmpcError) as exc:
        raise UsageError(str(exc)) from exc
    tmp_tlog = flown.tlog if flown is not None and flown.temporary else None
    fits = fit_all(data, args.axes, input_scale=scale, settings=settings)
    _print_report(data, fits, scale)
    veh = None
    if all(f.ok for f in fits):
        try:
            veh = build_vehicle(fits, base, scale, args.name, source)
        except RtiNmpcError as exc:
            raise UsageError(f"the identified values do not make a vehicle: {exc}") from exc
    if args.json_path:
        write_json(args.json_path, report_doc(data, fits, scale, veh))
    if args.plot:
        warn = plot_fits(args.plot, data, fits)
        if warn:
            print(f"[identify] WARNING: {warn}", file=sys.stderr)
    if veh is None:
        raise _refusal(fits, tmp_tlog)
    print(f"[identify] {written_summary(veh, fits, base)}")
    _write_vehicle(args, veh, flown)
    if tmp_tlog:
        from identify.connect import remove_temp

        remove_temp(tmp_tlog)
    return EXIT_OK


__all__ = [
    "EXIT_OK",
    "EXIT_REFUSED",
    "add_subcommands",
    "parse_axes",
    "parse_delay",
    "parse_four",
    "run",
]
