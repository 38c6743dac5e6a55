"""Simulated plant: the SPEC section 1 model integrated finely, with disturbances.

The plant is deliberately separate from the controller's prediction model:

* its vehicle has a gain error (the paper's "30 %": every ``K_i`` times 1.3), scalar
  or per axis;
* wind gusts (F1) on any inertial axis, any number of windows, enter as an added
  *inertial* velocity of the position (SPEC section 6 [chosen]):
  ``eta_dot = R(psi) v_b + [d_x(t), d_y(t), d_z(t), 0]``;
* optional measurement noise (Gaussian, per state, seeded);
* a computation delay ``d``: the command computed from the sample at ``t_k`` takes
  effect at ``t_k + d`` (until then the previous command is held).

Integration is classical RK4 with ``substeps`` steps per sample period; every interval
is split exactly at the delay's switch times and at gust window edges, so the delay
is exact and the (F1) profile is integrated without straddling a kink.

The plant has the same step contract as the controllers (do-mpc style):
``Plant.step(u, t) -> measured state at t + dt``.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rti_nmpc import ConfigError, Vehicle

Array = NDArray[np.float64]

AXES = ("x", "y", "z")
_AXIS_INDEX = {"x": 0, "y": 1, "z": 2}
STATE_NAMES = ("x", "y", "z", "psi", "u", "v", "w", "r")


def _finite(name: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, value, "give a number")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(name, value, "must be finite")
    if positive and v <= 0.0:
        raise ConfigError(name, value, "must be > 0")
    if nonneg and v < 0.0:
        raise ConfigError(name, value, "must be >= 0")
    return v


@dataclass(frozen=True)
class Gust:
    """One wind-gust window of (F1), as an added inertial velocity on ``axis``.

    ``d(t) = v_max/2 (1 - cos(2 pi (t - t1)/tp))`` for ``t1 < t < t1 + tp``, else 0,
    with ``t1 = t_start_s``, ``tp = duration_s`` and ``v_max = v_max_m_s`` (m/s; a
    negative value blows towards the negative axis).
    """

    axis: str = "y"
    t_start_s: float = 5.0
    duration_s: float = 3.0
    v_max_m_s: float = 0.2

    def __post_init__(self) -> None:
        if not isinstance(self.axis, str) or self.axis not in _AXIS_INDEX:
            raise ConfigError("gust.axis", self.axis, "use 'x', 'y' or 'z' (inertial axis, z up)")
        object.__setattr__(self, "t_start_s", _finite("gust.t_start_s", self.t_start_s))
        object.__setattr__(
            self, "duration_s", _finite("gust.duration_s", self.duration_s, positive=True)
        )
        object.__setattr__(self, "v_max_m_s", _finite("gust.v_max_m_s", self.v_max_m_s))

    @property
    def t_end_s(self) -> float:
        """End of the window ``t1 + tp``, s."""
        return self.t_start_s + self.duration_s

    @property
    def axis_index(self) -> int:
        """Index of the axis in the state (0, 1, 2)."""
        return _AXIS_INDEX[self.axis]

    def velocity(self, t: float | Array) -> Array:
        """(F1) at time(s) ``t``: the gust's inertial velocity, m/s (same shape as ``t``)."""
        tt = np.asarray(t, dtype=float)
        inside = (tt > self.t_start_s) & (tt < self.t_end_s)
        shape = (
            0.5
            * self.v_max_m_s
            * (1.0 - np.cos(2.0 * math.pi * (tt - self.t_start_s) / self.duration_s))
        )
        return np.where(inside, shape, 0.0)

    def velocity_scalar(self, t: float) -> float:
        """(F1) at one time ``t`` (plain float; the integrator's hot path)."""
        if not self.t_start_s < t < self.t_end_s:
            return 0.0
        return (
            0.5
            * self.v_max_m_s
            * (1.0 - math.cos(2.0 * math.pi * (t - self.t_start_s) / self.duration_s))
        )

    def displacement(self, t: float | Array) -> Array:
        """Integral of :meth:`velocity` from -inf to ``t``, m (analytic; for tests and plots)."""
        tt = np.asarray(t, dtype=float)
        tau = np.clip(tt - self.t_start_s, 0.0, self.duration_s)
        tp = self.duration_s
        return (
            0.5 * self.v_max_m_s * (tau - tp / (2.0 * math.pi) * np.sin(2.0 * math.pi * tau / tp))
        )

    def to_mapping(self) -> dict[str, Any]:
        """TOML-ready table."""
        return {
            "axis": self.axis,
            "t_start_s": self.t_start_s,
            "duration_s": self.duration_s,
            "v_max_m_s": self.v_max_m_s,
        }


