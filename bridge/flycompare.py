"""``rti-nmpc fly --compare``: a scenario's comparison set flown on a real vehicle, one flight
per variant, with the table ``rti-nmpc compare`` prints offline (the paper's claims on the
autopilot: NMPC vs LBSC on the circle, the gap with and without the obstacle cost).

Each variant is a complete flight (arm, take off, fly, hold, the exit action, touchdown and
disarm) through :class:`bridge.flight.Flight`, one after the other on the same link. The
series stops at the first flight that does not end with exit 0 (a vehicle in trouble is not
sent up again) and returns that exit code.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TextIO

from ._simapi import (
    Scenario,
    json_safe,
    load_scenario,
    markdown_table,
    traversal_time,
    variants_for,
)
from .flight import EXIT_OK, Flight, FlightResult, FlyOptions
from .signals import ending_signals


def _slug(label: str) -> str:
    out = "".join(c if c.isalnum() or c in "-." else "-" for c in label.lower())
    while "--" in out:
        out = out.replace("--", "-")
    return out.strip("-")


@dataclass
class FlyCompareResult:
    """Exit code (the first non-zero one, else 0), one row per variant flown, the table."""

    exit_code: int
    rows: list[dict[str, Any]] = field(default_factory=list)
    results: list[FlightResult] = field(default_factory=list)

    @property
    def table(self) -> str:
        """The rows as the Markdown table of ``rti-nmpc compare``."""
        return markdown_table(self.rows)


def fly_compare(
    opts: FlyOptions, set_name: str | None = None, out: TextIO | None = None
) -> FlyCompareResult:
    """Fly every variant of the comparison set of ``opts.scenario`` (or ``set_name``).

    ``opts.log_dir`` gets a sub-folder per variant; ``opts.json_path`` receives
    ``{"scenario", "runs": [{label, scenario, controller, metrics, flight}]}`` at the end."""
    base = opts.scenario if isinstance(opts.scenario, Scenario) else load_scenario(opts.scenario)
    variants = variants_for(base, set_name)
    res = FlyCompareResult(EXIT_OK)
    with ending_signals() as guard:  # between two flights (nothing flying): stop, write the JSON
        try:
            _fly_variants(opts, base, variants, set_name, out, res)
        except KeyboardInterrupt as exc:
            guard.ending = True
            res.exit_code = int(getattr(exc, "exit_code", 130))
            if out is not None:
                out.write(f"[fly --compare] interrupted between flights: exit {res.exit_code}\n")
        guard.ending = True
    if opts.json_path:
        p = Path(opts.json_path)
        p.parent.mkdir(parents=True, exist_ok=True)
        doc = {"scenario": base.name, "source": "mavlink", "runs": res.rows}
        p.write_text(json.dumps(json_safe(doc), indent=2) + "\n")
    return res


def _fly_variants(
    opts: FlyOptions,
    base: Scenario,
    variants: Any,
    set_name: str | None,
    out: TextIO | None,
    res: FlyCompareResult,
) -> None:
    """Fly the variants one after the other into ``res`` (stops after a failed one)."""
    for var in variants:
        sc = base.with_overrides(**var.overrides)
        label = var.label if var.overrides else sc.controller_kind.upper()
        vopts = replace(
            opts,
            scenario=sc,
            json_path=None,
            log_dir=str(Path(opts.log_dir) / _slug(label)) if opts.log_dir else None,
            tlog_path=None,
        )
        if out is not None:
            out.write(f"[fly --compare] {label}\n")
        flight = Flight(vopts, out)
        result = flight.run()
        res.results.append(result)
        if (set_name or base.name) == "gap" and result.log is not None and result.metrics:
            result.metrics["traversal_time_x3m_s"] = traversal_time(result.log, 3.0)
        res.rows.append(
            {
                "label": label,
                "scenario": flight.sc.to_mapping(),
                "controller": flight.sc.controller_mapping(),
                "metrics": result.metrics,
                "flight": result.summary(),
            }
        )
        if result.exit_code != EXIT_OK:
            res.exit_code = result.exit_code
            if out is not None:
                out.write(f"[fly --compare] stopped after {label!r}: exit {result.exit_code}\n")
            break
