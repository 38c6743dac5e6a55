"""Command-line front ends: ``rti-nmpc fly`` and ``rti-nmpc plant``.

``add_subcommands(subparsers)`` registers both on the front door's sub-parsers
(:mod:`cli.main`), each with ``func(args) -> int``; bad input raises
:class:`~rti_nmpc.errors.UsageError` (or another RtiNmpcError / ValueError), which the front
door prints as one line ``rti-nmpc: error: ...`` with exit 2. :func:`add_link_arguments` and
:func:`link_options` are shared with ``rti-nmpc identify --connect``.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from typing import Any

from rti_nmpc.errors import UsageError

from ._simapi import (
    HelpFormatter,
    check_output_dir,
    check_output_file,
    converged_text,
    dead_time_arg,
    nonneg_float,
    num,
    positive_float,
)
from .plant_cli import add_plant_parser, run_plant

EXIT_CODES = """exit codes:
  0    flight complete (held, then landed/loitered as asked)
  1    other error (the message says what to do)
  2    bad command line or scenario file, or the reference path leaves the --fence
       (refused before arming: nothing armed)
  3    the vehicle left GUIDED/OFFBOARD or disarmed (pilot, GCS or failsafe):
       the bridge stopped commanding
  4    no vehicle heartbeat within --heartbeat-timeout, or the link was lost in flight
  5    the vehicle refused (GUIDED/OFFBOARD, arming, take-off) or never became ready
  7    geofence: the measured position or the controller's predicted trajectory left the
       --fence: held zero velocity, then the --on-exit action
  129, 130, 143  ended by SIGHUP, SIGINT (Ctrl-C), SIGTERM (128 + the signal number):
       held, then the --on-exit action, logs written
  8    two sources claim to be the vehicle (heartbeats from one system/component disagree
       about mode/armed): held, then the --on-exit action; use MAVLink 2 signing
"""


__all__ = [
    "EXIT_CODES",
    "add_fly_parser",
    "add_link_arguments",
    "add_plant_parser",
    "add_subcommands",
    "link_options",
    "run_fly",
    "run_plant",
]


def add_subcommands(subparsers: Any) -> None:
    """Register ``fly`` and ``plant`` on the front door's sub-parsers (:mod:`cli.main`)."""
    add_fly_parser(subparsers)
    add_plant_parser(subparsers)


def _fence_spec(text: str) -> str:
    """argparse type: a ``--fence`` SPEC (bridge.fence syntax), checked, kept as text."""
    from .fence import parse_fence_spec

    try:
        parse_fence_spec(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_link_arguments(group: Any, *, stale_help: str | None = None) -> None:
    """The link, timeout and identity options of ``fly``, shared with ``identify --connect``
    (same names, defaults and meaning); :func:`link_options` turns them into FlyOptions."""
    if stale_help is None:
        stale_help = "telemetry older than this (vehicle s) -> zero-velocity hold (default 0.25)"
    group.add_argument(
        "--dialect",
        choices=("ardupilot", "px4"),
        default=None,
        help="force the autopilot rules (default: detected from the heartbeat)",
    )
    group.add_argument(
        "--telemetry-hz",
        type=positive_float,
        default=50.0,
        metavar="HZ",
        help="requested telemetry rate (default 50)",
    )
    group.add_argument(
        "--stale",
        dest="stale_s",
        type=positive_float,
        default=0.25,
        metavar="S",
        help=stale_help,
    )
    group.add_argument(
        "--link-lost",
        dest="link_lost_s",
        type=positive_float,
        default=5.0,
        metavar="S",
        help="no telemetry for this long (vehicle s) -> give up: hold, exit action, exit 4",
    )
    group.add_argument(
        "--heartbeat-timeout",
        type=positive_float,
        default=10.0,
        metavar="S",
        help="wait at most this long (wall s) for the vehicle's heartbeat (default 10)",
    )
    group.add_argument(
        "--ready-timeout",
        type=positive_float,
        default=90.0,
        metavar="S",
        help="wait at most this long (vehicle s) for the EKF / arming (default 90)",
    )
    group.add_argument(
        "--takeoff-timeout",
        type=positive_float,
        default=40.0,
        metavar="S",
        help="wait at most this long (vehicle s) for the take-off altitude (default 40)",
    )
    group.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing key file (32 bytes, 64 hex chars or a passphrase); "
        "signs everything and rejects unsigned messages",
    )
    group.add_argument(
        "--source-system", type=int, default=1, metavar="ID", help="our system id (default 1)"
    )
    group.add_argument(
        "--source-component",
        type=int,
        default=191,
        metavar="ID",
        help="our component id (default 191, MAV_COMP_ID_ONBOARD_COMPUTER)",
    )


