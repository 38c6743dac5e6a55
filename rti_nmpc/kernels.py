# mypy: disable-error-code="no-untyped-def"
"""Optional compiled kernels for the hot path (numba), with the numpy path as reference.

At N = 7 the controller's arrays are tiny and the cost of a step is dominated by the
per-call overhead of numpy operations (about 1-3 us each on our machines). When numba is
installed (extra ``fast``), the preparation's linearization, the stability row and the
projection run as compiled loops; otherwise the vectorized numpy / plain-float versions in
:mod:`rti_nmpc.model` and :mod:`rti_nmpc.lyapunov` are used. Both compute the same numbers
(tests compare them); ``NmpcConfig.kernels`` selects (``"auto"``: numba if importable).

Compilation happens once per machine: the first controller built compiles every kernel
(8-15 s) and numba caches the machine code. Before it does, :func:`warm_up` logs
:data:`COMPILE_MESSAGE` once at INFO on the ``rti_nmpc.kernels`` logger (the core prints
nothing itself; the ``rti-nmpc`` CLI shows it on stderr). Where the cache lives (numba's own
order): ``$NUMBA_CACHE_DIR`` if set and writable, else ``__pycache__`` next to this file, else,
for a read-only install, numba's user cache directory (``$XDG_CACHE_HOME/numba`` or
``~/.cache/numba``); when none of those is writable, ``<tempdir>/rti-nmpc-numba-<user>``; and
failing that the kernels are compiled in every process (not cached).
"""

from __future__ import annotations

import getpass
import logging
import math
import os
import tempfile
from typing import Any

import numpy as np

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None  # type: ignore[assignment]
    HAVE_NUMBA = False


log = logging.getLogger(__name__)

#: what :func:`warm_up` logs (INFO, ``rti_nmpc.kernels``) before compiling the kernels
COMPILE_MESSAGE = "compiling the controller kernels, first run only (about 10 s; cached after)"

#: every compiled kernel of the core (numba dispatchers), for :func:`cache_is_cold`
KERNELS: list[Any] = []


def _fallback_cache_dir() -> str:
    """``<tempdir>/rti-nmpc-numba-<user>``: the cache when no numba locator is writable."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no user name (a container's anonymous uid)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), f"rti-nmpc-numba-{user}")


def _jit(fn: Any) -> Any:
    if not HAVE_NUMBA:
        return fn
    try:
        kernel = numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available" (read-only)
        numba.config.CACHE_DIR = _fallback_cache_dir()  # type: ignore[attr-defined]
        try:
            kernel = numba.njit(cache=True, nogil=True)(fn)
        except RuntimeError:  # not even the temp dir is writable: compile in every process
            kernel = numba.njit(nogil=True)(fn)
    KERNELS.append(kernel)
    return kernel


def cache_dirs() -> list[str]:
    """The directories numba caches the core's kernels in (empty without numba or cache)."""
    out: list[str] = []
    for k in KERNELS:
        path = getattr(getattr(k, "_cache", None), "_cache_path", None)
        if isinstance(path, str) and path not in out:
            out.append(path)
    return out


def cache_is_cold() -> bool:
    """True when some kernel has no valid cache entry yet (it will be compiled, not loaded:
    no index, or one written for another version of the source). Reads numba's cache index;
    where that cannot be read (not cached, another numba layout), assumes cold."""
    for k in KERNELS:
        try:
            if not k._cache._cache_file._load_index():  # {} when missing or stale
                return True
        except Exception:  # numba internals: any failure means "do not know"
            return True
    return False


def announce_compile() -> None:
    """Log :data:`COMPILE_MESSAGE` (once per process) if the kernels are about to compile."""
    global _ANNOUNCED
    if not HAVE_NUMBA or _ANNOUNCED:
        return
    _ANNOUNCED = True
    if cache_is_cold():
        log.info(COMPILE_MESSAGE)


_ANNOUNCED = False


