"""Run a :class:`~sim.scenario.Scenario` in closed loop and record a :class:`~sim.log.SimLog`.

Sample loop (sample period ``dt``), for ``k = 0 .. n_steps - 1``:

0. ``initialize(y_0, 0)`` does the one-time setup before the loop (its time is
   ``meta["setup_s"]``, not a step time; the RTI controller's first guess and OSQP setup);
1. ``feedback(y_k, t_k)``: the controller receives the measurement ``y_k`` taken at ``t_k``
   and returns ``u_k`` (the RTI controller's preparation for ``t_k`` already ran after the
   previous sample, so ``feedback`` is the only work between measurement and command; SQP
   and LBSC do their whole step here);
2. row ``k`` of the log is written (true state, measurement, reference, ``u_k``, ...);
3. the plant applies ``u_k`` from ``t_k + delay`` and returns ``y_{k+1}``;
4. ``prepare(t_{k+1})`` (a no-op for SQP and LBSC).

Every controller is used through the :class:`~rti_nmpc.controller.Controller` protocol.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from rti_nmpc import LbscController, RtiController, SqpController
from rti_nmpc.controller import Controller
from rti_nmpc.errors import MeasurementError
from rti_nmpc.measurement import measurement_problem
from sim.log import LogRecorder, SimLog
from sim.plant import Plant
from sim.scenario import Scenario

ProgressFn = Callable[[int, int], None]


def make_controller(sc: Scenario, realtime: bool = False) -> Controller:
    """The controller of the scenario (nominal model, the scenario's reference).

    Offline (``realtime=False``) OSQP's wall-clock time limit is off, so that a simulation
    gives the same numbers however loaded the machine is (the iteration cap still bounds a
    solve); a flight (``realtime=True``) keeps the configured limit."""
    ref = sc.reference()
    cfg = sc.nmpc if realtime else replace(sc.nmpc, osqp=replace(sc.nmpc.osqp, time_limit_s=0.0))
    if sc.controller_kind == "lbsc":
        return LbscController(sc.controller_vehicle, ref, cfg)
    if sc.controller_kind == "sqp":
        return SqpController(
            sc.controller_vehicle,
            ref,
            cfg,
            max_iterations=sc.sqp_max_iterations,
            tol=sc.sqp_tol,
        )
    return RtiController(sc.controller_vehicle, ref, cfg)


def make_plant(sc: Scenario) -> Plant:
    """The scenario's plant at its initial state."""
    return Plant(sc.plant, np.asarray(sc.x0, dtype=float), sc.dt_s, 0.0)


def log_meta(
    sc: Scenario, label: str | None = None, *, source: str = "sim", **extra: Any
) -> dict[str, Any]:
    """Metadata stored with the log (JSON-able): the scenario's, ``source`` ("sim", or
    "mavlink" for a flight) and the caller's ``extra`` keys (a flight: connection, dialect,
    frame, anchor; JSON-able values)."""
    return {
        "name": label or sc.name,
        "scenario_name": sc.name,
        "dt_s": sc.dt_s,
        "u_max": sc.nmpc.u_max,
        "alpha1": sc.nmpc.alpha1,
        "alpha2": sc.nmpc.alpha2,
        "obstacles": [{"center_m": list(o.center_m), "radius_m": o.radius_m} for o in sc.obstacles],
        "scenario": sc.to_mapping(),
        "controller": sc.controller_mapping(),
        "source": source,
        **extra,
    }


def run(sc: Scenario, progress: ProgressFn | None = None, label: str | None = None) -> SimLog:
    """Simulate ``sc`` from t = 0 and return its log.

    Stops early only if the true state becomes non-finite. ``label`` names the run in
    the log (default: the scenario's name)."""
    ctrl = make_controller(sc)
    plant = make_plant(sc)
    ref = sc.reference()
    n = sc.n_steps
    times = sc.dt_s * np.arange(n)  # the run starts at t = 0 (t0_s only shifts the timing law)
    refs = ref.sample(times, psi_hint=float(sc.x0[3])).state
    rec = LogRecorder(log_meta(sc, label))
    y = plant.measure()
    problem = measurement_problem(sc.x0, 0.0, sc.nmpc.measurement_bounds)
    if problem is not None:  # every step would be rejected: say so instead of holding
        raise MeasurementError(
            f"{sc.name}: the controller rejects the initial state: {problem} "
            "(see [controller] measurement_max_position_m, ..._yaw_rad, ..._velocity_m_s, "
            "..._yaw_rate_rad_s)"
        )
    # one-time setup (first guess, OSQP setup) outside the loop, as on a vehicle
    rec.meta["setup_s"] = float(ctrl.initialize(y, float(times[0]) if n else 0.0))
    for k in range(n):
        t = float(times[k])
        res = ctrl.feedback(y, t)
        rec.add(t, plant.state, refs[k], res.u0, res, measured=y, wind=plant.wind(t))
        y = plant.step(res.u0, t)
        if not np.all(np.isfinite(plant.state)):
            break
        ctrl.prepare(t + sc.dt_s)  # (a no-op for the controllers without a preparation)
        if progress is not None:
            progress(k + 1, n)
    return rec.finish()


class ProgressBar:
    """A progress bar for :func:`run`'s ``progress`` callback (``bar(done, total)``), drawn by
    tqdm: rate and time left, a widget in a notebook, nothing when ``stream`` (default
    stderr) is not a terminal (piped, redirected). :meth:`close` ends it early (a run that
    stopped before ``total``)."""

    def __init__(self, label: str, stream: Any = None, width: int | None = None) -> None:
        from tqdm.auto import tqdm as auto_tqdm

        self.stream = stream if stream is not None else sys.stderr
        self._tqdm = auto_tqdm
        # (in Jupyter tqdm.auto is the notebook widget, which draws whatever the stream)
        notebook = any(c.__module__ == "tqdm.notebook" for c in auto_tqdm.__mro__)
        self.enabled = notebook or bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self.width = width  # total columns (None: the terminal's)
        self._bar: Any = None

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        if self._bar is None:
            self._bar = self._tqdm(
                total=total,
                desc=self.label,
                unit="step",
                file=self.stream,
                mininterval=0.1,
                ncols=self.width,
                dynamic_ncols=self.width is None,
                leave=True,
            )
        self._bar.update(min(done, total) - self._bar.n)
        if done >= total:
            self.close()

    def close(self) -> None:
        """End the bar (idempotent)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
