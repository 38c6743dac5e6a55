"""``rti-nmpc sweep SWEEP.toml``: run a robustness sweep on Dask and write its verdict.

    rti-nmpc sweep SWEEP [--out DIR] [--workers N | --scheduler ADDRESS] [--resume]
                         [--key KEY=VALUE ...] [--format parquet|csv] [--no-plots] ...

SWEEP is a sweep TOML file (see :mod:`sweep.spec`) or a built-in study (``robustness``).
Output in DIR (default ``rti-nmpc-out/sweep-<name>``): ``results.parquet`` (or ``.csv``), one
row per (run, controller) with every swept value and metric, written as the sweep goes
(``rows/``); ``summary.md`` and ``summary.json``; heat maps and CDFs (``*.png``).

Registered on the front door by :func:`add_subcommands`; Dask is imported only when a sweep
runs. Bad input is one line ``rti-nmpc: error: ...`` and exit 2; Ctrl-C keeps the rows done
(exit 130) and ``--resume`` completes them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from sim.cliargs import PROG, UsageError
from sim.overrides import parse_assignment

from .spec import Sweep, builtin_studies, load_sweep
from .store import FORMATS, ResultStore, have_pyarrow
from .summary import markdown, summarize, write_summary


def add_subcommands(subparsers: Any) -> None:
    """Register ``sweep`` on the front door's sub-parsers; ``func`` is :func:`cmd_sweep`."""
    p = subparsers.add_parser(
        "sweep",
        help="run a robustness sweep (a grid / random samples over scenario keys) on Dask",
        description="Run every (run, controller) of SWEEP (a sweep TOML file or a built-in "
        f"study: {', '.join(builtin_studies()) or 'none'}) on an embedded Dask cluster or on "
        "--scheduler, write the rows as they come, then a summary and figures.",
    )
    p.add_argument("sweep", metavar="SWEEP", help="sweep TOML file or built-in study name")
    p.add_argument(
        "--out", metavar="DIR", help="output directory (default rti-nmpc-out/sweep-<name>)"
    )
    _add_cluster_options(p.add_argument_group("cluster"))
    _add_output_options(p.add_argument_group("runs and output"))
    p.set_defaults(func=cmd_sweep)


def _add_cluster_options(g: Any) -> None:
    g.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="embedded cluster: N worker processes (default: one per core)",
    )
    g.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on an existing Dask cluster (e.g. tcp://10.0.0.5:8786 from 'dask scheduler')",
    )
    g.add_argument(
        "--batch-size",
        type=int,
        metavar="B",
        help="rows per task (default: adaptive, at most 16, smaller towards the end)",
    )
    g.add_argument(
        "--retries",
        type=int,
        default=2,
        metavar="R",
        help="re-runs of a task that raised (default 2)",
    )
    g.add_argument(
        "--stall-timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up when no result came for S seconds (default 600)",
    )
    g.add_argument(
        "--connect-timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="wait at most S seconds for the scheduler and a first worker (default 30)",
    )


def _add_output_options(o: Any) -> None:
    o.add_argument(
        "--key",
        dest="keys",
        action="append",
        metavar="KEY=VALUE",
        help="set a scenario key on every run, after the file's [set] (repeatable), "
        "e.g. scenario.duration_s=10",
    )
    o.add_argument(
        "--resume",
        action="store_true",
        help="complete the rows missing in --out (same sweep file, keys and seed)",
    )
    o.add_argument(
        "--format",
        choices=FORMATS,
        help="results table: parquet (default, needs pyarrow) or csv",
    )
    o.add_argument("--no-plots", action="store_true", help="no figures")
    o.add_argument(
        "--fig-format", choices=("png", "svg", "pdf"), default="png", help="figure format"
    )
    o.add_argument(
        "--fig-dpi", type=int, default=90, metavar="DPI", help="figure resolution (default 90)"
    )
    o.add_argument(
        "--axes",
        metavar="KEY[,KEY]",
        help="the heat maps' axes: one or two swept keys (default: the file's heatmap)",
    )
    o.add_argument(
        "--dry-run",
        action="store_true",
        help="check the sweep file, print its size and the first row's command, run nothing",
    )
    o.add_argument("-q", "--quiet", action="store_true", help="no progress bar or size line")


def _check_options(args: argparse.Namespace, sweep: Sweep) -> list[str] | None:
    for opt, v, lo in (
        ("--workers", args.workers, 1),
        ("--batch-size", args.batch_size, 1),
        ("--retries", args.retries, 0),
        ("--fig-dpi", args.fig_dpi, 20),
    ):
        if v is not None and v < lo:
            raise UsageError(f"{opt} {v}: give a whole number >= {lo}")
    for opt, v in (
        ("--stall-timeout", args.stall_timeout),
        ("--connect-timeout", args.connect_timeout),
    ):
        if not v > 0:
            raise UsageError(f"{opt} {v:g}: give seconds > 0")
    if args.workers is not None and args.scheduler:
        raise UsageError(
            "--workers sizes the embedded cluster; with --scheduler the cluster has its own"
        )
    axes = None
    if args.axes:
        axes = [a.strip() for a in args.axes.split(",") if a.strip()]
        if not 1 <= len(axes) <= 2:
            raise UsageError(f"--axes {args.axes}: give one or two swept keys, comma-separated")
        for a in axes:
            if a not in sweep.swept_keys:
                raise UsageError(
                    f"--axes: {a!r} is not a swept key "
                    f"(swept: {', '.join(sweep.swept_keys) or 'none'})"
                )
    return axes


