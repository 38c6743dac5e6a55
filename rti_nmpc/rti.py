"""Real-time-iteration NMPC (SPEC section 5): one QP per sample, split acados-style into

* :meth:`RtiController.prepare` — before the measurement: shift the previous solution
  one stage, sample the reference, linearize the RK4 dynamics along the guess (analytic
  Jacobians), Gauss-Newton tracking cost and convexified obstacle model;
* :meth:`RtiController.feedback` — after the measurement: set ``x_0``, the Lyapunov
  stability row (1d), one OSQP update + warm-started solve, apply ``u_0``.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from .ocp import ShootingController
from .result import StepResult

Array = NDArray[np.float64]


class RtiController(ShootingController):
    """Real-time-iteration SQP controller: ``step(x, t) -> StepResult``.

    Args:
        vehicle: the prediction model's parameters.
        reference: the time-parameterized reference (eq. (A1)).
        config: problem and solver settings (defaults: the paper's).
    """

    def __init__(self, vehicle, reference, config=None) -> None:  # type: ignore[no-untyped-def]
        super().__init__(vehicle, reference, config)
        self._prepared_t: float | None = None
        self._prep_s = 0.0

    def prepare(self, t: float) -> None:
        """Preparation phase for the feedback at time ``t`` (s): shift, sample, linearize."""
        t0 = time.perf_counter()
        if not self.initialized:
            self._prepared_t = None  # nothing to linearize along yet: done in feedback
            self._prep_s = 0.0
            return
        k = round((t - self._t_solution) / self._dt) if math.isfinite(self._t_solution) else 0
        if k < 0 or k > self.n_stages:
            self.reset()
            self._prepared_t = None
            self._prep_s = 0.0
            return
        if k > 0:
            self._shift(k)
        self._ref = self._sample_reference(t)
        self._fill(self._ref)
        self.qp.push_all()
        if self.y is not None:
            self.qp.warm_start(self._z_guess(), self.y)
        self._prepared_t = t
        self._prep_s = time.perf_counter() - t0

    def feedback(self, x: Array, t: float | None = None) -> StepResult:
        """Feedback phase: solve for the measured state ``x`` (8,) and return ``u_0``.

        ``t`` defaults to the time of the last :meth:`prepare`; if the controller was not
        prepared (first step, after a reset) preparation happens here and is counted in
        the feedback time.
        """
        t_start = time.perf_counter()
        tt = self._prepared_t if t is None else t
        if tt is None:
            tt = self._t_solution if math.isfinite(self._t_solution) else 0.0
        prep_s = self._prep_s
        self._prep_s = 0.0
        xa = np.asarray(x, dtype=float)
        if xa.shape != (8,) or not math.isfinite(float(xa.sum())):  # NaN/inf anywhere -> sum
            self._prepared_t = None
            return self._invalid(tt, prep_s, t_start)
        xa = self._align_yaw(xa)
        if self._prepared_t is None or self._prepared_t != tt or self._ref is None:
            if not self.initialized:
                self._rollout_guess(
                    xa, self.reference.sample(tt + self._stage_times, psi_hint=float(xa[3]))
                )
                self._t_solution = tt
            else:
                k = round((tt - self._t_solution) / self._dt)
                if k > 0:
                    self._shift(min(k, self.n_stages))
            self._ref = self._sample_reference(tt)
            self._fill(self._ref)
        self._prepared_t = None
        out = self._solve_at(xa, self._ref)
        iters = out.solution.iterations if out.solution is not None else 0
        return self._finish(xa, tt, self._ref, out, prep_s, t_start, iters, 1)

    def step(self, x: Array, t: float) -> StepResult:
        """Prepare (if not yet prepared for ``t``) and feed back the measured state ``x``."""
        if self._prepared_t != t:
            self.prepare(t)
        return self.feedback(x, t)
