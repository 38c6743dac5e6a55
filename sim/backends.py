"""The same RTI QP solved by other back-ends through qpsolvers (comparison, not control).

At every step of a closed loop driven by our OSQP controller, the QP that OSQP just
solved (P, q, A, l, u as filled for the measured state) is handed to each back-end
through :func:`qpsolvers.solve_problem`; we time each call (a cold solve: qpsolvers sets up
every call) and compare its ``u_0`` with OSQP's. Install with ``pip install 'rti-nmpc[backends]'``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from rti_nmpc.qp import INF, ShootingQp

Array = NDArray[np.float64]


def available_backends() -> list[str]:
    """Back-ends qpsolvers can use on this machine (empty if qpsolvers is missing)."""
    try:
        import qpsolvers
    except ImportError:
        return []
    return sorted(qpsolvers.available_solvers)


def qpsolvers_problem(qp: ShootingQp) -> Any:
    """Our ``l <= Az <= u`` QP as a :class:`qpsolvers.Problem` (equalities, inequalities,
    variable bounds)."""
    import qpsolvers

    p, q, a, lo, hi = qp.matrices()
    p_full = (p + sp.triu(p, 1).T).tocsc()
    a = a.tocsr()
    eq = np.abs(hi - lo) <= 1e-12
    # single-variable rows with coefficient 1 are variable bounds
    row_nnz = np.diff(a.indptr)
    single = (row_nnz == 1) & ~eq
    lb = np.full(qp.nz, -np.inf)
    ub = np.full(qp.nz, np.inf)
    if np.any(single):
        idx = np.flatnonzero(single)
        cols = a.indices[a.indptr[idx]]
        coef = a.data[a.indptr[idx]]
        lb[cols] = np.maximum(lb[cols], np.where(coef > 0, lo[idx], -hi[idx]) / np.abs(coef))
        ub[cols] = np.minimum(ub[cols], np.where(coef > 0, hi[idx], -lo[idx]) / np.abs(coef))
    lb[lb <= -INF] = -np.inf
    ub[ub >= INF] = np.inf
    ineq = ~eq & ~single
    g_rows, h_vals = [], []
    a_ineq = a[np.flatnonzero(ineq)]
    hi_i, lo_i = hi[ineq], lo[ineq]
    up = hi_i < INF
    low = lo_i > -INF
    if np.any(up):
        g_rows.append(a_ineq[np.flatnonzero(up)])
        h_vals.append(hi_i[up])
    if np.any(low):
        g_rows.append(-a_ineq[np.flatnonzero(low)])
        h_vals.append(-lo_i[low])
    g = sp.vstack(g_rows).tocsc() if g_rows else None
    h = np.concatenate(h_vals) if h_vals else None
    a_eq = a[np.flatnonzero(eq)].tocsc()
    return qpsolvers.Problem(p_full, q, g, h, a_eq, lo[eq], lb, ub)


@dataclass
class BackendStats:
    """Per back-end: solve times (s), |u0 - u0_osqp|_inf per step, failures."""

    name: str
    times_s: list[float] = field(default_factory=list)
    du0: list[float] = field(default_factory=list)
    failures: int = 0

    def summary(self) -> dict[str, Any]:
        t = np.asarray(self.times_s) * 1e3
        d = np.asarray(self.du0)
        return {
            "solver": self.name,
            "median_ms": float(np.median(t)) if t.size else None,
            "p99_ms": float(np.percentile(t, 99)) if t.size else None,
            "max_abs_du0": float(d.max()) if d.size else None,
            "median_abs_du0": float(np.median(d)) if d.size else None,
            "failures": self.failures,
        }


class BackendComparison:
    """``on_step`` hook for :func:`rti_nmpc.profiling.run_timing` that re-solves each QP."""

    def __init__(self, backends: list[str]) -> None:
        self.stats = {b: BackendStats(b) for b in backends}

    def __call__(self, ctrl: Any, x: Array, t: float, res: Any) -> None:
        import qpsolvers

        if not res.status.ok:  # a fallback step: the QP's solution was not OSQP's to compare
            return
        qp = ctrl.qp
        problem = qpsolvers_problem(qp)
        u0_ref = ctrl.U[0]
        iu = qp.iu[0]
        for name, st in self.stats.items():
            t0 = time.perf_counter()
            try:
                sol = qpsolvers.solve_problem(problem, solver=name, **_tight(name))
            except Exception:  # a back-end failing is a data point, not an error
                st.failures += 1
                continue
            st.times_s.append(time.perf_counter() - t0)
            if sol.x is None or not np.all(np.isfinite(sol.x)):
                st.failures += 1
                continue
            st.du0.append(float(np.max(np.abs(sol.x[iu : iu + 4] - u0_ref))))


def _tight(name: str) -> dict[str, Any]:
    """Comparable accuracy settings (about 1e-5, like our OSQP default)."""
    if name == "osqp":
        return {"eps_abs": 1e-5, "eps_rel": 1e-5, "polishing": False, "verbose": False}
    if name == "proxqp":
        return {"eps_abs": 1e-5, "eps_rel": 0.0}
    if name == "piqp":
        return {"eps_abs": 1e-5, "eps_rel": 1e-5}
    if name == "clarabel":
        return {"tol_feas": 1e-5, "tol_gap_abs": 1e-5, "tol_gap_rel": 1e-5, "verbose": False}
    return {}
