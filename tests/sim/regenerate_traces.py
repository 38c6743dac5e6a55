"""Regenerate the stored regression traces: ``python tests/sim/regenerate_traces.py [NAME ...]``."""

from __future__ import annotations

import sys

from regression_traces import TRACES, trace_path

from sim.scenario import load_scenario
from sim.simulation import run


def regenerate(names: list[str] | None = None) -> list[str]:
    """Re-run the traces (all, or ``names``) and overwrite their ``.npz`` files."""
    written = []
    for name in names or list(TRACES):
        if name not in TRACES:
            raise SystemExit(f"unknown trace {name!r}; known: {', '.join(TRACES)}")
        scenario, overrides = TRACES[name]
        log = run(load_scenario(scenario).with_overrides(**overrides), label=name)
        log.meta["trace"] = {"name": name, "scenario": scenario, "overrides": overrides}
        written.append(str(log.save(trace_path(name))))
    return written


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    for p in regenerate(list(sys.argv[1:] if argv is None else argv) or None):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
