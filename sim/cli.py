"""The simulator's ``rti-nmpc`` subcommands: sim, compare, plot, scenarios, profile.

    rti-nmpc sim SCENARIO [overrides] [--out DIR] [--json PATH] [--plot] [--format png|svg|pdf]
    rti-nmpc compare SCENARIO [--out DIR] [--format png|svg|pdf] [--set NAME] [--duration S]
    rti-nmpc plot LOG.npz [LOG.npz ...] [--out DIR] [--format ...]
    rti-nmpc plot FLIGHT.tlog|.bin|.ulg [--vehicle FILE]   (the flight review: identify.review)
    rti-nmpc scenarios

SCENARIO is a built-in name (``rti-nmpc scenarios`` lists them) or a path to a TOML file.
:func:`add_subcommands` registers these (and ``profile``, :mod:`sim.profile`) on the front
door's parser (:mod:`cli.main`); each sets ``func(args) -> int``. ``plot`` of a flight log
is the flight review, a handler the front door passes in (sim does not import the packages
above it).

Bad input (scenario file, option value) raises :class:`~rti_nmpc.errors.UsageError` (or
another :class:`~rti_nmpc.errors.RtiNmpcError`); the front door prints it as one line
``rti-nmpc: error: ...`` on stderr and exits 2; never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rti_nmpc.errors import RtiNmpcError
from sim.cliargs import UsageError, dead_time_arg
from sim.profile import add_parser as add_profile_parser

Handler = Callable[[argparse.Namespace], int]


# -- sim -------------------------------------------------------------------------------------
def _add_overrides(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("overrides (take precedence over the scenario file)")
    g.add_argument(
        "--controller",
        choices=("nmpc", "sqp", "lbsc"),
        help="controller: nmpc (RTI), sqp (iterated to convergence) or lbsc",
    )
    g.add_argument("--horizon", type=int, metavar="N", help="prediction horizon N")
    g.add_argument(
        "--stability",
        dest="stability",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="stability constraint (1d) on/off (--no-stability)",
    )
    g.add_argument(
        "--obstacle-cost",
        dest="obstacle_cost",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="obstacle cost on/off (--no-obstacle-cost)",
    )
    g.add_argument("--vt", type=float, metavar="V", help="timing law slope v_t (theta = v_t t)")
    g.add_argument("--duration", type=float, metavar="S", help="simulated time, s")
    g.add_argument(
        "--gain-error",
        type=float,
        metavar="E",
        help="plant gain factor on every K (1.3 = the paper's 30 %% error)",
    )
    g.add_argument("--seed", type=int, metavar="K", help="measurement-noise seed")
    g.add_argument(
        "--dead-time",
        type=dead_time_arg,
        metavar="auto|off|S",
        help="controller's dead-time compensation: auto (the vehicle's delay_s), off, or seconds",
    )
    g.add_argument(
        "--plant-delay",
        type=float,
        metavar="S",
        help="plant dead time, s (default: the plant vehicle's delay_s)",
    )
    g.add_argument(
        "--profile",
        choices=("paper", "autopilot"),
        help="weight profile: paper (SPEC 4) or autopilot (R = 10 I, for dead time)",
    )
    g.add_argument(
        "--key",
        dest="keys",
        action="append",
        metavar="KEY=VALUE",
        help="set any scenario key before the file is checked (repeatable), e.g. "
        "plant.gain_error[1]=1.5, plant.gusts[*].v_max_m_s=0.3, controller.kind=lbsc",
    )


#: override option -> (attribute, check): "pos" finite > 0, "nonneg" finite >= 0, "int1" >= 1
_OVERRIDE_CHECKS: tuple[tuple[str, str, str], ...] = (
    ("--duration", "duration", "pos"),
    ("--vt", "vt", "pos"),
    ("--gain-error", "gain_error", "pos"),
    ("--plant-delay", "plant_delay", "nonneg"),
    ("--horizon", "horizon", "int1"),
    ("--seed", "seed", "int0"),
)


def _check_overrides(args: argparse.Namespace) -> None:
    """Every numeric override is checked here, so the message names the option."""
    for option, attr, rule in _OVERRIDE_CHECKS:
        v = getattr(args, attr, None)
        if v is None:
            continue
        if rule == "pos" and not (math.isfinite(v) and v > 0):
            raise UsageError(f"{option} {v:g}: give a finite number > 0")
        if rule == "nonneg" and not (math.isfinite(v) and v >= 0):
            raise UsageError(f"{option} {v:g}: give a finite number >= 0")
        if rule == "int1" and v < 1:
            raise UsageError(f"{option} {v}: give a whole number >= 1")
        if rule == "int0" and v < 0:
            raise UsageError(f"{option} {v}: give a whole number >= 0")
    if getattr(args, "plant_delay", None) is not None and args.plant_delay > 5:
        raise UsageError(f"--plant-delay {args.plant_delay:g}: at most 5 s")


def _load(args: argparse.Namespace) -> Any:
    from .scenario import ScenarioValueError, check_samples, load_scenario

    _check_overrides(args)
    if getattr(args, "keys", None):
        from .overrides import load_scenario_with_keys, parse_assignment

        sc = load_scenario_with_keys(args.scenario, [parse_assignment(k) for k in args.keys])
    else:
        sc = load_scenario(args.scenario)
    duration = getattr(args, "duration", None)
    if duration is not None:
        try:
            check_samples(duration, sc.dt_s, "--duration")
        except ScenarioValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        return _with_overrides(sc, args)
    except RtiNmpcError as exc:  # a value only the controller can judge (e.g. --horizon 900)
        raise UsageError(_option_named(str(exc))) from None


_FIELD_OPTIONS = {
    "[scenario] duration_s": "--duration",
    "scenario.duration_s": "--duration",
    "[timing] v_t": "--vt",
    "timing.v_t": "--vt",
    "horizon": "--horizon",
    "plant.gain_error": "--gain-error",
    "plant.delay_s": "--plant-delay",
    "dead_time": "--dead-time",
    "seed": "--seed",
}


def _option_named(msg: str) -> str:
    """A config error of an override, with the field replaced by the option's name."""
    for field, option in _FIELD_OPTIONS.items():
        if msg.startswith(field + ":"):
            return option + msg[len(field) :]
    return msg


