"""How `rti-nmpc sweep` scales on Dask (issue 14's floors; not a CI gate).

    python benchmarks/sweep_scaling.py [--runs 200] [--duration 40] [--memory-rows 2000]
                                       [--memory-duration 5] [--skip-memory] [--json PATH]

1. **Parallel efficiency**: the same sweep (``--runs`` rows of the paper's circle, NMPC N = 7,
   ``--duration`` s = 400 samples by default, the plant gain error drawn from U(0.8, 1.6) per
   run) on the embedded cluster with ``--workers 1`` and then 2; efficiency = T1 / (2 T2) with
   T the wall time from the first task sent to the last row written (cluster start-up and the
   kernels' warm-up excluded; both printed). Floor: >= 85 % on a 2-core machine.
2. **Overhead per run**: wall time per row times the workers, minus the row's own time (the
   closed loop as measured inside the task: load, run, metrics), over the row's own time.
   Floor: <= 5 % for 400-step runs. Both runs report it.
3. **Memory**: a ``--memory-rows`` sweep of short runs (``--memory-duration`` s) on 2 workers;
   the peak resident set (``ru_maxrss``) of the client process, which holds the embedded
   scheduler, and of each worker, read at the end.

On a shared or loaded machine the figures move between runs; compare within one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from sweep.engine import ExecOptions, dask_client, execute, result_columns
from sweep.spec import Sweep, loads_sweep
from sweep.store import ResultStore
from sweep.task import peak_rss_bytes

SWEEP = """
[sweep]
name = "scaling"
scenario = "circle"
seed = 1
runs = {runs}

[set]
"scenario.duration_s" = {duration}

[[controllers]]
name = "NMPC"
kind = "nmpc"

[[random]]
key = "plant.gain_error"
distribution = "uniform"
low = 0.8
high = 1.6
"""


def make_sweep(runs: int, duration_s: float) -> Sweep:
    return loads_sweep(SWEEP.format(runs=runs, duration=duration_s), "<benchmark>")


def timed(sweep: Sweep, workers: int, tmp: Path) -> dict[str, Any]:
    """Run ``sweep`` on an embedded cluster of ``workers``; what it took."""
    out = tmp / f"w{workers}-{time.monotonic_ns()}"
    st = ResultStore(out, result_columns(sweep))
    st.open({"name": sweep.name, "fingerprint": sweep.fingerprint()}, resume=False)
    opts = ExecOptions(workers=workers, progress=False)
    t0 = time.perf_counter()
    with dask_client(opts) as (client, n):
        t_up = time.perf_counter() - t0
        stats = execute(sweep, st, opts, client=client)
        rss_workers = client.run(peak_rss_bytes)
    st.finalize([c.name for c in sweep.controllers])
    rows = stats.rows_run
    own = stats.run_time_s / rows
    per_row = stats.wall_s * n / rows
    return {
        "workers": n,
        "rows": rows,
        "tasks": stats.tasks,
        "startup_s": t_up,
        "warm_s": stats.warm_s,
        "wall_s": stats.wall_s,
        "own_mean_s": own,
        "wall_per_row_x_workers_s": per_row,
        "overhead_pct": 100.0 * (per_row - own) / own,
        "peak_rss_client_scheduler_mb": peak_rss_bytes() / 2**20,
        "peak_rss_workers_mb": sorted(v / 2**20 for v in rss_workers.values()),
        "results_kb": st.results_path.stat().st_size / 1024,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="rows of the efficiency sweep")
    ap.add_argument("--duration", type=float, default=40.0, help="s per run (400 samples)")
    ap.add_argument("--memory-rows", type=int, default=2000, help="rows of the memory sweep")
    ap.add_argument("--memory-duration", type=float, default=5.0, help="s per run there")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    args = ap.parse_args()

    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="sweep-bench-") as d:
        tmp = Path(d)
        sw = make_sweep(args.runs, args.duration)
        samples = round(args.duration / 0.1)
        print(f"efficiency: {sw.n_rows} rows of circle, {samples} samples each", flush=True)
        one = timed(sw, 1, tmp)
        two = timed(sw, 2, tmp)
        eff = one["wall_s"] / (2 * two["wall_s"])
        result.update(one_worker=one, two_workers=two, efficiency=eff)
        for r in (one, two):
            print(
                f"  workers {r['workers']}: wall {r['wall_s']:.2f} s ({r['tasks']} tasks; "
                f"start-up {r['startup_s']:.2f} s, warm-up {r['warm_s']:.2f} s), row's own "
                f"time {1e3 * r['own_mean_s']:.1f} ms, wall per row x workers "
                f"{1e3 * r['wall_per_row_x_workers_s']:.1f} ms -> overhead "
                f"{r['overhead_pct']:+.1f} %"
            )
        print(f"  parallel efficiency T1 / (2 T2) = {100 * eff:.1f} % (floor 85 %)")
        slow = two["own_mean_s"] / one["own_mean_s"]
        result["own_time_ratio_2_vs_1"] = slow
        print(
            f"  a row's own time with 2 workers / with 1: {slow:.3f} (> 1: the two workers "
            f"slowed each other or other load took a core); efficiency without that: "
            f"{100 * eff * slow:.1f} %"
        )
        if not args.skip_memory:
            mw = make_sweep(args.memory_rows, args.memory_duration)
            print(
                f"memory: {mw.n_rows} rows of {args.memory_duration:g} s on 2 workers", flush=True
            )
            mem = timed(mw, 2, tmp)
            result["memory"] = mem
            print(
                f"  wall {mem['wall_s']:.1f} s; peak RSS: client + scheduler "
                f"{mem['peak_rss_client_scheduler_mb']:.0f} MB, workers "
                + ", ".join(f"{v:.0f}" for v in mem["peak_rss_workers_mb"])
                + f" MB; results {mem['results_kb']:.0f} kB"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":  # the guard matters: Dask's worker processes re-import __main__
    sys.exit(main())