def link_options(args: argparse.Namespace) -> dict[str, Any]:
    """FlyOptions keywords of :func:`add_link_arguments`' options (+ ``--target-system``,
    ``--quiet``, which both commands have)."""
    return {
        "dialect": args.dialect,
        "telemetry_hz": args.telemetry_hz,
        "stale_s": args.stale_s,
        "link_lost_s": args.link_lost_s,
        "heartbeat_timeout_s": args.heartbeat_timeout,
        "ready_timeout_s": args.ready_timeout,
        "takeoff_timeout_s": args.takeoff_timeout,
        "signing_key": args.signing_key,
        "source_system": args.source_system,
        "source_component": args.source_component,
        "target_system": args.target_system,
        "quiet": args.quiet,
    }


def add_fly_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``fly``: fly a scenario's controller against a MAVLink vehicle."""
    p = subparsers.add_parser(
        "fly",
        help="fly a scenario's controller against a MAVLink endpoint "
        "(autopilot, SITL or the plant stub)",
        description="Fly the scenario's controller at 10 Hz against a MAVLink vehicle: ArduPilot "
        "(GUIDED) or PX4 (OFFBOARD), detected from its heartbeat. The scenario is flown relative "
        "to the vehicle's pose after take-off (--origin start) or in its local frame "
        "(--origin local).",
        epilog=EXIT_CODES,
        formatter_class=HelpFormatter,
    )
    _add_fly_scenario_arguments(p)
    _add_fly_output_arguments(p)
    _add_fly_safety_arguments(p)
    _add_fly_controller_arguments(p)
    p.add_argument(
        "--telemetry",
        choices=("position", "odometry"),
        default="position",
        help="state from LOCAL_POSITION_NED + ATTITUDE (default) or ODOMETRY",
    )
    add_link_arguments(p)
    p.add_argument(
        "--target-system",
        type=int,
        default=None,
        metavar="ID",
        help="the vehicle's system id (default: the first autopilot heartbeat)",
    )
    p.add_argument("--quiet", action="store_true", help="only warnings and errors")
    p.add_argument(
        "--compare",
        nargs="?",
        const="",
        default=None,
        metavar="SET",
        help="fly the scenario's comparison set (as `rti-nmpc compare`; or the named SET), one "
        "complete flight per variant, and print its table; stops at the first flight that does "
        "not end with exit 0",
    )
    p.set_defaults(func=run_fly)
    return p


def _add_fly_scenario_arguments(p: Any) -> None:
    """``fly``: where to connect, what to fly, how high and how long."""
    p.add_argument(
        "--connect",
        required=True,
        metavar="URL",
        help="pymavlink connection: udpin:127.0.0.1:14550 (listen), udpout:HOST:PORT, "
        "tcp:HOST:PORT, "
        "or a serial device such as /dev/ttyACM0",
    )
    p.add_argument(
        "--scenario",
        default="circle",
        metavar="SCENARIO",
        help="built-in scenario name or scenario TOML path (default: circle)",
    )
    p.add_argument(
        "--takeoff-alt",
        type=positive_float,
        default=None,
        metavar="M",
        help="take-off altitude above home, m "
        "(default: the scenario's start altitude, at least 1 m)",
    )
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="controlled flight time, vehicle seconds (default: the scenario's)",
    )


def _add_fly_output_arguments(p: Any) -> None:
    """``fly``: the output files (--json, --log, --tlog)."""
    p.add_argument(
        "--json",
        dest="json_path",
        default=None,
        metavar="PATH",
        help="write the metrics (same object as 'rti-nmpc sim --json') plus flight statistics",
    )
    p.add_argument(
        "--log",
        dest="log_dir",
        default=None,
        metavar="DIR",
        help="write the per-sample log (.npz, .csv, like the simulator) and the .tlog here",
    )
    p.add_argument(
        "--tlog",
        dest="tlog_path",
        default=None,
        metavar="PATH",
        help="record all MAVLink traffic to this .tlog "
        "(default with --log: DIR/<scenario>-flight.tlog)",
    )