def _with_overrides(sc: Any, args: argparse.Namespace) -> Any:
    return sc.with_overrides(
        controller=getattr(args, "controller", None),
        horizon=getattr(args, "horizon", None),
        stability_constraint=getattr(args, "stability", None),
        obstacle_cost=getattr(args, "obstacle_cost", None),
        v_t=getattr(args, "vt", None),
        duration_s=getattr(args, "duration", None),
        gain_error=getattr(args, "gain_error", None),
        seed=getattr(args, "seed", None),
        dead_time=getattr(args, "dead_time", None),
        plant_delay_s=getattr(args, "plant_delay", None),
        profile=getattr(args, "profile", None),
    )


def _default_out(name: str) -> Path:
    return Path("rti-nmpc-out") / name


def _summary(m: dict[str, Any]) -> str:
    from .textfmt import converged_text
    from .textfmt import num as f

    st = m["step_time_ms"]
    parts = [
        f"rmse {f(m['rmse_pos_m'], 'm')} (tail {f(m['rmse_pos_tail_m'], 'm')})",
        converged_text(m["converge_time_s"]),
        f"max|u| {f(m['max_abs_u'])}, saturated {f(100 * m['saturation_fraction'], '%')}",
        f"diverged {f(m['diverged'])}",
    ]
    if m["min_obstacle_clearance_m"] is not None:
        parts.append(
            f"clearance {f(m['min_obstacle_clearance_m'], 'm')}, collided {f(m['collided'])}"
        )
    parts.append(
        f"fallbacks {m['fallback_steps']}, row infeasible {m['stability_row_infeasible_steps']}"
    )
    parts.append(f"step {f(st['median'])} / {f(st['p99'])} / {f(st['max'])} ms (median/p99/max)")
    return "\n  ".join(parts)


