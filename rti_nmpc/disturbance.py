# mypy: disable-error-code="no-untyped-def"
"""Offset-free tracking: an estimate of the disturbance the model cannot see.

The model (SPEC section 1) is extended by an additive inertial velocity offset ``d`` on
``eta = [x, y, z, psi]`` (m/s on x, y, z; rad/s on psi):

    eta_dot = R(psi) v_b + d,        v_b_dot = S v_b + F u.

This is how wind enters (the offline plant's gusts add to the inertial velocity) and how a
drifting autopilot estimate looks (PX4 SIH drifts at 0.1-0.3 m/s under zero-velocity
setpoints). ``d`` is modelled as constant (``d_dot = 0``) and estimated each sample from the
one-step prediction error of ``eta``, from the previous measurement ``x(t_{k-1})`` to
``x^(t_k)``, by one of two predictions (``NmpcConfig.disturbance``):

* ``"velocity"`` (kinematic): ``eta^(t_k) = eta(t_{k-1}) + h/2 (R v_b (t_{k-1}) + R v_b (t_k))
  + h d`` with the *measured* body velocities at both ends. No input model enters, so the
  estimate converges to the true inertial offset (the wind) whatever the gain, time constant
  or dead time of the vehicle; a model error (gain) is not seen.
* ``"model"``: the whole model with the commands really acting over ``[t_{k-1}, t_k]`` (the
  dead-time history, with the delays) and the current ``d``
  (:meth:`~rti_nmpc.deadtime.DeadTime.advance`). The estimate then also absorbs the input
  model's error (a gain error: circle with gain 0.7, tail RMSE 0.0086 -> 0.0027 m), but it
  also follows a dead-time error, which can excite a limit cycle (circle-arducopter with the
  plant's delay half the model's).

With ``e = y(t_k) - eta^(t_k)`` on the rows x, y, z, psi (yaw wrapped),

    d <- sat(d + L e / h),        L = 1 - exp(-omega h),   h = t_k - t_{k-1},

a first-order observer: for a constant true offset the estimation error decays as
``exp(-omega t)``, whatever the sample period (``omega``: ``disturbance_bandwidth_rad_s``).
Measurement noise of standard deviation ``sigma`` (position) enters ``d`` as about
``sqrt(2) L sigma / h``, which is what the bandwidth trades against the convergence time
(``disturbance_window_s``: the kinematic error taken over a baseline of M samples instead of
one, ``e / (t_k - t_{k-M})``, scatters about ``sqrt(M)`` times less and lags by half the
baseline). Default 2 rad/s: the ``lemniscate`` scenario's noise (5 mm, 1 cm/s) raises the mean
``|u_k - u_(k-1)|`` by 13 % (floor: 20 %); the ``autopilot`` profile uses 3 rad/s, or what
the vehicle file gives (``px4-sih``: 5 rad/s with a lead of 0.3 s; rti_nmpc.config.
WEIGHT_PROFILES and :func:`rti_nmpc.config.weight_profile` say why).

The lead (``disturbance_lead_s`` ``L`` > 0; 0, the default, is off): a disturbance that
wanders (PX4 SIH's position estimate against its velocity: periods of 2-10 s) is followed by
the observer with a lag, and the vehicle answers a command only after its dead time and time
constant, so cancelling the current ``d`` comes late twice over. With a lead, the estimate the
controllers plan with is the observer's ``d`` extrapolated along its own rate,

    d_plan = sat(d + L d_dot),     d_dot <- d_dot + (1 - exp(-omega_r h)) ((d - d_prev)/h - d_dot),

``omega_r``: ``disturbance_rate_bandwidth_rad_s``. For a ramp ``d_true = a t`` the observer
lags by ``a / omega`` and ``L = 1 / omega`` cancels it; a constant ``d`` has no rate and is
unchanged. It is a first-order stand-in for a ramp over the dead time and the response (about
``D + tau / 2``): a lead longer than the loop tolerates excites the vehicle (circle-arducopter
with the plant's delay 0.15 s over the model's: saturation 2.8 % at L = 0.3 s, 8 % at 0.4 s,
27 % at 0.6 s), and the rate carries the noise of ``d`` (``L omega_r`` times it, roughly).

Bounds (what the estimate can do to the controller):

* each component is saturated at ``disturbance_max_m_s`` (m/s, or rad/s for the yaw);
* it is reset to zero on a controller reset and when the caller says the vehicle is holding
  (``note_sent(..., holding=True)``: a zero-velocity hold, the vehicle on the ground), where
  the prediction error is not the model's; :meth:`DisturbanceEstimator.update` given a
  non-finite ``x`` resets it too, but the controllers never pass it one: a measurement they
  reject (:mod:`rti_nmpc.measurement`) leaves the estimate as it was;
* it is frozen (no update; the next measurement restarts the prediction) when the gap since
  the previous measurement is not in ``(0, MAX_GAP_SAMPLES * dt]`` or there is no previous
  measurement, and when the prediction error is a jump rather than a disturbance: more than
  ``JUMP_FACTOR`` (10) times what the largest estimate moves the state over the baseline
  (a reset of the vehicle's estimate, a plausible but wrong measurement).

The controllers use the model with the estimate everywhere: the prediction over the dead time
(:meth:`~rti_nmpc.deadtime.DeadTime.predict`), the QP's dynamics (``c_i`` of the rows x, y, z,
psi get ``dt d``), the stability row (1d) and the LBSC law (the reference velocity enters as
``eta_r_dot - d``: with ``eta_dot = R v_b + d``, ``z1_dot = (eta_r_dot - d) - R v_b``; a yaw
offset also turns ``R``, :func:`rti_nmpc.lyapunov.with_disturbance`). The QP's dynamics use
the estimate of the previous feedback (they are filled in the preparation, before the
measurement); the prediction, the row and the fallback the current one.

What the Lyapunov row (1d) asserts with an estimate: ``V_dot <= -alpha1 |z1|^2 - alpha2
|z2|^2`` for the model *with the current estimate* (at the predicted state, with a dead time),
``V`` built from ``z2 = (eta_r_dot - d) - R v_b + alpha1 z1``. It is a statement about that
model, exact when the true offset equals ``d`` and is constant. While the estimate converges
the true ``V_dot`` differs by ``z2' (d_true - d)`` plus a term from ``V``'s own dependence on
``d`` (``z2`` changes when ``d`` is updated: ``Delta V`` is bounded by ``|z2| |Delta d| +
|Delta d|^2 / 2`` per update, and ``|Delta d| <= L |e| / h``); both vanish as the error
decays as ``exp(-omega t)``, and the saturation bounds ``d`` whatever the measurements.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .config import NmpcConfig
from .deadtime import DeadTime
from .kernels import jit_kernel

Array = NDArray[np.float64]

#: an update needs the previous measurement at most this many sample periods back
MAX_GAP_SAMPLES = 3.0

#: a prediction error of more than this many times what the largest estimate
#: (``disturbance_max_m_s``) moves the state over the baseline is a jump (a reset of the
#: vehicle's estimate, a hostile but plausible measurement), not a disturbance: no update
JUMP_FACTOR = 10.0


@jit_kernel
def observer_kernel(x, x_prev, pred, h, omega, lim, kinematic, d):
    """One observer update in place: ``d <- sat(d + (1 - exp(-omega h)) / h * e)`` with ``e``
    the error of ``eta`` against ``pred`` (4,; the model's prediction) or, when ``kinematic``,
    against the trapezoid of the measured ``R(psi) v_b`` from ``x_prev`` (8,) to ``x`` (8,)
    plus ``h d``. Then ``x_prev <- x``. Returns False (``d`` unchanged) when some ``|e|``
    exceeds ``JUMP_FACTOR * lim * h`` (a jump, not a disturbance)."""
    if kinematic:
        c0 = math.cos(x_prev[3])
        s0 = math.sin(x_prev[3])
        c1 = math.cos(x[3])
        s1 = math.sin(x[3])
        hh = 0.5 * h
        pred[0] = x_prev[0] + hh * (c0 * x_prev[4] - s0 * x_prev[5] + c1 * x[4] - s1 * x[5])
        pred[1] = x_prev[1] + hh * (s0 * x_prev[4] + c0 * x_prev[5] + s1 * x[4] + c1 * x[5])
        pred[2] = x_prev[2] + hh * (x_prev[6] + x[6])
        pred[3] = x_prev[3] + hh * (x_prev[7] + x[7])
        for i in range(4):
            pred[i] += h * d[i]
    gain = -math.expm1(-omega * h) / h
    jump = False
    for i in range(4):
        e = x[i] - pred[i]
        if i == 3:
            e = (e + math.pi) % (2.0 * math.pi) - math.pi
        pred[4 + i] = e
        jump = jump or not abs(e) <= JUMP_FACTOR * lim * h
    if not jump:
        for i in range(4):
            d[i] = min(lim, max(-lim, d[i] + gain * pred[4 + i]))
    for i in range(8):
        x_prev[i] = x[i]
    return not jump


@jit_kernel
def window_kernel(x, x_prev, h, t, omega, lim, d, hist_p, hist_s, hist_t, n_hist):
    """Kinematic update over a baseline of up to ``hist_t.size - 1`` samples: ``x`` (8,) at
    ``t`` extends the history of positions ``hist_p`` (yaw unwrapped) and of the cumulative
    trapezoid of ``R(psi) v_b`` ``hist_s`` (each (M+1, 4)); with the oldest entry ``0`` and
    ``T = t - hist_t[0]``,
    ``e = (eta - eta_0) - (S - S_0) - T d`` and ``d <- sat(d + (1 - exp(-omega h)) e / T)``
    (``e / T``: the mean true offset over the baseline minus ``d``). ``x_prev <- x``. Returns
    the new history length, or -1 (nothing changed) when ``x`` is not finite, or -2 (``d``
    unchanged; the caller restarts the history) when some ``|e|`` exceeds
    ``JUMP_FACTOR * lim * T`` (a jump, not a disturbance). With ``M = 1`` this is the
    one-sample kinematic update."""
    for i in range(8):
        if not math.isfinite(x[i]):
            return -1
    cap = hist_t.shape[0]
    c0 = math.cos(x_prev[3])
    s0 = math.sin(x_prev[3])
    c1 = math.cos(x[3])
    s1 = math.sin(x[3])
    hh = 0.5 * h
    last = n_hist - 1
    if n_hist == cap:  # drop the oldest
        for k in range(cap - 1):
            hist_t[k] = hist_t[k + 1]
            for j in range(4):
                hist_p[k, j] = hist_p[k + 1, j]
                hist_s[k, j] = hist_s[k + 1, j]
        last = cap - 2
    new = last + 1
    hist_t[new] = t
    hist_s[new, 0] = hist_s[last, 0] + hh * (
        c0 * x_prev[4] - s0 * x_prev[5] + c1 * x[4] - s1 * x[5]
    )
    hist_s[new, 1] = hist_s[last, 1] + hh * (
        s0 * x_prev[4] + c0 * x_prev[5] + s1 * x[4] + c1 * x[5]
    )
    hist_s[new, 2] = hist_s[last, 2] + hh * (x_prev[6] + x[6])
    hist_s[new, 3] = hist_s[last, 3] + hh * (x_prev[7] + x[7])
    for j in range(3):
        hist_p[new, j] = hist_p[last, j] + (x[j] - x_prev[j])
    dpsi = (x[3] - x_prev[3] + math.pi) % (2.0 * math.pi) - math.pi
    hist_p[new, 3] = hist_p[last, 3] + dpsi
    span = t - hist_t[0]
    gain = -math.expm1(-omega * h) / span
    for i in range(4):
        e = (hist_p[new, i] - hist_p[0, i]) - (hist_s[new, i] - hist_s[0, i]) - span * d[i]
        if not abs(e) <= JUMP_FACTOR * lim * span:
            return -2
    for i in range(4):
        e = (hist_p[new, i] - hist_p[0, i]) - (hist_s[new, i] - hist_s[0, i]) - span * d[i]
        d[i] = min(lim, max(-lim, d[i] + gain * e))
    for i in range(8):
        x_prev[i] = x[i]
    return new + 1


@jit_kernel
def lead_kernel(d, d_last, rate, est, h, max_gap, omega_rate, lead, lim):
    """The planning estimate ``est <- sat(d + L d_dot)`` (4,) from the observer's ``d``:
    ``d_dot`` (``rate``) is the first-order filtered (``omega_rate``) difference quotient
    ``(d - d_last) / h`` over the ``h`` s since the previous update (not updated over a gap
    ``h`` not in ``(0, max_gap]``); then ``d_last <- d``."""
    if 0.0 < h <= max_gap:
        g = -math.expm1(-omega_rate * h)
        for i in range(4):
            rate[i] += g * ((d[i] - d_last[i]) / h - rate[i])
    for i in range(4):
        d_last[i] = d[i]
        est[i] = min(lim, max(-lim, d[i] + lead * rate[i]))


class DisturbanceEstimator:
    """First-order observer of the inertial velocity offset ``d`` (see the module docstring).

    Args:
        prediction: ``"velocity"`` (kinematic) or ``"model"``, see the module docstring.
        dead_time: the controller's command history (its delays give the commands acting;
            used by the ``"model"`` prediction).
        dt_s: sample period, s.
        bandwidth_rad_s: observer bandwidth ``omega``, rad/s (> 0).
        max_abs: saturation of each component (m/s on x, y, z; rad/s on psi).
        window_s: kinematic baseline, s (0: one sample).
        lead_s: the lead ``L``, s (0: none; see the module docstring).
        rate_bandwidth_rad_s: bandwidth ``omega_r`` of the rate filter, rad/s.

    ``estimate`` (4,) is the ``d`` the controllers plan with (the observer's own, led by
    ``lead_s`` along ``rate`` (4,; per second) when the lead is on); :meth:`update`
    allocates nothing.
    """

    @classmethod
    def for_config(cls, dead_time: DeadTime, cfg: NmpcConfig) -> DisturbanceEstimator:
        """The estimator ``cfg`` asks for (``disturbance*`` settings), on ``dead_time``'s
        command history."""
        return cls(
            dead_time,
            cfg.dt_s,
            cfg.disturbance_bandwidth_rad_s,
            cfg.disturbance_max_m_s,
            "model" if cfg.disturbance == "model" else "velocity",
            cfg.disturbance_window_s,
            cfg.disturbance_lead_s,
            cfg.disturbance_rate_bandwidth_rad_s,
        )

    def __init__(
        self,
        dead_time: DeadTime,
        dt_s: float,
        bandwidth_rad_s: float,
        max_abs: float,
        prediction: str = "velocity",
        window_s: float = 0.0,
        lead_s: float = 0.0,
        rate_bandwidth_rad_s: float = 4.0,
    ) -> None:
        if prediction not in ("velocity", "model"):
            raise ValueError(f"prediction must be 'velocity' or 'model', got {prediction!r}")
        self._dead_time = dead_time
        self.dt_s = float(dt_s)
        self.bandwidth_rad_s = float(bandwidth_rad_s)
        self.max_abs = float(max_abs)
        self.estimate = np.zeros(4)
        # the lead (module docstring): the observer's own d, its filtered rate and the time
        # of its last update; without a lead the observer's d is the estimate itself
        self.lead_s = float(lead_s)
        self.rate_bandwidth_rad_s = float(rate_bandwidth_rad_s)
        self._lead_on = self.lead_s > 0.0
        self._d = np.zeros(4) if self._lead_on else self.estimate
        self._d_last = np.zeros(4)
        self.rate = np.zeros(4)
        self._t_last = math.nan
        self._x_prev = np.zeros(8)
        self._t_prev = math.nan
        self.updates = 0
        self.kinematic = prediction == "velocity"
        self._pred = np.zeros(8)
        self._max_gap_s = MAX_GAP_SAMPLES * self.dt_s + 1e-9
        # kinematic baseline: M samples (M = 1: the previous measurement only)
        m = max(1, round(float(window_s) / self.dt_s))
        self.window_samples = m
        self._hist_p = np.zeros((m + 1, 4))
        self._hist_s = np.zeros((m + 1, 4))
        self._hist_t = np.zeros(m + 1)
        self._n_hist = 0

    def reset(self) -> None:
        """Zero the estimate (and its rate) and forget the previous measurement."""
        self.estimate[:] = 0.0
        self._d[:] = 0.0
        self._d_last[:] = 0.0
        self.rate[:] = 0.0
        self._t_last = math.nan
        self._t_prev = math.nan
        self._n_hist = 0

    def update(self, x: Array, t: float) -> Array:
        """Take the measurement ``x`` (8,) at ``t`` (s): correct ``d`` from the error of the
        prediction made from the previous measurement, remember ``x``; with a lead, move the
        planning estimate to ``d + L d_dot``. Returns ``estimate`` (the array itself). An
        invalid ``x`` resets the estimate."""
        before = self.updates
        self._observe(x, t)
        if self._lead_on and self.updates != before:
            lead_kernel(
                self._d,
                self._d_last,
                self.rate,
                self.estimate,
                t - self._t_last,
                self._max_gap_s,
                self.rate_bandwidth_rad_s,
                self.lead_s,
                self.max_abs,
            )
            self._t_last = t
        return self.estimate

    def _observe(self, x: Array, t: float) -> None:
        """The observer's update of ``d`` (``_d``) from the measurement ``x`` at ``t``."""
        if x.shape != (8,):
            self.reset()
            return
        h = t - self._t_prev  # NaN when there is no previous measurement
        if 0.0 < h <= self._max_gap_s and self.kinematic:  # the hot path: one compiled call
            n = window_kernel(
                x,
                self._x_prev,
                h,
                t,
                self.bandwidth_rad_s,
                self.max_abs,
                self._d,
                self._hist_p,
                self._hist_s,
                self._hist_t,
                self._n_hist,
            )
            if n == -1:  # not finite
                self.reset()
                return
            if n == -2:  # a jump: no update, the history restarts here
                self._restart(x, t)
                return
            self._n_hist = n
            self.updates += 1
            self._t_prev = t
            return
        if not math.isfinite(float(x.sum())):
            self.reset()
            return
        if 0.0 < h <= self._max_gap_s:
            pred = self._dead_time.advance(self._x_prev, self._t_prev, h, self._d)
            if observer_kernel(
                x,
                self._x_prev,
                pred,
                h,
                self.bandwidth_rad_s,
                self.max_abs,
                self.kinematic,
                self._d,
            ):
                self.updates += 1
            self._t_prev = t
            return
        self._restart(x, t)  # no previous measurement or a gap: restart the history here

    def _restart(self, x: Array, t: float) -> None:
        """Start the prediction history at the measurement ``x`` at ``t`` (``d`` kept)."""
        self._x_prev[:] = x
        self._hist_p[0] = x[:4]
        self._hist_s[0] = 0.0
        self._hist_t[0] = t
        self._n_hist = 1
        self._t_prev = t

    def warm_up(self) -> None:
        """Compile/load the observer kernels now (not in the first control step)."""
        z = np.zeros(4)
        lead_kernel(z, z.copy(), z.copy(), z.copy(), 0.1, 0.3, 4.0, 0.3, 1.0)
        observer_kernel(np.zeros(8), np.zeros(8), np.zeros(8), 0.1, 1.0, 1.0, True, np.zeros(4))
        h = np.zeros((2, 4))
        window_kernel(
            np.zeros(8), np.zeros(8), 0.1, 0.1, 1.0, 1.0, np.zeros(4), h, h.copy(), np.zeros(2), 1
        )
