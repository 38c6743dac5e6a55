"""Stored closed-loop traces for the regression test (``tests/sim/test_sim_regression.py``).

Each trace is a :class:`~sim.log.SimLog` of a built-in scenario with the overrides below.
Regenerate them (after an intended change of the controller or the plant) with::

    python tests/sim/regenerate_traces.py

and say so in the commit message: the test compares states and inputs with a
tolerance that absorbs BLAS/OSQP rounding across machines, not behaviour changes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

TRACE_DIR = Path(__file__).resolve().parents[1] / "data" / "traces"

#: trace name -> (built-in scenario, overrides of Scenario.with_overrides).
#: Only well-conditioned closed loops are stored: runs where the RTI loop amplifies a
#: tiny perturbation enormously (the stability row projecting during a saturated
#: transient, the obstacle cost) cannot be compared trajectory by trajectory across
#: machines; the obstacle cost is covered by the claims tests (clearance with margins).
TRACES: dict[str, tuple[str, dict[str, Any]]] = {
    "circle-nmpc-nostab": (
        "circle",
        {"controller": "nmpc", "stability_constraint": False, "duration_s": 15.0},
    ),
    "circle-lbsc": ("circle", {"controller": "lbsc", "duration_s": 15.0}),
    "gap-nmpc-vt06-nocost": (
        "gap",
        {"controller": "nmpc", "v_t": 0.6, "obstacle_cost": False, "duration_s": 6.0},
    ),
    "sine-gust-nmpc-n7": ("sine-gust", {"controller": "nmpc", "horizon": 7, "duration_s": 12.0}),
    "sine-gust-nmpc-n2": ("sine-gust", {"controller": "nmpc", "horizon": 2, "duration_s": 12.0}),
    "helix-nmpc": ("helix", {"controller": "nmpc", "duration_s": 10.0}),
}

#: trace name -> (state tolerance, input tolerance), absolute, max over the run
#: (measured sensitivities: see tests/sim/test_sim_regression.py).
TOLERANCES: dict[str, tuple[float, float]] = {
    name: ((1e-6, 1e-6) if name.endswith("lbsc") else (1e-3, 1e-2)) for name in TRACES
}


def trace_path(name: str) -> Path:
    """Where the trace ``name`` is stored."""
    return TRACE_DIR / f"{name}.npz"
