"""The sweep's verdict: per scenario and controller the success rate, tail-RMSE quantiles and
the worst runs, each with the ``rti-nmpc sim`` command that reproduces it alone.

*Success* (column ``success``): the run ran, its position error stayed below 0.1 m from some
time on (``converge_time_s`` is set), it did not diverge and did not collide. Quantiles of
``rmse_pos_tail_m`` (last 25 % of the samples, m) are over the rows that ran; a diverged run's
tail is ``inf``, so a quantile of ``inf`` means that at least that share of the runs diverged.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.metrics import json_safe

from .spec import BaseScenario, Sweep

QUANTILES = (0.5, 0.9, 0.99)

Columns = Mapping[str, Sequence[Any]]


def _f(v: Any, digits: int = 3) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "—"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


def _tail(v: Any) -> float:
    return math.inf if v is None else float(v)


def _group_rows(cols: Columns, scenario: str, controller: str) -> list[int]:
    return [
        i
        for i in range(len(cols["run"]))
        if cols["scenario"][i] == scenario and cols["controller"][i] == controller
    ]


def _params(sweep: Sweep, cols: Columns, i: int) -> dict[str, Any]:
    return {k: cols[k][i] for k in sweep.swept_keys}


def _tail_quantiles(tails: np.ndarray) -> dict[str, float | None]:
    """p50/p90/... (:data:`QUANTILES`, inverted CDF) and max of the tail RMSEs, m."""
    quant: dict[str, float | None] = {
        f"p{round(100 * q):d}": (
            float(np.quantile(tails, q, method="inverted_cdf")) if tails.size else None
        )
        for q in QUANTILES
    }
    quant["max"] = float(tails.max()) if tails.size else None
    return quant


def _worst_rows(sweep: Sweep, cols: Columns, ran: list[int], ci: int) -> list[dict[str, Any]]:
    """The ``sweep.worst`` worst runs: failures first, then by tail RMSE (largest first)."""
    order = sorted(
        ran, key=lambda i: (bool(cols["success"][i]), -_tail(cols["rmse_pos_tail_m"][i]))
    )
    return [
        {
            "run": int(cols["run"][i]),
            "params": _params(sweep, cols, i),
            "success": bool(cols["success"][i]),
            "rmse_pos_tail_m": cols["rmse_pos_tail_m"][i],
            "converge_time_s": cols["converge_time_s"][i],
            "diverged": cols["diverged"][i],
            "command": sweep.command(int(cols["run"][i]), ci),
        }
        for i in order[: sweep.worst]
    ]


def _group(sweep: Sweep, cols: Columns, base: BaseScenario, ci: int) -> dict[str, Any]:
    """The summary of one (scenario, controller) group of rows."""
    ctrl = sweep.controllers[ci]
    idx = _group_rows(cols, base.label, ctrl.name)
    ran = [i for i in idx if cols["status"][i] == "ok"]
    errors = [i for i in idx if cols["status"][i] == "error"]
    lost = [i for i in idx if cols["status"][i] == "lost"]
    succ = [i for i in idx if cols["success"][i]]
    tails = np.array([_tail(cols["rmse_pos_tail_m"][i]) for i in ran], dtype=float)
    conv = [cols["converge_time_s"][i] for i in ran if cols["converge_time_s"][i] is not None]
    err_list = [
        {
            "run": int(cols["run"][i]),
            "params": _params(sweep, cols, i),
            "error": cols["error"][i],
            "command": sweep.command(int(cols["run"][i]), ci),
        }
        for i in (errors + lost)[: max(sweep.worst, 1)]
    ]
    return {
        "scenario": base.label,
        "controller": ctrl.name,
        "rows": len(idx),
        "expected": sweep.n_runs // len(sweep.scenarios),
        "ran": len(ran),
        "errors": len(errors),
        "lost": len(lost),
        "successes": len(succ),
        "success_rate": (len(succ) / len(idx)) if idx else None,
        "tail_rmse_m": _tail_quantiles(tails),
        "converge_time_median_s": float(np.median(conv)) if conv else None,
        "worst": _worst_rows(sweep, cols, ran, ci),
        "error_rows": err_list,
    }


def summarize(
    sweep: Sweep,
    cols: Columns,
    stats: Mapping[str, Any] | None = None,
    history: Sequence[Mapping[str, Any]] = (),
) -> dict[str, Any]:
    """The summary as a JSON-ready dict (see the module docstring); ``stats`` is this
    execution's figures, ``history`` every execution's (a resumed sweep has several)."""
    groups = [
        _group(sweep, cols, base, ci)
        for base in sweep.scenarios
        for ci in range(len(sweep.controllers))
    ]
    return json_safe(
        {
            "sweep": sweep.name,
            "description": sweep.description,
            "source": sweep.source,
            "fingerprint": sweep.fingerprint(),
            "runs": sweep.n_runs,
            "controllers": [c.name for c in sweep.controllers],
            "scenarios": [b.label for b in sweep.scenarios],
            "grid": {a.key: list(a.values) for a in sweep.grid},
            "random": {r.key: r.distribution for r in sweep.random},
            "runs_per_point": sweep.runs,
            "seed": sweep.seed,
            "rows": sweep.n_rows,
            "groups": groups,
            "execution": dict(stats) if stats else None,
            "executions": [dict(h) for h in history],
        }
    )


def _size_text(sweep: Sweep) -> str:
    parts = []
    for a in sweep.grid:
        vals = a.values
        span = f"{_f(vals[0])} .. {_f(vals[-1])}" if len(vals) > 1 else _f(vals[0])
        parts.append(f"`{a.key}` {len(vals)} values ({span})")
    for r in sweep.random:
        parts.append(f"`{r.key}` {r.distribution}")
    axes = "; ".join(parts) or "no swept key"
    return (
        f"{sweep.n_runs} runs ({len(sweep.scenarios)} scenario(s) x {sweep.grid_points} grid "
        f"point(s) x {sweep.runs} per point) x {len(sweep.controllers)} controllers = "
        f"{sweep.n_rows} rows; {axes}; seed {sweep.seed}"
    )


def markdown(
    summary: Mapping[str, Any], sweep: Sweep, figures: Sequence[Path] = (), worst: bool = True
) -> str:
    """The summary as Markdown: a verdict table per scenario, the figures, the worst runs
    (``worst=False``: the tables only)."""
    lines = [f"# Sweep {sweep.name}", ""]
    if sweep.description:
        lines += [sweep.description, ""]
    lines += [_size_text(sweep) + ".", ""]
    lines += [
        "Success: converged (error below 0.1 m from some time on), not diverged, no collision. "
        "Tail RMSE: last 25 % of the run, m (inf: diverged).",
        "",
    ]
    groups = summary["groups"]
    for base in sweep.scenarios:
        gs = [g for g in groups if g["scenario"] == base.label]
        lines += [f"## {base.label}", ""]
        lines += [
            "| controller | success | tail RMSE p50 [m] | p90 | p99 | max | converged "
            "(median) [s] | errors | lost |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for g in gs:
            q = g["tail_rmse_m"]
            rate = g["success_rate"]
            rate_t = "—" if rate is None else f"{100 * rate:.1f} % ({g['successes']}/{g['rows']})"
            lines.append(
                f"| {g['controller']} | {rate_t} | {_f(q['p50'])} | {_f(q['p90'])} | "
                f"{_f(q['p99'])} | {_f(q['max'])} | {_f(g['converge_time_median_s'])} | "
                f"{g['errors']} | {g['lost']} |"
            )
        missing = [g for g in gs if g["rows"] < g["expected"]]
        if missing:
            lines += [
                "",
                f"Incomplete: {sum(g['expected'] - g['rows'] for g in missing)} rows "
                "missing (continue with --resume).",
            ]
        slug = _slug(base.label)
        figs = [f for f in figures if f.stem.endswith(f"-{slug}")]
        if figs:
            lines.append("")
            lines += [f"![{f.stem}]({f.name})" for f in figs]
        lines.append("")
        for g in gs:
            if not worst or (not g["worst"] and not g["error_rows"]):
                continue
            lines += [f"### Worst runs: {g['controller']} on {base.label}", ""]
            for w in g["worst"]:
                params = ", ".join(f"{k} = {_f(v)}" for k, v in w["params"].items())
                verdict = "success" if w["success"] else "failed"
                lines.append(
                    f"- run {w['run']} ({params or 'no swept key'}): "
                    f"tail {_f(w['rmse_pos_tail_m'])} m, {verdict}"
                )
                lines.append(f"  `{w['command']}`")
            for e in g["error_rows"]:
                lines.append(f"- run {e['run']} raised: {e['error']}")
                lines.append(f"  `{e['command']}`")
            lines.append("")
    execs = summary.get("executions") or (
        [summary["execution"]] if summary.get("execution") else []
    )
    if execs and worst:
        lines += ["## Execution", ""]
        for ex in execs:
            lines.append(
                f"- {ex.get('finished', '')}: {ex.get('rows_run', 0)} rows run "
                f"({ex.get('rows_skipped', 0)} already done), {ex.get('workers', '?')} workers, "
                f"{ex.get('tasks', 0)} tasks; wall {_f(ex.get('wall_s'))} s (after "
                f"{_f(ex.get('startup_s'))} s start-up, {_f(ex.get('warm_s'))} s warm-up), "
                f"rows' own time {_f(ex.get('run_time_s'))} s."
            )
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _slug(text: str) -> str:
    out = "".join(c if c.isalnum() or c in "-." else "-" for c in text.lower())
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-")


def write_summary(
    out_dir: Path, sweep: Sweep, s: Mapping[str, Any], figures: Sequence[Path]
) -> list[Path]:
    """Write the summary ``s`` (:func:`summarize`) as ``summary.json`` and ``summary.md`` into
    ``out_dir``; returns their paths."""
    pj = out_dir / "summary.json"
    pj.write_text(json.dumps(s, indent=2) + "\n")
    pm = out_dir / "summary.md"
    pm.write_text(markdown(s, sweep, figures))
    return [pj, pm]
