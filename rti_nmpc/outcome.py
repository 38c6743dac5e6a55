"""What one QP solve produced (:class:`SolveOutcome`), the results the shooting controllers
build without a solve, and the KKT residual of a filled QP (a diagnostic)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rti_nmpc.model import NU
from rti_nmpc.qp import INF, QpSolution, ShootingQp
from rti_nmpc.result import Fallback, StabilityInfo, Status, StepResult, Timing

Array = NDArray[np.float64]


@dataclass(slots=True)
class SolveOutcome:
    """What one QP solve at the measured state produced (internal)."""

    status: Status
    fallback: Fallback
    solution: QpSolution | None
    a: list[float]
    b: float
    feasible: bool
    softened: bool
    v: float
    h: list[float]
    vdot_lbsc: float


def retry_cold(out: SolveOutcome) -> bool:
    """Whether a failed warm-started solve is repeated from a cold start in the same step:
    any failure but OSQP's iteration/time cap (a capped solve is not retried: that would double
    the step's worst-case time; the next step starts cold)."""
    if out.fallback is Fallback.NON_FINITE_SOLUTION:
        return True
    return out.fallback is Fallback.SOLVER_FAILED and not out.status.capped


def out_iterations(out: SolveOutcome) -> int:
    """ADMM iterations of the solve behind ``out`` (0 when nothing was solved)."""
    return out.solution.iterations if out.solution is not None else 0


def step_result(
    out: SolveOutcome,
    u: list[float],
    *,
    projected: bool,
    stability_on: bool,
    plan: tuple[Array, Array] | None,
    iterations: tuple[int, int],
    t: float,
    disturbance: Array | None,
    prep_s: float,
    t_start: float,
) -> StepResult:
    """The step's result for the applied input ``u`` (4,) after the solve behind ``out``:
    the stability report at ``u`` (V_dot(x, u0) of (C11) = V_dot(x, h(x)) + (a.u0 - b)),
    ``plan``: the predicted ``(X, U)`` (None after a fallback), ``iterations``: ADMM
    iterations and QP solves, ``t``: the problem's time s, ``prep_s``: the preparation's
    seconds, ``t_start``: ``perf_counter`` at the feedback's start."""
    a, b = out.a, out.b
    au = a[0] * u[0] + a[1] * u[1] + a[2] * u[2] + a[3] * u[3]
    # active: on the row up to the QP tolerance, relative to the row's own scale
    scale_row = abs(a[0]) + abs(a[1]) + abs(a[2]) + abs(a[3]) + abs(b)
    active = stability_on and au - b >= -1e-4 * scale_row
    stab = StabilityInfo(
        stability_on,
        out.feasible,
        active,
        out.softened,
        projected,
        out.v,
        out.vdot_lbsc + au - b,
        out.vdot_lbsc,
    )
    fb_s = time.perf_counter() - t_start
    return StepResult(
        u0=np.array(u),
        status=out.status,
        fallback=out.fallback,
        x_pred=plan[0] if plan is not None else None,
        u_pred=plan[1] if plan is not None else None,
        qp_iterations=iterations[0],
        sqp_iterations=iterations[1],
        timing=Timing(prep_s, fb_s, prep_s + fb_s),
        stability=stab,
        t_s=t,
        disturbance=disturbance,
    )


def invalid_result(stability_on: bool, t: float, prep_s: float, t_start: float) -> StepResult:
    """The result for a rejected measurement (problem time ``t`` s): the hold ``u0 = 0``;
    ``prep_s``: the preparation's seconds, ``t_start``: ``perf_counter`` at the feedback's
    start."""
    fb_s = time.perf_counter() - t_start
    stab = StabilityInfo(stability_on, False, False, False, False, math.nan, math.nan, math.nan)
    return StepResult(
        np.zeros(NU),
        Status.INVALID_MEASUREMENT,
        Fallback.INVALID_MEASUREMENT,
        None,
        None,
        0,
        0,
        Timing(prep_s, fb_s, prep_s + fb_s),
        stab,
        t,
    )


def qp_kkt_residual(qp: ShootingQp, z: Array, y: Array, defects: Array) -> float:
    """Relative KKT residual of the filled ``qp`` at the primal ``z`` and dual ``y`` with the
    nonlinear dynamics' ``defects`` (N, 8): stationarity and complementarity relative to
    ``max(1, |Pz|, |q|, |A'y|)``, bound violation and defects relative to ``max(1, |Az|)``
    (as OSQP scales its residuals). Inf-norms."""
    px = qp.P @ z + qp.P.T @ z - qp.P.diagonal() * z
    aty = qp.A.T @ y
    stat = np.abs(px + qp.q + aty)
    stat[qp.slack] = 0.0  # slack is fixed at 0 when the row is hard
    finite_q = np.abs(np.where(np.abs(qp.q) < INF, qp.q, 0.0))
    stat_scale = max(1.0, float(np.abs(px).max()), float(finite_q.max()), float(np.abs(aty).max()))
    az = qp.A @ z
    primal = np.maximum(az - qp.hi, qp.lo - az).clip(min=0.0)
    comp = np.maximum(
        np.minimum(np.maximum(y, 0), np.abs(qp.hi - az)),
        np.minimum(np.maximum(-y, 0), np.abs(az - qp.lo)),
    )
    primal_scale = max(1.0, float(np.abs(az).max()))
    return float(
        max(
            stat.max() / stat_scale,
            primal.max() / primal_scale,
            np.abs(defects).max() / primal_scale,
            comp.max() / stat_scale,
        )
    )
