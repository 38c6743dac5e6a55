"""Step-time benchmark of the RTI controller (issue 2): closed-loop circle, 400 steps.

    python benchmarks/step_times.py [--horizons 7,20,50] [--steps 400] [--freeze-gc]

Prints median/p90/p99/max of preparation, feedback (measurement -> command) and total
step time per horizon. Not a CI gate: these machines are noisy, compare runs in one process.
"""

from __future__ import annotations

import argparse

from rti_nmpc.profiling import run_timing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", default="7,20,50")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--freeze-gc", action="store_true")
    ap.add_argument("--no-stability", action="store_true")
    ap.add_argument(
        "--dead-time",
        type=float,
        default=0.0,
        metavar="S",
        help="also time the arducopter-sitl vehicle with S s of dead time, compensated, against "
        "the same vehicle without dead time or compensation (same process, interleaved)",
    )
    ap.add_argument(
        "--disturbance",
        choices=("velocity", "model"),
        default=None,
        help="also time the disturbance estimator (offset-free tracking) in this mode against "
        "the same controller with it off (same process)",
    )
    args = ap.parse_args()
    from rti_nmpc import NmpcConfig, load_vehicle

    cfg = NmpcConfig(stability_constraint=not args.no_stability)
    runs: list[tuple[str, dict]] = [("", {})]
    if args.dead_time > 0:
        veh = load_vehicle("arducopter-sitl")
        runs = [
            ("no dead time", {"vehicle": veh, "config": cfg.with_(dead_time="off")}),
            (
                f"dead time {args.dead_time:g} s, compensated",
                {
                    "vehicle": veh,
                    "config": cfg.with_(dead_time=args.dead_time),
                    "plant_delay_s": args.dead_time,
                },
            ),
        ]
    if args.disturbance:
        runs = [
            (
                f"{lb + ', ' if lb else ''}estimator {mode}",
                {**kw, "config": kw.get("config", cfg).with_(disturbance=mode)},
            )
            for lb, kw in runs
            for mode in ("off", args.disturbance)
        ]
    print(f"{'N':>3} {'phase':>12} {'median':>8} {'p90':>8} {'p99':>8} {'max':>8}   (ms)")
    for n, (label, kw) in ((int(v), r) for v in args.horizons.split(",") for r in runs):
        kw = {"config": cfg, **kw}
        run = run_timing(n, args.steps, freeze_gc=args.freeze_gc, **kw)
        s = run.summary()
        if label:
            print(f"{'':>3} {label}")
        for phase in ("preparation_ms", "feedback_ms", "total_ms"):
            st = s[phase]
            assert isinstance(st, dict)
            print(
                f"{n:>3} {phase[:-3]:>12} {st['p50']:8.3f} {st['p90']:8.3f} {st['p99']:8.3f} {st['max']:8.3f}"
            )
        print(
            f"{'':>3} qp iterations p50 {s['qp_iters']['p50']:.0f} max {s['qp_iters']['max']}, "  # type: ignore[index]
            f"fallbacks {s['fallback_steps']}, statuses {s['status_counts']}, "
            f"tracking cost {s['tracking_cost']:.2f}"
        )


if __name__ == "__main__":
    main()
