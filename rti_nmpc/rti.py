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
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import capi_kernels, kernels, osqp_capi, rti_kernels
from .config import NmpcConfig
from .frame import KernelFrame
from .kernels import as_kernel_arg
from .measurement import as_state, require_initial_state, time_ok
from .outcome import SolveOutcome, out_iterations, retry_cold
from .packs import Guess, ProblemParams, ReferenceCache, RowState
from .qp import INF, QpSolution
from .reference import Reference
from .result import (
    _OSQP_STATUS,
    Fallback,
    PhaseSeconds,
    StabilityInfo,
    Status,
    StepResult,
    Timing,
    status_from_osqp,
)
from .shooting import ShootingController
from .vehicle import Vehicle

Array = NDArray[np.float64]


#: which pack of the kernel frame is the reference cache (rebuilt when the cache is refilled)
_FRAME_REFERENCE = 3
_STATE_SHAPE = (8,)
#: a cold solve (after a jump, a rejected measurement, a failed warm solve) may take this
#: many times OSQP's iteration cap: it starts far from the solution, and is rare
COLD_CAP_FACTOR = 4

#: what :func:`rti_nmpc.rti_kernels.feedback_kernel` returns: ``(b, V, vdot_lbsc, feasible,
#: softened, fallback, |a|_1)`` of the stability row at the measurement
FeedbackRow = tuple[float, float, float, bool, bool, bool, float]