def _per_axis(
    name: str, value: float | Sequence[float], n: int, *, positive: bool
) -> tuple[float, ...]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        vals = [float(value)] * n
    else:
        try:
            vals = [float(v) for v in value]  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ConfigError(name, value, f"give a number or a list of {n} numbers") from None
        if len(vals) != n:
            raise ConfigError(name, value, f"give a number or exactly {n} numbers")
    for v in vals:
        if not math.isfinite(v) or (positive and v <= 0.0) or (not positive and v < 0.0):
            raise ConfigError(
                name, value, "every entry must be finite and " + ("> 0" if positive else ">= 0")
            )
    return tuple(vals)


@dataclass(frozen=True)
class PlantConfig:
    """Frozen, validated settings of the simulated plant.

    Attributes:
        vehicle: the *nominal* vehicle the plant starts from.
        gain_error: factor on the gains K (scalar or per axis u, v, w, r); 1.3 is the
            paper's 30 % error. The plant flies ``vehicle.with_gain_error(gain_error)``.
        gusts: wind-gust windows (F1).
        noise_std: measurement-noise standard deviation per state (scalar or 8 values,
            in the state's units); 0 disables noise.
        seed: seed of the noise generator.
        delay_s: dead time of the plant's inputs, s: one number or four (u, v, w, r); the
            command computed at ``t_k`` acts on axis ``i`` from ``t_k + d_i`` (an autopilot's
            dead time plus any computation delay). None (the default): the plant vehicle's
            own ``delay_s``.
        substeps: RK4 steps per sample period (>= 1).
    """

    vehicle: Vehicle = field(default_factory=Vehicle.m100)
    gain_error: float | tuple[float, ...] = 1.0
    gusts: tuple[Gust, ...] = ()
    noise_std: float | tuple[float, ...] = 0.0
    seed: int = 0
    delay_s: float | tuple[float, ...] | None = None
    substeps: int = 10

    def __post_init__(self) -> None:
        if not isinstance(self.vehicle, Vehicle):
            raise ConfigError("plant.vehicle", self.vehicle, "give an rti_nmpc.Vehicle")
        ge = _per_axis("plant.gain_error", self.gain_error, 4, positive=True)
        object.__setattr__(self, "gain_error", ge[0] if len(set(ge)) == 1 else ge)
        gusts = tuple(self.gusts)
        for g in gusts:
            if not isinstance(g, Gust):
                raise ConfigError("plant.gusts", g, "give sim.plant.Gust objects")
        object.__setattr__(self, "gusts", gusts)
        ns = _per_axis("plant.noise", self.noise_std, 8, positive=False)
        object.__setattr__(self, "noise_std", ns[0] if len(set(ns)) == 1 else ns)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", self.seed, "give a whole number >= 0")
        if self.delay_s is not None:
            ds = _per_axis("plant.delay_s", self.delay_s, 4, positive=False)
            object.__setattr__(self, "delay_s", ds[0] if len(set(ds)) == 1 else ds)
        if (
            isinstance(self.substeps, bool)
            or not isinstance(self.substeps, int)
            or not 1 <= self.substeps <= 1000
        ):
            raise ConfigError("plant.substeps", self.substeps, "give a whole number in 1..1000")

    @property
    def true_vehicle(self) -> Vehicle:
        """The vehicle the plant actually flies (gains times ``gain_error``)."""
        return self.vehicle.with_gain_error(self.gain_error)

    @property
    def delays(self) -> tuple[float, float, float, float]:
        """Dead time per axis (u, v, w, r), s: ``delay_s`` or the vehicle's."""
        if self.delay_s is None:
            return self.vehicle.delays
        d = np.broadcast_to(np.asarray(self.delay_s, dtype=float), (4,))
        return (float(d[0]), float(d[1]), float(d[2]), float(d[3]))

    @property
    def noise_vector(self) -> Array:
        """Noise standard deviations as an (8,) array."""
        return np.broadcast_to(np.asarray(self.noise_std, dtype=float), (8,)).copy()

    def to_mapping(self) -> dict[str, Any]:
        """Resolved settings (JSON-ready)."""
        tv = self.true_vehicle
        return {
            "vehicle": self.vehicle.name,
            "gain_error": list(self.gain_error)
            if isinstance(self.gain_error, tuple)
            else self.gain_error,
            "true_gain": list(tv.gain),
            "tau_s": list(tv.tau_s),
            "gusts": [g.to_mapping() for g in self.gusts],
            "noise": list(self.noise_std) if isinstance(self.noise_std, tuple) else self.noise_std,
            "seed": self.seed,
            "delay_s": self.delays[0] if len(set(self.delays)) == 1 else list(self.delays),
            "substeps": self.substeps,
        }


