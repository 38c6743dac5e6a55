"""Closed-loop simulation of rti-nmpc: plant, scenario files, logs, metrics, figures, CLI.

Reproduces the paper's Appendix F scenarios (SPEC section 6)::

    from sim import load_scenario, run, compute_metrics
    log = run(load_scenario("circle"))
    print(compute_metrics(log))

``sim.log`` and ``sim.metrics`` do not depend on the controllers, so flight logs
(MAVLink bridge) use the same :class:`SimLog`, metrics and figures.
"""

from .log import LogRecorder, SimLog
from .metrics import compute_metrics
from .plant import Gust, Plant, PlantConfig
from .scenario import (
    Scenario,
    builtin_scenarios,
    load_scenario,
    loads_scenario,
    scenario_from_mapping,
)
from .simulation import make_controller, make_plant, run

__all__ = [
    "Gust",
    "LogRecorder",
    "Plant",
    "PlantConfig",
    "Scenario",
    "SimLog",
    "builtin_scenarios",
    "compute_metrics",
    "load_scenario",
    "loads_scenario",
    "make_controller",
    "make_plant",
    "run",
    "scenario_from_mapping",
]
