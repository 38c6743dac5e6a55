"""Closed-loop step-time measurement on the nominal model (used by benchmarks and profiling).

Runs the paper's circle (or any reference) for a number of 0.1 s samples with the
controller's own model as the plant, timing each phase with ``time.perf_counter``:
preparation (before the measurement), feedback (measurement -> command) and total.
Speed is reported as statistics, never asserted in tests.
"""

from __future__ import annotations

import gc
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rti_nmpc.config import NmpcConfig
from rti_nmpc.deadtime import DeadTime
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle
from rti_nmpc.reference import Reference, wrap_angle
from rti_nmpc.result import StepResult
from rti_nmpc.rti import RtiController
from rti_nmpc.vehicle import Vehicle

Array = NDArray[np.float64]
PERCENTILES = (50.0, 90.0, 99.0, 99.9)


def stats_ms(seconds: Array) -> dict[str, float]:
    """p50/p90/p99/p99.9/max of a sample of durations, in milliseconds."""
    ms = 1e3 * np.asarray(seconds, dtype=float)
    p = np.percentile(ms, PERCENTILES)
    return {
        "p50": float(p[0]),
        "p90": float(p[1]),
        "p99": float(p[2]),
        "p999": float(p[3]),
        "max": float(ms.max()),
    }


@dataclass
class TimingRun:
    """Per-step records of one closed-loop timing run."""

    horizon: int
    preparation_s: Array
    feedback_s: Array
    total_s: Array
    qp_iterations: NDArray[np.int64]
    statuses: Counter[str] = field(default_factory=Counter)
    fallback_steps: int = 0
    tracking_cost: float = 0.0
    max_abs_u: float = 0.0
    sample_period_s: float = 0.1
    setup_s: float = 0.0
    #: per step (steps, 4), s: the preparation's and the feedback's compiled call, OSQP's
    #: update (refactorization) and solve timers (:meth:`RtiController.phase_seconds`; NaN
    #: where the phases did not run as the compiled C-API calls)
    phases: Array | None = None

    def deadline_misses(self, budget_s: float | None = None) -> dict[str, int]:
        """Steps whose total time exceeded the sample period (and ``budget_s`` if given)."""
        out = {"sample_period": int(np.sum(self.total_s > self.sample_period_s))}
        if budget_s is not None:
            out["budget"] = int(np.sum(self.total_s > budget_s))
        return out

    def summary(self) -> dict[str, object]:
        """Machine-readable summary (the ``horizons`` entries of ``rti-nmpc profile --json``)."""
        return {
            "N": self.horizon,
            "total_ms": stats_ms(self.total_s),
            "feedback_ms": stats_ms(self.feedback_s),
            "preparation_ms": stats_ms(self.preparation_s),
            "qp_iters": {
                "p50": float(np.median(self.qp_iterations)),
                "max": int(self.qp_iterations.max()),
            },
            "status_counts": dict(self.statuses),
            "fallback_steps": self.fallback_steps,
            "tracking_cost": self.tracking_cost,
            "max_abs_u": self.max_abs_u,
            "setup_ms": 1e3 * self.setup_s,
            "breakdown_ms": self.breakdown(),
        }

    def breakdown(self) -> dict[str, dict[str, float]] | None:
        """Where each phase's time goes, p50 and p99 in ms: its compiled call (of which OSQP's
        update, the refactorization, or its solve) and Python (the phase's time minus the
        compiled call: argument handling, checks, the result record). None when no step ran
        as the compiled C-API calls."""
        ph = self.phases
        if ph is None or not np.isfinite(ph).any():
            return None
        ok = np.all(np.isfinite(ph), axis=1)

        def pct(v: Array) -> dict[str, float]:
            return {
                "p50": float(np.percentile(1e3 * v, 50)),
                "p99": float(np.percentile(1e3 * v, 99)),
            }

        prep, fb = self.preparation_s[ok], self.feedback_s[ok]
        return {
            "preparation_compiled": pct(ph[ok, 0]),
            "preparation_osqp_update": pct(ph[ok, 2]),
            "preparation_python": pct(prep - ph[ok, 0]),
            "feedback_compiled": pct(ph[ok, 1]),
            "feedback_osqp_solve": pct(ph[ok, 3]),
            "feedback_python": pct(fb - ph[ok, 1]),
        }


