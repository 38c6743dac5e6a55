"""``rti-nmpc profile``: solve-time profiling of the RTI controller, per horizon.

    rti-nmpc profile [SCENARIO] [--horizons 7,20,50] [--steps K] [--backend osqp,proxqp,...]
                     [--no-stability] [--budget-ms B] [--json PATH] [--plot PATH]
                     [--freeze-gc] [--cpu K]

Runs the closed loop with the controller's own (nominal) model as the plant — the timing
benchmark of the paper's circle by default; with SCENARIO, that scenario's reference,
initial state and controller settings (obstacles included) — and reports, per horizon,
p50/p90/p99/p99.9/max of preparation, feedback (measurement -> command) and total step
time, where the median phase goes (its compiled call, OSQP's update or solve inside it, and
Python's share), QP iterations, solver status counts, fallbacks and deadline misses against
the sample period and a budget (default 0.5 ms). The controller is initialized (first
guess, OSQP setup) before the loop; that one-time cost is reported as ``setup_ms``. ``--backend``
re-solves every step's QP with other back-ends through qpsolvers (time of a cold solve
and agreement of u0 with OSQP's), see :mod:`sim.backends`.

JSON (``--json``; ``-`` for stdout)::

    {"scenario": str, "steps": int, "kernels": "numba"|"numpy", "budget_ms": float,
     "horizons": [{"N": int,
                   "total_ms": {"p50", "p90", "p99", "p999", "max"},
                   "feedback_ms": {...}, "preparation_ms": {...},
                   "qp_iters": {"p50", "max"}, "status_counts": {status: count},
                   "fallback_steps": int, "tracking_cost": float, "max_abs_u": float,
                   "setup_ms": float,
                   "breakdown_ms": {"preparation_compiled", "preparation_osqp_update",
                                    "preparation_python", "feedback_compiled",
                                    "feedback_osqp_solve", "feedback_python": {"p50", "p99"}}
                                   | null,   # the compiled C-API path only
                   "deadline_misses": {"sample_period": int, "budget": int},
                   "backends": [{"solver", "median_ms", "p99_ms", "max_abs_du0",
                                 "median_abs_du0", "failures"}]   # with --backend
                  }]}
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from rti_nmpc import kernels
from rti_nmpc.profiling import TimingRun, run_timing

from .textfmt import HelpFormatter, check_output_file


def add_parser(subparsers: Any) -> None:
    """Register ``profile`` with the ``rti-nmpc`` command line."""
    p = subparsers.add_parser(
        "profile",
        help="profile the controller's step time",
        description=__doc__,
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "scenario",
        nargs="?",
        default=None,
        help="built-in scenario name or TOML path (default: the paper's circle)",
    )
    p.add_argument("--horizons", default="7,20,50", help="comma-separated N values")
    p.add_argument("--steps", type=int, default=400, help="closed-loop samples per horizon")
    p.add_argument(
        "--backend",
        default=None,
        help="comma-separated qpsolvers back-ends to compare (e.g. osqp,proxqp,piqp,clarabel,daqp)",
    )
    p.add_argument("--no-stability", action="store_true", help="without the stability row")
    p.add_argument(
        "--budget-ms",
        type=budget_ms_arg,
        default=0.5,
        help="step-time budget for the miss count (default 0.5 ms)",
    )
    p.add_argument(
        "--json", default=None, metavar="PATH", help="write the results as JSON ('-': stdout)"
    )
    p.add_argument("--plot", type=Path, default=None, help="write a histogram + time-vs-N figure")
    p.add_argument(
        "--freeze-gc", action="store_true", help="freeze and disable the garbage collector"
    )
    p.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    p.set_defaults(func=run_profile)


def budget_ms_arg(text: str) -> float:
    """argparse type of ``--budget-ms``: a finite step-time budget > 0 ms."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a step-time budget in ms, > 0")
    return v


def _horizons(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(
            f"--horizons: {text!r} is not a comma-separated list of whole numbers"
        ) from None
    if not out or any(n < 1 for n in out):
        raise ValueError(f"--horizons: {text!r}: give whole numbers >= 1, e.g. 7,20,50")
    return out


def _check_args(args: argparse.Namespace) -> list[int]:
    """The horizons; --steps, the output paths and --cpu checked (pinned) before any run."""
    horizons = _horizons(args.horizons)
    if args.steps < 2:
        raise ValueError("--steps: give at least 2 samples")
    if args.json not in (None, "-"):
        check_output_file(args.json, "--json")
    if args.plot is not None:
        check_output_file(args.plot, "--plot")
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
        except (OSError, ValueError) as exc:
            raise ValueError(f"--cpu {args.cpu}: cannot pin to that CPU ({exc})") from None
    return horizons


def _backends(text: str | None) -> list[str]:
    """--backend's solvers, each installed (else ValueError naming the missing ones)."""
    if not text:
        return []
    from .backends import available_backends

    backends = [b.strip() for b in text.split(",") if b.strip()]
    avail = available_backends()
    missing = [b for b in backends if b not in avail]
    if missing:
        raise ValueError(
            f"--backend: not installed: {', '.join(missing)} (available: "
            f"{', '.join(avail) or 'none'}); pip install 'rti-nmpc[backends]'"
        )
    return backends


def _setup(args: argparse.Namespace) -> tuple[str, Any, dict[str, Any]]:
    """(name, NmpcConfig, run_timing's vehicle/reference/x0): the paper's circle by default,
    else SCENARIO's controller settings; --no-stability applied."""
    from rti_nmpc import NmpcConfig

    kw: dict[str, Any] = {}
    name = "circle (nominal plant, paper defaults)"
    cfg = NmpcConfig()
    if args.scenario is not None:
        from .scenario import load_scenario

        sc = load_scenario(args.scenario)
        name = sc.name
        cfg = sc.nmpc
        kw = {
            "vehicle": sc.controller_vehicle,
            "reference": sc.reference(),
            "x0": np.asarray(sc.x0),
        }
    if args.no_stability:
        cfg = cfg.with_(stability_constraint=False)
    return name, cfg, kw


def _write_json(out: dict[str, Any], target: str | None) -> None:
    if target == "-":
        json.dump(out, sys.stdout, indent=2)
        print()
    elif target is not None:
        path = Path(target)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2))


