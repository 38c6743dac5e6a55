"""Fully iterated SQP on the same QP machinery: the optimality reference for RTI.

Each step starts from the shifted previous solution and repeats linearize -> QP ->
step until the step is below ``tol`` (Gauss-Newton Hessian, convexified obstacle
model). A backtracking line search on the l1 merit ``J(z) + nu |defects|_1`` guards
the full step.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from .config import NmpcConfig, OsqpSettings
from .controller import WholeStep
from .measurement import as_state
from .model import rk4
from .outcome import SolveOutcome, retry_cold
from .reference import Reference, ReferenceSamples
from .result import Fallback, StepResult
from .shooting import ShootingController
from .vehicle import Vehicle

Array = NDArray[np.float64]

#: OSQP settings accurate enough for a converged reference solution.
TIGHT_OSQP = OsqpSettings(
    eps_abs=1e-10,
    eps_rel=1e-10,
    max_iter=50000,
    time_limit_s=0.0,
    polishing=True,
    check_termination=25,
)


class SqpController(ShootingController, WholeStep):
    """SQP iterated to convergence; ``step(x, t) -> StepResult``.

    Args:
        vehicle, reference, config: as for :class:`~rti_nmpc.rti.RtiController`;
            ``config.osqp`` is replaced by ``qp_settings``.
        max_iterations: cap on QP solves per step.
        tol: convergence threshold on ``|z_new - z|_inf``.
        qp_settings: OSQP settings for the inner QPs (default: :data:`TIGHT_OSQP`).
    """

    def __init__(
        self,
        vehicle: Vehicle,
        reference: Reference,
        config: NmpcConfig | None = None,
        max_iterations: int = 50,
        tol: float = 1e-9,
        qp_settings: OsqpSettings | None = None,
    ) -> None:
        cfg = config if config is not None else NmpcConfig()
        cfg = replace(cfg, osqp=qp_settings if qp_settings is not None else TIGHT_OSQP)
        super().__init__(vehicle, reference, cfg)
        self.max_iterations = max_iterations
        self.tol = tol
        self.last_step_norm = math.inf

    def _merit(self, ref: ReferenceSamples, x: Array, nu: float) -> float:
        cfg = self.config
        ex = self.X - ref.state
        j = float(np.sum(self._qx_w * ex * ex))
        uref = self._u_ref if cfg.input_cost_about == "reference" else 0.0
        eu = self.U - uref
        j += float(np.sum(cfg.r * eu * eu))
        if self._obstacles is not None:
            j += float(self._obstacles.evaluate(self.X[:-1, :2])[0].sum())
        defects = (
            self.X[1:]
            - rk4(self.X[:-1], self.U, self._dt, self._s, self._f, cfg.model_substeps)
            - self._dist_step()
        )
        return j + nu * (float(np.abs(defects).sum()) + float(np.abs(self.X[0] - x).sum()))

    def step(self, x: Array, t: float) -> StepResult:
        """Solve P(x(t)) to convergence at the measured state ``x`` (8,) and time ``t`` (s).

        With a dead time ``D`` the problem is P(x_hat(t + D)), the measurement predicted over
        the commands in flight (as for :class:`~rti_nmpc.rti.RtiController`). A rejected
        measurement gives ``Status.INVALID_MEASUREMENT`` and ``u0 = 0``
        (:mod:`rti_nmpc.measurement`); SQP iterations from the shifted guess that end in a failed
        QP are repeated once from a cold start (the rolled-out LBSC guess)."""
        t_start = time.perf_counter()
        xa = as_state(x)
        if xa is None or not self._accepts(xa, t):  # rejected (rti_nmpc.measurement)
            return self._rejected(t, 0.0, t_start)
        t = float(t)
        if not self._compensating:
            return self._step_at(xa, t, t_start)
        res = self._step_at(self._predict_measured(xa, t), t + self._shift_s, t_start)
        self._record_sent(res, t)
        return res

    def _step_at(self, xa: Array, t: float, t_start: float) -> StepResult:
        """:meth:`step` for the (predicted) state ``xa`` and the problem's time ``t``."""
        if xa.shape != (8,) or not np.all(np.isfinite(xa)):
            return self._invalid(t, 0.0, t_start)
        xa = self._align_yaw(xa)
        cold = not self.initialized
        if not cold:
            k = round((t - self._t_solution) / self._dt)
            cold = k < 0 or k > self.n_stages
            if not cold and k > 0:
                self._shift(k)
            if not cold and self._jumped(xa):  # the guess is for another state
                cold = True
                self.cold_restarts += 1
        if cold:
            self._rollout_guess(
                xa, self.reference.sample(t + self._stage_times, psi_hint=float(xa[3]))
            )
            self._cold_start_qp()
        ref = self._sample_reference(t)
        outcome, qp_iters, n_iter = self._iterate(xa, ref)
        if not cold and retry_cold(outcome):  # a warm start failed: once more, cold
            self.cold_restarts += 1
            self._rollout_guess(xa, ref)
            self._cold_start_qp()
            outcome, more_qp, more_sqp = self._iterate(xa, ref)
            qp_iters += more_qp
            n_iter += more_sqp
        # the final QP solution is the converged point (its u0 satisfies the row exactly)
        return self._finish(xa, t, ref, outcome, 0.0, t_start, qp_iters, n_iter)

    def _iterate(self, xa: Array, ref: ReferenceSamples) -> tuple[SolveOutcome, int, int]:
        """SQP iterations from the current guess at the state ``xa``: the last solve's outcome,
        the ADMM iterations and the QP solves."""
        qp_iters = 0
        outcome = None
        n_iter = 0
        for n_iter in range(1, self.max_iterations + 1):  # noqa: B007
            self._fill(ref)
            x_old, u_old = self.X.copy(), self.U.copy()
            outcome = self._solve_at(xa, ref)
            sol = outcome.solution
            qp_iters += sol.iterations if sol is not None else 0
            if outcome.fallback is not Fallback.NONE or sol is None:
                break
            z = np.asarray(sol.z)
            x_new, u_new = z[self._idx_x], z[self._idx_u]
            nu = 10.0 * (float(np.abs(sol.y).max()) + 1.0)
            phi0 = self._merit(ref, xa, nu)
            alpha = 1.0
            for _ in range(12):
                self.X[:] = x_old + alpha * (x_new - x_old)
                self.U[:] = u_old + alpha * (u_new - u_old)
                if self._merit(ref, xa, nu) <= phi0 + 1e-12 * abs(phi0) or alpha < 1e-3:
                    break
                alpha *= 0.5
            step_norm = alpha * float(max(np.abs(x_new - x_old).max(), np.abs(u_new - u_old).max()))
            self.y = np.array(sol.y, dtype=float)
            self.last_step_norm = step_norm
            if alpha == 1.0 and step_norm < self.tol:
                break
        assert outcome is not None
        return outcome, qp_iters, n_iter
