"""Thin adapter to the simulator package ``sim/`` (plant, scenarios, log, metrics, runner).

The bridge and the plant stub use the simulator's pieces so that a flight and a simulation
are logged, measured and compared the same way. Everything the bridge needs from ``sim``
goes through this module, so an API change there is fixed in one place.
"""

from __future__ import annotations

from typing import Any

from sim.cliargs import dead_time_arg, nonneg_float, positive_float
from sim.compare import markdown_table, traversal_time, variants_for
from sim.log import COLUMNS as LOG_COLUMNS
from sim.log import LogRecorder, SimLog
from sim.metrics import compute_metrics, json_safe
from sim.plant import Gust, Plant, PlantConfig
from sim.scenario import Scenario, builtin_scenarios, load_scenario
from sim.simulation import log_meta, make_controller, run
from sim.textfmt import (
    HelpFormatter,
    check_output_dir,
    check_output_file,
    converged_text,
    num,
)

__all__ = [
    "LOG_COLUMNS",
    "Gust",
    "HelpFormatter",
    "LogRecorder",
    "Plant",
    "PlantConfig",
    "Scenario",
    "SimLog",
    "builtin_scenarios",
    "check_output_dir",
    "check_output_file",
    "compute_metrics",
    "converged_text",
    "dead_time_arg",
    "json_safe",
    "load_scenario",
    "log_meta",
    "make_controller",
    "markdown_table",
    "nonneg_float",
    "num",
    "offline_run",
    "positive_float",
    "traversal_time",
    "variants_for",
]


def offline_run(sc: Scenario, label: str | None = None) -> Any:
    """The offline simulation of ``sc`` (the reference a flight is compared with)."""
    return run(sc, label=label)
