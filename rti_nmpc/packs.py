"""The typed packs the compiled kernels of the shooting controllers take
(:mod:`rti_nmpc.rti_kernels`): built once by the controller and the QP, passed as plain tuples
(:func:`rti_nmpc.kernels.as_kernel_arg`) and rebuilt inside the kernels.

No numba code here. Numba's cache does not see a change in this file (it checks only the
kernels' own file), so :data:`rti_nmpc.rti_kernels.PACKS_DIGEST` records :func:`packs_digest`
of the fields below and a test fails when they change without it (updating it edits the
kernels' file, which recompiles them).
"""

from __future__ import annotations

import hashlib
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


class Linearization(NamedTuple):
    """What the compiled linearization reads: the structured RK4 model
    (:class:`~rti_nmpc.model.StructuredRk4`) and where its varying Jacobian entries go in the
    QP's ``A`` data (rows x and y of ``-A_i``, ``-B_i``; the rows z..r are constant)."""

    d_psi: Array  # (ns, 12): psi of each RK4 stage as a linear map of [x u]
    d_u: Array  # (ns, 12): body velocity u of each stage
    d_v: Array  # (ns, 12): body velocity v of each stage
    beta: Array  # (ns,): RK4 stage weights times dt
    lin_full: Array  # (8, 12): the linear part of f_d on [x u]
    var_pos: IntArray  # (N, nv): position in A's data of each varying entry per stage
    var_row: IntArray  # (nv,): 0 for the x row, 1 for the y row
    var_col: IntArray  # (nv,): column in [x u]
    dt: float  # sample period (s)


class ProblemParams(NamedTuple):
    """Constants of the problem the fused kernels read (SPEC sections 1, 4, 5)."""

    qx2: Array  # (N+1, 8): -2 Q per stage (the terminal weight in the last row)
    s_diag: Array  # (4,) vehicle damping S
    f_diag: Array  # (4,) vehicle gain F
    alpha1: float  # LBSC gain alpha_1 (1/s)
    alpha2: float  # LBSC gain alpha_2 (1/s)
    stab_on: bool  # the stability row (1d) is on
    u_max: float  # input box bound (m/s, rad/s)
    policy: int  # infeasible row: 0 soften, 1 fallback, 2 drop
    inf: float  # OSQP's infinity


class ReferenceCache(NamedTuple):
    """The cached reference grid (rows at ``t_0 + k dt``) the kernels slice windows from."""

    state: Array  # (K, 8) reference states
    eta_dot: Array  # (K, 4) inertial reference velocities (m/s, rad/s)
    eta_ddot: Array  # (K, 4) their derivatives
    q_u: Array  # (K, 4) input part of the cost's linear term per row (-2 R u_ff, or zeros)


class Guess(NamedTuple):
    """The controller's guess and its duals, written in place by the kernels."""

    x: Array  # (N+1, 8) state guess
    u: Array  # (N, 4) input guess
    nxt: Array  # (N, 8) f_d(x_i, u_i) of the last linearization
    y_perm: IntArray  # (m,) dual shift map (row i takes the dual of row y_perm[i])
    y_store: Array  # (m,) the duals of the last accepted solve


class RowState(NamedTuple):
    """The stability row's vectors at the prediction and at the measurement, the applied
    input and the disturbance estimate they use (written in place, but ``dist``)."""

    a_hat: Array  # (4,) the predicted stability row's coefficients
    u0_hat: Array  # (4,) the guess's u_0 the predicted row is linearized at
    xa: Array  # (8,) the measured state on the guess's yaw branch
    a: Array  # (4,) the stability row at the measurement
    h: Array  # (4,) the LBSC law h(x) at the measurement
    u_out: Array  # (4,) the applied input
    dist: Array  # (4,) the inertial disturbance estimate (zeros: the nominal model)


class QpBounds(NamedTuple):
    """The bound vectors of a :class:`~rti_nmpc.qp.ShootingQp` (unscaled and as OSQP sees
    them) and the rows the feedback phase writes (``x_0`` is rows 0..7)."""

    lo: Array  # (m,) lower bounds
    hi: Array  # (m,) upper bounds
    lo_s: Array  # (m,) scaled l = E l
    hi_s: Array  # (m,) scaled u = E u
    e: Array  # (m,) row scaling E
    row_stab: int  # the stability row
    row_slack: int  # the slack's bound row


class QpScaling(NamedTuple):
    """How OSQP's (scaled) solution maps back: ``z = D z^``, ``y = E y^ / c``."""

    s_z: Array  # (nz,) D
    s_y: Array  # (m,) E / c


class QpWorkspace(NamedTuple):
    """The arrays of a :class:`~rti_nmpc.qp.ShootingQp` the compiled RTI phases read and
    write in place (:mod:`rti_nmpc.rti_kernels`), owned by the QP (views of its matrices and
    vectors; valid from OSQP's setup on: ``ShootingQp.workspace``). Unscaled values are the
    problem's, scaled ones OSQP's (``A^ = E A D``, ``q^ = c D q``; see
    ``ShootingQp._equilibrate``)."""

    ax: Array  # (nnz(A),) A's data (CSC order)
    ax_s: Array  # (nnz(A),) scaled A data (what OSQP holds)
    s_ax: Array  # (nnz(A),) A's data scaling E_r D_c per entry
    row_pos: NDArray[np.int64]  # (4,) positions of the stability row's u_0 entries in A's data
    q: Array  # (nz,) linear cost
    q_s: Array  # (nz,) scaled q
    s_q: Array  # (nz,) c D
    z_ws: Array  # (nz,) scaled primal warm start
    y_ws: Array  # (m,) scaled dual warm start
    bounds: QpBounds
    scaling: QpScaling


class SolverHandle(NamedTuple):
    """What the phase kernels need to drive one OSQP solver through its C API
    (:class:`~rti_nmpc.osqp_capi.CSolver`): its address and numpy views of OSQP's memory."""

    address: int  # the OSQPSolver* (an integer address)
    info_i: NDArray[np.int32]  # (2,) info->status_val, info->iter (a strided view)
    info_f: Array  # (1,) info->prim_res
    x: Array  # (nz,) solution->x (the scaled problem's primal solution)
    y: Array  # (m,) solution->y (its dual solution)
    rho: Array  # (1,) settings->rho (the current step size)
    rho0: float  # the configured rho (a cold start puts it back)


#: every pack, in the order :func:`packs_digest` reads them
PACKS: tuple[Any, ...] = (
    Linearization,
    ProblemParams,
    ReferenceCache,
    Guess,
    RowState,
    QpBounds,
    QpScaling,
    QpWorkspace,
    SolverHandle,
)


def packs_digest() -> str:
    """A digest of every pack's name, field names and field annotations, in order."""
    text = ";".join(
        f"{p.__name__}(" + ",".join(f"{f}:{p.__annotations__[f]}" for f in p._fields) + ")"
        for p in PACKS
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]
