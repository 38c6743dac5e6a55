# mypy: disable-error-code="no-untyped-def"
"""Optional compiled kernels for the hot path (numba), with the numpy path as reference.

At N = 7 the controller's arrays are tiny and the cost of a step is dominated by the
per-call overhead of numpy operations (about 1-3 us each on our machines). When numba is
installed (extra ``fast``), the preparation's linearization, the stability row and the
projection run as compiled loops; otherwise the vectorized numpy / plain-float versions in
:mod:`rti_nmpc.model` and :mod:`rti_nmpc.lyapunov` are used. Both compute the same numbers
(tests compare them); ``NmpcConfig.kernels`` selects (``"auto"``: numba if importable).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False


def _jit(fn: Any) -> Any:
    if HAVE_NUMBA:
        return numba.njit(cache=True, nogil=True)(fn)
    return fn


@_jit
def linearize_into(
    x_guess,
    u_guess,
    d_psi,
    d_u,
    d_v,
    beta,
    lin_full,
    var_pos,
    var_row,
    var_col,
    ax,
    lo,
    hi,
    row0,
    nxt,
):
    """Structured RK4 linearization of every interval (see ``StructuredRk4``), written
    straight into the QP: ``ax[var_pos[i, k]] = -J_i[var_row[k], var_col[k]]`` for the x/y
    rows, the affine terms ``c_i`` into ``lo``/``hi`` rows ``row0 + 8 i (+1)``, and
    ``f_d(x_i, u_i)`` into ``nxt[i]``."""
    n = u_guess.shape[0]
    ns = beta.shape[0]
    z = np.empty(12)
    jx = np.empty(12)
    jy = np.empty(12)
    for i in range(n):
        for j in range(8):
            z[j] = x_guess[i, j]
        for j in range(4):
            z[8 + j] = u_guess[i, j]
        for r in range(8):
            acc = 0.0
            for j in range(12):
                acc += lin_full[r, j] * z[j]
            nxt[i, r] = acc
        for j in range(12):
            jx[j] = 0.0
            jy[j] = 0.0
        jx[0] = 1.0
        jy[1] = 1.0
        cx = 0.0
        cy = 0.0
        dx = 0.0
        dy = 0.0
        for s in range(ns):
            psi = 0.0
            uu = 0.0
            vv = 0.0
            for j in range(12):
                psi += d_psi[s, j] * z[j]
                uu += d_u[s, j] * z[j]
                vv += d_v[s, j] * z[j]
            c = math.cos(psi)
            sn = math.sin(psi)
            kx = c * uu - sn * vv
            ky = sn * uu + c * vv
            b = beta[s]
            dx += b * kx
            dy += b * ky
            cx += b * ky * psi
            cy -= b * kx * psi
            for j in range(12):
                jx[j] += b * (c * d_u[s, j] - sn * d_v[s, j] - ky * d_psi[s, j])
                jy[j] += b * (sn * d_u[s, j] + c * d_v[s, j] + kx * d_psi[s, j])
        nxt[i, 0] += dx
        nxt[i, 1] += dy
        for k in range(var_pos.shape[1]):
            col = var_col[k]
            if var_row[k] == 0:
                ax[var_pos[i, k]] = -jx[col]
            else:
                ax[var_pos[i, k]] = -jy[col]
        lo[row0 + 8 * i] = cx
        hi[row0 + 8 * i] = cx
        lo[row0 + 8 * i + 1] = cy
        hi[row0 + 8 * i + 1] = cy


@_jit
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


@_jit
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


def warm_up() -> None:
    """Compile the kernels now (first call otherwise pays the JIT cost, ~seconds)."""
    if not HAVE_NUMBA:
        return
    x = np.zeros((2, 8))
    u = np.zeros((2, 4))
    d = np.zeros((4, 12))
    lin = np.zeros((8, 12))
    pos = np.zeros((2, 1), dtype=np.int64)
    rows = np.zeros(1, dtype=np.int64)
    ax = np.zeros(4)
    lo = np.zeros(40)
    hi = np.zeros(40)
    linearize_into(
        x, u, d, d, d, np.zeros(4), lin, pos, rows, rows, ax, lo, hi, 8, np.zeros((2, 8))
    )
    a = np.zeros(4)
    h = np.zeros(4)
    v4 = np.zeros(4)
    row_kernel(np.zeros(8), v4, v4, v4, np.ones(4), np.ones(4), 0.45, 1.0, a, h)
    project_kernel(v4, np.ones(4), -1.0, 1.0, np.zeros(4))
    finish_kernel(np.zeros(12), 8, np.ones(4), -1.0, 1.0, True, np.zeros(4))
    set_x0_kernel(np.zeros(8), np.ones(8), lo, hi, lo.copy(), hi.copy())


@_jit
def finish_kernel(z, iu0, a, b, u_max, project, out):
    """Feedback epilogue: ``out = clip(z[iu0:iu0+4])``, projected onto ``a.u <= b`` and the box
    when ``project`` and the row is violated. Returns ``(finite, projected, a.out)``;
    ``finite`` is False if ``z`` has a NaN/inf anywhere."""
    total = 0.0
    for i in range(z.shape[0]):
        total += z[i]
    finite = math.isfinite(total)
    g = -b
    for i in range(4):
        out[i] = min(u_max, max(-u_max, z[iu0 + i]))
        g += a[i] * out[i]
    projected = False
    if finite and project and g > 0.0:
        u = out.copy()
        project_kernel(u, a, b, u_max, out)
        projected = True
    au = 0.0
    for i in range(4):
        au += a[i] * out[i]
    return finite, projected, au


@_jit
def set_x0_kernel(x, e, lo, hi, los, his):
    """Write ``x_0 = x`` into the first 8 rows of the unscaled and scaled bound vectors."""
    for i in range(8):
        lo[i] = x[i]
        hi[i] = x[i]
        los[i] = x[i] * e[i]
        his[i] = x[i] * e[i]
