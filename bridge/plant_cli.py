"""``rti-nmpc plant``: the SITL-like plant stub (a test double of an autopilot) on a MAVLink
endpoint, registered by :func:`bridge.cli.add_subcommands`. Bad input raises
:class:`~rti_nmpc.errors.UsageError` (the front door: one line, exit 2)."""

from __future__ import annotations

import argparse
import contextlib
import sys
from dataclasses import replace
from typing import Any

from rti_nmpc.errors import UsageError

from ._simapi import nonneg_float, positive_float


def add_plant_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``plant``: the SITL-like plant stub (a test double of an autopilot)."""
    p = subparsers.add_parser(
        "plant",
        help="run the SITL-like plant stub (an autopilot test double) on a MAVLink endpoint",
        description="A test double of an autopilot: the simulator's plant "
        "(SPEC section 1 model with "
        "gain error, gusts, noise) behind MAVLink, behaving like ArduCopter (GUIDED) or PX4 "
        "(OFFBOARD) for what the bridge uses. Not an autopilot. Runs until Ctrl-C (or --duration).",
    )
    p.add_argument(
        "--listen",
        required=True,
        metavar="URL",
        help="udpin:127.0.0.1:14550 (wait for the client there) or udpout:127.0.0.1:14550 "
        "(push to a client listening there, like SITL)",
    )
    p.add_argument(
        "--dialect", choices=("ardupilot", "px4"), default="ardupilot", help="autopilot to imitate"
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="SCENARIO",
        help="take the plant settings (vehicle, gain error, gusts, noise, delay) "
        "from this scenario",
    )
    _add_plant_model_arguments(p)
    _add_plant_run_arguments(p)
    p.set_defaults(func=run_plant)
    return p


def _add_plant_model_arguments(p: Any) -> None:
    """``plant``: the simulated vehicle (model, gain error, gusts, noise, delay, seed)."""
    p.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|PATH",
        help="the plant's nominal vehicle (default m100)",
    )
    p.add_argument(
        "--gain-error",
        type=positive_float,
        default=None,
        metavar="E",
        help="factor on every gain K (1.3 = the paper's 30 %%)",
    )
    p.add_argument(
        "--gust",
        action="append",
        default=None,
        metavar="AXIS:T:D:V",
        help="wind gust (F1) on AXIS (x|y|z) from T s for D s, peak V m/s; repeatable. Times count "
        "from the first obeyed velocity setpoint",
    )
    p.add_argument(
        "--noise",
        type=nonneg_float,
        default=None,
        metavar="STD",
        help="measurement noise std (every state)",
    )
    p.add_argument(
        "--delay",
        type=nonneg_float,
        default=None,
        metavar="S",
        help="response delay (dead time) of the plant, s, every axis (default: the scenario's, "
        "else the --vehicle file's delay_s, per axis)",
    )
    p.add_argument("--seed", type=int, default=None, metavar="K", help="noise seed")


def _add_plant_run_arguments(p: Any) -> None:
    """``plant``: timing, identity, faults and status output of the stub."""
    p.add_argument(
        "--speedup",
        type=positive_float,
        default=1.0,
        metavar="X",
        help="simulated s per wall s (default 1)",
    )
    p.add_argument(
        "--physics-dt",
        type=positive_float,
        default=0.01,
        metavar="S",
        help="tick, s (default 0.01)",
    )
    p.add_argument(
        "--ready-after",
        type=nonneg_float,
        default=2.0,
        metavar="S",
        help="simulated time until the position estimate is ready (default 2)",
    )
    p.add_argument(
        "--sysid", type=int, default=1, metavar="ID", help="the stub's system id (default 1)"
    )
    p.add_argument("--signing-key", default=None, metavar="FILE", help="MAVLink 2 signing key file")
    p.add_argument(
        "--refuse-offboard", action="store_true", help="fault: PX4 always refuses OFFBOARD"
    )
    p.add_argument(
        "--no-message-interval",
        action="store_true",
        help="fault: answer SET_MESSAGE_INTERVAL with UNSUPPORTED (only REQUEST_DATA_STREAM works)",
    )
    p.add_argument(
        "--status-period",
        type=nonneg_float,
        default=1.0,
        metavar="S",
        help="wall seconds between status lines (0: none; default 1)",
    )
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        metavar="S",
        help="stop after S wall seconds",
    )


def run_plant(args: argparse.Namespace) -> int:
    """``rti-nmpc plant``: run the stub until --duration or a signal (bad input: UsageError)."""
    from rti_nmpc import RtiNmpcError, load_vehicle

    from ._simapi import PlantConfig, load_scenario
    from .mavlink_io import BridgeError, load_signing_key
    from .stub import PlantStub, StubConfig, gust_from_text

    try:
        pc = load_scenario(args.scenario).plant if args.scenario else PlantConfig()
        changes: dict[str, Any] = {}
        if args.vehicle:
            changes["vehicle"] = load_vehicle(args.vehicle)
        if args.gain_error is not None:
            changes["gain_error"] = args.gain_error
        if args.gust:
            changes["gusts"] = tuple(gust_from_text(g) for g in args.gust)
        if args.noise is not None:
            changes["noise_std"] = args.noise
        if args.delay is not None:
            changes["delay_s"] = args.delay
        if args.seed is not None:
            changes["seed"] = args.seed
        pc = replace(pc, **changes) if changes else pc
        key = load_signing_key(args.signing_key) if args.signing_key else None
        cfg = StubConfig(
            dialect=args.dialect,
            plant=pc,
            speedup=args.speedup,
            physics_dt_s=args.physics_dt,
            ready_after_s=args.ready_after,
            system_id=args.sysid,
            signing_key=key,
            refuse_offboard=args.refuse_offboard,
            refuse_message_interval=args.no_message_interval,
            status_period_s=args.status_period,
        )
        stub = PlantStub(args.listen, cfg)
    except (RtiNmpcError, ValueError, BridgeError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    print(
        f"[plant] {args.dialect} test double on {args.listen} (sys {args.sysid}), "
        f"x{args.speedup:g} real time; plant: {pc.vehicle.name}, gain error {pc.gain_error}, "
        f"{len(pc.gusts)} gust(s). Ctrl-C stops.",
        file=sys.stderr,
    )
    from .signals import ending_signals

    code = 0
    with ending_signals() as guard:
        try:
            stub.run(args.duration)
        except KeyboardInterrupt as exc:  # Ctrl-C (exit 0: the stub's stop button), SIGTERM,
            # SIGHUP (128 + the signal number)
            guard.ending = True
            signum = getattr(exc, "signum", 2)
            code = 0 if signum == 2 else int(getattr(exc, "exit_code", 1))
        finally:
            guard.ending = True
            stub.stop()
            with contextlib.suppress(OSError, ValueError):  # the console may be gone (SIGHUP)
                print("\n[plant] stopped", file=sys.stderr)
    return code