#: decorator for a kernel of another core module: compiled when numba is installed
jit_kernel = _jit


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
    dist,
    dt,
):
    """Structured RK4 linearization of every interval (see ``StructuredRk4``), written
    straight into the QP: ``ax[var_pos[i, k]] = -J_i[var_row[k], var_col[k]]`` for the x/y
    rows, the affine terms ``c_i`` into ``lo``/``hi`` rows ``row0 + 8 i + 0..3``, and
    ``f_d(x_i, u_i)`` into ``nxt[i]``. The inertial disturbance estimate ``dist`` (4,) adds
    ``dt * dist`` to ``f_d`` and ``c_i`` on the rows x, y, z, psi (zero: the nominal model)."""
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
        nxt[i, 0] += dx + dt * dist[0]
        nxt[i, 1] += dy + dt * dist[1]
        nxt[i, 2] += dt * dist[2]
        nxt[i, 3] += dt * dist[3]
        for k in range(var_pos.shape[1]):
            col = var_col[k]
            if var_row[k] == 0:
                ax[var_pos[i, k]] = -jx[col]
            else:
                ax[var_pos[i, k]] = -jy[col]
        cx += dt * dist[0]
        cy += dt * dist[1]
        lo[row0 + 8 * i] = cx
        hi[row0 + 8 * i] = cx
        lo[row0 + 8 * i + 1] = cy
        hi[row0 + 8 * i + 1] = cy
        lo[row0 + 8 * i + 2] = dt * dist[2]
        hi[row0 + 8 * i + 2] = dt * dist[2]
        lo[row0 + 8 * i + 3] = dt * dist[3]
        hi[row0 + 8 * i + 3] = dt * dist[3]


@_jit
def _ref_with_dist(x, eta_r_dot, eta_r_ddot, dist, erd, erdd):
    """Compiled :func:`rti_nmpc.lyapunov.with_disturbance` into ``erd``, ``erdd`` (4,)."""
    c = math.cos(x[3])
    s = math.sin(x[3])
    for j in range(4):
        erd[j] = eta_r_dot[j] - dist[j]
        erdd[j] = eta_r_ddot[j]
    erdd[0] += dist[3] * (s * x[4] + c * x[5])
    erdd[1] -= dist[3] * (c * x[4] - s * x[5])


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
    """Compile (or load from numba's cache) every kernel now, with the argument types the
    controller uses, so that no control step pays the JIT cost."""
    global _WARM
    if not HAVE_NUMBA or _WARM:
        return
    announce_compile()
    n, nz, m = 2, 33, 36
    x = np.zeros((n + 1, 8))
    u = np.zeros((n, 4))
    d = np.zeros((4, 12))
    lin = np.zeros((8, 12))
    pos = np.zeros((n, 1), dtype=np.int64)
    rows = np.zeros(1, dtype=np.int64)
    ax = np.zeros(40)
    lo = np.zeros(m)
    hi = np.zeros(m)
    f4 = np.ones(4)
    v4 = np.zeros(4)
    linearize_into(
        x, u, d, d, d, v4, lin, pos, rows, rows, ax, lo, hi, 8, np.zeros((n, 8)), v4, 0.1
    )
    row_kernel(np.zeros(8), v4, v4, v4, f4, f4, 0.45, 1.0, np.zeros(4), np.zeros(4))
    project_kernel(v4, f4, -1.0, 1.0, np.zeros(4))
    set_x0_kernel(np.zeros(8), np.ones(8), lo, hi, lo.copy(), hi.copy())
    ref = np.zeros((10, 8))
    ref4 = np.zeros((10, 4))
    y = np.zeros(m)
    perm = np.arange(m, dtype=np.int64)
    prepare_kernel(
        x,
        u,
        y,
        perm,
        True,
        True,
        ref,
        ref4,
        ref4,
        0,
        np.ones((n + 1, 8)),
        ref4,
        np.zeros(nz),
        d,
        d,
        d,
        v4,
        lin,
        pos,
        rows,
        rows,
        ax,
        lo,
        hi,
        f4,
        f4,
        0.45,
        1.0,
        True,
        np.zeros(4, dtype=np.int64),
        np.zeros(4),
        np.zeros(4),
        np.ones(40),
        np.zeros(40),
        np.ones(nz),
        np.zeros(nz),
        np.ones(m),
        np.zeros(m),
        np.zeros(m),
        1e30,
        np.ones(nz),
        np.zeros(nz),
        np.ones(m),
        np.zeros(m),
        np.zeros((n, 8)),
        30,
        1.0,
        v4,
        0.1,
    )
    feedback_kernel(
        np.zeros(8),
        0.0,
        ref,
        ref4,
        ref4,
        0,
        0,
        f4,
        f4,
        0.45,
        1.0,
        True,
        0,
        1.0,
        v4,
        v4,
        1.0,
        1.0,
        lo,
        hi,
        lo.copy(),
        hi.copy(),
        np.ones(m),
        30,
        31,
        1e30,
        np.zeros(8),
        np.zeros(4),
        np.zeros(4),
        v4,
    )
    post_kernel(
        np.zeros(nz),
        np.zeros(m),
        np.ones(nz),
        np.ones(m),
        x,
        u,
        np.zeros(m),
        f4,
        0.0,
        1.0,
        True,
        np.zeros(4),
    )
    _WARM = True


