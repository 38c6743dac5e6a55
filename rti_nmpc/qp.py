"""The sparse multiple-shooting QP of one RTI/SQP iteration, with a fixed pattern.

Decision vector ``z = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N, s]`` (``s``: slack
of the stability row). OSQP form ``min 1/2 z'Pz + q'z  s.t.  l <= Az <= u`` with rows

    x_0                              = x(t_k)                    (8 rows)
    x_{i+1} - A_i x_i - B_i u_i      = c_i,   i = 0..N-1         (8N rows, linearized f_d)
    -u_max <= u_i <= u_max,          i = 0..N-1                  (4N rows)
    a . u_0 - s                      <= b                        (stability row (1d))
    0 <= s <= s_max                                              (s_max = 0: hard row)

The pattern of ``P`` (upper triangle) and ``A`` is built once, from the structural
non-zeros of the RK4 Jacobians; each step only refills value arrays through
precomputed CSC index maps and calls OSQP ``update`` once. OSQP ``setup`` runs once,
lazily at the first solve (so its scaling sees representative values).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from . import osqp_capi, rti_kernels
from .config import OsqpSettings
from .model import NU, NX
from .packs import QpBounds, QpScaling, QpWorkspace

Array = NDArray[np.float64]
INF = 1e30  # OSQP_INFTY
STAGE = NX + NU


def _csc_with_map(
    rows: NDArray[np.int64], cols: NDArray[np.int64], shape: tuple[int, int]
) -> tuple[sp.csc_matrix, NDArray[np.int64]]:
    """CSC matrix of the given (unique) entries and, per entry, its position in ``data``."""
    ids = np.arange(1, rows.size + 1, dtype=float)
    m = sp.coo_matrix((ids, (rows, cols)), shape=shape).tocsc()
    m.sort_indices()
    if m.nnz != rows.size:
        raise AssertionError("duplicate entries in a QP pattern")
    pos = np.empty(rows.size, dtype=np.int64)
    pos[m.data.astype(np.int64) - 1] = np.arange(m.nnz)
    return sp.csc_matrix((np.zeros(m.nnz), m.indices.copy(), m.indptr.copy()), shape=shape), pos


@dataclass(frozen=True)
class QpSolution:
    """Raw result of one QP solve: OSQP status code, iterations, primal ``z`` and dual ``y``."""

    status_val: int
    iterations: int
    z: Array
    y: Array
    prim_res: float = 0.0  # OSQP's primal residual (of the scaled problem OSQP sees)


class ShootingQp:
    """Fixed-pattern sparse QP for horizon ``n_stages`` (see module docstring).

    Args:
        n_stages: horizon N.
        a_pattern: (8, 8) bool, structural non-zeros of ``A_i`` (off the identity).
        b_pattern: (8, 4) bool, structural non-zeros of ``B_i``.
        obstacle_stages: stage indices whose ``(x, y)`` block carries an obstacle Hessian.
        settings: OSQP settings.
    """

    def __init__(
        self,
        n_stages: int,
        a_pattern: NDArray[np.bool_],
        b_pattern: NDArray[np.bool_],
        obstacle_stages: NDArray[np.int64],
        settings: OsqpSettings,
    ) -> None:
        n_ = n_stages
        self.n_stages = n_
        self.nz = STAGE * n_ + NX + 1
        self.slack = STAGE * n_ + NX
        self.ix = STAGE * np.arange(n_ + 1)
        self.iu = STAGE * np.arange(n_) + NX
        self.row_dyn = NX + NX * np.arange(n_)
        self.row_box = NX + NX * n_ + NU * np.arange(n_)
        self.row_stab = NX + (NX + NU) * n_
        self.row_slack = self.row_stab + 1
        self.m = self.row_slack + 1
        self.settings = settings

        self._build_p(obstacle_stages)
        self._build_a(a_pattern, b_pattern)
        # ---- value arrays (refilled in place every step) ----
        self.Px = self.P.data  # views: P and A always hold the current values
        self.Ax = self.A.data
        self.q = np.zeros(self.nz)
        self.lo = np.zeros(self.m)
        self.hi = np.zeros(self.m)
        self._solver: Any = None  # osqp.OSQP, or the C API's CSolver (then also _raw)
        self._raw: Any = None  # the osqp extension solver object (fast path) or None
        #: use OSQP's C API (rti_nmpc.osqp_capi) where it works: set by the controller (with
        #: the compiled kernels); ``capi`` is then the kernels' handle of the solver
        self.use_capi = False
        self.capi: osqp_capi.SolverHandle | None = None
        self.setup_count = 0
        self._vectors_synced = False
        self.use_kernels = False  # set by the controller (numba available and selected)
        self._p_dirty = True
        self._a_dirty = True
        #: what the compiled RTI phases work on (set at OSQP's setup: :meth:`_equilibrate`)
        self.workspace: QpWorkspace | None = None

    def _build_p(self, obstacle_stages: NDArray[np.int64]) -> None:
        """P's pattern: the diagonal and the (x, y) off-diagonal per obstacle stage (upper
        triangle), with the maps of both into ``P.data``."""
        diag = np.arange(self.nz - 1)  # the slack has no quadratic term
        obs = np.asarray(obstacle_stages, dtype=np.int64)
        p_rows = np.concatenate([diag, self.ix[obs]])
        p_cols = np.concatenate([diag, self.ix[obs] + 1])
        self.P, p_pos = _csc_with_map(p_rows, p_cols, (self.nz, self.nz))
        self._p_rows, self._p_cols = self._data_coords(self.P)
        self.p_pos_diag = p_pos[: diag.size]
        self.p_pos_xy = p_pos[diag.size :]
        self.obstacle_stages = obs

    def _build_a(self, a_pattern: NDArray[np.bool_], b_pattern: NDArray[np.bool_]) -> None:
        """A's pattern (rows of the module docstring) with the maps of the dynamics blocks and
        the stability row into ``A.data``; the constant entries (identities, slack) are set."""
        ar, ac = np.nonzero(a_pattern)
        br, bc = np.nonzero(b_pattern)
        self.a_rows, self.a_cols = ar, ac
        self.b_rows, self.b_cols = br, bc
        rows: list[NDArray[np.int64]] = []
        cols: list[NDArray[np.int64]] = []
        vals: list[Array] = []

        def add(r: NDArray[np.int64], c: NDArray[np.int64], v: float) -> slice:
            start = sum(x.size for x in rows)
            rows.append(np.asarray(r, dtype=np.int64).ravel())
            cols.append(np.asarray(c, dtype=np.int64).ravel())
            vals.append(np.full(rows[-1].size, v))
            return slice(start, start + rows[-1].size)

        add(np.arange(NX), np.arange(NX), 1.0)  # x_0
        add(
            self.row_dyn[:, None] + np.arange(NX), self.ix[1:, None] + np.arange(NX), 1.0
        )  # x_{i+1}
        sl_a = add(self.row_dyn[:, None] + ar, self.ix[:-1, None] + ac, 0.0)  # -A_i
        sl_b = add(self.row_dyn[:, None] + br, self.iu[:, None] + bc, 0.0)  # -B_i
        add(self.row_box[:, None] + np.arange(NU), self.iu[:, None] + np.arange(NU), 1.0)
        sl_row = add(np.full(NU, self.row_stab), self.iu[0] + np.arange(NU), 0.0)
        add(np.array([self.row_stab]), np.array([self.slack]), -1.0)
        add(np.array([self.row_slack]), np.array([self.slack]), 1.0)
        r_all, c_all = np.concatenate(rows), np.concatenate(cols)
        self.A, a_pos = _csc_with_map(r_all, c_all, (self.m, self.nz))
        self.A.data[a_pos] = np.concatenate(vals)
        self._a_rows_all, self._a_cols_all = self._data_coords(self.A)
        self.a_pos_dyn_a = a_pos[sl_a]
        self.a_pos_dyn_b = a_pos[sl_b]
        self.a_pos_row = a_pos[sl_row]

    @staticmethod
    def _data_coords(m: sp.csc_matrix) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Row and column of every entry of ``m.data``."""
        cols = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
        return m.indices.astype(np.int64), cols.astype(np.int64)

    # ---- value setters ---------------------------------------------------------------------
    def set_dynamics(self, a_mats: Array, b_mats: Array) -> None:
        """Write ``-A_i`` and ``-B_i`` (shapes (N, 8, 8) and (N, 8, 4)) into ``A``."""
        self.Ax[self.a_pos_dyn_a] = -a_mats[:, self.a_rows, self.a_cols].ravel()
        self.Ax[self.a_pos_dyn_b] = -b_mats[:, self.b_rows, self.b_cols].ravel()
        self._a_dirty = True

    def set_row(self, a: Array) -> None:
        """Coefficients of the stability row on ``u_0`` (4,)."""
        self.Ax[self.a_pos_row] = a
        self._a_dirty = True

    def set_p_diag(self, diag: Array) -> None:
        """Diagonal of ``P`` for every variable but the slack ((nz - 1,))."""
        self.Px[self.p_pos_diag] = diag
        self._p_dirty = True

    def add_p_xy(self, h_xy: Array) -> None:
        """Off-diagonal ``P[x_i, y_i]`` for the obstacle stages ((len(obstacle_stages),))."""
        self.Px[self.p_pos_xy] = h_xy
        self._p_dirty = True

    def mark_a_dirty(self) -> None:
        """Flag that ``Ax`` was written directly."""
        self._a_dirty = True

    # ---- solve -----------------------------------------------------------------------------
    def _equilibrate(self) -> None:
        """Fixed Ruiz equilibration of the KKT matrix, computed once from the first QP.

        OSQP recomputes its own scaling on every matrix update (which costs more than the
        factorization at these sizes), so we scale once ourselves and run OSQP unscaled:
        ``P^ = c D P D``, ``q^ = c D q``, ``A^ = E A D``, ``l^, u^ = E l, E u``,
        ``z = D z^``, ``y = E y^ / c``."""
        n, m = self.nz, self.m
        d = np.ones(n)
        e = np.ones(m)
        p_full = (self.P + sp.triu(self.P, 1).T).tocsc()
        a = self.A.tocsc()
        for _ in range(self.settings.scaling):
            ps = sp.diags(d) @ p_full @ sp.diags(d)
            as_ = sp.diags(e) @ a @ sp.diags(d)
            col = np.maximum(
                abs(ps).max(axis=0).toarray().ravel(), abs(as_).max(axis=0).toarray().ravel()
            )
            row = abs(as_).max(axis=1).toarray().ravel()
            col = np.where(col < 1e-4, 1.0, col)
            row = np.where(row < 1e-4, 1.0, row)
            d = np.clip(d / np.sqrt(col), 1e-4, 1e4)
            e = np.clip(e / np.sqrt(row), 1e-4, 1e4)
        ps = sp.diags(d) @ p_full @ sp.diags(d)
        pcol = abs(ps).max(axis=0).toarray().ravel()
        # (the slack's exact-penalty weight is left out: it would dwarf the tracking cost)
        qn = float(np.abs(d[: self.slack] * self.q[: self.slack]).max()) if n > 1 else 1.0
        c = 1.0 / max(float(pcol.mean()), qn, 1e-4)
        c = min(max(c, 1e-4), 1e4)
        self.scale_d, self.scale_e, self.scale_c = d, e, c
        pr, pc = self._p_rows, self._p_cols
        ar, ac = self._a_rows_all, self._a_cols_all
        self._s_px = c * d[pr] * d[pc]
        self._s_ax = e[ar] * d[ac]
        self._s_q = c * d
        self._s_z = d
        self._s_y = e / c
        self._ps = sp.csc_matrix(
            (self.Px * self._s_px, self.P.indices, self.P.indptr), shape=self.P.shape
        )
        self._as = sp.csc_matrix(
            (self.Ax * self._s_ax, self.A.indices, self.A.indptr), shape=self.A.shape
        )
        self._qs = np.empty(n)
        self._los = np.empty(m)
        self._his = np.empty(m)
        self._z_ws = np.zeros(n)
        self._y_ws = np.zeros(m)
        self.workspace = QpWorkspace(
            self.Ax,
            self._as.data,
            self._s_ax,
            np.ascontiguousarray(self.a_pos_row, dtype=np.int64),
            self.q,
            self._qs,
            self._s_q,
            self._z_ws,
            self._y_ws,
            QpBounds(
                self.lo, self.hi, self._los, self._his, e, int(self.row_stab), int(self.row_slack)
            ),
            QpScaling(self._s_z, self._s_y),
        )

    def _scaled_vectors(self) -> None:
        np.multiply(self.q, self._s_q, out=self._qs)
        np.multiply(self.lo, self.scale_e, out=self._los)
        np.multiply(self.hi, self.scale_e, out=self._his)
        np.maximum(self._los, -INF, out=self._los)
        np.minimum(self._his, INF, out=self._his)

    def _setup(self) -> None:
        self._equilibrate()
        self._scaled_vectors()
        kwargs = self.settings.as_osqp_kwargs()
        kwargs["scaling"] = 0  # see _equilibrate
        if self.use_capi and osqp_capi.available():
            # OSQP's C API, driven from the compiled phase kernels (rti_nmpc.osqp_capi)
            csolver = osqp_capi.CSolver(self._ps, self._qs, self._as, self._los, self._his, kwargs)
            self._solver = csolver
            self._raw = csolver
            self.capi = csolver.handle
        else:
            solver = osqp.OSQP()
            solver.setup(self._ps, self._qs, self._as, self._los, self._his, **kwargs)
            self._solver = solver
            raw = getattr(solver, "_solver", None)
            # fast path: the extension object (skips per-call Python bookkeeping of osqp.OSQP)
            needed = (
                "update_data_vec", "update_data_mat", "solve", "warm_start", "info", "solution"
            )  # fmt: skip
            self._raw = raw if raw is not None and all(hasattr(raw, a) for a in needed) else None
        self.setup_count += 1
        self._p_dirty = self._a_dirty = False

    def warm_start(self, z: Array, y: Array | None) -> None:
        """Warm-start OSQP with primal ``z`` and dual ``y`` (zeros if None), unscaled, and
        put its rho back at ``settings.rho`` (see :meth:`push_fused`)."""
        if self._solver is None:
            return
        self._reset_rho()
        zs = z / self._s_z
        ys = np.zeros(self.m) if y is None else y / self._s_y
        if self._raw is not None:
            self._raw.warm_start(zs, ys)
        else:
            self._solver.warm_start(x=zs, y=ys)

    def cold_start(self, z: Array) -> None:
        """Start the next solve cold: primal ``z`` (unscaled; zeros where not finite), zero
        duals, and OSQP's step size rho back at ``settings.rho`` (adaptive rho may have moved
        it far on a hostile problem). For recovery paths, not the hot path."""
        if self._solver is None:
            return
        self.warm_start(np.where(np.isfinite(z), z, 0.0), None)

    def _reset_rho(self) -> None:
        """Put OSQP's rho back at ``settings.rho`` if adaptive rho changed it."""
        if self._raw is not None:
            if self._raw.get_settings().rho != self.settings.rho:
                self._raw.update_rho(self.settings.rho)
        elif self._solver is not None:
            self._solver.update_settings(rho=self.settings.rho)

    @contextmanager
    def raised_cap(self, factor: int) -> Iterator[None]:
        """Within the block OSQP's iteration cap is ``factor`` times the configured one (for
        the recovery paths' cold solves, whose QP may start far from its solution); put back
        afterwards, also on an error."""
        settings = self.settings
        cap = settings.max_iter
        if factor <= 1:
            yield
            return
        if self._solver is None:  # (set up inside the block: with the raised cap)
            self.settings = replace(settings, max_iter=cap * factor)
        else:
            self._solver.update_settings(max_iter=cap * factor)
        try:
            yield
        finally:
            self.settings = settings
            if self._solver is not None:
                self._solver.update_settings(max_iter=cap)

    def push_matrices(self) -> None:
        """Send changed ``P``/``A`` values to OSQP now (this refactorizes the KKT system).

        Called in the preparation phase so that the feedback solve only updates vectors.
        The first call runs OSQP ``setup``."""
        if self._solver is None:
            self._setup()
            return
        if not (self._p_dirty or self._a_dirty):
            return
        px = np.multiply(self.Px, self._s_px, out=self._ps.data) if self._p_dirty else None
        ax = np.multiply(self.Ax, self._s_ax, out=self._as.data) if self._a_dirty else None
        if self._raw is not None:
            self._raw.update_data_mat(P_x=px, P_i=None, A_x=ax, A_i=None)
        else:
            kw: dict[str, Array] = {}
            if px is not None:
                kw["Px"] = px
            if ax is not None:
                kw["Ax"] = ax
            self._solver.update(**kw)
        self._p_dirty = self._a_dirty = False

    def push_all(self) -> None:
        """Preparation phase: send changed matrices and all (scaled) vectors to OSQP.

        After this, :meth:`solve_feedback` only has to change the ``x_0`` rows and the
        stability row's bounds."""
        self.push_matrices()
        self._scaled_vectors()
        if self._raw is not None:
            self._raw.update_data_vec(q=self._qs, l=self._los, u=self._his)
        else:
            assert self._solver is not None
            self._solver.update(q=self._qs, l=self._los, u=self._his)
        self._vectors_synced = True

    @property
    def osqp_times(self) -> Array | None:
        """OSQP's own timers of its last calls (s: setup, solve, update, polish, run) when it
        is driven through its C API (a view into OSQP's memory), else None."""
        return self._solver.times if self.capi is not None else None

    @property
    def fused_ready(self) -> bool:
        """True once OSQP is set up with the fast path (the fused RTI phases can be used)."""
        return self._solver is not None and self._raw is not None

    def push_fused(self, warm: bool) -> None:
        """Send the values the fused preparation kernel wrote (scaled ``A`` data, ``q``,
        ``l``, ``u``) to OSQP, and its scaled warm start (the shifted guess and duals, or, if
        not ``warm``, zero duals: a cold start); rho back at ``settings.rho`` either way."""
        raw = self._raw
        raw.update_data_mat(P_x=None, P_i=None, A_x=self._as.data, A_i=None)
        raw.update_data_vec(q=self._qs, l=self._los, u=self._his)
        # cold (no duals): the kernel wrote zero duals; without this OSQP would start from
        # its last iterate, which after a failed solve may be far off
        raw.warm_start(self._z_ws, self._y_ws)
        # rho back at settings.rho, warm or cold: OSQP adapts rho inside a hard solve (the
        # saturated start-up) and would keep that value for every later QP (at N = 20 a rho
        # of ~7 left by the start-up triples the iterations of every following step)
        self._reset_rho()
        self._p_dirty = self._a_dirty = False
        self._vectors_synced = True

    def solve_fused(self) -> QpSolution:
        """Feedback solve after the fused kernel wrote the bound vectors: push ``l``/``u``,
        solve, return OSQP's *scaled* ``z``/``y`` (the post kernel unscales them)."""
        raw = self._raw
        raw.update_data_vec(q=None, l=self._los, u=self._his)
        raw.solve()
        self._vectors_synced = False
        info = raw.info
        sol = raw.solution
        return QpSolution(int(info.status_val), int(info.iter), sol.x, sol.y, float(info.prim_res))

    def solve_feedback(self, x0: Array, row_hi: float, slack_hi: float) -> QpSolution:
        """Feedback phase after :meth:`push_all`: set ``x_0 = x0`` and the stability row's
        upper bounds, push only the bound vectors, solve once."""
        if not self._vectors_synced:
            self.lo[:NX] = x0
            self.hi[:NX] = x0
            self.hi[self.row_stab] = row_hi
            self.hi[self.row_slack] = slack_hi
            return self.solve()
        e = self.scale_e
        if self.use_kernels:
            rti_kernels.set_x0_kernel(x0, e, self.lo, self.hi, self._los, self._his)
        else:
            self.lo[:NX] = x0
            self.hi[:NX] = x0
            xs = x0 * e[:NX]
            self._los[:NX] = xs
            self._his[:NX] = xs
        self.hi[self.row_stab] = row_hi
        self.hi[self.row_slack] = slack_hi
        self._his[self.row_stab] = min(row_hi * e[self.row_stab], INF)
        self._his[self.row_slack] = min(slack_hi * e[self.row_slack], INF)
        if self._p_dirty or self._a_dirty:
            self.push_matrices()
        if self._raw is not None:
            self._raw.update_data_vec(q=None, l=self._los, u=self._his)
        else:
            assert self._solver is not None
            self._solver.update(l=self._los, u=self._his)
        self._vectors_synced = False
        return self._run()

    def solve(self) -> QpSolution:
        """Push the current vectors (and any changed matrix values) into OSQP, solve once.

        Returns the unscaled primal ``z`` and dual ``y`` (fresh arrays)."""
        if self._solver is None:
            self._setup()
        else:
            self._scaled_vectors()
            if self._raw is not None:
                self._raw.update_data_vec(q=self._qs, l=self._los, u=self._his)
            else:
                self._solver.update(q=self._qs, l=self._los, u=self._his)
            if self._p_dirty or self._a_dirty:
                self.push_matrices()
        self._vectors_synced = False
        return self._run()

    def _run(self) -> QpSolution:
        if self._raw is not None:
            raw = self._raw
            raw.solve()
            info = raw.info
            sol = raw.solution
            status, iters, zs, ys = info.status_val, info.iter, sol.x, sol.y
            prim = info.prim_res
        else:
            assert self._solver is not None
            res = self._solver.solve(raise_error=False)
            status, iters, zs, ys = res.info.status_val, res.info.iter, res.x, res.y
            prim = res.info.prim_res
        zs *= self._s_z
        ys *= self._s_y
        return QpSolution(int(status), int(iters), zs, ys, float(prim))

    def matrices(self) -> tuple[sp.csc_matrix, Array, sp.csc_matrix, Array, Array]:
        """Copies of ``(P, q, A, l, u)`` as currently filled (P upper triangular)."""
        return self.P.copy(), self.q.copy(), self.A.copy(), self.lo.copy(), self.hi.copy()