class RtiController(ShootingController):
    """Real-time-iteration SQP controller: ``step(x, t) -> StepResult``.

    Args:
        vehicle: the prediction model's parameters.
        reference: the time-parameterized reference (eq. (A1)).
        config: problem and solver settings (defaults: the paper's).
    """

    def __init__(
        self, vehicle: Vehicle, reference: Reference, config: NmpcConfig | None = None
    ) -> None:
        super().__init__(vehicle, reference, config)
        self._prepared_t: float | None = None
        self._prep_s = 0.0
        self._fused_t: float | None = None  # time the fused preparation was done for
        self._k0 = 0
        self._yaw_branch = 0
        cfg = self.config
        # the fused phases call OSQP's C API from compiled code where it works (osqp_capi)
        self.qp.use_capi = self._fused_ok and capi_kernels.CAPI
        if self._fused_ok and not capi_kernels.CAPI:
            kernels.announce_fallback("capi", str(osqp_capi.layout_problem() or "no llvmlite"))
        #: what the fused kernels read (rti_nmpc.rti_kernels): constants and the guess buffers
        self._params = ProblemParams(
            self._qx2,
            self._s,
            self._f,
            float(cfg.alpha1),
            float(cfg.alpha2),
            bool(cfg.stability_constraint),
            float(cfg.u_max),
            {"soften": 0, "fallback": 1, "drop": 2}[cfg.infeasible_policy],
            INF,
        )
        self._guess_arg = as_kernel_arg(
            Guess(self.X, self.U, self._nxt, self._y_shift.astype(np.int64), self._y_store)
        )
        self._row_arg = as_kernel_arg(
            RowState(
                self._a_hat,
                self._u0_hat,
                self._xa_buf,
                self._a_buf,
                self._h_buf,
                self._u_buf,
                self._dist,
            )
        )
        self._params_arg = as_kernel_arg(self._params)
        self._inexact_prim_res = float(cfg.inexact_prim_res)
        self._stab_on = bool(cfg.stability_constraint)
        self._same_tol = 1e-6 * self._dt  # (see _same_time)
        self._kref: ReferenceCache | None = None
        self._kref_arg: tuple[Any, ...] = ()
        self._ws_arg: tuple[Any, ...] | None = None  # (set at the first fused preparation)
        self._bounds_arg: tuple[Any, ...] = ()
        self._scaling_arg: tuple[Any, ...] = ()
        #: every pack of the fused phases as two flat tables, when they call OSQP's C API
        #: (rti_nmpc.frame; None: not through it)
        self._frame: KernelFrame | None = None
        self._fast = False  # feedback may go straight to the compiled phase (see feedback)
        self._prep_kernel_s = math.nan  # the last compiled calls' wall times (phase_seconds)
        self._fb_kernel_s = math.nan
        self._z_buf = np.zeros(0)  # the solution of the C-API feedback phase (y: _y_store)

    def initialize(self, x: Array, t: float) -> float:
        """Build the first guess from the state ``x`` at time ``t`` (rollout of the saturated
        LBSC law), fill the QP, run OSQP's one-time setup and solve that first QP now,
        outside the control loop (:meth:`_solve_first`): the first feedback at ``x`` then
        starts from its solution, not from zero duals.

        Optional: without it the first :meth:`feedback` does this work (and solves the first
        QP cold). Returns the seconds it took. With a dead time, the vehicle is assumed to
        have been holding (zero commands) before ``t``."""
        t0 = time.perf_counter()
        require_initial_state(x, t, self._x_bounds)
        xa = np.asarray(x, dtype=float)
        self.reset()
        xa = self._predict_measured(xa, t)
        t = t + self._shift_s
        self._rollout_guess(xa, self.reference.sample(t + self._stage_times, psi_hint=float(xa[3])))
        self._t_solution = t
        self._ref = self._sample_reference(t)
        self._fill(self._ref)
        self.qp.push_all()
        self.qp.warm_start(self._z_guess(), None)
        self._solve_first(xa)
        self._prepared_t = t
        self._prep_s = 0.0
        if self._fused_ok and self.qp.fused_ready and self._cache is not None:
            self._workspace_args()  # the kernel frame is built here, not in the first step
        return time.perf_counter() - t0

    #: OSQP calls of :meth:`_solve_first` at most (each up to ``osqp.max_iter`` iterations)
    FIRST_SOLVE_CALLS = 10

    def _solve_first(self, xa: Array) -> None:
        """Solve the first QP (at the initial state ``xa``, along the rollout guess) to OSQP's
        tolerance, for :meth:`initialize`. OSQP keeps its iterate between solves, so each call
        continues the last one (at most :data:`FIRST_SOLVE_CALLS` calls). The first feedback
        at ``xa`` converges in a few iterations from OSQP's iterate; the guess stays the
        rollout (the linearization point) and takes the solution's duals, for a preparation
        at the same time first. Cold, that QP is the start-up's worst at long horizons
        (circle from rest, N = 20 / 50: 192 / 219 ADMM iterations, with the stability row or
        without; from the solution: 3). If it is not solved (the row infeasible under the
        ``"fallback"`` policy, a failed solve, still capped after the calls), the first
        feedback starts cold, as without this."""
        ref = self._ref
        assert ref is not None  # (sampled by initialize)
        out = self._solve_at(xa, ref)
        for _ in range(self.FIRST_SOLVE_CALLS - 1):
            if out.status is Status.SOLVED or not (out.status.ok or out.status.capped):
                break
            out = self._solve_at(xa, ref)  # (solved inaccurate or capped: continue)
        if out.status.ok and out.fallback is Fallback.NONE and out.solution is not None:
            self.y = out.solution.y
        else:
            self.qp.push_all()
            self.qp.warm_start(self._z_guess(), None)

    def phase_seconds(self) -> PhaseSeconds | None:
        """Where the last step's time went, when its phases ran as the compiled C-API calls
        (None otherwise): the wall time of each compiled call (Python's share of a phase is
        its :class:`~rti_nmpc.result.Timing` minus that) and OSQP's own timers inside them
        (the update: the KKT refactorization; the solve: the ADMM iterations)."""
        times = self.qp.osqp_times
        if times is None or self._frame is None:
            return None
        return PhaseSeconds(
            self._prep_kernel_s, self._fb_kernel_s, float(times[2]), float(times[1])
        )

    def reset(self) -> None:
        """:meth:`ShootingController.reset`, and forget a preparation made before it."""
        super().reset()
        self._prepared_t = None
        self._fused_t = None

    def prepare(self, t: float) -> None:
        """Preparation phase for the feedback at time ``t`` (s, the measurement's time): shift,
        sample, linearize. With a dead time ``D`` the problem is prepared for ``t + D``."""
        t0 = time.perf_counter()
        if not time_ok(t):  # NaN, inf: nothing to prepare (the feedback reports the time)
            self._prepared_t = None
            self._prep_s = 0.0
            return
        t = t + self._shift_s
        if not self.initialized:
            self._prepared_t = None  # nothing to linearize along yet: done in feedback
            self._prep_s = 0.0
            return
        k = round((t - self._t_solution) / self._dt) if math.isfinite(self._t_solution) else 0
        if k < 0 or k > self.n_stages:
            self._reset_guess()
            self._prepared_t = None
            self._prep_s = 0.0
            return
        if self._fused_ok and k <= 1 and self.qp.fused_ready:
            self._prepare_fused(t, k == 1)
            self._t_solution = t  # the guess's stage 0 is now at t
            self._prepared_t = t
            self._prep_s = time.perf_counter() - t0
            return
        if k > 0:
            self._shift(k)
        self._t_solution = t
        self._ref = self._sample_reference(t)
        self._fill(self._ref)
        self.qp.push_all()
        if self.y is not None:
            self.qp.warm_start(self._z_guess(), self.y)
        else:  # after a fallback or a reset: not OSQP's last (failed) iterate
            self.qp.cold_start(self._z_guess())
        self._prepared_t = t
        self._prep_s = time.perf_counter() - t0

    def _kernel_reference(self) -> tuple[Any, ...]:
        """The cached reference grid as the fused kernels take it (rebuilt when refilled)."""
        c = self._cache
        assert c is not None
        kref = self._kref
        if kref is None or kref.state is not c.state or kref.q_u is not self._q_u:
            kref = ReferenceCache(c.state, c.eta_dot, c.eta_ddot, self._q_u)
            self._kref = kref
            self._kref_arg = as_kernel_arg(kref)
            if self._frame is not None:
                self._frame.replace(_FRAME_REFERENCE, self._kref_arg)
        return self._kref_arg

    def _workspace_args(self) -> tuple[Any, ...]:
        """The QP's workspace as the fused kernels take it (the QP is set up by then), and its
        bounds and scaling for the feedback and post kernels."""
        if self._ws_arg is None:
            ws = self.qp.workspace
            assert ws is not None
            self._ws_arg = as_kernel_arg(ws)
            self._bounds_arg = as_kernel_arg(ws.bounds)
            self._scaling_arg = as_kernel_arg(ws.scaling)
            capi = self.qp.capi
            if capi is not None:  # every pack in one frame (rti_nmpc.frame)
                self._z_buf = np.zeros(self.qp.nz)
                self._frame = KernelFrame(
                    (self._lin_arg, self._params_arg, self._ws_arg, self._kernel_reference(),
                     self._guess_arg, self._row_arg, capi,
                     (self._z_buf, self._x_bounds, self._jump_tol))
                )  # fmt: skip
                # the feedback's fast path (:meth:`feedback`): the measurement is the problem's
                self._fast = not (self._compensating or self._dist_on)
        return self._ws_arg

    def _prepare_fused(self, t: float, shift: bool) -> None:
        """:meth:`prepare` in one compiled kernel + one OSQP update (see
        :func:`rti_nmpc.rti_kernels.prepare_kernel`)."""
        qp = self.qp
        k0 = self._cache_index(t)
        has_y = self.y is not None
        y = self.y if self.y is not None else self._y_zero
        ws = self._workspace_args()
        kref = self._kernel_reference()
        fr = self._frame
        if fr is not None:  # one compiled call, OSQP's C API included
            tk = time.perf_counter()
            m, scale, l1, rc = capi_kernels.prepare_phase(fr.ints, fr.floats, y, k0, shift, has_y)
            self._prep_kernel_s = time.perf_counter() - tk
        else:
            m, scale, l1 = rti_kernels.prepare_kernel(
                self._lin_arg, self._params_arg, ws, kref, self._guess_arg, self._row_arg, y, k0,
                shift, has_y,
            )  # fmt: skip
            rc = 1
        self._k0, self._yaw_branch = k0, m
        self._a_hat_scale, self._a_hat_l1 = scale, l1
        self._a_hat_l = self._a_hat.tolist()
        self._u0_hat_l = self._u0_hat.tolist()
        self._ref = None
        self._tail_pending = False
        if rc:  # (not through the C API, or a C call failed: the checked Python calls)
            qp.push_fused(has_y)
        self._fused_t = t

    def _feedback_capi(
        self, xa: Array, t: float, prep_s: float, t_start: float
    ) -> StepResult | None:
        """:meth:`feedback` after a fused preparation, in one compiled call that also solves
        through OSQP's C API (:func:`rti_nmpc.capi_kernels.feedback_phase`); slow paths
        (fallbacks) go through the generic code. None, with nothing touched, when ``xa`` is
        not plausible or jumped away from the guess (the caller's generic checks decide)."""
        fr = self._frame
        assert fr is not None
        tk = time.perf_counter()
        code, out = capi_kernels.feedback_phase(
            fr.ints, fr.floats, xa, self._k0, self._yaw_branch, self._a_hat_scale,
            self._a_hat_l1, self._inexact_prim_res,
        )  # fmt: skip
        self._fb_kernel_s = time.perf_counter() - tk
        if code:  # not plausible, or jumped away from the guess: nothing was touched
            return None
        self._fused_t = None
        self._prepared_t = None
        if out[10] and out[11]:  # usable and finite: the common case, in few operations
            return self._solved_fast(out, t, prep_s, t_start)
        row: FeedbackRow = out[:7]
        if row[5]:  # the policy says: fall back
            fb = self._fused_outcome(
                Status.NOT_SOLVED, Fallback.STABILITY_ROW_INFEASIBLE, None, row
            )
            return self._fused_fallback(fb, t, prep_s, t_start, 0)
        status_val, iters, prim, usable = out[7:11]
        status = status_from_osqp(status_val)
        # (the solution was not stored: the guess and the duals are the preparation's)
        sol = QpSolution(status_val, iters, self._z_buf.copy(), self._y_store.copy(), prim)
        fallback = Fallback.NON_FINITE_SOLUTION if usable else Fallback.SOLVER_FAILED
        fb = self._fused_outcome(
            status if not usable else Status.NUMERICAL_ERROR, fallback, sol, row
        )
        return self._fused_fallback(fb, t, prep_s, t_start, iters)

    def _feedback_fused(self, xa: Array, t: float, prep_s: float, t_start: float) -> StepResult:
        """:meth:`feedback` after a fused preparation: one kernel before and one after the
        OSQP solve; slow paths (fallbacks) go through the generic code."""
        if self._frame is not None:
            res = self._feedback_capi(xa, t, prep_s, t_start)
            # (None: a prediction outside the plausibility bounds or away from the guess)
            return res if res is not None else self._solve_cold(xa, t, prep_s, t_start)
        row: FeedbackRow = rti_kernels.feedback_kernel(
            self._params_arg,
            self._bounds_arg,
            self._kref_arg,  # (the preparation's: the same cache rows)
            self._row_arg,
            xa,
            float(self.X[0, 3]),
            self._k0,
            self._yaw_branch,
            self._a_hat_scale,
            self._a_hat_l1,
        )
        self._fused_t = None
        if row[5]:  # the policy says: fall back
            out = self._fused_outcome(
                Status.NOT_SOLVED, Fallback.STABILITY_ROW_INFEASIBLE, None, row
            )
            return self._fused_fallback(out, t, prep_s, t_start, 0)
        sol = self.qp.solve_fused()
        status = status_from_osqp(sol.status_val)
        if not self._usable(status, sol):
            out = self._fused_outcome(status, Fallback.SOLVER_FAILED, sol, row)
            return self._fused_fallback(out, t, prep_s, t_start, sol.iterations)
        res = self._fused_result(sol, status, row, t, prep_s, t_start)
        if res is not None:
            return res
        out = self._fused_outcome(Status.NUMERICAL_ERROR, Fallback.NON_FINITE_SOLUTION, sol, row)
        return self._fused_fallback(out, t, prep_s, t_start, sol.iterations)

    def _fused_result(
        self,
        sol: QpSolution,
        status: Status,
        row: FeedbackRow,
        t: float,
        prep_s: float,
        t_start: float,
    ) -> StepResult | None:
        """The step's result from a usable fused solve (None when it is not finite)."""
        cfg = self.config
        b, _, _, feasible, _, _, _ = row
        project = cfg.stability_constraint and feasible
        finite, projected, au = rti_kernels.post_kernel(
            self._scaling_arg,
            self._guess_arg,
            self._row_arg,
            sol.z,
            sol.y,
            b,
            cfg.u_max,
            project,
        )
        if not finite:
            return None
        out = (*row, sol.status_val, sol.iterations, sol.prim_res, True, True, projected, au)
        return self._solved_fast(out, t, prep_s, t_start)

    def _solved_fast(
        self, out: tuple[Any, ...], t: float, prep_s: float, t_start: float
    ) -> StepResult:
        """The step's result once a fused feedback stored a usable, finite solution, from
        :func:`~rti_nmpc.capi_kernels.feedback_phase`'s tuple (few Python operations: the hot
        path)."""
        b, v, vdl, feasible, softened, _, a_l1, sv, iters, _, _, _, projected, au = out
        self.y = self._y_store
        self._t_solution = t
        on = self._stab_on
        active = on and au - b >= -1e-4 * (a_l1 + abs(b))
        fb_s = time.perf_counter() - t_start
        return StepResult(
            self._u_buf.copy(),
            _OSQP_STATUS.get(sv, Status.NUMERICAL_ERROR),
            Fallback.NONE,
            self.X.copy(),
            self.U.copy(),
            iters,
            1,
            Timing(prep_s, fb_s, prep_s + fb_s),
            StabilityInfo(on, feasible, active, softened, projected, v, vdl + au - b, vdl),
            t,
            self._dist.copy() if self._dist_on else None,
        )

    def _fused_outcome(
        self, status: Status, fallback: Fallback, sol: QpSolution | None, row: FeedbackRow
    ) -> SolveOutcome:
        """A fused feedback that falls back, as the generic code's :class:`SolveOutcome`."""
        b, v, vdl, feasible, softened, _, _ = row
        a, h = self._a_buf.tolist(), self._h_buf.tolist()
        return SolveOutcome(status, fallback, sol, a, b, feasible, softened, v, h, vdl)

    def _fused_fallback(
        self, out: SolveOutcome, t: float, prep_s: float, t_start: float, iters: int
    ) -> StepResult:
        """Slow path of a fused feedback: a fallback, through the generic code (a failed warm
        solve is first repeated cold)."""
        xb = self._xa_buf
        if self.y is not None and retry_cold(out):  # a warm solve failed: once more, cold
            return self._solve_cold(xb.copy(), t, prep_s, t_start, max(1, iters))
        ref = self._window(self._k0, self._yaw_branch)
        return self._finish(xb.copy(), t, ref, out, prep_s, t_start, iters, 1)

    def _solve_cold(
        self, xa: Array, tt: float, prep_s: float, t_start: float, iters: int = 0
    ) -> StepResult:
        """Solve at ``xa`` (problem time ``tt``) from a cold start: the guess rolled out from
        ``xa`` under the saturated LBSC law, zero duals, OSQP's rho reset. Used when the
        measurement jumped away from the guess or a warm-started solve failed (``iters``: its
        ADMM iterations; the step then reports 2 QP solves), so that whatever earlier steps
        left in the guess or the solver cannot make a solvable problem fail."""
        self.cold_restarts += 1
        self._fused_t = None
        self._prepared_t = None
        self._rollout_guess(
            xa, self.reference.sample(tt + self._stage_times, psi_hint=float(xa[3]))
        )
        self._t_solution = tt
        self._ref = self._sample_reference(tt)
        self._fill(self._ref)
        self.qp.push_all()
        self._cold_start_qp()
        with self.qp.raised_cap(COLD_CAP_FACTOR):  # (a recovery, not the hot path)
            out = self._solve_at(xa, self._ref)
        n_solves = 2 if iters else 1
        iters += out_iterations(out)
        return self._finish(xa, tt, self._ref, out, prep_s, t_start, iters, n_solves)

    def feedback(self, x: Array, t: float | None = None) -> StepResult:
        """Feedback phase: solve for the measured state ``x`` (8,) taken at ``t`` (s) and
        return ``u_0``, the command to send now.

        ``t`` defaults to the time of the last :meth:`prepare`; if the controller was not
        prepared (first step, after a reset) preparation happens here and is counted in
        the feedback time. With a dead time ``D`` (``config.dead_time``), ``x`` is first
        predicted to ``t + D`` with the commands in flight (:mod:`rti_nmpc.deadtime`) and the
        problem, its stability row (1d) and the fallback are posed there; the result's
        ``t_s`` and ``x_pred`` refer to ``t + D``. The guarantee of (1d) is then a statement
        about the predicted state under the nominal model.

        With the disturbance estimator on (``config.disturbance``), ``x`` first updates the
        estimate d (:mod:`rti_nmpc.disturbance`), and the prediction, the row and the fallback
        use the model with d; the QP's dynamics use the d of the previous feedback (they are
        filled in the preparation, before the measurement). (1d) is then a statement about
        the model with the estimate (see :mod:`rti_nmpc.disturbance`).

        A measurement that is not 8 finite numbers inside the plausibility bounds, or whose
        ``t`` is not a finite time, is rejected (``Status.INVALID_MEASUREMENT``, ``u0 = 0``)
        before it touches the guess, the estimate or the dead-time history
        (:mod:`rti_nmpc.measurement`). The solve starts cold (a guess rolled out from ``x``)
        after a rejected measurement or a fallback and when ``x`` jumped away from the guess;
        a warm-started QP that fails other than by its iteration/time cap is solved once more
        from a cold start in the same step (``sqp_iterations`` 2) before the fallback.
        """
        t_start = time.perf_counter()
        ft = self._fused_t
        if (  # the fast path: prepared for this t, no prediction or estimate in between
            self._fast
            and ft is not None
            and self._prepared_t is ft
            and isinstance(t, float)
            and abs(t - ft) <= self._same_tol
            and type(x) is np.ndarray
            and x.shape == _STATE_SHAPE
            and x.dtype == np.float64
            and not self._stale
        ):
            res = self._feedback_capi(x, ft, self._prep_s, t_start)
            if res is not None:
                self._prep_s = 0.0
                return res
        tm = t
        if tm is None:
            tm = (self._prepared_t if self._prepared_t is not None else self._t_solution) - (
                self._shift_s
            )
            tm = tm if math.isfinite(tm) else 0.0
        xa = as_state(x)
        if xa is None or not self._accepts(xa, tm):  # rejected (rti_nmpc.measurement)
            prep_s = self._prep_s
            self._prep_s = 0.0
            self._prepared_t = None
            self._fused_t = None
            return self._rejected(tm, prep_s, t_start)
        tm = float(tm)
        if not self._compensating:
            return self._feedback_at(xa, tm, t_start)
        res = self._feedback_at(self._predict_measured(xa, tm), tm + self._shift_s, t_start)
        self._record_sent(res, tm)
        return res

    def _feedback_at(self, x: Array, t: float | None, t_start: float) -> StepResult:
        """:meth:`feedback` for the problem at time ``t`` (the measurement's time plus the
        dead time) and the (predicted) state ``x``."""
        tt = self._prepared_t if t is None else t
        if tt is None:
            tt = self._t_solution if math.isfinite(self._t_solution) else 0.0
        prep_s = self._prep_s
        self._prep_s = 0.0
        xa = np.asarray(x, dtype=float)
        if xa.shape != (8,) or not math.isfinite(float(xa.sum())):  # (a prediction gone bad)
            self._prepared_t = None
            return self._invalid(tt, prep_s, t_start)
        if self._jumped(xa):  # the guess is for another state: start cold
            return self._solve_cold(xa, tt, prep_s, t_start)
        prepared = self._prepared_t is not None and self._same_time(self._prepared_t, tt)
        if prepared and self._fused_t is not None and self._same_time(self._fused_t, tt):
            self._prepared_t = None
            return self._feedback_fused(xa, self._fused_t, prep_s, t_start)
        self._fused_t = None
        xa = self._align_yaw(xa)
        if not prepared or self._ref is None:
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
            if self.y is None:  # a fresh guess: not OSQP's last iterate
                self._cold_start_qp()
        self._prepared_t = None
        warm = self.y is not None
        with self.qp.raised_cap(1 if warm else COLD_CAP_FACTOR):  # (cold: no duals yet)
            out = self._solve_at(xa, self._ref)
        if warm and retry_cold(out):  # a warm solve failed: once more, cold
            return self._solve_cold(xa, tt, prep_s, t_start, max(1, out_iterations(out)))
        return self._finish(xa, tt, self._ref, out, prep_s, t_start, out_iterations(out), 1)

    def _same_time(self, a: float, b: float) -> bool:
        """Sample times within a millionth of a period are the same sample (``k*dt + dt`` and
        ``(k+1)*dt`` differ in the last bits)."""
        return abs(a - b) <= 1e-6 * self._dt

    def step(self, x: Array, t: float) -> StepResult:
        """Prepare (if not yet prepared for ``t``) and feed back the measured state ``x``.

        Never raises on bad numbers: a rejected measurement (:mod:`rti_nmpc.measurement`)
        gives ``Status.INVALID_MEASUREMENT`` and the hold command ``u0 = 0``."""
        if not time_ok(t):
            return self.feedback(x, t)  # rejected there
        if self._prepared_t is None or not self._same_time(self._prepared_t, t + self._shift_s):
            self.prepare(t)
        return self.feedback(x, t)