def _cmd_sim(args: argparse.Namespace) -> int:
    from .metrics import compute_metrics, json_safe
    from .simulation import ProgressBar, run
    from .textfmt import check_output_dir, check_output_file, write_text

    sc = _load(args)
    if args.plot:
        from .plots import available

        if not available():
            raise UsageError("--plot needs matplotlib: pip install 'rti-nmpc[plot]'")
    # output paths are checked before the run, not after it
    if args.out:
        check_output_dir(args.out, "--out")
    elif args.plot:
        check_output_dir(_default_out(sc.name), "--plot (default output directory)")
    if args.json:
        check_output_file(args.json, "--json")
    bar = ProgressBar(f"{sc.name} ({sc.controller_kind})") if not args.quiet else None
    log = run(sc, progress=bar)
    if bar is not None:
        bar.close()  # (a run that stopped early)
    metrics = compute_metrics(log)
    out_dir = Path(args.out) if args.out else (_default_out(sc.name) if args.plot else None)
    files: list[str] = []
    if out_dir is not None:
        try:
            files.append(str(log.save(out_dir / f"{sc.name}.npz")))
            files.append(str(log.save_csv(out_dir / f"{sc.name}.csv")))
        except OSError as exc:
            raise UsageError(
                f"--out {out_dir}: cannot write the log: {exc.strerror or exc}"
            ) from None
    if args.plot and out_dir is not None:
        from .plots import save_figures

        files += [
            str(p)
            for p in save_figures(
                [log],
                out_dir,
                prefix=sc.name,
                fmt=args.format,
                title=f"{sc.name} ({sc.controller_kind})",
            )
        ]
    payload = json_safe(
        {
            "scenario": sc.to_mapping(),
            "controller": sc.controller_mapping(),
            "metrics": metrics,
            "files": files,
        }
    )
    if args.json:
        text = json.dumps(payload, indent=2) + "\n"
        if args.json == "-":
            sys.stdout.write(text)
        else:
            files.append(str(write_text(args.json, text, "--json")))
    if not args.quiet and args.json != "-":
        print(f"{sc.name} ({sc.controller_kind}, {sc.duration_s:g} s):\n  {_summary(metrics)}")
        for fp in files:
            print(f"  wrote {fp}")
    return 0


# -- compare ---------------------------------------------------------------------------------
def _cmd_compare(args: argparse.Namespace) -> int:
    from .claims import claims_markdown
    from .compare import claims_of, markdown_table, run_set, save_results
    from .plots import available
    from .textfmt import check_output_dir

    sc = _load(args)
    if not available() and not args.no_plots:
        raise UsageError(
            "compare draws figures with matplotlib: pip install 'rti-nmpc[plot]' "
            "(or pass --no-plots)"
        )
    out = Path(args.out) if args.out else _default_out(f"compare-{sc.name}")
    check_output_dir(out, "--out")
    res = run_set(sc, args.set, progress=not args.quiet)
    files = save_results(res, out, fmt=args.format, plots=not args.no_plots)
    print(f"# {sc.name}: comparison ({sc.duration_s:g} s)\n")
    claims = claims_of(res)
    if claims:
        print("## Claims (README: Claims and what we measure)\n")
        print(claims_markdown(claims))
        print("\n## Metrics\n")
    print(markdown_table(res.rows))
    if not args.quiet:
        print(f"\nwrote {len(files)} files to {out}/")
    return 0