_WARM = False


@_jit
def set_x0_kernel(x, e, lo, hi, los, his):
    """Write ``x_0 = x`` into the first 8 rows of the unscaled and scaled bound vectors."""
    for i in range(8):
        lo[i] = x[i]
        hi[i] = x[i]
        los[i] = x[i] * e[i]
        his[i] = x[i] * e[i]


# ---- fused RTI phases (used by RtiController when numba is available) ---------------------------
@_jit
def prepare_kernel(
    x_guess,
    u_guess,
    y,
    y_perm,
    do_shift,
    has_y,
    ref_state,
    ref_eta_dot,
    ref_eta_ddot,
    k0,
    qx2,
    q_u,
    q,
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
    s_diag,
    f_diag,
    alpha1,
    alpha2,
    stab_on,
    row_pos,
    a_hat,
    u0_hat,
    s_ax,
    ax_s,
    s_q,
    q_s,
    e,
    lo_s,
    hi_s,
    inf,
    s_z,
    z_ws,
    s_y,
    y_ws,
    nxt,
    row_stab,
    u_max,
    dist,
    dt,
):
    """The whole preparation phase in one call: shift the guess (and duals) one stage, put
    the reference window on the guess's yaw branch, fill ``q`` (``q_u``: the input part per
    reference row), linearize the dynamics into
    ``ax``/``lo``/``hi``, evaluate the stability row at the predicted state into ``ax``
    (normalized), write the scaled copies OSQP receives and the scaled warm start.

    ``x_0`` and the row's bounds are set for the predicted state (``row_stab + 1`` is the
    slack's row).

    ``dist`` (4,): the inertial disturbance estimate (the dynamics get ``dt * dist``, the row
    the reference velocity ``eta_r_dot - dist``; zeros: the nominal model).

    Returns ``(yaw_branch, row_scale, row_l1)``: the 2 pi multiple added to the window's
    yaw, ``1/|a_hat|`` (0 if the row vanishes) and ``|a_hat|_1``."""
    n = u_guess.shape[0]
    two_pi = 2.0 * math.pi
    if do_shift:
        for i in range(n):
            for j in range(8):
                x_guess[i, j] = x_guess[i + 1, j]
        for i in range(n - 1):
            for j in range(4):
                u_guess[i, j] = u_guess[i + 1, j]
        if has_y:
            tmp = y.copy()
            for i in range(y.shape[0]):
                y[i] = tmp[y_perm[i]]
    m = round((x_guess[0, 3] - ref_state[k0, 3]) / two_pi)
    # tracking cost: q = -2 Q x_ref (terminal weight in the last row of qx2)
    for i in range(n + 1):
        for j in range(8):
            val = ref_state[k0 + i, j]
            if j == 3:
                val += two_pi * m
            q[12 * i + j] = qx2[i, j] * val
    # input cost: q_u = -2 R u_ff per cache row (zeros when R weights u itself)
    for i in range(n):
        for j in range(4):
            q[12 * i + 8 + j] = q_u[k0 + i, j]
    linearize_into(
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
        8,
        nxt,
        dist,
        dt,
    )
    if do_shift:
        for j in range(8):
            x_guess[n, j] = nxt[n - 1, j]
    scale = 0.0
    l1 = 0.0
    b_hat = 0.0
    if stab_on:
        er = np.empty(4)
        for j in range(4):
            er[j] = ref_state[k0, j]
        er[3] += two_pi * m
        erd = np.empty(4)
        erdd = np.empty(4)
        _ref_with_dist(x_guess[0], ref_eta_dot[k0], ref_eta_ddot[k0], dist, erd, erdd)
        h = np.empty(4)
        b_hat, _, _ = row_kernel(
            x_guess[0],
            er,
            erd,
            erdd,
            s_diag,
            f_diag,
            alpha1,
            alpha2,
            a_hat,
            h,
        )
        nrm = 0.0
        for j in range(4):
            nrm += a_hat[j] * a_hat[j]
            l1 += abs(a_hat[j])
        nrm = math.sqrt(nrm)
        scale = 1.0 / nrm if nrm > 1e-12 else 0.0
        for j in range(4):
            ax[row_pos[j]] = a_hat[j] * scale
            u0_hat[j] = u_guess[0, j]
    # x_0 and the row's bounds for the predicted state (the feedback kernel overwrites them
    # with the measured state's; until then the QP is the one at the predicted state)
    for j in range(8):
        lo[j] = x_guess[0, j]
        hi[j] = x_guess[0, j]
    if stab_on and scale > 0.0:
        hi[row_stab] = b_hat * scale
        hi[row_stab + 1] = 0.0 if -l1 * scale * u_max <= b_hat * scale else inf
    else:
        hi[row_stab] = inf
        hi[row_stab + 1] = 0.0
    for k in range(ax.shape[0]):
        ax_s[k] = ax[k] * s_ax[k]
    for k in range(q.shape[0]):
        q_s[k] = q[k] * s_q[k]
    for k in range(lo.shape[0]):
        lo_s[k] = max(lo[k] * e[k], -inf)
        hi_s[k] = min(hi[k] * e[k], inf)
    # warm start (scaled): the shifted guess and duals
    for i in range(n):
        for j in range(8):
            z_ws[12 * i + j] = x_guess[i, j] / s_z[12 * i + j]
        for j in range(4):
            z_ws[12 * i + 8 + j] = u_guess[i, j] / s_z[12 * i + 8 + j]
    for j in range(8):
        z_ws[12 * n + j] = x_guess[n, j] / s_z[12 * n + j]
    z_ws[12 * n + 8] = 0.0
    for k in range(y_ws.shape[0]):
        y_ws[k] = y[k] / s_y[k] if has_y else 0.0
    return m, scale, l1