def run_timing(
    horizon: int,
    steps: int = 400,
    config: NmpcConfig | None = None,
    vehicle: Vehicle | None = None,
    reference: Reference | None = None,
    x0: Array | None = None,
    freeze_gc: bool = False,
    on_step: Callable[[RtiController, Array, float, StepResult], None] | None = None,
    plant_delay_s: float = 0.0,
) -> TimingRun:
    """Closed loop of ``steps`` samples at horizon ``horizon``; the plant is the nominal model
    (RK4, 10 substeps). The controller is initialized (first guess, OSQP setup) before the
    loop and that time is reported as ``setup_s``; every sample is then timed alike:
    preparation for sample k+1 runs right after command k is applied.

    The tracking cost is ``sum_k |x_k - x_r(t_k)|_Q^2 + |u_k|_R^2`` (yaw error wrapped).
    ``on_step(controller, x, t, result)`` is called after each feedback (outside the timed phases),
    e.g. to solve the same QP with another back-end. ``plant_delay_s``: the plant's dead time
    (every axis); the controller compensates what ``config.dead_time`` says."""
    veh = vehicle if vehicle is not None else Vehicle.m100()
    ref = reference if reference is not None else Reference(Circle.paper(), math.pi / 20)
    cfg = (config if config is not None else NmpcConfig()).with_(horizon=horizon)
    ctrl = RtiController(veh, ref, cfg)
    x = np.zeros(8) if x0 is None else np.asarray(x0, dtype=float).copy()
    setup_s = ctrl.initialize(x, 0.0)  # OSQP setup and the first guess, outside the loop
    prep = np.zeros(steps)
    fb = np.zeros(steps)
    tot = np.zeros(steps)
    iters = np.zeros(steps, dtype=np.int64)
    phases = np.full((steps, 4), np.nan)
    statuses: Counter[str] = Counter()
    fallbacks = 0
    cost = 0.0
    umax = 0.0
    q, r = cfg.q, cfg.r
    dt = cfg.dt_s
    ref_states = ref.sample(dt * np.arange(steps)).state
    plant = DeadTime(veh, plant_delay_s, dt) if plant_delay_s > 0 else None
    gc_was_enabled = gc.isenabled()
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        for k in range(steps):
            t = k * dt
            res = ctrl.feedback(x, t)
            prep[k] = res.timing.preparation_s
            fb[k] = res.timing.feedback_s
            tot[k] = res.timing.total_s
            iters[k] = res.qp_iterations
            ph = ctrl.phase_seconds()
            if ph is not None and res.status.ok and not res.used_fallback:
                phases[k] = ph
            statuses[res.status.value] += 1
            fallbacks += res.used_fallback
            e = x - ref_states[k]
            e[3] = float(wrap_angle(e[3]))
            cost += float(e @ (q * e) + res.u0 @ (r * res.u0))
            umax = max(umax, float(np.abs(res.u0).max()))
            if on_step is not None:
                on_step(ctrl, x, t, res)
            if plant is None:
                x = rk4_step(veh, x, res.u0, dt, 10)
            else:  # the model over [t, t + dt] with the delayed commands (RK4, dt / 5 steps)
                plant.record(res.u0, t)
                x = plant.advance(x, t, dt)
            ctrl.prepare(t + dt)
    finally:
        if freeze_gc:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()
    return TimingRun(
        horizon, prep, fb, tot, iters, statuses, fallbacks, cost, umax, dt, setup_s, phases
    )