def _add_fly_safety_arguments(p: Any) -> None:
    """``fly``: setpoint frame, exit action, geofence, hold, landing wait, origin."""
    p.add_argument(
        "--frame",
        choices=("local", "body", "body-offset"),
        default="local",
        help="setpoint frame: MAV_FRAME_LOCAL_NED (default), BODY_NED or BODY_OFFSET_NED",
    )
    p.add_argument(
        "--on-exit",
        choices=("land", "loiter"),
        default="land",
        help="after the run (or Ctrl-C) and a zero-velocity hold: LAND or LOITER/Hold "
        "(default: land)",
    )
    fence = p.add_mutually_exclusive_group()
    fence.add_argument(
        "--fence",
        type=_fence_spec,
        default=None,
        metavar="SPEC",
        help="geofence around the start point (always on; default: the reference path's "
        "bounding box + 1 m, altitude from the path and --takeoff-alt, 0.5 m below, 1 m above). "
        "SPEC parts, space- or ';'-separated, each optional (the rest derived): box:H, "
        "box:HX,HY or box:X0..X1,Y0..Y1 (m along the scenario axes from the start point), "
        "radius:R, alt:MIN..MAX (m above home), margin:M. The path leaving it is refused "
        "before arming (exit 2); leaving it in flight (measured or predicted) holds, then "
        "--on-exit (exit 7)",
    )
    fence.add_argument(
        "--no-fence", action="store_true", help="fly without the geofence (not recommended)"
    )
    p.add_argument(
        "--hold",
        dest="hold_s",
        type=nonneg_float,
        default=1.0,
        metavar="S",
        help="zero-velocity hold before the exit action, s (default 1)",
    )
    p.add_argument(
        "--land-timeout",
        dest="land_timeout_s",
        type=nonneg_float,
        default=60.0,
        metavar="S",
        help="after LAND: wait at most this long (vehicle s) for touchdown and disarm and report "
        "them (0: exit at once; default 60); the exit code stays the flight's",
    )
    p.add_argument(
        "--origin",
        choices=("start", "local"),
        default="start",
        help="start: the scenario's initial pose is where the vehicle is when control starts "
        "(default); local: scenario coordinates are the vehicle's local ENU frame",
    )


def _add_fly_controller_arguments(p: Any) -> None:
    """``fly``: the controller (kind, horizon, vehicle model, weights, dead time)."""
    p.add_argument(
        "--controller",
        choices=("nmpc", "sqp", "lbsc"),
        default=None,
        help="override the scenario's controller",
    )
    p.add_argument(
        "--horizon", type=int, default=None, metavar="N", help="override the NMPC horizon"
    )
    p.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|PATH",
        help="the controller's vehicle model (e.g. arducopter-sitl or a file written by "
        "`rti-nmpc identify`); its input_scale maps the normalized input to m/s and rad/s, its "
        "delay_s is the dead time the controller compensates",
    )
    p.add_argument(
        "--profile",
        choices=("auto", "autopilot", "paper", "scenario"),
        default="auto",
        help="controller weights: autopilot (R = 10 I, robust to a dead time known to tens of "
        "ms), paper (SPEC 4), scenario (the file's); auto (default): autopilot when the "
        "controller compensates a dead time, else the scenario's",
    )
    p.add_argument(
        "--dead-time",
        type=dead_time_arg,
        default=None,
        metavar="auto|off|S",
        help="dead-time compensation: auto (the vehicle's delay_s; the default), off, or seconds",
    )


def _run_fly_compare(opts: Any, set_name: str | None) -> int:
    """``fly --compare``: every variant of the comparison set, then the table."""
    from .flycompare import fly_compare

    res = fly_compare(opts, set_name, sys.stdout)  # bad input: RtiNmpcError / ValueError
    print(res.table)
    return res.exit_code


def run_fly(args: argparse.Namespace) -> int:
    """``rti-nmpc fly``: the exit code of the flight (bad input: UsageError, exit 2)."""
    from .flight import Flight, FlyOptions

    opts = FlyOptions(
        connect=args.connect,
        scenario=args.scenario,
        takeoff_alt_m=args.takeoff_alt,
        duration_s=args.duration,
        json_path=args.json_path,
        log_dir=args.log_dir,
        tlog_path=args.tlog_path,
        frame=args.frame,
        on_exit=args.on_exit,
        hold_s=args.hold_s,
        land_timeout_s=args.land_timeout_s,
        origin=args.origin,
        controller=args.controller,
        horizon=args.horizon,
        vehicle=args.vehicle,
        profile=args.profile,
        dead_time=args.dead_time,
        telemetry=args.telemetry,
        fence=args.fence,
        no_fence=args.no_fence,
        **link_options(args),
    )
    try:  # output paths are checked before the flight, not after it
        if args.json_path:
            check_output_file(args.json_path, "--json")
        if args.log_dir:
            check_output_dir(args.log_dir, "--log")
        if args.tlog_path:
            check_output_file(args.tlog_path, "--tlog")
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if args.compare is not None:
        return _run_fly_compare(opts, args.compare or None)
    # a bad scenario, vehicle or --fence raises RtiNmpcError / ValueError: the front door
    # prints it as one line, exit 2
    result = Flight(opts).run()
    if not args.quiet and result.metrics:
        m = result.metrics
        lp = result.loop
        with contextlib.suppress(OSError, ValueError):  # the console may be gone (SIGHUP)
            print(
                f"[fly] rmse_pos = {num(m.get('rmse_pos_m'), 'm')}, "
                f"{converged_text(m.get('converge_time_s'))}, period jitter p50/p99 = "
                f"{num(lp['period_jitter_ms']['p50'])}/{num(lp['period_jitter_ms']['p99'])} ms, "
                f"holds = {lp['hold_samples']}, missed = {lp['missed_samples']}, "
                f"fallbacks = {m.get('fallback_steps')}",
                file=sys.stderr,
            )
    return result.exit_code
