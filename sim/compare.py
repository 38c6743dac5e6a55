"""The paper's comparison sets (Appendix F), run from a scenario, with a metrics table.

* ``circle``: NMPC (RTI, N = 7) vs LBSC;
* ``sine-gust``: NMPC N = 7, N = 2 with and without the stability constraint, LBSC;
* ``gap``: v_t = 0.3 and 0.6, each with and without the obstacle cost;
* ``sine-gust-unstable`` (not in the paper): N = 2 and N = 7 with and without the
  stability constraint, LBSC;
* any other scenario: its own controller vs LBSC.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .claims import ClaimRow, claims_for, claims_markdown
from .log import SimLog
from .metrics import compute_metrics, json_safe
from .scenario import Scenario
from .simulation import ProgressBar, run


@dataclass(frozen=True)
class Variant:
    """One run of a comparison set: a label and the overrides applied to the scenario."""

    label: str
    overrides: dict[str, Any]


def _slug(label: str) -> str:
    out = "".join(c if c.isalnum() or c in "-." else "-" for c in label.lower())
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-")


COMPARISON_SETS: dict[str, list[Variant]] = {
    "circle": [
        Variant("NMPC N=7", {"controller": "nmpc"}),
        Variant("LBSC", {"controller": "lbsc"}),
    ],
    "sine-gust": [
        Variant("NMPC N=7", {"controller": "nmpc", "horizon": 7, "stability_constraint": True}),
        Variant(
            "NMPC N=2 with stability",
            {"controller": "nmpc", "horizon": 2, "stability_constraint": True},
        ),
        Variant(
            "NMPC N=2 without stability",
            {"controller": "nmpc", "horizon": 2, "stability_constraint": False},
        ),
        Variant("LBSC", {"controller": "lbsc"}),
    ],
    "sine-gust-unstable": [
        Variant(
            "NMPC N=2 without stability",
            {"controller": "nmpc", "horizon": 2, "stability_constraint": False},
        ),
        Variant(
            "NMPC N=2 with stability",
            {"controller": "nmpc", "horizon": 2, "stability_constraint": True},
        ),
        Variant(
            "NMPC N=7 without stability",
            {"controller": "nmpc", "horizon": 7, "stability_constraint": False},
        ),
        Variant(
            "NMPC N=7 with stability",
            {"controller": "nmpc", "horizon": 7, "stability_constraint": True},
        ),
        Variant("LBSC", {"controller": "lbsc"}),
    ],
    "gap": [
        Variant("v_t=0.3 with obstacle cost", {"v_t": 0.3, "obstacle_cost": True}),
        Variant("v_t=0.3 without obstacle cost", {"v_t": 0.3, "obstacle_cost": False}),
        Variant("v_t=0.6 with obstacle cost", {"v_t": 0.6, "obstacle_cost": True}),
        Variant("v_t=0.6 without obstacle cost", {"v_t": 0.6, "obstacle_cost": False}),
    ],
    "circle-arducopter": [
        Variant("NMPC, dead time compensated", {"controller": "nmpc"}),
        Variant("NMPC, compensation off", {"controller": "nmpc", "dead_time": "off"}),
        Variant("NMPC, plant 0.15 s (model 0.3 s)", {"plant_delay_s": 0.15}),
        Variant("NMPC, plant 0.45 s (model 0.3 s)", {"plant_delay_s": 0.45}),
        Variant("LBSC, dead time compensated", {"controller": "lbsc"}),
        Variant("LBSC, compensation off", {"controller": "lbsc", "dead_time": "off"}),
    ],
    "lemniscate-arducopter": [
        Variant("NMPC, dead time compensated", {"controller": "nmpc"}),
        Variant("NMPC, compensation off", {"controller": "nmpc", "dead_time": "off"}),
        Variant("LBSC, dead time compensated", {"controller": "lbsc"}),
    ],
}
DEFAULT_SET = [Variant("scenario controller", {}), Variant("LBSC", {"controller": "lbsc"})]


def variants_for(sc: Scenario, set_name: str | None = None) -> list[Variant]:
    """The comparison set for ``sc`` (by ``set_name``, else by the scenario's name)."""
    key = set_name if set_name is not None else sc.name
    if set_name is not None and set_name not in COMPARISON_SETS:
        raise ValueError(
            f"unknown comparison set {set_name!r}; use one of: "
            + ", ".join(sorted(COMPARISON_SETS))
        )
    return COMPARISON_SETS.get(key, DEFAULT_SET)


def traversal_time(log: SimLog, x_target_m: float) -> float | None:
    """First time the vehicle's x reaches ``x_target_m`` (None if never)."""
    import numpy as np

    idx = np.flatnonzero(log.state[:, 0] >= x_target_m)
    return float(log.t[idx[0]]) if idx.size else None


@dataclass
class CompareResult:
    """Logs and metrics of a comparison set (``set_name``: the set that was run)."""

    scenario: Scenario
    labels: list[str]
    logs: list[SimLog]
    rows: list[dict[str, Any]]
    set_name: str = ""


def claims_of(res: CompareResult) -> list[ClaimRow]:
    """The paper's claims evaluated on this set's runs (empty for a set without claims)."""
    return claims_for(res.set_name or res.scenario.name, res.rows, res.scenario.nmpc.u_max)


def run_set(
    sc: Scenario,
    set_name: str | None = None,
    progress: bool = False,
    on_run: Callable[[str], None] | None = None,
) -> CompareResult:
    """Run every variant of the comparison set and compute its metrics."""
    labels, logs, rows = [], [], []
    for var in variants_for(sc, set_name):
        vs = sc.with_overrides(**var.overrides)
        label = var.label if var.overrides else f"{vs.controller_kind.upper()}"
        if on_run is not None:
            on_run(label)
        log = run(vs, progress=ProgressBar(label) if progress else None, label=label)
        m = compute_metrics(log)
        if sc.name == "gap" or set_name == "gap":
            m["traversal_time_x3m_s"] = traversal_time(log, 3.0)
        labels.append(label)
        logs.append(log)
        rows.append(
            {
                "label": label,
                "scenario": vs.to_mapping(),
                "controller": vs.controller_mapping(),
                "metrics": m,
            }
        )
    key = set_name if set_name is not None else sc.name
    return CompareResult(sc, labels, logs, rows, key if key in COMPARISON_SETS else "")


_TABLE_COLS: tuple[tuple[str, str], ...] = (
    ("rmse_pos_m", "RMSE [m]"),
    ("rmse_pos_tail_m", "RMSE tail [m]"),
    ("converge_time_s", "converge [s]"),
    ("max_pos_error_m", "max err [m]"),
    ("max_abs_u", "max|u|"),
    ("saturation_fraction", "sat. frac"),
    ("diverged", "diverged"),
    ("min_obstacle_clearance_m", "clearance [m]"),
    ("collided", "collided"),
    ("traversal_time_x3m_s", "t(x=3 m) [s]"),
    ("fallback_steps", "fallbacks"),
    ("stability_row_infeasible_steps", "row infeas."),
)


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.3e}"
    return str(v)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The metrics as a Markdown table (columns without any value are left out)."""
    cols = [(k, h) for k, h in _TABLE_COLS if any(k in r["metrics"] for r in rows)]
    if not any(r["metrics"].get("min_obstacle_clearance_m") is not None for r in rows):
        cols = [(k, h) for k, h in cols if k not in ("min_obstacle_clearance_m", "collided")]
    head = (
        "| run | "
        + " | ".join(h.replace("|", "\\|") for _, h in cols)
        + " | step ms (median / p99) |"
    )
    sep = "|---|" + "---|" * len(cols) + "---|"
    lines = [head, sep]
    for r in rows:
        m = r["metrics"]
        st = m.get("step_time_ms", {})
        tms = f"{_fmt(st.get('median'))} / {_fmt(st.get('p99'))}"
        cells = [
            "never" if k == "converge_time_s" and m.get(k) is None else _fmt(m.get(k))
            for k, _ in cols
        ]
        lines.append(
            "| " + r["label"].replace("|", "\\|") + " | " + " | ".join(cells) + f" | {tms} |"
        )
    return "\n".join(lines)


def save_results(
    res: CompareResult, out_dir: str | Path, fmt: str = "png", plots: bool = True
) -> list[Path]:
    """Write every log (.npz, .csv), the metrics (JSON, Markdown) and the figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for label, log in zip(res.labels, res.logs, strict=True):
        slug = _slug(label)
        written.append(log.save(out / f"{slug}.npz"))
        written.append(log.save_csv(out / f"{slug}.csv"))
    claims = claims_of(res)
    payload = {
        "scenario": res.scenario.name,
        "claims": [c.to_mapping() for c in claims],
        "runs": json_safe(res.rows),
    }
    pj = out / "metrics.json"
    pj.write_text(json.dumps(payload, indent=2) + "\n")
    pm = out / "metrics.md"
    claims_md = f"## Claims\n\n{claims_markdown(claims)}\n\n## Metrics\n\n" if claims else ""
    pm.write_text(f"# {res.scenario.name}: comparison\n\n{claims_md}{markdown_table(res.rows)}\n")
    written += [pj, pm]
    if plots:
        from .plots import save_figures

        written += save_figures(
            res.logs, out, prefix=res.scenario.name, fmt=fmt, title=res.scenario.name
        )
    return written
