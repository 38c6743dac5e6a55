"""The Lyapunov-based backstepping controller (LBSC), the paper's baseline (Appendix C).

``u = sat(h(x))`` with h of (C9), clipped to the input box; ``StepResult.stability``
reports V and V_dot, and the result says whether the command saturated.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from . import lyapunov
from .config import NmpcConfig
from .controller import WholeStep
from .deadtime import DeadTime, resolve_delays
from .disturbance import DisturbanceEstimator
from .measurement import as_state, time_ok, within_bounds
from .reference import Reference, ReferenceSamples
from .result import Fallback, StabilityInfo, Status, StepResult, Timing
from .vehicle import Vehicle

Array = NDArray[np.float64]


class LbscController(WholeStep):
    """Saturated LBSC ``u = clip(h(x), -u_max, u_max)`` with the same ``step`` contract.

    Uses ``config.alpha1``, ``config.alpha2`` and ``config.u_max`` of an :class:`NmpcConfig`.
    """

    def __init__(
        self, vehicle: Vehicle, reference: Reference, config: NmpcConfig | None = None
    ) -> None:
        self.vehicle = vehicle
        self.reference = reference
        self.config = config if config is not None else NmpcConfig()
        self._s = vehicle.s_diag
        self._f = vehicle.f_diag
        self._cache: ReferenceSamples | None = None
        self.saturated_steps = 0
        self.steps = 0
        self.dead_time = DeadTime(
            vehicle, resolve_delays(self.config.dead_time, vehicle), self.config.dt_s
        )
        cfg = self.config
        self._dist_on = cfg.disturbance != "off"
        self.disturbance = DisturbanceEstimator.for_config(self.dead_time, cfg)
        self._x_bounds = cfg.measurement_bounds  # plausibility (rti_nmpc.measurement)
        within_bounds(np.zeros(8), self._x_bounds)  # (compile/load now when numba is on)

    def _sample(self, t: float) -> tuple[ReferenceSamples, int]:
        """The reference at ``t``: a row of a cached grid when ``t`` is on it (the yaw branch
        does not matter: (C1) wraps the yaw error)."""
        dt = self.config.dt_s
        c = self._cache
        if c is not None:
            kf = (t - float(c.t_s[0])) / dt
            k = round(kf)
            if abs(kf - k) <= 1e-7 and 0 <= k < c.t_s.size:
                return c, k
        self._cache = self.reference.sample(t + dt * np.arange(256))
        return self._cache, 0

    def reset(self) -> None:
        """Forget the cached reference, the counters and the commands in flight."""
        self._cache = None
        self.dead_time.reset()
        self.disturbance.reset()
        self.saturated_steps = self.steps = 0

    def note_sent(self, u: Array, t: float, holding: bool = False) -> None:
        """Tell the controller that ``u`` (4,), not its own command, was sent at ``t`` (s);
        ``holding``: the vehicle holds (zero-velocity hold, on the ground): the disturbance
        estimate is reset. A ``u`` that is not 4 finite numbers or a ``t`` that is not a valid
        time is not recorded."""
        ua = np.asarray(u, dtype=float)
        if ua.shape == (4,) and bool(np.all(np.isfinite(ua))) and time_ok(t):  # else: ignored
            self.dead_time.record(ua, float(t))
        if holding:
            self.disturbance.reset()

    def step(self, x: Array, t: float) -> StepResult:
        """Saturated h(x) at the measured state ``x`` (8,) and time ``t`` (s).

        With a dead time ``D`` (``config.dead_time``), h is evaluated at the state predicted
        to ``t + D`` with the commands in flight and the reference at ``t + D``. With the
        disturbance estimator on, ``x`` updates the estimate d first and the prediction and h
        use the model with d (:mod:`rti_nmpc.disturbance`). A rejected measurement
        (:mod:`rti_nmpc.measurement`) gives ``Status.INVALID_MEASUREMENT`` and ``u0 = 0``."""
        t0 = time.perf_counter()
        xa = as_state(x)
        if xa is None or not time_ok(t) or not within_bounds(xa, self._x_bounds):
            # rejected (rti_nmpc.measurement): the hold, recorded as sent; nothing else touched
            ok_t = time_ok(t)
            res = self._invalid(float(t) + self.dead_time.shift_s if ok_t else math.nan, t0)
            if ok_t and self.dead_time.active:
                self.dead_time.record(res.u0, float(t))
            return res
        t = float(t)
        if not self.dead_time.active and not self._dist_on:
            return self._step_at(xa, t, t0)
        if self._dist_on:
            self.disturbance.update(xa, t)
        dist = self.disturbance.estimate
        xp = self.dead_time.predict(xa, t, dist) if self.dead_time.active else xa
        res = self._step_at(xp, t + self.dead_time.shift_s, t0)
        self.dead_time.record(res.u0, t)
        return res

    def _invalid(self, t: float, t0: float) -> StepResult:
        """The result for a rejected measurement: the hold ``u0 = 0`` (problem time ``t``)."""
        dt = time.perf_counter() - t0
        stab = StabilityInfo(False, False, False, False, False, math.nan, math.nan, math.nan)
        return StepResult(
            np.zeros(4),
            Status.INVALID_MEASUREMENT,
            Fallback.INVALID_MEASUREMENT,
            None,
            None,
            0,
            0,
            Timing(0.0, dt, dt),
            stab,
            t,
        )

    def _step_at(self, xa: Array, t: float, t0: float) -> StepResult:
        """:meth:`step` at the (predicted) state ``xa`` and the reference time ``t``."""
        cfg = self.config
        if xa.shape != (8,) or not np.all(np.isfinite(xa)):  # (a prediction gone bad)
            return self._invalid(t, t0)
        ref, k = self._sample(t)
        erd, erdd = ref.eta_dot[k], ref.eta_ddot[k]
        if self._dist_on:
            erd, erdd = lyapunov.with_disturbance(xa, erd, erdd, self.disturbance.estimate)
        lt = lyapunov.terms(
            xa,
            ref.state[k, :4].copy(),
            erd,
            erdd,
            self._s,
            self._f,
            cfg.alpha1,
            cfg.alpha2,
        )
        u = np.clip(lt.h, -cfg.u_max, cfg.u_max)
        saturated = bool(np.any(np.abs(lt.h) > cfg.u_max))
        self.steps += 1
        self.saturated_steps += int(saturated)
        vd = lyapunov.vdot(xa, u, lt, self._s, self._f, cfg.alpha1, cfg.alpha2)
        vd_l = -cfg.alpha1 * float(lt.z1 @ lt.z1) - cfg.alpha2 * float(lt.z2 @ lt.z2)
        dt = time.perf_counter() - t0
        stab = StabilityInfo(False, not saturated, False, False, False, lt.value, vd, vd_l)
        dist = self.disturbance.estimate.copy() if self._dist_on else None
        return StepResult(
            u, Status.LBSC, Fallback.NONE, None, None, 0, 0, Timing(0.0, dt, dt), stab, t, dist
        )