def run_profile(args: argparse.Namespace) -> int:
    """Handler of ``rti-nmpc profile``."""
    horizons = _check_args(args)
    backends = _backends(args.backend)
    name, cfg, kw = _setup(args)
    kernels.warm_up()
    results: list[dict[str, Any]] = []
    runs: list[TimingRun] = []
    quiet = args.json == "-"
    for n in horizons:
        hook = None
        if backends:
            from .backends import BackendComparison

            hook = BackendComparison(backends)
        run = run_timing(n, args.steps, config=cfg, freeze_gc=args.freeze_gc, on_step=hook, **kw)
        runs.append(run)
        s = run.summary()
        s["deadline_misses"] = run.deadline_misses(args.budget_ms / 1e3)
        if hook is not None:
            s["backends"] = [st.summary() for st in hook.stats.values()]
        results.append(s)
        if not quiet:
            _print(s, args.budget_ms)
    out = {
        "scenario": name,
        "steps": args.steps,
        "budget_ms": args.budget_ms,
        "kernels": "numba" if kernels.HAVE_NUMBA else "numpy",
        "horizons": results,
    }
    _write_json(out, args.json)
    if args.plot is not None:
        plot_profile(runs, args.plot)
    return 0


def _print(s: dict[str, Any], budget_ms: float) -> None:
    print(f"N = {s['N']}  (setup {s['setup_ms']:.1f} ms, not counted)")
    print(f"  {'phase':<12}{'p50':>9}{'p90':>9}{'p99':>9}{'p99.9':>9}{'max':>9}  ms")
    for key in ("preparation_ms", "feedback_ms", "total_ms"):
        st = s[key]
        print(
            f"  {key[:-3]:<12}"
            + "".join(f"{st[k]:9.3f}" for k in ("p50", "p90", "p99", "p999", "max"))
        )
    bd = s.get("breakdown_ms")
    if bd is not None:
        p50 = {k: v["p50"] for k, v in bd.items()}
        print(
            f"  p50 breakdown: preparation = compiled {p50['preparation_compiled']:.3f} "
            f"(OSQP update {p50['preparation_osqp_update']:.3f}) + Python "
            f"{p50['preparation_python']:.3f}; feedback = compiled {p50['feedback_compiled']:.3f} "
            f"(OSQP solve {p50['feedback_osqp_solve']:.3f}) + Python "
            f"{p50['feedback_python']:.3f} ms"
        )
    dm = s["deadline_misses"]
    print(
        f"  qp iterations p50 {s['qp_iters']['p50']:.0f} max {s['qp_iters']['max']}; "
        f"statuses {s['status_counts']}; fallbacks {s['fallback_steps']}; "
        f"misses: {dm['sample_period']} > sample period, {dm.get('budget', 0)} > {budget_ms:g} ms; "
        f"tracking cost {s['tracking_cost']:.3f}"
    )
    for b in s.get("backends", []):
        med = "n/a" if b["median_ms"] is None else f"{b['median_ms']:.3f} ms"
        du = (
            "n/a"
            if b["max_abs_du0"] is None
            else f"{b['median_abs_du0']:.1e} / {b['max_abs_du0']:.1e}"
        )
        print(
            f"  backend {b['solver']:<9} median {med:>10}  |u0-u0_osqp| median/max {du}  "
            f"failures {b['failures']}"
        )


def plot_profile(runs: list[TimingRun], path: Path) -> None:
    """Histogram of total step time per horizon and median/p99 vs N (from the timing runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for run in runs:
        ax1.hist(1e3 * run.total_s, bins=60, alpha=0.55, label=f"N = {run.horizon}")
    ax1.set_xlabel("total step time [ms]")
    ax1.set_ylabel("steps")
    ax1.set_title("step-time histogram")
    ax1.legend()
    ns = [r.horizon for r in runs]
    phases = (("total_s", "-o", "C0"), ("feedback_s", "--s", "C1"), ("preparation_s", ":^", "C2"))
    for phase, style, color in phases:
        med = [1e3 * float(np.median(getattr(r, phase))) for r in runs]
        p99 = [1e3 * float(np.percentile(getattr(r, phase), 99)) for r in runs]
        ax2.plot(ns, med, style, color=color, label=f"{phase[:-2]} median")
        ax2.plot(ns, p99, style, color=color, alpha=0.35, label=f"{phase[:-2]} p99")
    ax2.set_xlabel("horizon N")
    ax2.set_ylabel("time [ms]")
    ax2.set_title("time vs N")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
