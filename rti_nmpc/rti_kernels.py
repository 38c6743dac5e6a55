# mypy: disable-error-code="no-untyped-def"
"""The compiled kernels of the shooting controllers (numba; built by :mod:`rti_nmpc.kernels`).

All in this one file: numba's cache checks only a kernel's own file, so a kernel and every
kernel it calls (or inlines) live together (the packs they read are checked by
:data:`PACKS_DIGEST`). The leaves, also called from Python by the generic path:
:func:`linearize_into` (the structured RK4 linearization written into the QP),
:func:`row_kernel` (the stability row), :func:`project_kernel` (the projection onto it and the
box), :func:`set_x0_kernel`. When numba is available, :class:`~rti_nmpc.rti.RtiController`
runs its default problem class (no obstacle cost, predicted stability row) through three
kernels per sample:

* :func:`prepare_kernel`: the whole preparation phase (shift, cost, linearization, predicted
  stability row, scaled copies and warm start for OSQP);
* :func:`feedback_kernel`: the feedback phase before the solve (``x_0``, the stability row at
  the measurement, its feasibility and bounds);
* :func:`post_kernel`: after the solve (unscale, store the guess, clip/project ``u_0``).

Their arguments are packed in a few typed NamedTuples, built once by the controller and the QP
(adding a parameter touches the tuple and where it is built, not every call site), passed as
plain tuples (:func:`~rti_nmpc.kernels.as_kernel_arg`: cheaper to dispatch) and rebuilt
inside:

* :class:`~rti_nmpc.packs.Linearization`: the structured RK4 model and where its Jacobian
  entries go in ``A``;
* :class:`~rti_nmpc.packs.ProblemParams`: weights, vehicle and row parameters;
* :class:`~rti_nmpc.packs.QpWorkspace`: the QP's value arrays, scalings and warm start (owned
  by :class:`~rti_nmpc.qp.ShootingQp`; the feedback kernel takes only its ``bounds``, the post
  kernel its ``scaling``);
* :class:`~rti_nmpc.packs.ReferenceCache`: the cached reference grid;
* :class:`~rti_nmpc.packs.Guess`: the guess and its duals; :class:`~rti_nmpc.packs.RowState`:
  the stability row's vectors.

Each packed array costs about 0.1 us per call (numba unboxes it), so each kernel takes the
packs it uses.

The generic (numpy) code in :mod:`rti_nmpc.shooting` and :mod:`rti_nmpc.rti` is the reference
these kernels must reproduce (tests/core/test_core_kernels.py compares the closed loops).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .kernels import jit_helper, jit_kernel, jit_without_capi
from .packs import (
    Guess,
    Linearization,
    ProblemParams,
    QpBounds,
    QpScaling,
    QpWorkspace,
    ReferenceCache,
    RowState,
)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
TWO_PI = 2.0 * math.pi


#: :func:`rti_nmpc.packs.packs_digest` of the packs these kernels were written for (a test
#: compares; change it with the packs: that edits this file, so numba recompiles the kernels)
PACKS_DIGEST = "4b8df957a36fd73e"


# ---- leaves, also called from Python by the generic (numpy-reference) path ------------------
@jit_kernel
def within_bounds(x, bounds):
    """True when every ``|x[i]| <= bounds[i]`` (False for a NaN): the measurement's
    plausibility test (:mod:`rti_nmpc.measurement`)."""
    for i in range(x.shape[0]):
        v = x[i]
        if not (-bounds[i] <= v <= bounds[i]):
            return False
    return True


@jit_kernel
def far_from(x, guess, tol):
    """True when the state ``x`` (8,) differs from ``guess`` (8,) by more than ``tol`` (8,) in
    any component (the yaw difference wrapped to (-pi, pi]; False for equal states): the
    measurement jumped away from the guess (:mod:`rti_nmpc.measurement`)."""
    for i in range(8):
        d = x[i] - guess[i]
        if i == 3:
            d = (d + math.pi) % (2.0 * math.pi) - math.pi
        if not abs(d) <= tol[i]:
            return True
    return False


@jit_helper
def _stage_input(x_guess, u_guess, i, z):
    """``z = [x_i, u_i]`` (12,)."""
    for j in range(8):
        z[j] = x_guess[i, j]
    for j in range(4):
        z[8 + j] = u_guess[i, j]


@jit_helper
def _rotation_terms(lin, z, jx, jy):
    """The rotation part of f_d at ``z``: its x/y Jacobian rows into ``jx``, ``jy`` (12,) and
    ``(dx, dy, cx, cy)``: its value and the affine terms of the x/y rows."""
    for j in range(12):
        jx[j] = 0.0
        jy[j] = 0.0
    jx[0] = 1.0
    jy[1] = 1.0
    cx = 0.0
    cy = 0.0
    dx = 0.0
    dy = 0.0
    for s in range(lin.beta.shape[0]):
        psi = 0.0
        uu = 0.0
        vv = 0.0
        for j in range(12):
            psi += lin.d_psi[s, j] * z[j]
            uu += lin.d_u[s, j] * z[j]
            vv += lin.d_v[s, j] * z[j]
        c = math.cos(psi)
        sn = math.sin(psi)
        kx = c * uu - sn * vv
        ky = sn * uu + c * vv
        b = lin.beta[s]
        dx += b * kx
        dy += b * ky
        cx += b * ky * psi
        cy -= b * kx * psi
        for j in range(12):
            jx[j] += b * (c * lin.d_u[s, j] - sn * lin.d_v[s, j] - ky * lin.d_psi[s, j])
            jy[j] += b * (sn * lin.d_u[s, j] + c * lin.d_v[s, j] + kx * lin.d_psi[s, j])
    return dx, dy, cx, cy


@jit_helper
def _set_row_pair(lo, hi, row, value):
    lo[row] = value
    hi[row] = value


@jit_kernel
def linearize_into(lin, x_guess, u_guess, ax, lo, hi, row0, nxt, dist):
    """Structured RK4 linearization of every interval (see ``StructuredRk4``), written
    straight into the QP: ``ax[var_pos[i, k]] = -J_i[var_row[k], var_col[k]]`` for the x/y
    rows, the affine terms ``c_i`` into ``lo``/``hi`` rows ``row0 + 8 i + 0..3``, and
    ``f_d(x_i, u_i)`` into ``nxt[i]``. ``lin``: a :class:`Linearization` as a plain tuple
    (``tuple(lin)``: see :func:`as_kernel_arg`). The inertial disturbance estimate ``dist``
    (4,) adds ``dt * dist`` to ``f_d`` and ``c_i`` on the rows x, y, z, psi (zero: the
    nominal model)."""
    linearize_stages(Linearization(*lin), x_guess, u_guess, ax, lo, hi, row0, nxt, dist)


@jit_helper
def linearize_stages(lin, x_guess, u_guess, ax, lo, hi, row0, nxt, dist):
    """:func:`linearize_into` for a :class:`Linearization` (from compiled callers)."""
    dt = lin.dt
    z = np.empty(12)
    jx = np.empty(12)
    jy = np.empty(12)
    for i in range(u_guess.shape[0]):
        _stage_input(x_guess, u_guess, i, z)
        for r in range(8):
            acc = 0.0
            for j in range(12):
                acc += lin.lin_full[r, j] * z[j]
            nxt[i, r] = acc
        dx, dy, cx, cy = _rotation_terms(lin, z, jx, jy)
        nxt[i, 0] += dx + dt * dist[0]
        nxt[i, 1] += dy + dt * dist[1]
        nxt[i, 2] += dt * dist[2]
        nxt[i, 3] += dt * dist[3]
        for k in range(lin.var_pos.shape[1]):
            col = lin.var_col[k]
            ax[lin.var_pos[i, k]] = -jx[col] if lin.var_row[k] == 0 else -jy[col]
        row = row0 + 8 * i
        _set_row_pair(lo, hi, row, cx + dt * dist[0])
        _set_row_pair(lo, hi, row + 1, cy + dt * dist[1])
        _set_row_pair(lo, hi, row + 2, dt * dist[2])
        _set_row_pair(lo, hi, row + 3, dt * dist[3])


@jit_helper
def ref_with_dist(x, eta_r_dot, eta_r_ddot, dist, erd, erdd):
    """Compiled :func:`rti_nmpc.lyapunov.with_disturbance` into ``erd``, ``erdd`` (4,)."""
    c = math.cos(x[3])
    s = math.sin(x[3])
    for j in range(4):
        erd[j] = eta_r_dot[j] - dist[j]
        erdd[j] = eta_r_ddot[j]
    erdd[0] += dist[3] * (s * x[4] + c * x[5])
    erdd[1] -= dist[3] * (c * x[4] - s * x[5])


@jit_kernel
def row_kernel(x, eta_r, eta_r_dot, eta_r_ddot, s_diag, f_diag, alpha1, alpha2, a_out, h_out):
    """Compiled :func:`rti_nmpc.lyapunov.row_scalar`: writes ``a`` and ``h`` (each (4,)) and
    returns ``(b, V, vdot_lbsc)``."""
    two_pi = 2.0 * math.pi
    c = math.cos(x[3])
    s = math.sin(x[3])
    u, v, w, r = x[4], x[5], x[6], x[7]
    a1 = alpha1
    z10 = eta_r[0] - x[0]
    z11 = eta_r[1] - x[1]
    z12 = eta_r[2] - x[2]
    z13 = (eta_r[3] - x[3] + math.pi) % two_pi - math.pi
    z20 = eta_r_dot[0] - (c * u - s * v) + a1 * z10
    z21 = eta_r_dot[1] - (s * u + c * v) + a1 * z11
    z22 = eta_r_dot[2] - w + a1 * z12
    z23 = eta_r_dot[3] - r + a1 * z13
    k1 = alpha1 + alpha2
    k2 = 1.0 - alpha1 * alpha1
    mu0 = eta_r_ddot[0] + r * (s * u + c * v) + k1 * z20 + k2 * z10
    mu1 = eta_r_ddot[1] - r * (c * u - s * v) + k1 * z21 + k2 * z11
    mu2 = eta_r_ddot[2] + k1 * z22 + k2 * z12
    mu3 = eta_r_ddot[3] + k1 * z23 + k2 * z13
    h_out[0] = (-s_diag[0] * u + c * mu0 + s * mu1) / f_diag[0]
    h_out[1] = (-s_diag[1] * v - s * mu0 + c * mu1) / f_diag[1]
    h_out[2] = (-s_diag[2] * w + mu2) / f_diag[2]
    h_out[3] = (-s_diag[3] * r + mu3) / f_diag[3]
    a_out[0] = -f_diag[0] * (c * z20 + s * z21)
    a_out[1] = -f_diag[1] * (-s * z20 + c * z21)
    a_out[2] = -f_diag[2] * z22
    a_out[3] = -f_diag[3] * z23
    su = s_diag[0] * u
    sv = s_diag[1] * v
    b = -(
        z20 * (mu0 - (c * su - s * sv))
        + z21 * (mu1 - (s * su + c * sv))
        + z22 * (mu2 - s_diag[2] * w)
        + z23 * (mu3 - s_diag[3] * r)
    )
    z1sq = z10 * z10 + z11 * z11 + z12 * z12 + z13 * z13
    z2sq = z20 * z20 + z21 * z21 + z22 * z22 + z23 * z23
    return b, 0.5 * (z1sq + z2sq), -alpha1 * z1sq - alpha2 * z2sq


@jit_kernel
def project_kernel(u, a, b, u_max, out):
    """Compiled :func:`rti_nmpc.lyapunov.project_list` (``u``, ``a``, ``out``: (n,))."""
    n = u.shape[0]
    g_lo = -b
    for i in range(n):
        out[i] = min(u_max, max(-u_max, u[i]))
        g_lo += a[i] * out[i]
    if g_lo <= 0.0:
        return
    lo = 0.0
    while True:
        # next breakpoint beyond lo along -a
        nxt = math.inf
        for i in range(n):
            if abs(a[i]) > 1e-200:  # as in project_list
                for bp in ((u[i] - u_max) / a[i], (u[i] + u_max) / a[i]):
                    if lo < bp < nxt:
                        nxt = bp
        if nxt == math.inf:
            break
        g_hi = -b
        for i in range(n):
            g_hi += a[i] * min(u_max, max(-u_max, u[i] - nxt * a[i]))
        if g_hi <= 0.0:
            lam = lo + (nxt - lo) * g_lo / (g_lo - g_hi) if g_lo != g_hi else nxt
            for i in range(n):
                out[i] = min(u_max, max(-u_max, u[i] - lam * a[i]))
            return
        lo = nxt
        g_lo = g_hi
    for i in range(n):
        out[i] = min(u_max, max(-u_max, u[i] - lo * a[i]))


@jit_kernel
def set_x0_kernel(x, e, lo, hi, los, his):
    """Write ``x_0 = x`` into the first 8 rows of the unscaled and scaled bound vectors."""
    for i in range(8):
        lo[i] = x[i]
        hi[i] = x[i]
        los[i] = x[i] * e[i]
        his[i] = x[i] * e[i]


# ---- the RTI controller's fused phases ---------------------------------------------------------
@jit_helper
def _shift_guess(g, y, has_y):
    """Shift the guess one stage (``x_N`` comes with the linearization) and the duals."""
    n = g.u.shape[0]
    for i in range(n):
        for j in range(8):
            g.x[i, j] = g.x[i + 1, j]
    for i in range(n - 1):
        for j in range(4):
            g.u[i, j] = g.u[i + 1, j]
    if has_y:
        tmp = y.copy()
        for i in range(y.shape[0]):
            y[i] = tmp[g.y_perm[i]]


@jit_helper
def _fill_cost(qx2, ref, q, k0, branch, n):
    """Tracking cost ``q = -2 Q x_ref`` (yaw on the guess's branch) and the input part."""
    for i in range(n + 1):
        for j in range(8):
            val = ref.state[k0 + i, j]
            if j == 3:
                val += TWO_PI * branch
            q[12 * i + j] = qx2[i, j] * val
    for i in range(n):
        for j in range(4):
            q[12 * i + 8 + j] = ref.q_u[k0 + i, j]


@jit_helper
def _row_at(p, ref, r, x, k0, branch, a_out, h_out):
    """The stability row at ``x`` against the reference row ``k0`` (yaw on ``branch``, the
    model with the estimate ``r.dist``): writes ``a_out``, ``h_out`` and returns
    ``(b, V, vdot_lbsc)``."""
    er = np.empty(4)
    for j in range(4):
        er[j] = ref.state[k0, j]
    er[3] += TWO_PI * branch
    erd = np.empty(4)
    erdd = np.empty(4)
    ref_with_dist(x, ref.eta_dot[k0], ref.eta_ddot[k0], r.dist, erd, erdd)
    return row_kernel(x, er, erd, erdd, p.s_diag, p.f_diag, p.alpha1, p.alpha2, a_out, h_out)


@jit_helper
def _predicted_row(p, ws, ref, g, r, k0, branch):
    """The stability row at the predicted state ``x_0`` into ``A`` (normalized); returns
    ``(b_hat, 1/|a_hat|, |a_hat|_1)``."""
    h = np.empty(4)
    b_hat, _, _ = _row_at(p, ref, r, g.x[0], k0, branch, r.a_hat, h)
    nrm = 0.0
    l1 = 0.0
    for j in range(4):
        nrm += r.a_hat[j] * r.a_hat[j]
        l1 += abs(r.a_hat[j])
    nrm = math.sqrt(nrm)
    scale = 1.0 / nrm if nrm > 1e-12 else 0.0
    for j in range(4):
        ws.ax[ws.row_pos[j]] = r.a_hat[j] * scale
        r.u0_hat[j] = g.u[0, j]
    return b_hat, scale, l1


@jit_helper
def _predicted_bounds(p, bd, g, b_hat, scale, l1):
    """``x_0`` and the row's bounds for the predicted state (the feedback kernel overwrites
    them with the measured state's; until then the QP is the one at the predicted state)."""
    for j in range(8):
        bd.lo[j] = g.x[0, j]
        bd.hi[j] = g.x[0, j]
    if p.stab_on and scale > 0.0:
        bd.hi[bd.row_stab] = b_hat * scale
        bd.hi[bd.row_slack] = 0.0 if -l1 * scale * p.u_max <= b_hat * scale else p.inf
    else:
        bd.hi[bd.row_stab] = p.inf
        bd.hi[bd.row_slack] = 0.0


@jit_helper
def _scale_into(ws, inf):
    """The scaled copies OSQP receives: ``A`` data, ``q``, ``l``, ``u``."""
    bd = ws.bounds
    for k in range(ws.ax.shape[0]):
        ws.ax_s[k] = ws.ax[k] * ws.s_ax[k]
    for k in range(ws.q.shape[0]):
        ws.q_s[k] = ws.q[k] * ws.s_q[k]
    for k in range(bd.lo.shape[0]):
        bd.lo_s[k] = max(bd.lo[k] * bd.e[k], -inf)
        bd.hi_s[k] = min(bd.hi[k] * bd.e[k], inf)


@jit_helper
def _warm_start(ws, g, y, has_y):
    """The scaled warm start: the (shifted) guess, its duals (zeros when ``not has_y``)."""
    s_z = ws.scaling.s_z
    s_y = ws.scaling.s_y
    n = g.u.shape[0]
    for i in range(n):
        for j in range(8):
            ws.z_ws[12 * i + j] = g.x[i, j] / s_z[12 * i + j]
        for j in range(4):
            ws.z_ws[12 * i + 8 + j] = g.u[i, j] / s_z[12 * i + 8 + j]
    for j in range(8):
        ws.z_ws[12 * n + j] = g.x[n, j] / s_z[12 * n + j]
    ws.z_ws[12 * n + 8] = 0.0
    for k in range(ws.y_ws.shape[0]):
        ws.y_ws[k] = y[k] / s_y[k] if has_y else 0.0


@jit_helper
def _prepare(lin, p, ws, ref, g, r, y, k0, do_shift, has_y):
    """The whole preparation phase in one call: shift the guess (and the duals ``y``) one
    stage, put the reference window (cache rows ``k0..k0+N``) on the guess's yaw branch, fill
    ``q``, linearize the dynamics into ``ws.ax`` and the bounds, evaluate the stability row
    at the predicted state into ``ws.ax`` (normalized), write the scaled copies OSQP receives
    and the scaled warm start.

    ``r.dist`` (4,): the inertial disturbance estimate (the dynamics get ``dt * dist``, the
    row the reference velocity ``eta_r_dot - dist``; zeros: the nominal model).

    Returns ``(yaw_branch, row_scale, row_l1)``: the 2 pi multiple added to the window's
    yaw, ``1/|a_hat|`` (0 if the row vanishes) and ``|a_hat|_1``."""
    n = g.u.shape[0]
    bd = ws.bounds
    if do_shift:
        _shift_guess(g, y, has_y)
    branch = round((g.x[0, 3] - ref.state[k0, 3]) / TWO_PI)
    _fill_cost(p.qx2, ref, ws.q, k0, branch, n)
    linearize_stages(lin, g.x, g.u, ws.ax, bd.lo, bd.hi, 8, g.nxt, r.dist)
    if do_shift:
        for j in range(8):
            g.x[n, j] = g.nxt[n - 1, j]
    b_hat = 0.0
    scale = 0.0
    l1 = 0.0
    if p.stab_on:
        b_hat, scale, l1 = _predicted_row(p, ws, ref, g, r, k0, branch)
    _predicted_bounds(p, bd, g, b_hat, scale, l1)
    _scale_into(ws, p.inf)
    _warm_start(ws, g, y, has_y)
    return branch, scale, l1


@jit_helper
def _row_bounds(p, b, corr, feasible, row_scale, row_l1):
    """Right-hand side and slack bound of the row: the first-order corrected predicted row,
    then the infeasible-row policy. Returns ``(rhs, slack_hi, softened, fallback)``."""
    rhs = p.inf
    slack_hi = 0.0
    softened = False
    fallback = False
    if p.stab_on:
        rhs = (b - corr) * row_scale if row_scale > 0.0 else p.inf
        slack_hi = 0.0 if -p.u_max * row_l1 * row_scale <= rhs else p.inf
        if not feasible:
            if p.policy == 0:
                slack_hi = p.inf
                softened = True
            elif p.policy == 2:
                rhs = p.inf
                slack_hi = 0.0
            else:
                fallback = True
    return rhs, slack_hi, softened, fallback


@jit_helper
def _measured_bounds(bd, xa, rhs, slack_hi, inf):
    """``x_0 = xa`` and the row's upper bounds, unscaled and scaled."""
    for j in range(8):
        bd.lo[j] = xa[j]
        bd.hi[j] = xa[j]
        bd.lo_s[j] = xa[j] * bd.e[j]
        bd.hi_s[j] = xa[j] * bd.e[j]
    bd.hi[bd.row_stab] = rhs
    bd.hi[bd.row_slack] = slack_hi
    bd.hi_s[bd.row_stab] = min(rhs * bd.e[bd.row_stab], inf)
    bd.hi_s[bd.row_slack] = min(slack_hi * bd.e[bd.row_slack], inf)


@jit_helper
def _feedback(p, bd, ref, r, x, psi_guess, k0, yaw_branch, row_scale, row_l1):
    """Feedback phase before the solve: the measured state ``x`` on the yaw branch of the
    guess's ``psi_guess`` (``r.xa``), the stability row at it (``r.a``, ``r.h``), its
    closed-form feasibility, the first-order corrected right-hand side of the predicted row,
    and the bound vectors ``bd`` (unscaled and scaled) for ``x_0`` and the row. ``r.dist``
    (4,): the inertial disturbance estimate (the row sees ``eta_r_dot - dist``).

    Returns ``(b, V, vdot_lbsc, feasible, softened, fallback, |a|_1)``."""
    k = round((psi_guess - x[3]) / TWO_PI)
    for j in range(8):
        r.xa[j] = x[j]
    r.xa[3] += TWO_PI * k
    b, v, vdl = _row_at(p, ref, r, r.xa, k0, yaw_branch, r.a, r.h)
    l1 = 0.0
    corr = 0.0
    for j in range(4):
        l1 += abs(r.a[j])
        corr += (r.a[j] - r.a_hat[j]) * r.u0_hat[j]
    feasible = -p.u_max * l1 <= b
    rhs, slack_hi, softened, fallback = _row_bounds(p, b, corr, feasible, row_scale, row_l1)
    _measured_bounds(bd, r.xa, rhs, slack_hi, p.inf)
    return b, v, vdl, feasible, softened, fallback, l1


@jit_helper
def _store_solution(zs, ys, g):
    """The unscaled solution as the new guess and duals."""
    n = g.u.shape[0]
    for i in range(n):
        for j in range(8):
            g.x[i, j] = zs[12 * i + j]
        for j in range(4):
            g.u[i, j] = zs[12 * i + 8 + j]
    for j in range(8):
        g.x[n, j] = zs[12 * n + j]
    for i in range(ys.shape[0]):
        g.y_store[i] = ys[i]


@jit_helper
def _post(sc, g, r, zs, ys, b, u_max, project):
    """Feedback phase after the solve: unscale OSQP's ``zs``/``ys`` in place (``sc``: the
    QP's :class:`~rti_nmpc.packs.QpScaling`), check they are finite, store them as the new guess
    and duals, and write the applied input ``r.u_out`` (clipped; projected onto
    ``r.a . u <= b`` and the box when ``project``).

    Returns ``(finite, projected, a.u_out)``; nothing is stored when not finite."""
    total = 0.0
    for i in range(zs.shape[0]):
        zs[i] *= sc.s_z[i]
        total += zs[i]
    for i in range(ys.shape[0]):
        ys[i] *= sc.s_y[i]
        total += ys[i]
    if not math.isfinite(total):
        return False, False, 0.0
    _store_solution(zs, ys, g)
    a = r.a
    out_u = r.u_out
    gap = -b
    for j in range(4):
        out_u[j] = min(u_max, max(-u_max, g.u[0, j]))
        gap += a[j] * out_u[j]
    projected = False
    if project and gap > 0.0:
        u = out_u.copy()
        project_kernel(u, a, b, u_max, out_u)
        projected = True
    au = 0.0
    for j in range(4):
        au += a[j] * out_u[j]
    return True, projected, au


# ---- entry points: the packs arrive as plain tuples (rti_nmpc.kernels.as_kernel_arg) ----------
@jit_helper
def _workspace(ws):
    """The :class:`~rti_nmpc.packs.QpWorkspace` from its plain-tuple form."""
    bounds = QpBounds(*ws[9])
    scaling = QpScaling(*ws[10])
    return QpWorkspace(
        ws[0], ws[1], ws[2], ws[3], ws[4], ws[5], ws[6], ws[7], ws[8], bounds, scaling
    )


@jit_without_capi
def prepare_kernel(lin, p, ws, ref, g, r, y, k0, do_shift, has_y):
    """:func:`_prepare` for the packs as plain tuples (``Linearization``, ``ProblemParams``,
    ``QpWorkspace``, ``ReferenceCache``, ``Guess``, ``RowState``)."""
    return _prepare(
        Linearization(*lin),
        ProblemParams(*p),
        _workspace(ws),
        ReferenceCache(*ref),
        Guess(*g),
        RowState(*r),
        y,
        k0,
        do_shift,
        has_y,
    )


@jit_without_capi
def feedback_kernel(p, bd, ref, r, x, psi_guess, k0, yaw_branch, row_scale, row_l1):
    """:func:`_feedback` for the packs as plain tuples (``ProblemParams``, ``QpBounds``,
    ``ReferenceCache``, ``RowState``)."""
    return _feedback(
        ProblemParams(*p),
        QpBounds(*bd),
        ReferenceCache(*ref),
        RowState(*r),
        x,
        psi_guess,
        k0,
        yaw_branch,
        row_scale,
        row_l1,
    )


@jit_without_capi
def post_kernel(sc, g, r, zs, ys, b, u_max, project):
    """:func:`_post` for the packs as plain tuples (``QpScaling``, ``Guess``, ``RowState``)."""
    return _post(QpScaling(*sc), Guess(*g), RowState(*r), zs, ys, b, u_max, project)
