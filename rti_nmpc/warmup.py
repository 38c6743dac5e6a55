"""Compile (or load from numba's cache) the controller kernels by running tiny controllers.

:func:`rti_nmpc.kernels.warm_up` calls :func:`step_tiny_controllers` once per process. The
kernels then see exactly the argument types the controllers give them (no call with
dimensions typed in by hand that could drift from the real ones): an RTI controller of
horizon 2 is stepped through its generic first feedback (``set_x0_kernel``,
``linearize_into``, ``row_kernel``), the fused phases (``prepare_phase`` and
``feedback_phase`` with OSQP's C API; ``prepare_kernel``, ``feedback_kernel``, ``post_kernel``
without it) and a projection of a command onto the stability row
(``project_kernel``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import capi_kernels
from .config import NmpcConfig
from .paths import Circle
from .reference import Reference
from .rti import RtiController
from .vehicle import Vehicle

#: the tiny problem: horizon 2, the paper's circle, numba kernels
_HORIZON = 2
_STEPS = 3


def step_tiny_controllers() -> None:
    """Build RTI controllers of horizon 2 and step them through the loop's compiled paths:
    with OSQP's C API called from the phase kernels where that works, and through the osqp
    Python interface (the path taken where it does not: only there)."""
    _step_tiny(capi=True)
    if not capi_kernels.CAPI:  # (the path without the C API: compiled only where it is taken)
        _step_tiny(capi=False)
    # the dead-time prediction and the disturbance estimators' kernels (the bridge's
    # controllers on a real autopilot use them)
    _step_tiny(True, dead_time=0.2, disturbance="model", disturbance_lead_s=0.5)
    _step_tiny(True, disturbance="velocity", disturbance_window_s=0.3)


def _step_tiny(capi: bool, **settings: Any) -> None:
    ctrl = RtiController(
        Vehicle.m100(),
        Reference(Circle.paper(), math.pi / 20),
        NmpcConfig(horizon=_HORIZON, kernels="numba", **settings),
    )
    ctrl.qp.use_capi = ctrl.qp.use_capi and capi  # (before OSQP's set-up, in initialize)
    dt = ctrl.config.dt_s
    x = np.zeros(8)
    ctrl.initialize(x, 0.0)
    for k in range(_STEPS):  # the first feedback is generic, the others fused
        ctrl.feedback(x, k * dt)
        ctrl.prepare((k + 1) * dt)
    # a command off the stability row, projected onto it and the box (as after a fallback)
    a = [1.0, 0.0, 0.0, 0.0]
    ctrl._project([1.0, 0.0, 0.0, 0.0], a, -0.5)
