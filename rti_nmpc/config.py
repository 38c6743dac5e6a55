"""Frozen, validated configuration of the NMPC (defaults: the paper's, SPEC section 4)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError
from .obstacle import Obstacle, ObstacleCost, ObstacleForm, obstacles_from_list

if TYPE_CHECKING:
    from .vehicle import Vehicle

InfeasiblePolicy = Literal["soften", "fallback", "drop"]
InputCostAbout = Literal["zero", "reference"]
RowEvaluation = Literal["predicted", "measured"]
Kernels = Literal["auto", "numba", "numpy"]
DeadTimeSetting = float | Literal["auto", "off"]
DisturbanceModel = Literal["off", "velocity", "model"]


#: the paper's weights (SPEC section 4): Q on [x, y, z, psi, u, v, w, r] and R
PAPER_Q_DIAG = (1e3, 1e3, 1e3, 10.0, 10.0, 10.0, 10.0, 10.0)
PAPER_R_DIAG = (1.0, 1.0, 1.0, 1.0)


def _diag(name: str, value: Sequence[float], n: int, strictly_positive: bool) -> tuple[float, ...]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(name, value, f"give {n} numbers (the diagonal)") from None
    if arr.ndim == 2 and arr.shape == (n, n):
        if np.any(arr - np.diag(np.diag(arr))):
            raise ConfigError(
                name, "full matrix", f"only diagonal weights are supported; give {n} numbers"
            )
        arr = np.diag(arr)
    if arr.shape != (n,):
        raise ConfigError(
            name, f"shape {arr.shape}", f"give exactly {n} numbers (the diagonal), shape ({n},)"
        )
    if not np.all(np.isfinite(arr)):
        raise ConfigError(name, value, "every weight must be finite")
    if strictly_positive and np.any(arr <= 0):
        raise ConfigError(name, value, "every weight must be > 0")
    if np.any(arr < 0):
        raise ConfigError(name, value, "weights must be >= 0 (the cost must be convex)")
    return tuple(float(v) for v in arr)


def _positive(name: str, value: float, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, value, "give a number")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(
            name, value, "must be a finite number " + (">= 0" if allow_zero else "> 0")
        )
    return v


@dataclass(frozen=True)
class OsqpSettings:
    """OSQP settings used by the controllers (deterministic, bounded).

    ``time_limit_s`` caps one QP solve (0 disables the cap); ``max_iter`` caps ADMM
    iterations, the step's deterministic budget (a cold solve, with no duals yet, may take
    ``rti_nmpc.rti.COLD_CAP_FACTOR`` = 4 times it). 60: on the circle from rest the 3-4
    hardest QPs of the saturated start-up (the stability row active at a vertex of the input
    box) take 72-400 iterations to converge, every other one under 60; one iteration costs about
    2.4 / 7.4 / 19 us at N = 7 / 20 / 50, about 0.4 us per stage. ``stage_iterations``
    bounds the same budget as work: the cap is ``min(max_iter, stage_iterations // N)``
    (2000: 60 up to N = 33, 40 at N = 50, which keeps the step's worst case near 1.1 ms
    there, where 100 capped iterations took 2-3 ms; 0: the cap is ``max_iter`` alone). On the
    circle with the row the applied capped iterates change the tracking cost by +0.65 % at
    N = 7 (8970.6 against 8912.7 with a cap of 100) and -0.44 % at N = 50. A solve the cap
    cuts short is applied when its primal residual is
    within ``NmpcConfig.inexact_prim_res``. ``check_termination`` is the interval
    (in iterations) of the convergence check. ``scaling`` is the number of Ruiz equilibration
    passes of our own fixed scaling, computed once at setup (OSQP's own scaling is off: it would be
    recomputed at every matrix update). ``check_dualgap`` adds OSQP 1.x's duality-gap test
    to the termination check (off: the primal/dual residual tests decide, as in OSQP 0.6).
    ``adaptive_rho_interval`` must be fixed
    (> 0) for deterministic behaviour; 0 lets OSQP choose it from measured time.
    """

    eps_abs: float = 1e-5
    eps_rel: float = 2.5e-5
    max_iter: int = 60
    time_limit_s: float = 0.02
    rho: float = 0.1
    sigma: float = 1e-6
    alpha: float = 1.6
    adaptive_rho: bool = True
    adaptive_rho_interval: int = 25
    check_termination: int = 3
    polishing: bool = False
    scaling: int = 10
    check_dualgap: bool = False
    stage_iterations: int = 2000

    def iteration_cap(self, horizon: int) -> int:
        """OSQP's iteration cap for a QP of ``horizon`` stages: ``max_iter``, and at most
        ``stage_iterations // horizon`` (at least 1) when ``stage_iterations`` is set."""
        if self.stage_iterations <= 0:
            return self.max_iter
        return max(1, min(self.max_iter, self.stage_iterations // max(1, horizon)))

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel"):
            _positive(f"osqp.{name}", getattr(self, name))
        _positive("osqp.time_limit_s", self.time_limit_s, allow_zero=True)
        _positive("osqp.rho", self.rho)
        _positive("osqp.sigma", self.sigma)
        if not (0.0 < self.alpha < 2.0):
            raise ConfigError("osqp.alpha", self.alpha, "the relaxation must lie in (0, 2)")
        for name in (
            "max_iter", "check_termination", "scaling", "adaptive_rho_interval", "stage_iterations"
        ):  # fmt: skip
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int)
                or v < 0
                or (name == "max_iter" and v < 1)
            ):
                raise ConfigError(
                    f"osqp.{name}",
                    v,
                    "give a whole number" + (" >= 1" if name == "max_iter" else " >= 0"),
                )

    def as_osqp_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``osqp.OSQP.setup``."""
        return {
            "eps_abs": self.eps_abs,
            "eps_rel": self.eps_rel,
            "max_iter": self.max_iter,
            "time_limit": self.time_limit_s if self.time_limit_s > 0 else 1e10,
            "rho": self.rho,
            "sigma": self.sigma,
            "alpha": self.alpha,
            "adaptive_rho": self.adaptive_rho,
            "adaptive_rho_interval": self.adaptive_rho_interval,
            "check_termination": self.check_termination,
            "polishing": self.polishing,
            "check_dualgap": self.check_dualgap,
            "scaling": self.scaling,
            "warm_starting": True,
            "verbose": False,
        }


#: Named weight profiles (``[controller] profile`` in a scenario, ``fly --profile``).
#:
#: ``paper``: SPEC section 4, for the paper's scenarios (no dead time).
#: ``autopilot``: for real velocity-command autopilots, which answer after a dead time that is
#: only known to a few tens of ms. R = 10 I lowers the loop's gain so that a dead time 50 %
#: off the model's does not excite a saturated limit cycle (circle, ArduCopter-like vehicle,
#: model 0.3 s, plant 0.15 / 0.45 s: with R = I every command saturates, 95-99 % of samples),
#: and R weights ``u - u_ff`` (the reference's feed-forward input) rather than ``u``, so that
#: the larger R does not make the vehicle lag a moving reference (lemniscate on the
#: arducopter-sitl file: max heading error over the tail 14.7 -> 0.7 deg, tail RMSE
#: 0.0092 -> 0.0002 m). Measured figures in the README ("Flying a real autopilot").
WEIGHT_PROFILES: dict[str, dict[str, Any]] = {
    "paper": {"q_diag": PAPER_Q_DIAG, "r_diag": PAPER_R_DIAG, "input_cost_about": "zero"},
    "autopilot": {
        "q_diag": PAPER_Q_DIAG,
        "r_diag": (10.0, 10.0, 10.0, 10.0),
        "input_cost_about": "reference",
        # the saturated start (the vehicle far from the path, the row active) can need more
        # ADMM iterations than the default budget; the time limit still bounds a solve (50 ms, half
        # the sample: on a loaded flight computer 20 ms cut solves short)
        "osqp": OsqpSettings(max_iter=4000, time_limit_s=0.05, stage_iterations=0),
        # ... and when even that is cut short by the time limit, a nearly feasible iterate
        # (primal residual <= 1e-2, about 10x that of a solved QP) is applied, not the fallback
        "inexact_prim_res": 1e-2,
        # the row's coefficients at the measured (dead-time predicted) state, not the guess's:
        # with a model as far off as PX4 SIH's (drift, weak fit) the first-order corrected
        # "predicted" row made u and v chatter between +-1 (78 % saturated); measured: 3 %
        "stability_row": "measured",
        # offset-free tracking (rti_nmpc.disturbance): a real vehicle flies in wind and drifts.
        # The kinematic estimate: the "model" one follows a dead-time error (circle-arducopter,
        # plant 0.15 s, model 0.3 s: saturation 0.33 at 1 rad/s). 3 rad/s, no lead: on
        # ArduCopter SITL (no wind, a consistent estimate) anything faster only passes noise
        # (circle tail 0.006-0.007 m at 3 rad/s, 0.009-0.027 m at 5 rad/s with a 0.3 s lead).
        # A vehicle whose position estimate wanders says so in its file (px4-sih: 5 rad/s and
        # a 0.3 s lead; circle tail 0.05-0.08 m -> 0.041-0.048 m), see weight_profile. The
        # price of the estimate is noise: offline, lemniscate-arducopter's white 5 mm / 1 cm/s
        # raise mean |du| from 0.053 (off) to 0.075 here, 0.165 with px4-sih's settings.
        "disturbance": "velocity",
        "disturbance_bandwidth_rad_s": 3.0,
        "disturbance_lead_s": 0.0,
        "disturbance_rate_bandwidth_rad_s": 4.0,
    },
}


def weight_profile(name: str, vehicle: Vehicle | None = None) -> dict[str, Any]:
    """The settings of profile ``name`` (see :data:`WEIGHT_PROFILES`): ``NmpcConfig`` fields.

    For ``"autopilot"``, the disturbance settings a vehicle file gives
    (``Vehicle.disturbance_settings`` of the controller's ``vehicle``, e.g. ``px4-sih``: its
    position estimate wanders) replace the profile's own."""
    if name not in WEIGHT_PROFILES:
        raise ConfigError("profile", name, f"use one of: {', '.join(WEIGHT_PROFILES)}")
    settings = dict(WEIGHT_PROFILES[name])
    if name == "autopilot" and vehicle is not None:
        settings.update(vehicle.disturbance_settings)
    return settings


@dataclass(frozen=True)
class NmpcConfig:
    """Problem P(x(t_k)) of SPEC section 4 and how it is solved (section 5).

    Attributes:
        horizon: number of shooting intervals N (>= 1).
        dt_s: sample period delta, s.
        q_diag: state weight Q on ``[x, y, z, psi, u, v, w, r]``.
        r_diag: input weight R.
        terminal_q_diag: terminal weight (None: Q, as in the paper).
        input_cost_about: ``"zero"`` weights ``u`` (paper); ``"reference"`` weights
            ``u - u_ff`` with the reference's feed-forward input.
        u_max: input box ``|u_i|_inf <= u_max`` (normalized).
        alpha1, alpha2: LBSC gains of (C3) and (C10).
        stability_constraint: add the Lyapunov row (1d) on ``u_0``.
        stability_row: where the row's coefficients on ``u_0`` are evaluated. ``"measured"``:
            at the measured state, in feedback (exact row; the KKT matrix is refactorized in
            the feedback phase). ``"predicted"``: at the predicted state, in preparation; the
            feedback phase corrects the right-hand side to first order,
            ``a(x^) u0 <= b(x) - (a(x) - a(x^)) u0^``, so only vectors change (no
            refactorization at feedback). Either way the applied ``u_0`` is projected onto
            the exact row at the measured state, so (1d) holds whenever it is feasible.
        infeasible_policy: what to do when the row is infeasible inside the box:
            ``"soften"`` (slack with ``slack_penalty``), ``"fallback"`` (apply saturated
            h(x) without solving) or ``"drop"`` (solve without the row).
        slack_penalty: linear penalty on the row's violation when softened.
        obstacle_cost: add J_obs for ``obstacles`` to the stage costs 0..N-1.
        obstacles: obstacle list (centres and safety radii r_s).
        obstacle_weight, obstacle_steepness_per_m, obstacle_form: lambda, k, form.
        model_substeps: RK4 steps per sample in the prediction model.
        inexact_prim_res: a QP stopped by OSQP's iteration or time cap is applied anyway (its
            ``u_0`` clipped to the box and projected onto the exact row (1d), as always) when
            its primal residual (OSQP's, of the scaled problem) is at most this; the status
            still says ``max_iter_reached``/``time_limit_reached``. Larger residuals, and 0,
            take the fallback (saturated h). The default 0.1 is about 100x a solved QP's
            (OSQP's primal tolerance is about 1e-3 here); with the paper's weights it bounds
            the plan's dynamics defects by 2.3 mm in position and 2.2 cm/s in velocity. The
            applied ``u_0`` satisfies the box and (1d) whatever the residual (the clip and the
            projection); on the circle's start-up (N = 7 / 20 / 50) the iterates capped at 100
            iterations (residuals up to 5.4e-3) gave a ``u_0`` within 0.06 of the converged
            one (at 60 iterations: up to 3.6e-2, within 0.22).
        dead_time: dead-time compensation (see :mod:`rti_nmpc.deadtime`): ``"auto"`` uses
            the prediction model's ``Vehicle.delay_s`` (per axis), ``"off"`` none, a number
            of seconds that delay on every axis. With a dead time the measured state is
            predicted over it with the commands in flight, and the problem (QP, stability
            row, fallback) is posed at that predicted state and the time it refers to.
        disturbance: offset-free tracking (see :mod:`rti_nmpc.disturbance`): ``"off"`` (the
            paper's model), or an inertial velocity offset d on ``[x, y, z, psi]`` estimated
            each sample from the one-step prediction error and used by the dead-time
            prediction, the QP's dynamics, the stability row (1d) and the LBSC law; the error
            is that of the measured kinematics (``"velocity"``: converges to the wind, blind to
            model error, insensitive to a dead-time error) or of the whole model with the
            commands in flight (``"model"``: also absorbs a gain error, follows a dead-time
            error).
        disturbance_bandwidth_rad_s: the estimator's bandwidth omega, rad/s (the estimate
            settles as ``exp(-omega t)``; higher also passes more measurement noise).
        disturbance_max_m_s: saturation of each component of the estimate (m/s on x, y, z;
            the same number in rad/s on the yaw).
        disturbance_window_s: baseline of the ``"velocity"`` estimate's prediction error, s
            (0: one sample). Longer averages the measurement noise (its scatter in d falls
            about as the square root of the number of samples) and delays the estimate by half
            the baseline.
        disturbance_lead_s: lead L of the planning estimate along the estimate's rate, s
            (``d + L d_dot``, rti_nmpc.disturbance; 0: off). Follows a wandering disturbance
            sooner; more than the loop tolerates (about the dead time) excites the vehicle.
        disturbance_rate_bandwidth_rad_s: bandwidth of the filter on that rate, rad/s.
        measurement_max_position_m: plausibility bound on ``|x|``, ``|y|``, ``|z|`` of a
            measured state, m (the reference's frame). A measurement outside any bound of
            this group is rejected as ``Status.INVALID_MEASUREMENT`` before it reaches the
            prediction, the disturbance estimate or the QP (:mod:`rti_nmpc.measurement`).
        measurement_max_yaw_rad: bound on ``|psi|`` (an unwrapped yaw; rad).
        measurement_max_velocity_m_s: bound on the body velocities ``|u|``, ``|v|``, ``|w|``,
            m/s.
        measurement_max_yaw_rate_rad_s: bound on ``|r|``, rad/s.
        kernels: hot-path implementation: ``"numba"`` (compiled, needs the ``fast`` extra),
            ``"numpy"`` (vectorized numpy), ``"auto"`` (numba when installed). Same numbers.
        osqp: solver settings.
    """

    horizon: int = 7
    dt_s: float = 0.1
    q_diag: tuple[float, ...] = PAPER_Q_DIAG
    r_diag: tuple[float, ...] = PAPER_R_DIAG
    terminal_q_diag: tuple[float, ...] | None = None
    input_cost_about: InputCostAbout = "zero"
    u_max: float = 1.0
    alpha1: float = 0.45
    alpha2: float = 1.0
    stability_constraint: bool = True
    stability_row: RowEvaluation = "predicted"
    infeasible_policy: InfeasiblePolicy = "soften"
    slack_penalty: float = 1e4
    obstacle_cost: bool = True
    obstacles: tuple[Obstacle, ...] = ()
    obstacle_weight: float = 2000.0
    obstacle_steepness_per_m: float = 5.0
    obstacle_form: ObstacleForm = "logistic"
    model_substeps: int = 1
    inexact_prim_res: float = 0.1
    dead_time: DeadTimeSetting = "auto"
    disturbance: DisturbanceModel = "off"
    disturbance_bandwidth_rad_s: float = 2.0
    disturbance_max_m_s: float = 1.0
    disturbance_window_s: float = 0.0
    disturbance_lead_s: float = 0.0
    disturbance_rate_bandwidth_rad_s: float = 4.0
    measurement_max_position_m: float = 1e4
    measurement_max_yaw_rad: float = 1e6
    measurement_max_velocity_m_s: float = 100.0
    measurement_max_yaw_rate_rad_s: float = 100.0
    kernels: Kernels = "auto"
    osqp: OsqpSettings = field(default_factory=OsqpSettings)

    def __post_init__(self) -> None:
        self._check_problem()
        self._check_dead_time()
        self._check_disturbance()
        self._check_measurement_bounds()
        self._check_solver()
        # validate the obstacle parameters eagerly
        self.obstacle_model()

    def _check_problem(self) -> None:
        """Horizon, sample period, weights and the input cost's reference."""
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ConfigError("horizon", self.horizon, "the horizon N must be a whole number >= 1")
        if self.horizon > 500:
            raise ConfigError(
                "horizon", self.horizon, "N > 500 is not supported; use a longer dt_s"
            )
        _positive("dt_s", self.dt_s)
        object.__setattr__(self, "q_diag", _diag("q_diag", self.q_diag, 8, False))
        object.__setattr__(self, "r_diag", _diag("r_diag", self.r_diag, 4, True))
        if self.terminal_q_diag is not None:
            object.__setattr__(
                self, "terminal_q_diag", _diag("terminal_q_diag", self.terminal_q_diag, 8, False)
            )
        if self.input_cost_about not in ("zero", "reference"):
            raise ConfigError(
                "input_cost_about", self.input_cost_about, "use 'zero' or 'reference'"
            )
        self._check_row_and_model()

    def _check_row_and_model(self) -> None:
        """Input box, LBSC gains, the stability row and its policy, obstacles, RK4 substeps."""
        _positive("u_max", self.u_max)
        _positive("alpha1", self.alpha1)
        _positive("alpha2", self.alpha2)
        if self.stability_row not in ("predicted", "measured"):
            raise ConfigError("stability_row", self.stability_row, "use 'predicted' or 'measured'")
        if self.infeasible_policy not in ("soften", "fallback", "drop"):
            raise ConfigError(
                "infeasible_policy", self.infeasible_policy, "use 'soften', 'fallback' or 'drop'"
            )
        _positive("slack_penalty", self.slack_penalty)
        _positive("inexact_prim_res", self.inexact_prim_res, allow_zero=True)
        for name in ("stability_constraint", "obstacle_cost"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, getattr(self, name), "give true or false")
        object.__setattr__(self, "obstacles", obstacles_from_list(self.obstacles))
        if not isinstance(self.model_substeps, int) or not 1 <= self.model_substeps <= 20:
            raise ConfigError("model_substeps", self.model_substeps, "give a whole number in 1..20")

    def _check_dead_time(self) -> None:
        """``dead_time``: 'auto', 'off' or seconds in [0, 5]."""
        if isinstance(self.dead_time, str):
            if self.dead_time not in ("auto", "off"):
                raise ConfigError(
                    "dead_time", self.dead_time, "use 'auto', 'off' or a number of seconds >= 0"
                )
        else:
            v = _positive("dead_time", self.dead_time, allow_zero=True)
            if v > 5.0:
                raise ConfigError("dead_time", v, "a dead time over 5 s is not supported")
            object.__setattr__(self, "dead_time", v)

    def _check_disturbance(self) -> None:
        """The disturbance estimator's mode, bandwidths, bound, baseline window and lead."""
        if self.disturbance not in ("off", "velocity", "model"):
            raise ConfigError("disturbance", self.disturbance, "use 'off', 'velocity' or 'model'")
        nyquist_4 = 0.5 * math.pi / self.dt_s  # a quarter of the sampling rate, rad/s
        for name in ("disturbance_bandwidth_rad_s", "disturbance_rate_bandwidth_rad_s"):
            bw = _positive(name, getattr(self, name))
            if bw > nyquist_4:
                raise ConfigError(
                    name,
                    bw,
                    f"must be at most a quarter of the sampling rate, pi / (2 dt_s) = "
                    f"{nyquist_4:.3g} rad/s",
                )
            object.__setattr__(self, name, bw)
        object.__setattr__(
            self, "disturbance_max_m_s", _positive("disturbance_max_m_s", self.disturbance_max_m_s)
        )
        w = _positive("disturbance_window_s", self.disturbance_window_s, allow_zero=True)
        if w > 5.0:
            raise ConfigError("disturbance_window_s", w, "a baseline over 5 s is not supported")
        object.__setattr__(self, "disturbance_window_s", w)
        lead = _positive("disturbance_lead_s", self.disturbance_lead_s, allow_zero=True)
        if lead > 2.0:
            raise ConfigError("disturbance_lead_s", lead, "a lead over 2 s is not supported")
        object.__setattr__(self, "disturbance_lead_s", lead)

    def _check_measurement_bounds(self) -> None:
        """The plausibility bounds of a measurement (positive, at most 1e12)."""
        for name in (
            "measurement_max_position_m",
            "measurement_max_yaw_rad",
            "measurement_max_velocity_m_s",
            "measurement_max_yaw_rate_rad_s",
        ):
            v = _positive(name, getattr(self, name))
            if v > 1e12:
                raise ConfigError(
                    name, v, "a bound over 1e12 is not a plausibility check; give at most 1e12"
                )
            object.__setattr__(self, name, v)

    def _check_solver(self) -> None:
        """Kernels (numba available when asked for) and the OSQP settings."""
        if self.kernels not in ("auto", "numba", "numpy"):
            raise ConfigError("kernels", self.kernels, "use 'auto', 'numba' or 'numpy'")
        if self.kernels == "numba":
            from .kernels import HAVE_NUMBA, NUMBA_PROBLEM

            if not HAVE_NUMBA:
                raise ConfigError(
                    "kernels",
                    self.kernels,
                    f"numba could not be loaded ({NUMBA_PROBLEM}): pip install numba, or use "
                    "'auto' (the numpy path)",
                )
        if not isinstance(self.osqp, OsqpSettings):
            raise ConfigError("osqp", self.osqp, "give an OsqpSettings")

    # -- derived ------------------------------------------------------------------------
    @property
    def q(self) -> NDArray[np.float64]:
        """Q diagonal as an array."""
        return np.asarray(self.q_diag)

    @property
    def r(self) -> NDArray[np.float64]:
        """R diagonal as an array."""
        return np.asarray(self.r_diag)

    @property
    def q_terminal(self) -> NDArray[np.float64]:
        """Terminal weight diagonal (Q unless set)."""
        return np.asarray(self.terminal_q_diag if self.terminal_q_diag is not None else self.q_diag)

    @property
    def measurement_bounds(self) -> NDArray[np.float64]:
        """Plausibility bounds (8,) on ``|x_i|`` of a measured ``[x, y, z, psi, u, v, w, r]``."""
        p, v = self.measurement_max_position_m, self.measurement_max_velocity_m_s
        return np.array(
            [p, p, p, self.measurement_max_yaw_rad, v, v, v, self.measurement_max_yaw_rate_rad_s]
        )

    @property
    def uses_obstacles(self) -> bool:
        """True when the obstacle cost is on and there is at least one obstacle."""
        return self.obstacle_cost and len(self.obstacles) > 0

    def obstacle_model(self) -> ObstacleCost:
        """The obstacle cost object for these settings."""
        return ObstacleCost(
            self.obstacles, self.obstacle_weight, self.obstacle_steepness_per_m, self.obstacle_form
        )

    def with_(self, **changes: Any) -> NmpcConfig:
        """Copy with ``changes`` applied (validated)."""
        return replace(self, **changes)

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any]) -> NmpcConfig:
        """Build from a dict (e.g. a TOML table); unknown keys raise ConfigError."""
        names = {f.name for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in table.items():
            if key not in names:
                raise ConfigError(
                    key, value, f"unknown controller setting; allowed: {', '.join(sorted(names))}"
                )
            kwargs[key] = value
        if "osqp" in kwargs and isinstance(kwargs["osqp"], Mapping):
            onames = {f.name for f in fields(OsqpSettings)}
            for key in kwargs["osqp"]:
                if key not in onames:
                    raise ConfigError(
                        f"osqp.{key}",
                        kwargs["osqp"][key],
                        f"unknown OSQP setting; allowed: {', '.join(sorted(onames))}",
                    )
            kwargs["osqp"] = OsqpSettings(**kwargs["osqp"])
        for key in ("q_diag", "r_diag", "terminal_q_diag"):
            if key in kwargs and isinstance(kwargs[key], list):
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)
