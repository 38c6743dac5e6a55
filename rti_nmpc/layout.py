"""How the optimal-control problem of :mod:`rti_nmpc.shooting` is laid out in its
:class:`~rti_nmpc.qp.ShootingQp`: the structural Jacobian patterns, the constant parts written
once (rows z..r of the dynamics, weights, input box, row bounds), where the varying Jacobian
entries go, and the dual shift map of a one-stage shift of the guess.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rti_nmpc.config import NmpcConfig
from rti_nmpc.model import NU, NX, StructuredRk4, rk4_with_jacobians
from rti_nmpc.packs import Linearization
from rti_nmpc.qp import INF, ShootingQp
from rti_nmpc.vehicle import Vehicle

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def structural_patterns(
    vehicle: Vehicle, config: NmpcConfig
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Structural non-zeros of the RK4 Jacobians ``A_i`` and ``B_i`` (union over random points)."""
    rng = np.random.default_rng(12345)
    x = rng.normal(size=(16, NX)) * 2.0
    u = rng.uniform(-1, 1, size=(16, NU))
    _, a, b = rk4_with_jacobians(
        x, u, config.dt_s, vehicle.s_diag, vehicle.f_diag, config.model_substeps
    )
    return np.any(np.abs(a) > 0, axis=0), np.any(np.abs(b) > 0, axis=0)


@dataclass(frozen=True)
class DynamicsLayout:
    """Where the varying entries of the linearized dynamics (rows x and y of ``-A_i``,
    ``-B_i``; the rows z..r are linear and written once) go in ``A``'s data."""

    var_pos: IntArray  # (N, nv): position in A's data, per stage and entry
    var_row: IntArray  # (nv,): 0 for the x row, 1 for the y row
    var_col: IntArray  # (nv,): column in [x u]
    var_flat: IntArray  # (N, nv): index into the (12, 2N) block [jx | jy] of StructuredRk4.step


def write_constant_dynamics(qp: ShootingQp, model: StructuredRk4) -> DynamicsLayout:
    """Write the constant rows z..r of every ``-A_i``, ``-B_i`` into ``qp`` and return where
    the varying rows x, y go."""
    n_ = qp.n_stages
    a_full = np.zeros((n_, NX, NX))
    b_full = np.zeros((n_, NX, NU))
    a_full[:, 2:] = np.broadcast_to(model.lin[:, :NX], (n_, 6, NX))
    b_full[:, 2:] = np.broadcast_to(model.lin[:, NX:], (n_, 6, NU))
    qp.set_dynamics(a_full, b_full)
    ar, ac = qp.a_rows, qp.a_cols
    br, bc = qp.b_rows, qp.b_cols
    sel_a = ar < 2
    sel_b = br < 2
    pos_a = qp.a_pos_dyn_a.reshape(n_, ar.size)
    pos_b = qp.a_pos_dyn_b.reshape(n_, br.size)
    var_pos = np.ascontiguousarray(np.concatenate([pos_a[:, sel_a], pos_b[:, sel_b]], axis=1))
    var_row = np.concatenate([ar[sel_a], br[sel_b]])
    var_col = np.concatenate([ac[sel_a], NX + bc[sel_b]])
    stage_idx = np.arange(n_)[:, None]
    var_flat = var_col[None, :] * (2 * n_) + var_row[None, :] * n_ + stage_idx
    return DynamicsLayout(var_pos, var_row, var_col, var_flat)


def linearization(model: StructuredRk4, dyn: DynamicsLayout, dt_s: float) -> Linearization:
    """What the compiled linearization (:func:`rti_nmpc.rti_kernels.linearize_into`) reads."""
    ns = model.n_stages
    d = model.d_all_t
    return Linearization(
        np.ascontiguousarray(d[:ns]),
        np.ascontiguousarray(d[ns : 2 * ns]),
        np.ascontiguousarray(d[2 * ns :]),
        np.ascontiguousarray(model.beta, dtype=float),
        np.ascontiguousarray(model.lin_full, dtype=float),
        dyn.var_pos.astype(np.int64),
        dyn.var_row.astype(np.int64),
        dyn.var_col.astype(np.int64),
        float(dt_s),
    )


def write_constant_costs_and_bounds(qp: ShootingQp, cfg: NmpcConfig) -> Array:
    """Write ``P``'s diagonal (2 Q, 2 R per stage, 2 Q_N), the input box, the stability
    row's and the slack's bounds and the slack's penalty into ``qp``; returns the diagonal."""
    n_ = qp.n_stages
    p_diag = np.concatenate(
        [np.tile(np.concatenate([2 * cfg.q, 2 * cfg.r]), n_), 2 * cfg.q_terminal]
    )
    qp.set_p_diag(p_diag)
    qp.lo[qp.row_box[:, None] + np.arange(NU)] = -cfg.u_max
    qp.hi[qp.row_box[:, None] + np.arange(NU)] = cfg.u_max
    qp.lo[qp.row_stab], qp.hi[qp.row_stab] = -INF, INF
    qp.lo[qp.row_slack], qp.hi[qp.row_slack] = 0.0, 0.0
    qp.q[qp.slack] = cfg.slack_penalty
    return p_diag


def dual_shift_map(qp: ShootingQp) -> IntArray:
    """The duals' permutation of a one-stage shift: ``x_0``'s rows take the first dynamics
    block's, the dynamics and box blocks move one stage earlier (the rest stays)."""
    perm = np.arange(qp.m)
    perm[:NX] = qp.row_dyn[0] + np.arange(NX)
    if qp.n_stages > 1:
        perm[qp.row_dyn[0] : qp.row_dyn[-1]] = np.arange(qp.row_dyn[1], qp.row_dyn[-1] + NX)
        perm[qp.row_box[0] : qp.row_box[-1]] = np.arange(qp.row_box[1], qp.row_box[-1] + NU)
    return perm


def affine_rows(vec: Array, row: int, n_stages: int) -> Array:
    """View of ``vec`` at dynamics row ``row`` (0..7: x..r) of every stage (the ``c_i``)."""
    return vec[NX + row : NX + NX * n_stages : NX]