@_jit
def feedback_kernel(
    x,
    psi_guess,
    ref_state,
    ref_eta_dot,
    ref_eta_ddot,
    k0,
    yaw_branch,
    s_diag,
    f_diag,
    alpha1,
    alpha2,
    stab_on,
    policy,
    u_max,
    a_hat,
    u0_hat,
    row_scale,
    row_l1,
    lo,
    hi,
    lo_s,
    hi_s,
    e,
    row_stab,
    row_slack,
    inf,
    xa,
    a,
    h,
    dist,
):
    """Feedback phase before the solve: the measured state on the guess's yaw branch (``xa``),
    the stability row at it (``a``, ``h``), its closed-form feasibility, the first-order
    corrected right-hand side of the predicted row, and the bound vectors (unscaled and
    scaled) for ``x_0`` and the row. ``policy``: 0 soften, 1 fallback, 2 drop. ``dist`` (4,):
    the inertial disturbance estimate (the row sees the reference velocity ``eta_r_dot - dist``).

    Returns ``(b, V, vdot_lbsc, feasible, softened, fallback, |a|_1)``."""
    two_pi = 2.0 * math.pi
    k = round((psi_guess - x[3]) / two_pi)
    for j in range(8):
        xa[j] = x[j]
    xa[3] += two_pi * k
    er = np.empty(4)
    for j in range(4):
        er[j] = ref_state[k0, j]
    er[3] += two_pi * yaw_branch
    erd = np.empty(4)
    erdd = np.empty(4)
    _ref_with_dist(xa, ref_eta_dot[k0], ref_eta_ddot[k0], dist, erd, erdd)
    b, v, vdl = row_kernel(xa, er, erd, erdd, s_diag, f_diag, alpha1, alpha2, a, h)
    l1 = 0.0
    corr = 0.0
    for j in range(4):
        l1 += abs(a[j])
        corr += (a[j] - a_hat[j]) * u0_hat[j]
    feasible = -u_max * l1 <= b
    softened = False
    fallback = False
    rhs = inf
    slack_hi = 0.0
    if stab_on:
        rhs = (b - corr) * row_scale if row_scale > 0.0 else inf
        slack_hi = 0.0 if -u_max * row_l1 * row_scale <= rhs else inf
        if not feasible:
            if policy == 0:
                slack_hi = inf
                softened = True
            elif policy == 2:
                rhs = inf
                slack_hi = 0.0
            else:
                fallback = True
    for j in range(8):
        lo[j] = xa[j]
        hi[j] = xa[j]
        lo_s[j] = xa[j] * e[j]
        hi_s[j] = xa[j] * e[j]
    hi[row_stab] = rhs
    hi[row_slack] = slack_hi
    hi_s[row_stab] = min(rhs * e[row_stab], inf)
    hi_s[row_slack] = min(slack_hi * e[row_slack], inf)
    return b, v, vdl, feasible, softened, fallback, l1