# -- plot ------------------------------------------------------------------------------------
def _cmd_plot(args: argparse.Namespace) -> int:
    from .compare import markdown_table
    from .metrics import compute_metrics
    from .plots import available, figure_prefix, save_figures
    from .textfmt import check_output_dir

    if not available():
        raise UsageError("plot needs matplotlib: pip install 'rti-nmpc[plot]'")
    review = getattr(args, "review", False) or getattr(args, "vehicle", None) is not None
    if review or any(Path(p).suffix.lower() in FLIGHT_LOG_SUFFIXES for p in args.logs):
        flight_review: Handler | None = getattr(args, "flight_review", None)
        if flight_review is None:
            raise UsageError("plot: the flight review (identify.review) is not registered")
        return int(flight_review(args))
    logs = [_read_plot_log(p) for p in args.logs]
    out = Path(args.out) if args.out else Path(args.logs[0]).parent
    check_output_dir(out, "--out" if args.out else "plot (the first log's directory)")
    paths = save_figures(logs, out, prefix=args.prefix or figure_prefix(logs), fmt=args.format)
    rows = [{"label": lg.name, "metrics": compute_metrics(lg)} for lg in logs]
    print(markdown_table(rows))
    for p in paths:
        print(f"wrote {p}")
    return 0


#: flight-log suffixes that are not our .npz/.csv (read by a reader of the autopilot's format)
FLIGHT_LOG_SUFFIXES = (".tlog", ".bin", ".ulg")


def _read_plot_log(path: str) -> Any:
    """A log for ``plot``: our .npz or .csv (``sim --out``, ``fly --log``); errors in one line."""
    from .log import LogFormatError, read_log

    suffix = Path(path).suffix.lower()
    if suffix in FLIGHT_LOG_SUFFIXES:
        raise UsageError(
            f"{path}: plot reads the .npz or .csv log of 'rti-nmpc sim --out' / 'fly --log', "
            f"not a {suffix} flight log"
        )
    try:
        return read_log(path)
    except LogFormatError as exc:
        raise UsageError(str(exc)) from None


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from .scenario import SCENARIO_DIR, builtin_scenarios, load_scenario, scenario_text
    from .textfmt import check_output_file

    if args.show is not None:
        sys.stdout.write(scenario_text(args.show))
        return 0
    if args.new is not None:
        builtin, out = args.new
        p = Path(out)
        if p.suffix != ".toml":
            raise UsageError(f"--new {builtin} {out}: the output file must end in .toml")
        if p.exists() and not args.force:
            raise UsageError(f"--new {builtin} {out}: the file exists (add --force to replace it)")
        check_output_file(p, f"--new {builtin}")
        name = args.name or p.stem
        text = scenario_text(builtin, name)
        from .scenario import loads_scenario

        loads_scenario(text, str(p))  # what is written loads back
        from .textfmt import write_text

        write_text(p, text, f"--new {builtin}")
        print(
            f"wrote {p} (scenario {name!r}, from the built-in {builtin!r}); run: rti-nmpc sim {p}"
        )
        return 0
    for name in builtin_scenarios():
        sc = load_scenario(name)
        print(f"{name:20s} {sc.description}")
    print(f"\n(files in {SCENARIO_DIR})")
    return 0


# -- parser ----------------------------------------------------------------------------------
def _help_formatter() -> type[argparse.HelpFormatter]:
    from .textfmt import HelpFormatter

    return HelpFormatter


def _add_format(p: argparse.ArgumentParser, **kw: Any) -> None:
    p.add_argument("--format", choices=("png", "svg", "pdf"), default="png", **kw)


def _add_sim_parser(sub: Any) -> None:
    p = sub.add_parser(
        "sim",
        help="simulate one scenario in closed loop",
        description="Simulate SCENARIO (a built-in name or a TOML path).",
    )
    p.add_argument("scenario", metavar="SCENARIO")
    _add_overrides(p)
    p.add_argument("--out", metavar="DIR", help="write the log (.npz, .csv) and figures here")
    p.add_argument(
        "--json",
        metavar="PATH",
        help="write scenario, controller and metrics as JSON ('-': stdout)",
    )
    p.add_argument(
        "--plot",
        action="store_true",
        help=f"draw the figures (into --out, default {_default_out('<name>')})",
    )
    _add_format(p, help="figure format")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=_cmd_sim)


