# mypy: disable-error-code="no-untyped-def"
"""Dead-time compensation: predict the measured state over the vehicle's input delay.

A velocity-command autopilot answers a setpoint only after a pure delay ``d_i`` per axis
(u, v, w, r): the input acting on axis ``i`` at time ``s`` is the command *sent* at
``s - d_i``. A command computed from the measurement ``x(t)`` and sent at ``t`` therefore
starts to act at ``t + d_i``; until then the vehicle flies the commands already in flight.
The controllers handle this as a Smith-predictor-like state prediction:

1. ``x_hat = x(t + D)`` with ``D = max_i d_i``: the model (SPEC section 1)
   ``x_dot = f(x, u_d(s))``, ``u_d,i(s) = c_i(s - d_i)`` is integrated from the measured
   ``x(t)`` over ``[t, t + D]``, where ``c`` is the history of commands sent (zero-order
   hold: a vehicle keeps its last setpoint). The integration is piecewise: a new piece starts
   at every ``sigma_j + d_i`` (a command's arrival on an axis), so any delay, including
   fractions of a sample, is exact: within a piece the velocities, ``z`` and ``psi`` are the
   closed-form solution of the linear part, and ``x``, ``y`` a Gauss-Legendre quadrature
   (order 6 on sub-intervals of at most ``dt / 2``; 3.5e-10 m from a 400-step RK4 over
   0.45 s) of ``R(psi) [u, v]``.
2. The controller solves its problem at ``x_hat`` with the reference taken at ``t + D``, the
   time the new command starts to act (for equal delays; see below).

Per-axis delays: where ``d_i < D``, axis ``i`` also flies the *new* command over
``[t + d_i, t + D]``, and the one after it if the gap exceeds a sample. Those commands are not
known yet; they are taken from the controller's previous plan (its ``u_pred``), or the last
command held where there is none (LBSC). That part is exact only when the plan does not change;
and in the problem the new command then acts from ``t + D`` instead of ``t + d_i`` on that axis,
a residual model error of ``D - d_i``.

What is left uncompensated: model error over the dead time (gain, time constant), and delay
misestimation. The prediction is open loop over ``D``; an inertial velocity offset (wind) enters
it through the disturbance estimate when that is on (``dist``, :mod:`rti_nmpc.disturbance`),
else only through the next measurement.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .kernels import jit_kernel
from .vehicle import Vehicle

Array = NDArray[np.float64]

#: quadrature sub-intervals per sample period for x and y (the rest is closed form)
SUBSTEPS_PER_SAMPLE = 2


@jit_kernel
def _command_at(sigma, t_now, sent_t, sent_u, n_sent, plan_u, plan_t0, n_plan, dt, axis):
    """Command of ``axis`` sent at time ``sigma``: the history (zero-order hold) before
    ``t_now``, the plan (or the last command) from ``t_now`` on."""
    eps = 1e-9 * dt
    if sigma >= t_now - eps and n_plan > 0:
        j = math.floor((sigma - plan_t0) / dt + 1e-6)
        j = min(max(j, 0), n_plan - 1)
        return plan_u[j, axis]
    # last command sent at or before sigma
    for k in range(n_sent - 1, -1, -1):
        if sent_t[k] <= sigma + eps:
            return sent_u[k, axis]
    return 0.0  # before the first command: the vehicle was holding (zero velocity)


@jit_kernel
def predict_kernel(
    x,
    t_now,
    horizon_s,
    delays,
    sent_t,
    sent_u,
    n_sent,
    plan_u,
    plan_t0,
    n_plan,
    dt,
    s_diag,
    f_diag,
    dist,
    out,
):
    """``out = x(t_now + horizon_s)`` from ``x(t_now)`` under the delayed commands (see the
    module docstring) and the inertial velocity disturbance ``dist`` (4,) on ``[x, y, z, psi]``
    (m/s, rad/s; :mod:`rti_nmpc.disturbance`). Returns the number of pieces integrated."""
    for j in range(8):
        out[j] = x[j]
    if horizon_s <= 0.0:
        return 0
    t_end = t_now + horizon_s
    eps = 1e-9 * dt
    # breakpoints: the arrival sigma + d_i of every known or planned command on every axis
    nb_max = 4 * (n_sent + n_plan) + 2
    bp = np.empty(nb_max)
    nb = 0
    bp[nb] = t_now
    nb += 1
    bp[nb] = t_end
    nb += 1
    for i in range(4):
        for k in range(n_sent):
            a = sent_t[k] + delays[i]
            if t_now + eps < a < t_end - eps:
                bp[nb] = a
                nb += 1
        for k in range(1, n_plan):
            a = plan_t0 + k * dt + delays[i]
            if a > t_now + eps and a < t_end - eps:
                bp[nb] = a
                nb += 1
    # insertion sort (a few dozen entries at most)
    for a in range(1, nb):
        v = bp[a]
        b = a - 1
        while b >= 0 and bp[b] > v:
            bp[b + 1] = bp[b]
            b -= 1
        bp[b + 1] = v
    u = np.empty(4)
    work = np.empty(12)
    h_max = dt / SUBSTEPS_PER_SAMPLE
    pieces = 0
    for p in range(nb - 1):
        a = bp[p]
        b = bp[p + 1]
        span = b - a
        if span <= eps:
            continue
        mid = 0.5 * (a + b)
        for i in range(4):
            u[i] = _command_at(
                mid - delays[i], t_now, sent_t, sent_u, n_sent, plan_u, plan_t0, n_plan, dt, i
            )
        _piece(out, u, span, s_diag, f_diag, dist, max(1, math.ceil(span / h_max - 1e-9)), work)
        pieces += 1
    return pieces


@jit_kernel
def _piece(x, u, span, s_diag, f_diag, dist, n_sub, work):
    """Advance ``x`` in place over ``span`` s at the constant input ``u``.

    Exact for the linear part: per axis ``v_i(s) = v_inf + (v_i0 - v_inf) e^(-s/tau_i)`` with
    ``v_inf = K_i u_i`` and ``z``, ``psi`` their integrals; ``x`` and ``y`` integrate
    ``R(psi(s)) [u(s), v(s)]`` with 3-point Gauss-Legendre on ``n_sub`` sub-intervals (order 6;
    the integrand is smooth). The inertial disturbance ``dist`` (4,) adds ``dist * s`` to
    ``x, y, z, psi`` (and its yaw part turns ``R(psi(s))``). ``work``: scratch of 12 floats."""
    tau = work[0:4]
    vinf = work[4:8]
    v0 = work[8:12]
    for i in range(4):
        tau[i] = -1.0 / s_diag[i]
        vinf[i] = f_diag[i] * tau[i] * u[i]
        v0[i] = x[4 + i]
    psi0 = x[3]
    h = span / n_sub
    g = math.sqrt(0.6)
    dx = 0.0
    dy = 0.0
    for k in range(n_sub):
        c = (k + 0.5) * h
        for node in range(3):
            if node == 0:
                sg, w = c - 0.5 * h * g, 5.0 / 9.0
            elif node == 1:
                sg, w = c, 8.0 / 9.0
            else:
                sg, w = c + 0.5 * h * g, 5.0 / 9.0
            e0 = math.exp(-sg / tau[0])
            e1 = math.exp(-sg / tau[1])
            ub = vinf[0] + (v0[0] - vinf[0]) * e0
            vb = vinf[1] + (v0[1] - vinf[1]) * e1
            psi = psi0 + (vinf[3] + dist[3]) * sg
            psi -= (v0[3] - vinf[3]) * tau[3] * math.expm1(-sg / tau[3])
            cs = math.cos(psi)
            sn = math.sin(psi)
            dx += w * (cs * ub - sn * vb)
            dy += w * (sn * ub + cs * vb)
    x[0] += 0.5 * h * dx + dist[0] * span
    x[1] += 0.5 * h * dy + dist[1] * span
    x[2] += (vinf[2] + dist[2]) * span - (v0[2] - vinf[2]) * tau[2] * math.expm1(-span / tau[2])
    x[3] = psi0 + (vinf[3] + dist[3]) * span
    x[3] -= (v0[3] - vinf[3]) * tau[3] * math.expm1(-span / tau[3])
    for i in range(4):
        x[4 + i] = vinf[i] + (v0[i] - vinf[i]) * math.exp(-span / tau[i])


def resolve_delays(setting: float | str, vehicle: Vehicle) -> tuple[float, float, float, float]:
    """Per-axis dead times for ``NmpcConfig.dead_time``: ``"auto"`` (the vehicle's
    ``delay_s``), ``"off"`` (none) or seconds (every axis)."""
    if setting == "auto":
        return vehicle.delays
    if setting == "off":
        return (0.0, 0.0, 0.0, 0.0)
    d = float(setting)
    return (d, d, d, d)


class DeadTime:
    """History of sent commands and the state prediction over the dead time.

    Args:
        vehicle: the model's parameters (S, F of SPEC section 1).
        delays_s: dead time per axis (u, v, w, r), s (one number: every axis).
        dt_s: sample period, s (the plan's stage length).
        horizon: length of the controller's plan (stages), 0 for none.

    Preallocated: :meth:`predict` and :meth:`record` allocate nothing but the returned state.
    """

    def __init__(
        self, vehicle: Vehicle, delays_s: float | Sequence[float], dt_s: float, horizon: int = 0
    ) -> None:
        self.delays_s = np.broadcast_to(np.asarray(delays_s, dtype=float), (4,)).copy()
        if not np.all(np.isfinite(self.delays_s)) or np.any(self.delays_s < 0):
            raise ValueError(f"dead times must be finite and >= 0, got {delays_s!r}")
        self.shift_s = float(self.delays_s.max())
        self.dt_s = float(dt_s)
        self._s = vehicle.s_diag
        self._f = vehicle.f_diag
        cap = math.ceil(self.shift_s / self.dt_s) + 4
        self._sent_t = np.full(cap, -math.inf)
        self._sent_u = np.zeros((cap, 4))
        self._n = 0
        self._plan = np.zeros((max(horizon, 1), 4))
        self._n_plan = 0
        self._plan_t0 = 0.0
        self._out = np.zeros(8)
        self._zero4 = np.zeros(4)

    @property
    def active(self) -> bool:
        """True when there is a dead time to compensate."""
        return self.shift_s > 0.0

    def reset(self) -> None:
        """Forget the command history and the plan (the vehicle is assumed to hold)."""
        self._n = 0
        self._n_plan = 0

    def record(self, u: Array, t: float, plan: Array | None = None) -> None:
        """Note the command ``u`` (4,) sent at ``t`` (s) and, optionally, the plan it starts
        (``plan[j]`` is the command to be sent at ``t + j dt``). A command without a plan (a
        hold, a fallback sent by someone else) invalidates the previous plan."""
        n, cap = self._n, self._sent_t.size
        while n and self._sent_t[n - 1] >= t - 1e-9 * self.dt_s:
            n -= 1  # a newer command replaces one recorded for the same or a later time
        if n == cap:
            self._sent_t[:-1] = self._sent_t[1:]
            self._sent_u[:-1] = self._sent_u[1:]
            n -= 1
        self._sent_t[n] = t
        self._sent_u[n] = u
        self._n = n + 1
        if plan is not None and plan.shape[0] <= self._plan.shape[0]:
            self._plan[: plan.shape[0]] = plan
            self._n_plan = plan.shape[0]
            self._plan_t0 = t
        else:
            self._n_plan = 0

    def predict(self, x: Array, t: float, dist: Array | None = None) -> Array:
        """The state at ``t + shift_s`` predicted from the measurement ``x`` (8,) at ``t``
        (a new array; the input is not modified), with the inertial velocity disturbance
        ``dist`` (4,: m/s on x, y, z, rad/s on psi; None: none) over the dead time."""
        return self._run(x, t, self.shift_s, self._n_plan, dist)

    def advance(self, x: Array, t: float, span_s: float, dist: Array | None = None) -> Array:
        """The state at ``t + span_s`` from ``x`` at ``t`` under the recorded commands only
        (a delayed plant of the nominal model, for benchmarks and tests; the disturbance
        estimator's one-step prediction), with the inertial disturbance ``dist`` (4,)."""
        return self._run(x, t, span_s, 0, dist)

    def _run(self, x: Array, t: float, span_s: float, n_plan: int, dist: Array | None) -> Array:
        """``predict_kernel`` over ``span_s`` from ``(x, t)``; ``n_plan`` 0 ignores the plan."""
        predict_kernel(
            x,
            t,
            span_s,
            self.delays_s,
            self._sent_t,
            self._sent_u,
            self._n,
            self._plan,
            self._plan_t0,
            n_plan,
            self.dt_s,
            self._s,
            self._f,
            self._zero4 if dist is None else dist,
            self._out,
        )
        return self._out.copy()

    def warm_up(self) -> None:
        """Compile/load the prediction kernel now (not in the first control step)."""
        self.predict(np.zeros(8), 0.0)
