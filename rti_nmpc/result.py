"""Per-step result record shared by every controller (``step(x, t) -> StepResult``)."""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class Status(enum.Enum):
    """Outcome of a controller step (mapped from OSQP's status where a QP was solved)."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITER_REACHED = "max_iter_reached"
    TIME_LIMIT_REACHED = "time_limit_reached"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NON_CONVEX = "non_convex"
    NUMERICAL_ERROR = "numerical_error"
    INVALID_MEASUREMENT = "invalid_measurement"
    NOT_SOLVED = "not_solved"
    LBSC = "lbsc"
    #: the bridge held zero velocity because the telemetry was stale (no controller step)
    TELEMETRY_STALE = "telemetry_stale"

    @property
    def ok(self) -> bool:
        """True when the QP's solution was applied."""
        return self in (Status.SOLVED, Status.SOLVED_INACCURATE)

    @property
    def capped(self) -> bool:
        """True when OSQP stopped at its iteration or time cap (see
        ``NmpcConfig.inexact_prim_res``)."""
        return self in (Status.MAX_ITER_REACHED, Status.TIME_LIMIT_REACHED)


class Fallback(enum.Enum):
    """Why a step applied a fallback command instead of the QP's ``u_0``."""

    NONE = "none"
    SOLVER_FAILED = "solver_failed"
    NON_FINITE_SOLUTION = "non_finite_solution"
    INVALID_MEASUREMENT = "invalid_measurement"
    STABILITY_ROW_INFEASIBLE = "stability_row_infeasible"
    #: the bridge flew LBSC: the controller raised or returned a non-finite command
    BRIDGE_LBSC = "bridge_lbsc"


_OSQP_STATUS = {
    1: Status.SOLVED,
    2: Status.SOLVED_INACCURATE,
    3: Status.PRIMAL_INFEASIBLE,
    4: Status.PRIMAL_INFEASIBLE,
    5: Status.DUAL_INFEASIBLE,
    6: Status.DUAL_INFEASIBLE,
    7: Status.MAX_ITER_REACHED,
    8: Status.TIME_LIMIT_REACHED,
    9: Status.NON_CONVEX,
    10: Status.NOT_SOLVED,
    11: Status.NOT_SOLVED,
}


def status_from_osqp(status_val: int) -> Status:
    """Map OSQP's integer ``status_val`` (``osqp.SolverStatus``) to :class:`Status`."""
    return _OSQP_STATUS.get(int(status_val), Status.NUMERICAL_ERROR)


class Timing(NamedTuple):
    """Wall time of one step, seconds (``total = preparation + feedback``)."""

    preparation_s: float
    feedback_s: float
    total_s: float


class StabilityInfo(NamedTuple):
    """State of the Lyapunov stability row (1d) at this step.

    Attributes:
        enabled: the row is part of the problem.
        feasible: the row is satisfiable inside the input box (closed-form test).
        active: the applied ``u_0`` lies on the row (within 1e-4 of the row's scale).
        softened: the row was infeasible and solved with a penalized slack.
        projected: ``u_0`` was projected onto the row and box after the solve.
        v: Lyapunov function V at the measured state.
        vdot: V_dot(x, u_0) of (C11) for the applied input.
        vdot_lbsc: V_dot(x, h(x)) = -a1|z1|^2 - a2|z2|^2 (the row's bound).
    """

    enabled: bool
    feasible: bool
    active: bool
    softened: bool
    projected: bool
    v: float
    vdot: float
    vdot_lbsc: float


class StepResult(NamedTuple):
    """What one controller step returns; ``u0`` never NaN, never raised on solver failure or
    on a bad measurement (``Status.INVALID_MEASUREMENT``, :mod:`rti_nmpc.measurement`).

    An immutable record (a named tuple: cheap to build in the feedback phase).

    Attributes:
        u0: the command to apply, normalized, (4,), always finite and inside the box.
        status: solver outcome.
        fallback: why a fallback command was used (``Fallback.NONE`` if not).
        x_pred: predicted states (N+1, 8) (the model's, z up), or None.
        u_pred: predicted inputs (N, 4), or None.
        qp_iterations: ADMM iterations (summed over SQP iterations).
        sqp_iterations: QP solves in this step (1 for RTI; 2 when a failed warm-started solve
            was repeated from a cold start, :mod:`rti_nmpc.measurement`).
        timing: preparation / feedback / total seconds.
        stability: the stability row's state.
        t_s: the time the step was computed for.
        disturbance: the disturbance estimate the step used (4,: inertial velocity offset on
            x, y, z (m/s) and psi (rad/s), :mod:`rti_nmpc.disturbance`), None when off.
    """

    u0: Array
    status: Status
    fallback: Fallback
    x_pred: Array | None
    u_pred: Array | None
    qp_iterations: int
    sqp_iterations: int
    timing: Timing
    stability: StabilityInfo
    t_s: float
    disturbance: Array | None = None

    @property
    def used_fallback(self) -> bool:
        """True when ``u0`` is not the QP's solution."""
        return self.fallback is not Fallback.NONE


class PhaseSeconds(NamedTuple):
    """The compiled share of a step's phases, s
    (:meth:`rti_nmpc.rti.RtiController.phase_seconds`)."""

    preparation_compiled_s: float  # the preparation's one compiled call (OSQP update included)
    feedback_compiled_s: float  # the feedback's one compiled call (OSQP solve included)
    osqp_update_s: float  # OSQP's timer of its data updates (the refactorization)
    osqp_solve_s: float  # OSQP's timer of the solve