def _size_line(sweep: Sweep) -> str:
    return (
        f"{sweep.name}: {sweep.n_runs} runs x {len(sweep.controllers)} controllers = "
        f"{sweep.n_rows} rows"
    )


def _now_utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _check_plots(args: argparse.Namespace) -> bool:
    """Whether to draw the figures; UsageError when asked for without matplotlib."""
    if args.no_plots:
        return False
    from .plots import available

    if not available():
        raise UsageError(
            "sweep draws figures with matplotlib: pip install 'rti-nmpc[plot]' (or pass --no-plots)"
        )
    return True


def _dry_run(sweep: Sweep) -> int:
    print(_size_line(sweep))
    print(f"  swept: {', '.join(sweep.swept_keys) or 'nothing'}")
    print(f"  first row: {sweep.command(0, 0)}")
    return 0


def _open_store(args: argparse.Namespace, sweep: Sweep, columns: Any) -> ResultStore:
    """The result store in --out (default rti-nmpc-out/sweep-<name>), opened (or resumed)."""
    fmt = args.format or ("parquet" if have_pyarrow() else "csv")
    out = Path(args.out) if args.out else Path("rti-nmpc-out") / f"sweep-{sweep.name}"
    store = ResultStore(out, columns, fmt=fmt)
    store.open(
        {
            "name": sweep.name,
            "source": sweep.source,
            "fingerprint": sweep.fingerprint(),
            "rows": sweep.n_rows,
            "written": _now_utc(),
        },
        resume=args.resume,
    )
    return store


def _interrupted(args: argparse.Namespace, sweep: Sweep, store: ResultStore, stats: Any) -> int:
    """Ctrl-C: the rows done stay on disk; say how to complete them; exit 130."""
    store.record_execution({**vars(stats), "interrupted": True, "finished": _now_utc()})
    done = stats.rows_skipped + stats.rows_run
    out = store.out
    print(
        f"{PROG}: interrupted: {done} of {sweep.n_rows} rows are in "
        f"{out}/{store.parts_dir.name}; "
        f"continue with: {PROG} sweep {args.sweep} --out {out} --resume",
        file=sys.stderr,
    )
    return 130


def _finish(
    args: argparse.Namespace,
    sweep: Sweep,
    store: ResultStore,
    stats: Any,
    axes: list[str] | None,
    plots: bool,
) -> int:
    """The results table, figures, summary; print the verdict and the files written."""
    out = store.out
    results = store.finalize([c.name for c in sweep.controllers])
    cols = store.read_all()
    figures = []
    if plots:
        from .plots import save_figures

        figures = save_figures(sweep, cols, out, axes=axes, fmt=args.fig_format, dpi=args.fig_dpi)
    stats_d = dict(vars(stats))
    stats_d["finished"] = _now_utc()
    history = store.record_execution(stats_d)
    summary = summarize(sweep, cols, stats_d, history)
    files = [results, *write_summary(out, sweep, summary, figures), *figures]
    print(markdown(summary, sweep, worst=False), end="")
    lost = sum(g["lost"] for g in summary["groups"])
    if lost:
        print(f"{lost} rows lost (their workers died repeatedly): rerun them with --resume")
    for f in files:
        print(f"wrote {f}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """The ``sweep`` handler (see the module docstring); returns the exit code."""
    extra = [parse_assignment(k) for k in (args.keys or [])]
    sweep = load_sweep(args.sweep, extra)
    axes = _check_options(args, sweep)
    plots = _check_plots(args)
    if args.dry_run:
        return _dry_run(sweep)
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise UsageError("sweep runs on Dask: pip install 'rti-nmpc[sweep]'") from None
    from .engine import ExecOptions, SweepInterrupted, execute, result_columns

    store = _open_store(args, sweep, result_columns(sweep))
    opts = ExecOptions(
        workers=args.workers,
        scheduler=args.scheduler,
        batch_size=args.batch_size,
        retries=args.retries,
        progress=not args.quiet,
        stall_timeout_s=args.stall_timeout,
        connect_timeout_s=args.connect_timeout,
    )
    if not args.quiet:
        print(_size_line(sweep) + f" -> {store.out}/", file=sys.stderr)
    try:
        stats = execute(sweep, store, opts)
    except SweepInterrupted as exc:
        return _interrupted(args, sweep, store, exc.stats)
    return _finish(args, sweep, store, stats, axes, plots)
