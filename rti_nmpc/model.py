"""Continuous velocity-command model, RK4 discretization and its analytic Jacobians.

State ``x = [x, y, z, psi, u, v, w, r]`` (inertial position in m, z up, yaw in rad;
body velocities in m/s and yaw rate in rad/s), input ``u = [u_x, u_y, u_z, u_psi]``
(normalized). SPEC section 1:

    eta_dot = R(psi) v_b,         R(psi) = [[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    v_b_dot = S v_b + F u

All functions are vectorized over leading axes: ``x`` has shape ``(..., 8)`` and ``u``
``(..., 4)``, so a whole horizon is linearized in one call.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .vehicle import Vehicle

NX = 8
NU = 4
Array = NDArray[np.float64]


def dynamics(x: Array, u: Array, s_diag: Array, f_diag: Array) -> Array:
    """Continuous dynamics ``x_dot = f(x, u)`` (SPEC section 1), shape like ``x``."""
    psi = x[..., 3]
    c, s = np.cos(psi), np.sin(psi)
    vb = x[..., 4:]
    out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (NX,)))
    out[..., 0] = c * vb[..., 0] - s * vb[..., 1]
    out[..., 1] = s * vb[..., 0] + c * vb[..., 1]
    out[..., 2] = vb[..., 2]
    out[..., 3] = vb[..., 3]
    out[..., 4:] = s_diag * vb + f_diag * u
    return out


def _jac_xu(x: Array, s_diag: Array, f_diag: Array) -> Array:
    """Jacobian of ``f`` w.r.t. ``[x, u]``, shape (..., 8, 12)."""
    psi = x[..., 3]
    c, s = np.cos(psi), np.sin(psi)
    ub, vb = x[..., 4], x[..., 5]
    jac = np.zeros(x.shape[:-1] + (NX, NX + NU))
    jac[..., 0, 3] = -s * ub - c * vb
    jac[..., 0, 4] = c
    jac[..., 0, 5] = -s
    jac[..., 1, 3] = c * ub - s * vb
    jac[..., 1, 4] = s
    jac[..., 1, 5] = c
    jac[..., 2, 6] = 1.0
    jac[..., 3, 7] = 1.0
    idx = np.arange(4)
    jac[..., 4 + idx, 4 + idx] = s_diag
    jac[..., 4 + idx, 8 + idx] = f_diag
    return jac


def rk4_step(vehicle: Vehicle, x: Array, u: Array, dt: float, substeps: int = 1) -> Array:
    """One sample of the RK4 discretization ``x+ = f_d(x, u)`` with ``substeps`` RK4 steps."""
    return rk4(x, u, dt, vehicle.s_diag, vehicle.f_diag, substeps)


def rk4(x: Array, u: Array, dt: float, s_diag: Array, f_diag: Array, substeps: int = 1) -> Array:
    """RK4 discretization ``f_d`` (zero-order hold on ``u``), vectorized over leading axes."""
    h = dt / substeps
    xk = np.asarray(x, dtype=float)
    for _ in range(substeps):
        k1 = dynamics(xk, u, s_diag, f_diag)
        k2 = dynamics(xk + 0.5 * h * k1, u, s_diag, f_diag)
        k3 = dynamics(xk + 0.5 * h * k2, u, s_diag, f_diag)
        k4 = dynamics(xk + h * k3, u, s_diag, f_diag)
        xk = xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return xk


def rk4_with_jacobians(
    x: Array, u: Array, dt: float, s_diag: Array, f_diag: Array, substeps: int = 1
) -> tuple[Array, Array, Array]:
    """RK4 step and its analytic Jacobians.

    Returns ``(x_next, A, B)`` with ``A = d f_d / d x`` (shape ``(..., 8, 8)``) and
    ``B = d f_d / d u`` (``(..., 8, 4)``), obtained by differentiating each RK4 stage
    by the chain rule: ``dk_j = J(x_j) (E + c_j h dk_{j-1})`` with ``E = [I 0]``.
    """
    h = dt / substeps
    lead = x.shape[:-1]
    eye = np.zeros(lead + (NX, NX + NU))
    eye[..., np.arange(NX), np.arange(NX)] = 1.0
    xk = np.asarray(x, dtype=float)
    total = eye.copy()  # d x_k / d [x0, u]
    for _ in range(substeps):
        k1 = dynamics(xk, u, s_diag, f_diag)
        x2 = xk + 0.5 * h * k1
        k2 = dynamics(x2, u, s_diag, f_diag)
        x3 = xk + 0.5 * h * k2
        k3 = dynamics(x3, u, s_diag, f_diag)
        x4 = xk + h * k3
        k4 = dynamics(x4, u, s_diag, f_diag)
        # stage sensitivities w.r.t. [x_k, u]
        d1 = _jac_xu(xk, s_diag, f_diag)
        d2 = _stage(x2, d1, 0.5 * h, eye, s_diag, f_diag)
        d3 = _stage(x3, d2, 0.5 * h, eye, s_diag, f_diag)
        d4 = _stage(x4, d3, h, eye, s_diag, f_diag)
        step_jac = eye + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)  # d x_{k+1} / d [x_k, u]
        # chain with the accumulated sensitivity: x part composes, u part adds
        new_total = step_jac[..., :NX] @ total
        new_total[..., NX:] += step_jac[..., NX:]
        total = new_total
        xk = xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return xk, total[..., :NX], total[..., NX:]


def _stage(xs: Array, dprev: Array, c: float, eye: Array, s_diag: Array, f_diag: Array) -> Array:
    """Sensitivity of one RK4 stage ``k_j = f(x_k + c k_{j-1}, u)`` w.r.t. ``[x_k, u]``."""
    jac = _jac_xu(xs, s_diag, f_diag)
    d = jac[..., :NX] @ (eye + c * dprev)
    d[..., NX:] += jac[..., NX:]
    return d


class StructuredRk4:
    """Fast evaluation of ``f_d`` and its Jacobians exploiting the model's structure.

    The subsystem ``(z, psi, u, v, w, r)`` is linear and does not see ``(x, y)``, so every
    RK4 stage value of ``psi``, ``u`` and ``v`` is a fixed linear map of ``[x, u]``, and the
    horizontal position advances by a weighted sum of ``exp(i psi_s) (u_s + i v_s)`` over
    the ``4 * substeps`` stage evaluations. Rows 2..7 of ``A`` and ``B`` are constant; only
    the rows of ``x`` and ``y`` are computed per call. Identical (to rounding) to
    :func:`rk4_with_jacobians`, which the tests check.
    """

    def __init__(self, dt: float, s_diag: Array, f_diag: Array, substeps: int = 1) -> None:
        h = dt / substeps
        nxu = NX + NU
        # coefficient vectors over [x(8), u(4)] of every state component, propagated
        xi = np.zeros((NX, nxu))
        xi[np.arange(NX), np.arange(NX)] = 1.0
        d_psi, d_u, d_v, beta = [], [], [], []

        def deriv(st: Array) -> Array:
            """Linear part of f applied to coefficient rows (rows 2..7); x, y rows left 0."""
            out = np.zeros_like(st)
            out[2] = st[6]
            out[3] = st[7]
            for i in range(4):
                out[4 + i] = s_diag[i] * st[4 + i]
                out[4 + i, NX + i] += f_diag[i]
            return out

        for _ in range(substeps):
            k_prev = None
            ks = []
            for c, w in ((0.0, 1.0), (0.5, 2.0), (0.5, 2.0), (1.0, 1.0)):
                st = xi if k_prev is None else xi + c * h * k_prev
                d_psi.append(st[3].copy())
                d_u.append(st[4].copy())
                d_v.append(st[5].copy())
                beta.append(h * w / 6.0)
                k_prev = deriv(st)
                ks.append(k_prev)
            xi = xi + (h / 6.0) * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
        ns = len(beta)
        self.n_stages = ns
        dp, du, dv = np.array(d_psi), np.array(d_u), np.array(d_v)  # (ns, 12) each
        self.d_all_t = np.vstack([dp, du, dv])  # (3 ns, 12): stage psi, u, v from [x, u]
        self.d_stack_t = np.vstack([du, dv, dp]).T.copy()  # (12, 3 ns)
        self.beta = np.array(beta)
        self.beta3 = np.tile(self.beta, 3)[:, None]  # (3 ns, 1)
        self.lin = xi[2:].copy()  # (6, 12): rows z..r of [A B]
        full = np.zeros((NX, NX + NU))
        full[0, 0] = full[1, 1] = 1.0
        full[2:] = self.lin
        self.lin_full = full  # (8, 12): the linear part of f_d (x, y rows: identity)

    def step(self, z: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Next states and the varying Jacobian rows for ``z = [x, u]`` rows (M, 12).

        Returns ``(x_next (M, 8), jx (12, M), jy (12, M), cx (M,), cy (M,))`` where ``jx``/``jy``
        are ``d x+/d[x,u]`` and ``d y+/d[x,u]`` (transposed, identity included) and
        ``c = f_d - J z`` for those rows. With ``psi_s, u_s, v_s`` the (linear) stage values:
        ``x+ = x + sum_s beta_s (cos psi_s u_s - sin psi_s v_s)`` and likewise for y, so
        ``c_x = sum_s beta_s ky_s psi_s`` and ``c_y = -sum_s beta_s kx_s psi_s``.
        """
        ns = self.n_stages
        zt = z.T
        p = self.d_all_t @ zt  # (3 ns, M), contiguous row blocks
        psi, uu, vv = p[:ns], p[ns : 2 * ns], p[2 * ns :]
        c = np.cos(psi)
        s = np.sin(psi)
        kx = c * uu
        kx -= s * vv
        ky = s * uu
        ky += c * vv
        g = np.empty((3 * ns, 2 * z.shape[0]))
        m = z.shape[0]
        g[:ns, :m] = c
        np.negative(s, out=g[ns : 2 * ns, :m])
        np.negative(ky, out=g[2 * ns :, :m])
        g[:ns, m:] = s
        g[ns : 2 * ns, m:] = c
        g[2 * ns :, m:] = kx
        g *= self.beta3
        jac = self.d_stack_t @ g  # (12, 2M)
        jx, jy = jac[:, :m], jac[:, m:]
        jx[0] += 1.0
        jy[1] += 1.0
        nxt = z @ self.lin_full.T
        beta = self.beta
        nxt[:, 0] += beta @ kx
        nxt[:, 1] += beta @ ky
        cx = beta @ (ky * psi)
        cy = beta @ (kx * psi)
        np.negative(cy, out=cy)
        return nxt, jx, jy, cx, cy

    def full_jacobians(self, z: Array) -> tuple[Array, Array, Array]:
        """``(x_next, A, B)`` like :func:`rk4_with_jacobians` (for tests and diagnostics)."""
        nxt, jx, jy, _, _ = self.step(z)
        m = z.shape[0]
        jac = np.zeros((m, NX, NX + NU))
        jac[:, 0] = jx.T
        jac[:, 1] = jy.T
        jac[:, 2:] = self.lin
        return nxt, jac[:, :, :NX], jac[:, :, NX:]