@_jit
def post_kernel(zs, ys, s_z, s_y, x_guess, u_guess, y_store, a, b, u_max, project, out_u):
    """Feedback phase after the solve: unscale OSQP's ``zs``/``ys`` in place, check they are
    finite, store them as the new guess and duals, and write the applied input ``out_u``
    (clipped; projected onto ``a.u <= b`` and the box when ``project``).

    Returns ``(finite, projected, a.out_u)``; nothing is stored when not finite."""
    total = 0.0
    for i in range(zs.shape[0]):
        zs[i] *= s_z[i]
        total += zs[i]
    for i in range(ys.shape[0]):
        ys[i] *= s_y[i]
        total += ys[i]
    if not math.isfinite(total):
        return False, False, 0.0
    n = u_guess.shape[0]
    for i in range(n):
        for j in range(8):
            x_guess[i, j] = zs[12 * i + j]
        for j in range(4):
            u_guess[i, j] = zs[12 * i + 8 + j]
    for j in range(8):
        x_guess[n, j] = zs[12 * n + j]
    for i in range(ys.shape[0]):
        y_store[i] = ys[i]
    g = -b
    for j in range(4):
        out_u[j] = min(u_max, max(-u_max, u_guess[0, j]))
        g += a[j] * out_u[j]
    projected = False
    if project and g > 0.0:
        u = out_u.copy()
        project_kernel(u, a, b, u_max, out_u)
        projected = True
    au = 0.0
    for j in range(4):
        au += a[j] * out_u[j]
    return True, projected, au
