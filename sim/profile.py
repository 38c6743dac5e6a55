"""``rti-nmpc profile``: closed-loop step times of the RTI controller (and other QP back-ends).

    rti-nmpc profile [--horizons 7,20,50] [--steps 400] [--freeze-gc] [--no-stability]
                     [--budget-ms B] [--backends osqp,proxqp,...] [--json]

Runs :func:`rti_nmpc.benchmark.run_timing` (the paper's circle, nominal plant) per horizon
and prints p50/p90/p99/max of preparation, feedback and total time; ``--json`` prints
``{"horizons": [TimingRun.summary() + deadline misses, ...], "backends": {...}}``.
``--backends`` re-solves every QP with other solvers through qpsolvers
(:mod:`sim.backends`). Registered in :data:`sim.cli.EXTERNAL`.

NOTE (sim engineer): this file is a reconstruction. A first version written here by
another session was overwritten by mistake; it was rebuilt from the APIs it used
(``rti_nmpc.benchmark.run_timing``, ``TimingRun.summary``, ``sim.backends``).
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def _horizons(text: str) -> list[int]:
    try:
        hs = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--horizons {text!r}: give whole numbers separated by commas") from None
    if not hs or any(h < 1 for h in hs):
        raise ValueError(f"--horizons {text!r}: every horizon must be >= 1")
    return hs


def profile(args: argparse.Namespace) -> int:
    """Handler of the ``profile`` subcommand."""
    from rti_nmpc import NmpcConfig
    from rti_nmpc.benchmark import run_timing

    if args.steps < 1:
        raise ValueError("--steps must be >= 1")
    horizons = _horizons(args.horizons)
    cfg = NmpcConfig(stability_constraint=not args.no_stability)
    budget = args.budget_ms / 1e3 if args.budget_ms is not None else None
    comparison = None
    if args.backends:
        from .backends import BackendComparison, available_backends

        wanted = [b.strip() for b in args.backends.split(",") if b.strip()]
        have = set(available_backends())
        missing = [b for b in wanted if b not in have]
        if missing:
            raise ValueError(
                f"back-end(s) not available: {', '.join(missing)} "
                "(pip install 'rti-nmpc[backends]')"
            )
        comparison = BackendComparison(wanted)
    out: dict[str, Any] = {"horizons": []}
    if not args.json:
        print(f"{'N':>3} {'phase':>12} {'p50':>8} {'p90':>8} {'p99':>8} {'max':>8}   (ms)")
    for n in horizons:
        run = run_timing(n, args.steps, cfg, freeze_gc=args.freeze_gc,
                         on_step=comparison)  # fmt: skip
        s = run.summary()
        s["deadline_misses"] = run.deadline_misses(budget)
        out["horizons"].append(s)
        if args.json:
            continue
        for phase in ("preparation_ms", "feedback_ms", "total_ms"):
            st = s[phase]
            assert isinstance(st, dict)
            print(
                f"{n:>3} {phase[:-3]:>12} {st['p50']:8.3f} {st['p90']:8.3f} "
                f"{st['p99']:8.3f} {st['max']:8.3f}"
            )
        print(
            f"{'':>3} qp iterations p50 {s['qp_iters']['p50']:.0f} "  # type: ignore[index]
            f"max {s['qp_iters']['max']}, fallbacks {s['fallback_steps']}, "  # type: ignore[index]
            f"deadline misses {s['deadline_misses']}"
        )
    if comparison is not None:
        out["backends"] = {name: st.summary() for name, st in comparison.stats.items()}
        if not args.json:
            for name, summ in out["backends"].items():
                print(f"  {name:10s} {summ}")
    if args.json:
        from .metrics import json_safe

        print(json.dumps(json_safe(out), indent=2))
    return 0


def add_parser(subparsers: Any) -> None:
    """Register ``profile`` (called by :func:`sim.cli.build_parser` when it is used)."""
    p = subparsers.add_parser(
        "profile",
        help="closed-loop step times of the RTI controller",
        description=__doc__.splitlines()[0] if __doc__ else None,
    )
    p.add_argument("--horizons", default="7,20,50", help="comma-separated horizons N")
    p.add_argument("--steps", type=int, default=400, help="samples per run")
    p.add_argument("--freeze-gc", action="store_true", help="freeze/disable the GC while timing")
    p.add_argument("--no-stability", action="store_true", help="without the stability row")
    p.add_argument("--budget-ms", type=float, help="also count steps over this budget")
    p.add_argument("--backends", help="re-solve each QP with these qpsolvers back-ends")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=profile)