def _add_compare_parser(sub: Any) -> None:
    p = sub.add_parser(
        "compare",
        help="run the paper's comparison set for a scenario",
        description="circle: NMPC vs LBSC; sine-gust: NMPC N=7, N=2 with/without the "
        "stability constraint, LBSC; gap: v_t 0.3/0.6 with/without "
        "the obstacle cost.",
    )
    p.add_argument("scenario", metavar="SCENARIO")
    p.add_argument(
        "--out", metavar="DIR", help=f"output directory (default {_default_out('compare-<name>')})"
    )
    _add_format(p, help="figure format")
    p.add_argument(
        "--set", metavar="NAME", help="comparison set to use (default: by scenario name)"
    )
    p.add_argument("--duration", type=float, metavar="S", help="override the simulated time, s")
    p.add_argument("--gain-error", type=float, metavar="E", help="override the plant gain factor")
    p.add_argument("--seed", type=int, metavar="K", help="measurement-noise seed")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_compare)


def _add_plot_parser(sub: Any, flight_review: Handler | None) -> None:
    p = sub.add_parser(
        "plot",
        help="draw the figures from saved logs (.npz), or the review of a flight log "
        "(.tlog, DataFlash .bin, ULog .ulg)",
        description="Our .npz/.csv logs: the simulation figures. A flight log (.tlog, "
        "ArduPilot DataFlash .bin, PX4 ULog .ulg; or our log with --review): the flight review "
        "(trajectory, commanded vs measured velocity per axis, flight modes shaded, and the "
        "first-order model's response with --vehicle FILE).",
    )
    p.add_argument("logs", nargs="+", metavar="LOG")
    p.add_argument("--out", metavar="DIR", help="output directory (default: the first log's)")
    p.add_argument("--prefix", metavar="NAME", help="file name prefix")
    _add_format(p)
    p.add_argument(
        "--review", action="store_true", help="the flight review also for our .npz/.csv logs"
    )
    p.add_argument(
        "--vehicle",
        metavar="NAME|PATH",
        help="flight review: overlay this vehicle's first-order response (K, tau, delay) to the "
        "commands (e.g. the file 'rti-nmpc identify --out' wrote)",
    )
    p.set_defaults(func=_cmd_plot, flight_review=flight_review)


def _add_scenarios_parser(sub: Any) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios, show one, or start your own from one",
        description="List the built-in scenarios. --show NAME prints one as TOML (with its "
        "comments); --new NAME OUT.toml writes it to OUT.toml under a new name (OUT's stem, "
        "or --name), so that your runs' outputs take your name, not the built-in's.",
        formatter_class=_help_formatter(),
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--show", metavar="NAME", help="print the built-in scenario NAME as TOML")
    g.add_argument(
        "--new",
        nargs=2,
        metavar=("NAME", "OUT.toml"),
        help="write the built-in NAME to OUT.toml, renamed, to edit and run",
    )
    p.add_argument(
        "--name", metavar="NEW", help="with --new: the scenario name (default: OUT's stem)"
    )
    p.add_argument("--force", action="store_true", help="with --new: replace an existing file")
    p.set_defaults(func=_cmd_scenarios)


def add_subcommands(subparsers: Any, *, flight_review: Handler | None = None) -> None:
    """Register ``sim``, ``compare``, ``plot``, ``scenarios`` and ``profile`` on the front
    door's sub-parsers (``argparse`` ``add_subparsers()``); each sets ``func(args) -> int``.

    ``flight_review(args) -> int`` draws ``plot`` of a flight log (.tlog/.bin/.ulg, or with
    --review/--vehicle): :func:`identify.review.plot_command`, passed in by the front door
    (identify is above sim). Without it such a ``plot`` is a one-line error.
    """
    _add_sim_parser(subparsers)
    _add_compare_parser(subparsers)
    _add_plot_parser(subparsers, flight_review)
    _add_scenarios_parser(subparsers)
    add_profile_parser(subparsers)
