# mypy: disable-error-code="no-untyped-def"
"""The RTI phases as single compiled calls that drive OSQP through its C API
(:mod:`rti_nmpc.osqp_capi`), on the kernel frame (:mod:`rti_nmpc.frame`).

* :func:`prepare_phase`: the whole preparation (:func:`rti_nmpc.rti_kernels._prepare`) and the
  OSQP update (the scaled ``A`` data, which refactorizes, ``q``, ``l``, ``u``, the warm start,
  rho back at its configured value);
* :func:`feedback_phase`: the measurement's checks, the stability row at the measurement and
  the bounds, the solve, and the stored solution and applied input.

OSQP's C functions are declared by name (numba ``ExternalFunction``; pointers passed as
integer addresses) and resolved in the osqp wheel's extension module, which
:func:`rti_nmpc.osqp_capi.load_for_kernels` makes visible to numba's linker.

These kernels inline the helpers of :mod:`rti_nmpc.rti_kernels`, but numba's cache checks
only this file: :data:`RTI_KERNELS_DIGEST` records the digest of that file's source (and
:data:`rti_nmpc.rti_kernels.PACKS_DIGEST` the packs'), and a test fails when it changes
without this file (updating the digest here makes numba recompile these kernels).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from . import osqp_capi, rti_kernels
from .kernels import HAVE_NUMBA, jit_helper, jit_kernel
from .packs import (
    Guess,
    Linearization,
    ProblemParams,
    QpBounds,
    QpScaling,
    QpWorkspace,
    ReferenceCache,
    RowState,
    SolverHandle,
)
from .rti_kernels import _feedback, _post, _prepare, far_from, within_bounds

#: :func:`source_digest` of :mod:`rti_nmpc.rti_kernels` these kernels were written for (a test
#: compares; change it with that file: that edits this one, so numba recompiles these kernels)
RTI_KERNELS_DIGEST = "62fe37ae17a292b7"


def source_digest() -> str:
    """A digest of :mod:`rti_nmpc.rti_kernels`' source file (see :data:`RTI_KERNELS_DIGEST`)."""
    return hashlib.sha256(Path(rti_kernels.__file__).read_bytes()).hexdigest()[:16]


#: True when the phase kernels can call OSQP's C API (numba, and rti_nmpc.osqp_capi usable)
CAPI = HAVE_NUMBA and osqp_capi.load_for_kernels()
if CAPI:
    from numba import types as _nt

    # OSQP's C functions by name (pointers passed as integer addresses; OSQPInt is int32)
    _osqp_solve: Any = _nt.ExternalFunction("osqp_solve", _nt.int32(_nt.intp))
    _osqp_update_data_vec: Any = _nt.ExternalFunction(
        "osqp_update_data_vec", _nt.int32(_nt.intp, _nt.intp, _nt.intp, _nt.intp)
    )
    _osqp_update_data_mat: Any = _nt.ExternalFunction(
        "osqp_update_data_mat",
        _nt.int32(_nt.intp, _nt.intp, _nt.intp, _nt.int32, _nt.intp, _nt.intp, _nt.int32),
    )
    _osqp_warm_start: Any = _nt.ExternalFunction(
        "osqp_warm_start", _nt.int32(_nt.intp, _nt.intp, _nt.intp)
    )
    _osqp_update_rho: Any = _nt.ExternalFunction(
        "osqp_update_rho", _nt.int32(_nt.intp, _nt.float64)
    )


# ---- the phases with OSQP's C API called from compiled code (rti_nmpc.osqp_capi) -------------
@jit_helper
def _push(ws, h, has_y):
    """Send what :func:`_prepare` wrote to OSQP: the scaled ``A`` data (refactorizes), ``q``,
    ``l``, ``u`` and the warm start; rho back at its configured value. Returns
    the OR of the C calls' error codes."""
    bd = ws.bounds
    addr = h.address
    rc = _osqp_update_data_mat(addr, 0, 0, 0, ws.ax_s.ctypes.data, 0, ws.ax_s.shape[0])
    rc |= _osqp_update_data_vec(addr, ws.q_s.ctypes.data, bd.lo_s.ctypes.data, bd.hi_s.ctypes.data)
    rc |= _osqp_warm_start(addr, ws.z_ws.ctypes.data, ws.y_ws.ctypes.data)
    if h.rho[0] != h.rho0:  # (see ShootingQp.push_fused)
        rc |= _osqp_update_rho(addr, h.rho0)
    return rc


