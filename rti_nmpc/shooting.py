"""Shared machinery of the QP-based controllers: the optimal-control problem P(x(t_k))
(SPEC section 4) on a :class:`~rti_nmpc.qp.ShootingQp`, linearized along a guess.

The guess (``X`` (N+1, 8), ``U`` (N, 4)) is the previous solution, shifted; the
QP is written in absolute variables with the dynamics linearized along it:
``x_{i+1} = A_i x_i + B_i u_i + c_i``, ``c_i = f_d(xbar_i, ubar_i) - A_i xbar_i - B_i ubar_i``.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from rti_nmpc import kernels, layout, lyapunov, rti_kernels
from rti_nmpc.config import NmpcConfig, OsqpSettings
from rti_nmpc.deadtime import DeadTime, resolve_delays
from rti_nmpc.disturbance import DisturbanceEstimator
from rti_nmpc.layout import structural_patterns
from rti_nmpc.measurement import JUMP_TOLERANCE, far_from, time_ok, within_bounds
from rti_nmpc.model import NU, NX, StructuredRk4, rk4
from rti_nmpc.outcome import SolveOutcome, invalid_result, qp_kkt_residual, step_result
from rti_nmpc.qp import INF, QpSolution, ShootingQp
from rti_nmpc.reference import Reference, ReferenceSamples
from rti_nmpc.result import Fallback, Status, StepResult, status_from_osqp
from rti_nmpc.vehicle import Vehicle

Array = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


class ShootingController:
    """Base of :class:`RtiController` and :class:`SqpController` (not used directly)."""

    def __init__(
        self, vehicle: Vehicle, reference: Reference, config: NmpcConfig | None = None
    ) -> None:
        self.vehicle = vehicle
        self.reference = reference
        self.config = config if config is not None else NmpcConfig()
        cfg = self.config
        n_ = cfg.horizon
        self.n_stages = n_
        self._s = vehicle.s_diag
        self._f = vehicle.f_diag
        self._dt = cfg.dt_s
        self._obstacles = cfg.obstacle_model() if cfg.uses_obstacles else None
        a_pat, b_pat = structural_patterns(vehicle, cfg)
        obs_stages = np.arange(n_) if self._obstacles is not None else np.zeros(0, dtype=np.int64)
        self.qp = ShootingQp(n_, a_pat, b_pat, obs_stages, self._qp_settings())
        qp = self.qp
        qp.use_kernels = cfg.kernels == "numba" or (cfg.kernels == "auto" and kernels.HAVE_NUMBA)
        self._model = StructuredRk4(cfg.dt_s, self._s, self._f, cfg.model_substeps)
        self._jit = cfg.kernels == "numba" or (cfg.kernels == "auto" and kernels.HAVE_NUMBA)
        if self._jit:
            kernels.warm_up()  # compile/load the kernels now, not in the first control step
        elif cfg.kernels == "auto":
            kernels.announce_fallback("numba", str(kernels.NUMBA_PROBLEM))
        self._nxt = np.zeros((n_, NX))
        self._a_buf = np.zeros(NU)
        self._h_buf = np.zeros(NU)
        self._p_buf = np.zeros(NU)
        self._u_buf = np.zeros(NU)
        # fused (numba) RTI phases: possible for the default problem class
        self._fused_ok = self._jit and not cfg.uses_obstacles and cfg.stability_row == "predicted"
        self._u0_hat = np.zeros(NU)
        self._xa_buf = np.zeros(NX)
        self._y_zero = np.zeros(self.qp.m)
        self._y_store = np.zeros(self.qp.m)
        self._z = np.zeros((n_, NX + NU))  # [xbar_i, ubar_i] rows for the linearization
        self._init_layout()
        # guess and state
        self.X = np.zeros((n_ + 1, NX))
        self.U = np.zeros((n_, NU))
        self.y: Array | None = None
        self.initialized = False
        self._t_solution = math.nan
        self._ref: ReferenceSamples | None = None
        self._u_ref = np.zeros((n_, NU))
        self._cache: ReferenceSamples | None = None
        self._tail_pending = False
        self._a_hat = np.zeros(NU)
        self._a_hat_scale = 0.0
        self._a_hat_l1 = 0.0
        self._a_hat_l = [0.0, 0.0, 0.0, 0.0]
        self._u0_hat_l = [0.0, 0.0, 0.0, 0.0]
        self._cache_len = 1024  # (a refill samples the reference anew: 0.1-0.7 ms, in prepare)
        self._q_u = np.zeros((self._cache_len + n_ + 1, NU))  # input part of q per cache row
        # dead-time compensation: problems are posed at t + shift_s (rti_nmpc.deadtime)
        self.dead_time = DeadTime(vehicle, resolve_delays(cfg.dead_time, vehicle), cfg.dt_s, n_)
        self._shift_s = self.dead_time.shift_s
        # offset-free tracking (rti_nmpc.disturbance): the estimate d the model uses (zeros
        # when off); updated at each feedback, used by the next preparation too
        self._dist_on = cfg.disturbance != "off"
        self.disturbance = DisturbanceEstimator.for_config(self.dead_time, cfg)
        self._dist = self.disturbance.estimate
        self._compensating = self.dead_time.active or self._dist_on
        # the command history is needed by the dead-time prediction and the "model" estimate
        self._records = self.dead_time.active or cfg.disturbance == "model"
        if self._jit and self._compensating:
            self.dead_time.warm_up()
            self.disturbance.warm_up()
        # plausibility bounds of a measurement (rti_nmpc.measurement)
        self._x_bounds = cfg.measurement_bounds
        within_bounds(np.zeros(NX), self._x_bounds)  # (compile/load now when numba is on)
        self._jump_tol = np.array(JUMP_TOLERANCE)
        far_from(np.zeros(NX), np.zeros(NX), self._jump_tol)
        #: steps solved from a cold start because the measurement jumped away from the guess
        #: or a warm-started solve failed (rti_nmpc.measurement)
        self.cold_restarts = 0
        self._stale = False  # a measurement was rejected since the last solve

    def _init_layout(self) -> None:
        """The QP's constant parts and the maps the linearization writes through
        (:mod:`rti_nmpc.layout`)."""
        cfg = self.config
        qp = self.qp
        n_ = self.n_stages
        dyn = layout.write_constant_dynamics(qp, self._model)
        self._var_pos, self._var_flat = dyn.var_pos, dyn.var_flat
        self._var_buf = np.zeros(dyn.var_flat.shape)
        #: what the compiled linearization reads (rti_nmpc.rti_kernels.linearize_into)
        self._lin = layout.linearization(self._model, dyn, cfg.dt_s)
        self._lin_arg = kernels.as_kernel_arg(self._lin)
        # the affine terms c_i of the rows x, y, z, psi (lower = upper bound)
        self._lo_cx, self._hi_cx = (layout.affine_rows(v, 0, n_) for v in (qp.lo, qp.hi))
        self._lo_cy, self._hi_cy = (layout.affine_rows(v, 1, n_) for v in (qp.lo, qp.hi))
        self._lo_cz, self._hi_cz = (layout.affine_rows(v, 2, n_) for v in (qp.lo, qp.hi))
        self._lo_cpsi, self._hi_cpsi = (layout.affine_rows(v, 3, n_) for v in (qp.lo, qp.hi))
        self._idx_x = qp.ix[:, None] + np.arange(NX)
        self._idx_u = qp.iu[:, None] + np.arange(NU)
        self._stage_times = cfg.dt_s * np.arange(n_ + 1)
        self._p_diag = layout.write_constant_costs_and_bounds(qp, cfg)
        self._qx_w = np.vstack([np.tile(cfg.q, (n_, 1)), cfg.q_terminal])  # (N+1, 8)
        self._qx2 = -2.0 * self._qx_w
        self._y_shift = layout.dual_shift_map(qp)

    # -- dead time -------------------------------------------------------------------------
    def note_sent(self, u: Array, t: float, holding: bool = False) -> None:
        """Tell the controller that ``u`` (4,), not its own command, was sent at ``t`` (s), e.g.
        a zero-velocity hold: the dead-time prediction then flies the commands really in flight.
        ``holding``: the vehicle is holding (a zero-velocity hold, on the ground): the
        disturbance estimate is reset (the prediction error is not the model's there). A ``u``
        that is not 4 finite numbers or a ``t`` that is not a valid time is not recorded."""
        ua = np.asarray(u, dtype=float)
        if ua.shape == (4,) and bool(np.all(np.isfinite(ua))) and time_ok(t):  # else: ignored
            self.dead_time.record(ua, float(t))
        if holding:
            self.disturbance.reset()

    def _predict_measured(self, x: Array, t: float) -> Array:
        """The measured state ``x`` at ``t`` predicted to ``t + shift_s`` (``x`` itself when
        there is no dead time or ``x`` is not a valid state: the solve then reports it). With
        the disturbance estimator on, ``x`` first updates the estimate, which the prediction
        then uses."""
        if self._dist_on:
            self.disturbance.update(x, t)  # resets the estimate on an invalid x
        if not self.dead_time.active or x.shape != (NX,):
            return x
        # (a NaN or inf in x propagates into the prediction, which the solve then reports)
        return self.dead_time.predict(x, t, self._dist)

    def _record_sent(self, res: StepResult, t: float) -> None:
        """Remember ``res.u0`` as sent at ``t`` with the plan it starts."""
        if self._records:
            self.dead_time.record(res.u0, t, res.u_pred)

    def _ref_derivs(self, x: Array, eta_r_dot: Array, eta_r_ddot: Array) -> tuple[Array, Array]:
        """The reference derivatives the Lyapunov terms see at ``x``: those of the model with
        the estimate d (:func:`rti_nmpc.lyapunov.with_disturbance`; unchanged when off)."""
        if not self._dist_on:
            return eta_r_dot, eta_r_ddot
        return lyapunov.with_disturbance(x, eta_r_dot, eta_r_ddot, self._dist)

    def _dist_step(self) -> Array:
        """``dt * [d, 0, 0, 0, 0]`` (8,): the disturbance's effect over one sample."""
        out = np.zeros(NX)
        out[:4] = self._dt * self._dist
        return out

    # -- views into the QP vectors (stage-major layout, 12 entries a stage) --------------------
    def _stage_view(self, vec: Array) -> Array:
        return vec[: (NX + NU) * self.n_stages].reshape(self.n_stages, NX + NU)

    # -- hooks ------------------------------------------------------------------------------
    def _qp_settings(self) -> OsqpSettings:
        """OSQP's settings for this QP: the configured ones with this horizon's iteration cap
        (:meth:`~rti_nmpc.config.OsqpSettings.iteration_cap`; a subclass may adjust them)."""
        o = self.config.osqp
        cap = o.iteration_cap(self.config.horizon)
        return o if cap == o.max_iter else replace(o, max_iter=cap)

    # -- guess management --------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the guess, the warm start and the history of sent commands (the next step
        re-initializes and assumes the vehicle was holding); the disturbance estimate is reset."""
        self.dead_time.reset()
        self.disturbance.reset()
        self._reset_guess()

    def _reset_guess(self) -> None:
        """Forget the guess and the warm start (not the commands in flight)."""
        self.initialized = False
        self.y = None
        self._t_solution = math.nan

    def _rollout_guess(self, x: Array, ref: ReferenceSamples) -> None:
        """Initialize the guess by simulating the model under saturated h(x) from ``x``."""
        cfg = self.config
        self._stale = False
        self.X[0] = x
        ddt = self._dist_step()
        for i in range(self.n_stages):
            lt = lyapunov.terms(
                self.X[i],
                ref.state[i, :4].copy(),
                *self._ref_derivs(self.X[i], ref.eta_dot[i], ref.eta_ddot[i]),
                self._s,
                self._f,
                cfg.alpha1,
                cfg.alpha2,
            )
            u = np.clip(lt.h, -cfg.u_max, cfg.u_max) if np.all(np.isfinite(lt.h)) else np.zeros(NU)
            self.U[i] = u
            self.X[i + 1] = rk4(self.X[i], u, self._dt, self._s, self._f, cfg.model_substeps) + ddt
        self.y = None
        self.initialized = True

    def _shift(self, k: int) -> None:
        """Shift the guess by ``k`` >= 1 stages (the tail repeats the last input)."""
        cfg = self.config
        k = min(k, self.n_stages)
        for j in range(k):
            self.X[:-1] = self.X[1:]
            self.U[:-1] = self.U[1:]
            if j < k - 1:
                self.X[-1] = (
                    rk4(self.X[-2], self.U[-1], self._dt, self._s, self._f, cfg.model_substeps)
                    + self._dist_step()
                )
            if self.y is not None:
                self.y = self.y[self._y_shift]
        self._tail_pending = True  # X[N] = f_d(X[N-1], U[N-1]) comes with the linearization

    def _cache_index(self, t: float) -> int:
        """Row of the cached reference grid at time ``t`` (the cache is refilled from ``t`` if
        ``t`` is not on it or the window would run past its end)."""
        n1 = self.n_stages + 1
        c = self._cache
        if c is not None:
            kf = (t - float(c.t_s[0])) / self._dt
            k = round(kf)
            if abs(kf - k) <= 1e-7 and k >= 0 and k + n1 <= c.t_s.size:
                return k
        times = t + self._dt * np.arange(self._cache_len + n1)
        self._cache = self.reference.sample(times)
        if self.config.input_cost_about == "reference":  # q_u = -2 R u_ff per cache row
            c = self._cache
            self._q_u = -2.0 * self.config.r * (c.vb_dot - self._s * c.state[:, 4:]) / self._f
        return 0

    def _window(self, k0: int, yaw_branch: int) -> ReferenceSamples:
        """The reference window of N+1 samples from cache row ``k0``, yaw moved by 2 pi m."""
        c = self._cache
        assert c is not None
        sl = slice(k0, k0 + self.n_stages + 1)
        state = c.state[sl]
        if yaw_branch:
            state = state.copy()
            state[:, 3] += TWO_PI * yaw_branch
        return ReferenceSamples(c.t_s[sl], state, c.eta_dot[sl], c.eta_ddot[sl], c.vb_dot[sl])

    def _sample_reference(self, t: float) -> ReferenceSamples:
        """Reference at ``t + i dt``, i = 0..N, sliced from a cached grid when ``t`` is on it.

        The window's yaw is moved by 2 pi k to the branch of the guess's yaw."""
        k0 = self._cache_index(t)
        m = 0
        if self.initialized:
            assert self._cache is not None
            m = round((float(self.X[0, 3]) - float(self._cache.state[k0, 3])) / TWO_PI)
        return self._window(k0, m)

    def _feedforward(self, ref: ReferenceSamples) -> Array:
        """u_ff = F^-1 (v_r_dot - S v_r) of the reference's body velocities (N, 4)."""
        return (ref.vb_dot[:-1] - self._s * ref.state[:-1, 4:]) / self._f

    # -- filling the QP ----------------------------------------------------------------------
    def _fill(self, ref: ReferenceSamples) -> None:
        """Cost (q, P's obstacle blocks) and linearized dynamics along the guess."""
        cfg = self.config
        qp = self.qp
        # tracking cost: q = -2 Q x_ref (stages and terminal), -2 R u_ff if asked
        qs = self._stage_view(qp.q)
        qs[:, :NX] = self._qx2[:-1] * ref.state[:-1]
        qp.q[qp.ix[-1] : qp.ix[-1] + NX] = self._qx2[-1] * ref.state[-1]
        if cfg.input_cost_about == "reference":
            self._u_ref = self._feedforward(ref)
            qs[:, NX:] = -2.0 * cfg.r * self._u_ref
        if self._obstacles is not None:
            pbar = self.X[:-1, :2]
            _, g, h = self._obstacles.evaluate(pbar)
            pd = self._p_diag.copy()
            ixs = qp.ix[:-1]
            pd[ixs] += h[:, 0, 0]
            pd[ixs + 1] += h[:, 1, 1]
            qp.set_p_diag(pd)
            qp.add_p_xy(h[:, 0, 1])
            lin = g - np.einsum("ijk,ik->ij", h, pbar)
            qp.q[ixs] += lin[:, 0]
            qp.q[ixs + 1] += lin[:, 1]
        self._linearize()
        if cfg.stability_constraint and cfg.stability_row == "predicted":
            a_hat, _, _, _, _ = self._row(self.X[0], ref)
            self._a_hat[:] = a_hat
            self._a_hat_l = a_hat
            self._u0_hat_l = self.U[0].tolist()
            # (1d) is homogeneous in z2: only the row's direction matters, so it enters the QP
            # normalized (a tiny |a| near perfect tracking would make the QP ill-conditioned)
            norm = float(np.sqrt(self._a_hat @ self._a_hat))
            self._a_hat_scale = 1.0 / norm if norm > 1e-12 else 0.0
            self._a_hat_l1 = float(np.abs(self._a_hat).sum())
            qp.set_row(self._a_hat * self._a_hat_scale)

    def _linearize(self) -> Array:
        """Linearized dynamics along the guess into ``A`` (rows x, y of ``-A_i``, ``-B_i``) and
        the dynamics rows' bounds ``c_i`` (zero in the linear rows z..r). Returns ``f_d`` at
        each interval (N, 8)."""
        qp = self.qp
        if self._jit:
            nxt = self._nxt
            rti_kernels.linearize_into(
                self._lin_arg, self.X, self.U, qp.Ax, qp.lo, qp.hi, NX, nxt, self._dist
            )
            if self._tail_pending:
                self.X[-1] = nxt[-1]
                self._tail_pending = False
            qp.mark_a_dirty()
            return nxt
        zb = self._z
        zb[:, :NX] = self.X[:-1]
        zb[:, NX:] = self.U
        nxt, jx, jy, cx, cy = self._model.step(zb)
        dd = self._dt * self._dist
        if self._dist_on:
            nxt = nxt.copy()
            nxt[:, :4] += dd
            cx = cx + dd[0]
            cy = cy + dd[1]
        if self._tail_pending:
            self.X[-1] = nxt[-1]
            self._tail_pending = False
        jac = jx.base if jx.base is not None and jx.base is jy.base else np.hstack([jx, jy])
        np.negative(jac.take(self._var_flat), out=self._var_buf)
        qp.Ax[self._var_pos] = self._var_buf
        qp.mark_a_dirty()
        self._lo_cx[:] = cx
        self._hi_cx[:] = cx
        self._lo_cy[:] = cy
        self._hi_cy[:] = cy
        self._lo_cz[:] = self._hi_cz[:] = dd[2]
        self._lo_cpsi[:] = self._hi_cpsi[:] = dd[3]
        return nxt

    def _z_guess(self) -> Array:
        z = np.zeros(self.qp.nz)
        zs = self._stage_view(z)
        zs[:, :NX] = self.X[:-1]
        zs[:, NX:] = self.U
        z[self.qp.ix[-1] : self.qp.ix[-1] + NX] = self.X[-1]
        return z

    def _align_yaw(self, x: Array) -> Array:
        """The measured state on the guess's yaw branch (adds 2 pi k to psi if needed)."""
        if not self.initialized:
            return x
        k = round((float(self.X[0, 3]) - float(x[3])) / TWO_PI)
        if k:
            x = x.copy()
            x[3] += TWO_PI * k
        return x

    # -- one QP solve at the measured state ----------------------------------------------------
    def _row(
        self, x: Array, ref: ReferenceSamples
    ) -> tuple[list[float], float, float, list[float], float]:
        """``(a, b, V, h, vdot_lbsc)`` of the stability row at ``x`` (see ``row_scalar``)."""
        cfg = self.config
        erd, erdd = self._ref_derivs(x, ref.eta_dot[0], ref.eta_ddot[0])
        args = (x, ref.state[0, :4], erd, erdd, self._s, self._f, cfg.alpha1, cfg.alpha2)
        if self._jit:
            b, v, vdl = rti_kernels.row_kernel(*args, self._a_buf, self._h_buf)
            return self._a_buf.tolist(), b, v, self._h_buf.tolist(), vdl
        return lyapunov.row_scalar(*args)

    def _project(self, u: list[float], a: list[float], b: float) -> list[float]:
        """Projection of ``u`` onto the row and the box (see ``project_box_halfspace``)."""
        if self._jit:
            rti_kernels.project_kernel(np.array(u), np.array(a), b, self.config.u_max, self._p_buf)
            return self._p_buf.tolist()
        return lyapunov.project_list(u, a, b, self.config.u_max)

    def _solve_at(self, x: Array, ref: ReferenceSamples) -> SolveOutcome:
        """Set ``x_0`` and the stability row at the measured state ``x``, solve once.

        Feedback-phase code: 4-vectors are handled as Python floats (cheaper than numpy here)."""
        cfg = self.config
        qp = self.qp
        a, b, v, h, vdot_l = self._row(x, ref)
        feasible = -cfg.u_max * (abs(a[0]) + abs(a[1]) + abs(a[2]) + abs(a[3])) <= b
        out = SolveOutcome(
            Status.NOT_SOLVED, Fallback.NONE, None, a, b, feasible, False, v, h, vdot_l
        )
        rhs, slack_hi = INF, 0.0
        if cfg.stability_constraint:
            if cfg.stability_row == "measured":
                norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2] + a[3] * a[3])
                scale = 1.0 / norm if norm > 1e-12 else 0.0
                qp.set_row(np.array(a) * scale)
                rhs = b * scale if scale else INF
                slack_hi = 0.0
            else:  # predicted coefficients, first-order corrected right-hand side
                scale = self._a_hat_scale
                ah, uh = self._a_hat_l, self._u0_hat_l
                corr = (
                    (a[0] - ah[0]) * uh[0]
                    + (a[1] - ah[1]) * uh[1]
                    + (a[2] - ah[2]) * uh[2]
                    + (a[3] - ah[3]) * uh[3]
                )
                rhs = (b - corr) * scale if scale else INF
                # hard unless the approximate row is infeasible in the box (closed form)
                slack_hi = 0.0 if -cfg.u_max * self._a_hat_l1 * scale <= rhs else INF
            if feasible:
                pass
            elif cfg.infeasible_policy == "soften":
                slack_hi = INF
                out.softened = True
            elif cfg.infeasible_policy == "drop":
                rhs, slack_hi = INF, 0.0
            else:
                out.fallback = Fallback.STABILITY_ROW_INFEASIBLE
                return out
        sol = qp.solve_feedback(x, rhs, slack_hi)
        out.solution = sol
        out.status = status_from_osqp(sol.status_val)
        if not self._usable(out.status, sol):
            out.fallback = Fallback.SOLVER_FAILED
        elif not (math.isfinite(float(sol.z.sum())) and math.isfinite(float(sol.y.sum()))):
            # (a sum is non-finite if any entry is; a finite overflow only errs on the safe side)
            out.status, out.fallback = Status.NUMERICAL_ERROR, Fallback.NON_FINITE_SOLUTION
        return out

    def _usable(self, status: Status, sol: QpSolution) -> bool:
        """Whether the QP's solution is applied: solved, or stopped at a cap with a primal
        residual within ``config.inexact_prim_res`` (the non-finite check comes after)."""
        return status.ok or (
            status.capped
            and self.config.inexact_prim_res > 0.0
            and sol.prim_res <= self.config.inexact_prim_res
        )

    def _accept(self, sol: QpSolution) -> None:
        """Store a QP solution as the new guess (``sol.z``/``sol.y`` are fresh arrays)."""
        z = sol.z
        zs = self._stage_view(z)
        self.X[:-1] = zs[:, :NX]
        self.U[:] = zs[:, NX:]
        self.X[-1] = z[self.qp.ix[-1] : self.qp.ix[-1] + NX]
        self.y = sol.y

    def _safe_input(self, raw: list[float], out: SolveOutcome) -> tuple[list[float], bool]:
        """``raw`` clipped to the input box and, where the row (1d) is on and feasible but
        violated, projected onto it and the box. Returns the input and whether it was projected."""
        cfg = self.config
        umax = cfg.u_max
        a, b = out.a, out.b
        u = [min(umax, max(-umax, c)) for c in raw]
        if (
            cfg.stability_constraint
            and out.feasible
            and (a[0] * u[0] + a[1] * u[1] + a[2] * u[2] + a[3] * u[3] > b)
        ):
            return self._project(u, a, b), True
        return u, False

    def _finish(
        self,
        x: Array,
        t: float,
        ref: ReferenceSamples,
        out: SolveOutcome,
        prep_s: float,
        t_start: float,
        qp_iter: int,
        sqp_iter: int,
    ) -> StepResult:
        """Turn a solve outcome into ``u_0`` (clipped, projected onto the row) or a fallback."""
        cfg = self.config
        projected = False
        ok = out.fallback is Fallback.NONE
        if ok:
            assert out.solution is not None
            self._accept(out.solution)
            u, projected = self._safe_input(self.U[0].tolist(), out)
        else:
            # fallback: saturated h(x); where the row is feasible, projected onto it, so (1d)
            # holds for the fallback too (clipping alone can break it)
            if all(math.isfinite(c) for c in out.h):
                u, projected = self._safe_input(out.h, out)
            else:
                u = [0.0, 0.0, 0.0, 0.0]
            # a sane guess for the next step: roll out the fallback policy from here
            self._rollout_guess(x, ref)
        self._t_solution = t
        return step_result(
            out,
            u,
            projected=projected,
            stability_on=cfg.stability_constraint,
            plan=(self.X.copy(), self.U.copy()) if ok else None,
            iterations=(qp_iter, sqp_iter),
            t=t,
            disturbance=self._dist.copy() if self._dist_on else None,
            prep_s=prep_s,
            t_start=t_start,
        )

    def _accepts(self, xa: Array | None, t: float) -> bool:
        """Whether the measurement ``xa`` (from :func:`~rti_nmpc.measurement.as_state`) at
        ``t`` is accepted (see :mod:`rti_nmpc.measurement`)."""
        return xa is not None and time_ok(t) and bool(within_bounds(xa, self._x_bounds))

    def _rejected(self, t: float, prep_s: float, t_start: float) -> StepResult:
        """Result for a rejected measurement taken at ``t`` (possibly not a valid time):
        the hold command, recorded as sent when ``t`` is valid; nothing else is touched."""
        ok_t = time_ok(t)
        self._stale = True  # the guess planned commands that the hold replaced
        res = self._invalid(float(t) + self._shift_s if ok_t else math.nan, prep_s, t_start)
        if self._records and ok_t:
            self.dead_time.record(res.u0, float(t))  # what the caller sends (no plan)
        return res

    def _jumped(self, xa: Array) -> bool:
        """Whether the solve at the measurement ``xa`` starts cold rather than from the guess:
        a measurement was rejected since the last solve (the guess planned commands that the
        hold replaced), or ``xa`` is too far from the guess's stage 0
        (:data:`rti_nmpc.measurement.JUMP_TOLERANCE`)."""
        return self.initialized and (self._stale or bool(far_from(xa, self.X[0], self._jump_tol)))

    def _cold_start_qp(self) -> None:
        """Start OSQP's next solve cold: the current guess, zero duals, the configured rho."""
        self.y = None
        self.qp.cold_start(self._z_guess())

    def _invalid(self, t: float, prep_s: float, t_start: float) -> StepResult:
        """Result for a rejected measurement: hold (zero input). The guess and the warm start
        are not changed (the next valid measurement starts cold anyway: :meth:`_jumped`)."""
        return invalid_result(self.config.stability_constraint, t, prep_s, t_start)

    # -- diagnostics ------------------------------------------------------------------------------
    def kkt_residual(self, x: Array, t: float) -> float:
        """Relative KKT residual of the nonlinear problem at the current guess and duals.

        Primal: initial-value and dynamics defects, box and row violation (relative to
        ``max(1, |Az|_inf)``); dual: ``grad J + J_c' y`` with the exact constraint Jacobian at
        the guess, and complementarity of the duals with the bounds (relative to
        ``max(1, |Pz|, |q|, |A'y|)``, as OSQP scales its residuals). Inf-norms.
        """
        if not self.initialized or self.y is None:
            return math.inf
        x = self._align_yaw(np.asarray(x, dtype=float))
        ref = self.reference.sample(t + self._stage_times, psi_hint=float(self.X[0, 3]))
        self._fill(ref)
        qp = self.qp
        lt = lyapunov.terms(
            x,
            ref.state[0, :4].copy(),
            *self._ref_derivs(x, ref.eta_dot[0], ref.eta_ddot[0]),
            self._s,
            self._f,
            self.config.alpha1,
            self.config.alpha2,
        )
        a, b = lyapunov.stability_row(x, lt, self._s, self._f)
        qp.lo[:NX] = qp.hi[:NX] = x
        if self.config.stability_constraint:  # normalized, as in the QP (the duals refer to it)
            norm = float(np.sqrt(a @ a))
            scale = 1.0 / norm if norm > 1e-12 else 0.0
            qp.set_row(a * scale)
            qp.hi[qp.row_stab] = b * scale if scale else INF
            qp.hi[qp.row_slack] = 0.0
        defects = (
            self.X[1:]
            - rk4(self.X[:-1], self.U, self._dt, self._s, self._f, self.config.model_substeps)
            - self._dist_step()
        )
        return qp_kkt_residual(self.qp, self._z_guess(), self.y, defects)
