"""``rti-nmpc identify --connect``: plan the excitation per autopilot, fly it
(:class:`identify.excite.ExcitationFlight`), and read back the flight's ``.tlog`` on the fit's
grid (the excitation's window on the vehicle clock, s).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bridge.cli import link_options
from identify.fit import UniformData
from identify.logs import read_any, resample
from rti_nmpc.errors import UsageError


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


def fly_excitation(
    args: argparse.Namespace, base: Any, scale: tuple[float, float, float, float]
) -> tuple[int, str | None, Any, bool]:
    """Fly the excitation; (exit code, tlog path, (t_start, t_end) window, tlog is temporary)."""
    from bridge.flight import FlyOptions
    from identify.excite import ExcitationFlight

    k = [float(g) / float(s) for g, s in zip(base.gain, scale, strict=True)]
    first, by_dialect = plan_for_dialects(args, (k[0], k[1], k[2], k[3]))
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


@dataclass(frozen=True)
class Flown:
    """The excitation flight's data on the fit's grid, the source named in the vehicle file,
    and its ``.tlog`` (``temporary``: removed after a successful fit, never named)."""

    data: UniformData
    source: str
    tlog: str
    temporary: bool


def fly_and_read(
    args: argparse.Namespace, base: Any, scale: tuple[float, float, float, float]
) -> Flown | int:
    """Fly the excitation and read its ``.tlog``: :class:`Flown`, or the flight's exit code
    when it did not complete (the ``.tlog`` is kept then)."""
    code, tlog, window, temp = fly_excitation(args, base, scale)
    if code != 0:
        return int(code)
    if tlog is None:
        raise UsageError("the flight wrote no .tlog to fit")
    rec = read_any(tlog, target_system=args.target_system, telemetry=args.telemetry)
    data = resample(rec, dt=args.dt, window=window)
    if temp:  # removed after the fit: do not name it
        source = "excitation flight (its .tlog not kept: --tlog PATH or --out keeps it)"
        data = replace(data, source=source)
    else:
        near = args.out is not None and Path(tlog).parent == Path(args.out).parent
        source = f"excitation flight ({Path(tlog).name if near else tlog})"
    return Flown(data, source, tlog, temp)


def remove_temp(path: str) -> None:
    """Remove the temporary ``.tlog`` and its directory (quietly: a leftover is harmless)."""
    p = Path(path)
    try:
        p.unlink(missing_ok=True)
        p.parent.rmdir()
    except OSError:
        pass


__all__ = ["Flown", "fly_and_read", "fly_excitation", "plan_for_dialects", "remove_temp"]