@jit_helper
def _solve(h, bd, zbuf, ybuf):
    """Push ``l``/``u`` and solve; the scaled solution copied into ``zbuf``/``ybuf``. Returns
    ``(status_val, iterations, prim_res)``."""
    addr = h.address
    _osqp_update_data_vec(addr, 0, bd.lo_s.ctypes.data, bd.hi_s.ctypes.data)
    _osqp_solve(addr)
    for i in range(zbuf.shape[0]):
        zbuf[i] = h.x[i]
    for i in range(ybuf.shape[0]):
        ybuf[i] = h.y[i]
    return h.info_i[0], h.info_i[1], h.info_f[0]


@jit_helper
def _feedback_solve(pp, bds, ref, rr, x, psi_guess, k0, yaw_branch, row_scale, row_l1, h, sc, g,
                    zbuf, ybuf, inexact_prim_res):  # fmt: skip
    """:func:`_feedback` (``x_0``, the stability row at the measurement, the bounds), the
    solve through OSQP's C API, and, when the solution is usable (solved, or capped with
    ``prim_res <= inexact_prim_res``), :func:`_post` (unscale, store the guess, the applied
    input ``rr.u_out``). See :func:`feedback_phase`."""
    b, v, vdl, feasible, softened, fallback, l1 = _feedback(
        pp, bds, ref, rr, x, psi_guess, k0, yaw_branch, row_scale, row_l1
    )
    status = 0
    iters = 0
    prim = 0.0
    usable = False
    finite = False
    projected = False
    au = 0.0
    if not fallback:
        status, iters, prim = _solve(h, bds, zbuf, ybuf)
        capped = status == 7 or status == 8
        usable = (
            status == 1
            or status == 2
            or (capped and inexact_prim_res > 0.0 and prim <= inexact_prim_res)
        )
        if usable:
            project = pp.stab_on and feasible
            finite, projected, au = _post(sc, g, rr, zbuf, ybuf, b, pp.u_max, project)
    return (b, v, vdl, feasible, softened, fallback, l1, status, iters, prim, usable, finite,
            projected, au)  # fmt: skip


# ---- the frame (rti_nmpc.frame): the packs rebuilt from two flat tables ------------------------
if HAVE_NUMBA:
    from numba import carray as _carray
    from numba.core import types as _ct
    from numba.extending import intrinsic as _intrinsic

    def _pointer_intrinsic(dtype: Any) -> Any:
        """An intrinsic: an integer address as a typed pointer (``CPointer(dtype)``)."""

        @_intrinsic
        def as_pointer(typingctx, addr):
            sig = _ct.CPointer(dtype)(_ct.int64)

            def codegen(context, builder, signature, args):
                return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

            return sig, codegen

        return as_pointer

    _f64_ptr = _pointer_intrinsic(_ct.float64)
    _i64_ptr = _pointer_intrinsic(_ct.int64)
    _i32_ptr = _pointer_intrinsic(_ct.int32)
else:  # pragma: no cover - the frame kernels are only used with numba
    _carray = _f64_ptr = _i64_ptr = _i32_ptr = None  # type: ignore[assignment]


@jit_helper
def _f1(ti, k):
    """The float64 1-D array of slot ``k`` (contiguous)."""
    return _carray(_f64_ptr(ti[k]), (ti[k + 1],))


@jit_helper
def _f2(ti, k):
    return _carray(_f64_ptr(ti[k]), (ti[k + 1], ti[k + 2]))


@jit_helper
def _i1(ti, k):
    return _carray(_i64_ptr(ti[k]), (ti[k + 1],))


@jit_helper
def _i2(ti, k):
    return _carray(_i64_ptr(ti[k]), (ti[k + 1], ti[k + 2]))