class Plant:
    """The simulated vehicle: ``step(u, t) -> measured state at t + dt``.

    Args:
        config: plant settings.
        x0: initial true state (8,) (default: at rest at the origin).
        dt_s: sample period, s.
        t0_s: initial time, s.

    Attributes:
        state: the true state (8,) at :attr:`t` (read-only copy via the property).
        t: the plant's current time, s.
    """

    def __init__(
        self,
        config: PlantConfig | None = None,
        x0: Sequence[float] | Array | None = None,
        dt_s: float = 0.1,
        t0_s: float = 0.0,
    ) -> None:
        self.config = config if config is not None else PlantConfig()
        self.dt_s = _finite("dt_s", dt_s, positive=True)
        tv = self.config.true_vehicle
        self._s = tv.s_diag
        self._f = tv.f_diag
        self._noise = self.config.noise_vector
        self._delays = self.config.delays
        self._gusts = self.config.gusts
        self._edges = sorted({e for g in self._gusts for e in (g.t_start_s, g.t_end_s)})
        self._t0 = float(t0_s)
        self.reset(x0, t0_s)

    # -- state --------------------------------------------------------------------------------
    def reset(self, x0: Sequence[float] | Array | None = None, t0_s: float | None = None) -> Array:
        """Restart at ``x0`` (default: rest at the origin) and ``t0_s``; reseed the noise.

        Returns the first measurement."""
        x = np.zeros(8) if x0 is None else np.asarray(x0, dtype=float).copy()
        if x.shape != (8,) or not np.all(np.isfinite(x)):
            raise ConfigError(
                "initial state", x0, "give 8 finite numbers [x, y, z, psi, u, v, w, r]"
            )
        self._x = x
        self.t = self._t0 if t0_s is None else float(t0_s)
        self._rng = np.random.default_rng(self.config.seed)
        # per axis: (time the command takes effect on that axis, value), in time order
        self._queues: tuple[deque[tuple[float, float]], ...] = tuple(deque() for _ in range(4))
        self._u_active = np.zeros(4)
        return self.measure()

    @property
    def state(self) -> Array:
        """True state (8,) at :attr:`t` (a copy)."""
        return self._x.copy()

    @property
    def applied_input(self) -> Array:
        """The command acting on the plant right now (4,)."""
        return self._u_active.copy()

    def measure(self) -> Array:
        """Measured state: the true state plus seeded Gaussian noise (if any)."""
        if not np.any(self._noise):
            return self._x.copy()
        return self._x + self._noise * self._rng.standard_normal(8)

    def wind(self, t: float | Array) -> Array:
        """Sum of the gusts' inertial velocities at time(s) ``t``: shape ``(..., 3)``, m/s."""
        tt = np.asarray(t, dtype=float)
        out = np.zeros(tt.shape + (3,))
        for g in self._gusts:
            out[..., g.axis_index] += g.velocity(tt)
        return out

    # -- dynamics -----------------------------------------------------------------------------
    def _f_cont(self, x: Array, u: Array, t: float) -> Array:
        c, s = math.cos(x[3]), math.sin(x[3])
        out = np.empty(8)
        out[0] = c * x[4] - s * x[5]
        out[1] = s * x[4] + c * x[5]
        out[2] = x[6]
        out[3] = x[7]
        out[4:] = self._s * x[4:] + self._f * u
        for g in self._gusts:
            if g.t_start_s < t < g.t_end_s:
                out[g.axis_index] += g.velocity_scalar(t)
        return out

    def _integrate(self, t_a: float, t_b: float, u: Array) -> None:
        """RK4 from ``t_a`` to ``t_b`` at constant input ``u``, split at gust edges."""
        cuts = [t_a] + [e for e in self._edges if t_a < e < t_b] + [t_b]
        for a, b in itertools.pairwise(cuts):
            span = b - a
            if span <= 0.0:
                continue
            n = max(1, math.ceil(self.config.substeps * span / self.dt_s - 1e-9))
            h = span / n
            x = self._x
            for i in range(n):
                t = a + i * h
                k1 = self._f_cont(x, u, t)
                k2 = self._f_cont(x + 0.5 * h * k1, u, t + 0.5 * h)
                k3 = self._f_cont(x + 0.5 * h * k2, u, t + 0.5 * h)
                k4 = self._f_cont(x + h * k3, u, t + h)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            self._x = x

    def advance(self, t_end: float) -> None:
        """Integrate the true state to ``t_end`` with the queued commands (no measurement)."""
        if t_end < self.t - 1e-12:
            raise ValueError(
                f"cannot integrate backwards: plant time {self.t:.6g} s > {t_end:.6g} s"
            )
        while self.t < t_end - 1e-12:
            seg_end = t_end
            for q in self._queues:
                if q and q[0][0] < seg_end - 1e-12:
                    seg_end = max(q[0][0], self.t)
            self._integrate(self.t, seg_end, self._u_active)
            self.t = seg_end
            self._activate()
        self.t = t_end
        self._activate()

    def _activate(self) -> None:
        """Make the queued commands due at the current time act (per axis)."""
        for i, q in enumerate(self._queues):
            while q and q[0][0] <= self.t + 1e-12:
                self._u_active[i] = q.popleft()[1]

    def command(self, u: Sequence[float] | Array, t: float) -> None:
        """Queue the command computed from the sample at ``t``; axis ``i`` feels it from
        ``t + delays[i]``."""
        ua = np.asarray(u, dtype=float).copy()
        if ua.shape != (4,) or not np.all(np.isfinite(ua)):
            raise ValueError(f"command must be 4 finite numbers, got {u!r}")
        for i, (q, d) in enumerate(zip(self._queues, self._delays, strict=True)):
            t_eff = float(t) + d
            while q and q[-1][0] >= t_eff:
                q.pop()  # a newer command supersedes one that has not acted yet
            if t_eff <= self.t + 1e-12:
                self._u_active[i] = ua[i]
            else:
                q.append((t_eff, float(ua[i])))

    def step(self, u: Sequence[float] | Array, t: float, dt_s: float | None = None) -> Array:
        """Apply ``u`` computed from the sample at ``t`` and return the measurement at ``t + dt``.

        The plant must be at time ``t`` or earlier (the gap is flown with the previous
        command); ``dt_s`` defaults to the sample period.
        """
        if float(t) < self.t - 1e-9:
            raise ValueError(f"command time {t:.6g} s is before the plant time {self.t:.6g} s")
        dt = self.dt_s if dt_s is None else _finite("dt_s", dt_s, positive=True)
        self.advance(float(t))
        self.command(u, t)
        self.advance(float(t) + dt)
        return self.measure()