@jit_helper
def _frame_packs(ti, tf):
    """The packs of :meth:`rti_nmpc.rti.RtiController._frame` from its tables, in their field
    order (:mod:`rti_nmpc.frame`: 4 ints per array, 1 per int/bool, 1 float per float):
    ``(Linearization, ProblemParams, QpWorkspace, ReferenceCache, Guess, RowState,
    SolverHandle, (zbuf, x_bounds, jump_tol))``."""
    k = 0
    lin = Linearization(
        _f2(ti, k), _f2(ti, k + 4), _f2(ti, k + 8), _f1(ti, k + 12), _f2(ti, k + 16),
        _i2(ti, k + 20), _i1(ti, k + 24), _i1(ti, k + 28), tf[0],
    )  # fmt: skip
    k += 32
    p = ProblemParams(
        _f2(ti, k), _f1(ti, k + 4), _f1(ti, k + 8), tf[1], tf[2], ti[k + 12] != 0, tf[3],
        ti[k + 13], tf[4],
    )  # fmt: skip
    k += 14
    bounds = QpBounds(
        _f1(ti, k + 36), _f1(ti, k + 40), _f1(ti, k + 44), _f1(ti, k + 48), _f1(ti, k + 52),
        ti[k + 56], ti[k + 57],
    )  # fmt: skip
    scaling = QpScaling(_f1(ti, k + 58), _f1(ti, k + 62))
    ws = QpWorkspace(
        _f1(ti, k), _f1(ti, k + 4), _f1(ti, k + 8), _i1(ti, k + 12), _f1(ti, k + 16),
        _f1(ti, k + 20), _f1(ti, k + 24), _f1(ti, k + 28), _f1(ti, k + 32), bounds, scaling,
    )  # fmt: skip
    k += 66
    ref = ReferenceCache(_f2(ti, k), _f2(ti, k + 4), _f2(ti, k + 8), _f2(ti, k + 12))
    k += 16
    g = Guess(_f2(ti, k), _f2(ti, k + 4), _f2(ti, k + 8), _i1(ti, k + 12), _f1(ti, k + 16))
    k += 20
    r = RowState(
        _f1(ti, k), _f1(ti, k + 4), _f1(ti, k + 8), _f1(ti, k + 12), _f1(ti, k + 16),
        _f1(ti, k + 20), _f1(ti, k + 24),
    )  # fmt: skip
    k += 28
    step = ti[k + 3] // 4  # info_i: int32 status_val and iter, a strided view
    info = _carray(_i32_ptr(ti[k + 1]), (step * (ti[k + 2] - 1) + 1,))[::step]
    h = SolverHandle(
        ti[k], info, _f1(ti, k + 5), _f1(ti, k + 9), _f1(ti, k + 13), _f1(ti, k + 17), tf[5]
    )
    k += 21
    return lin, p, ws, ref, g, r, h, (_f1(ti, k), _f1(ti, k + 4), _f1(ti, k + 8))


@jit_kernel
def prepare_phase(ti, tf, y, k0, do_shift, has_y):
    """The whole preparation phase in one call on the frame ``(ti, tf)``
    (:mod:`rti_nmpc.frame`): :func:`_prepare`, then :func:`_push` to OSQP through its C API.
    Returns ``(yaw_branch, row_scale, row_l1, error_code)``."""
    lin, p, ws, ref, g, r, h, _ = _frame_packs(ti, tf)
    branch, scale, l1 = _prepare(lin, p, ws, ref, g, r, y, k0, do_shift, has_y)
    rc = _push(ws, h, has_y)
    return branch, scale, l1, rc


@jit_kernel
def feedback_phase(ti, tf, x, k0, yaw_branch, row_scale, row_l1, inexact_prim_res):
    """The whole feedback phase in one call on the frame ``(ti, tf)``: the measurement's
    checks, then :func:`_feedback_solve` (the row, the solve through OSQP's C API, the stored
    solution and applied input).

    Returns ``(code, (b, V, vdot_lbsc, feasible, softened, fallback, |a|_1, status_val,
    iterations, prim_res, usable, finite, projected, a.u_out))``: ``code`` 1 when ``x`` is
    not plausible (:func:`within_bounds`), 2 when it jumped away from the guess's stage 0
    (:func:`far_from`): nothing is touched then (the generic path takes the step); 0
    otherwise, and the frame's ``zbuf`` and the guess's ``y_store`` hold the solution
    (unscaled when usable, as OSQP returned it otherwise)."""
    _, p, ws, ref, g, r, h, extra = _frame_packs(ti, tf)
    zbuf, x_bounds, jump_tol = extra
    code = 0
    if not within_bounds(x, x_bounds):
        code = 1
    elif far_from(x, g.x[0], jump_tol):
        code = 2
    if code != 0:
        return code, (0.0, 0.0, 0.0, False, False, False, 0.0, 0, 0, 0.0, False, False, False, 0.0)
    out = _feedback_solve(
        p, ws.bounds, ref, r, x, g.x[0, 3], k0, yaw_branch, row_scale, row_l1, h, ws.scaling, g,
        zbuf, g.y_store, inexact_prim_res,
    )  # fmt: skip
    return code, out
