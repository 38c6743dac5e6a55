"""Lyapunov quantities of the LBSC design and the NMPC stability row (Appendix C).

With ``eta = [x, y, z, psi]``, ``v_b = [u, v, w, r]`` and the reference ``eta_r`` and its
first two time derivatives (all in the inertial frame, z up):

    z1 = eta_r - eta                                   (C1; yaw component wrapped)
    z2 = eta_r_dot - R(psi) v_b + alpha1 z1            (C3)
    V  = 1/2 z1'z1 + 1/2 z2'z2                         (C6)
    mu = eta_r_ddot - R_dot(psi) v_b + (alpha1 + alpha2) z2 + (1 - alpha1^2) z1     (C10)
    h(x) = -F^-1 S v_b + F^-1 R(psi)' mu               (C9)
    V_dot(x, u) = -alpha1|z1|^2 - alpha2|z2|^2 + z2'[mu - R(psi)(S v_b + F u)]   (C11)

The stability constraint (1d) ``V_dot(x, u0) <= V_dot(x, h(x))`` is the affine row
``a . u0 <= b`` with ``a = -F R(psi)' z2`` and ``b = -z2'(mu - R(psi) S v_b)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class LyapunovTerms:
    """``z1, z2, mu`` (each (4,)), ``V`` and the LBSC law ``h`` (4,) at one state."""

    z1: Array
    z2: Array
    mu: Array
    value: float
    h: Array


def _rot_apply(c: float, s: float, vec: Array) -> Array:
    """R(psi) vec for a 4-vector."""
    return np.array([c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2], vec[3]])


def _rot_t_apply(c: float, s: float, vec: Array) -> Array:
    """R(psi)' vec for a 4-vector."""
    return np.array([c * vec[0] + s * vec[1], -s * vec[0] + c * vec[1], vec[2], vec[3]])


def terms(
    x: Array,
    eta_r: Array,
    eta_r_dot: Array,
    eta_r_ddot: Array,
    s_diag: Array,
    f_diag: Array,
    alpha1: float,
    alpha2: float,
) -> LyapunovTerms:
    """Evaluate (C1), (C3), (C6), (C10) and (C9) at the state ``x`` (8,)."""
    psi = float(x[3])
    c, s = math.cos(psi), math.sin(psi)
    vb = x[4:8]
    z1 = eta_r - x[0:4]
    z1[3] = (z1[3] + math.pi) % TWO_PI - math.pi
    rv = _rot_apply(c, s, vb)
    z2 = eta_r_dot - rv + alpha1 * z1
    r = float(vb[3])
    # R_dot(psi) v_b = r dR/dpsi v_b = r [-s u - c v, c u - s v, 0, 0]
    rdot_v = np.array([r * (-s * vb[0] - c * vb[1]), r * (c * vb[0] - s * vb[1]), 0.0, 0.0])
    mu = eta_r_ddot - rdot_v + (alpha1 + alpha2) * z2 + (1.0 - alpha1 * alpha1) * z1
    h = (-s_diag * vb + _rot_t_apply(c, s, mu)) / f_diag
    value = 0.5 * float(z1 @ z1 + z2 @ z2)
    return LyapunovTerms(z1, z2, mu, value, h)


def with_disturbance(
    x: Array, eta_r_dot: Array, eta_r_ddot: Array, d: Array
) -> tuple[Array, Array]:
    """The reference derivatives that make :func:`terms` those of the model with the inertial
    velocity offset ``d`` (4,; rti_nmpc.disturbance), ``eta_dot = R(psi) v_b + d``.

    ``z1_dot = (eta_r_dot - d) - R v_b``, so ``eta_r_dot - d`` takes the place of
    ``eta_r_dot``; and ``psi_dot = r + d_psi`` turns ``R``: ``R_dot v_b = (r + d_psi) dR/dpsi
    v_b``, the extra ``d_psi dR/dpsi v_b`` moved into ``eta_r_ddot``. Exact for a constant d."""
    c, s = math.cos(float(x[3])), math.sin(float(x[3]))
    u, v = float(x[4]), float(x[5])
    dd = eta_r_ddot.copy()
    dd[0] += d[3] * (s * u + c * v)
    dd[1] -= d[3] * (c * u - s * v)
    return eta_r_dot - d, dd


def vdot(
    x: Array,
    u: Array,
    lt: LyapunovTerms,
    s_diag: Array,
    f_diag: Array,
    alpha1: float,
    alpha2: float,
) -> float:
    """V_dot(x, u) of (C11) for the input ``u`` (4,), given the terms at ``x``."""
    psi = float(x[3])
    c, s = math.cos(psi), math.sin(psi)
    vb_dot = s_diag * x[4:8] + f_diag * u
    return float(
        -alpha1 * lt.z1 @ lt.z1
        - alpha2 * lt.z2 @ lt.z2
        + lt.z2 @ (lt.mu - _rot_apply(c, s, vb_dot))
    )


def stability_row(x: Array, lt: LyapunovTerms, s_diag: Array, f_diag: Array) -> tuple[Array, float]:
    """Stability constraint (1d) as the row ``a . u0 <= b`` (see module docstring)."""
    psi = float(x[3])
    c, s = math.cos(psi), math.sin(psi)
    a = -f_diag * _rot_t_apply(c, s, lt.z2)
    b = -float(lt.z2 @ (lt.mu - _rot_apply(c, s, s_diag * x[4:8])))
    return a, b


def row_feasible(a: Array, b: float, u_max: float, tol: float = 0.0) -> bool:
    """Closed-form feasibility of ``a . u <= b`` in the box ``|u|_inf <= u_max``.

    The row is satisfiable iff its minimum over the box, ``-u_max |a|_1``, is ``<= b``.
    """
    return -u_max * float(np.abs(a).sum()) <= b + tol


def project_box_halfspace(u: Array, a: Array, b: float, u_max: float) -> Array:
    """Euclidean projection of ``u`` onto ``{v : a.v <= b, |v|_inf <= u_max}``.

    ``v(lam) = clip(u - lam a)`` and ``a.v(lam)`` is non-increasing in ``lam >= 0`` and
    piecewise linear, so the exact multiplier is found between consecutive breakpoints
    (the KKT conditions of the projection). If the set is empty the result is the box point
    reached when every coordinate has hit its bound (it minimizes ``a.v`` over the box).
    """
    return np.array(project_list([float(v) for v in u], [float(v) for v in a], float(b), u_max))


def project_list(ul: list[float], al: list[float], b: float, u_max: float) -> list[float]:
    """:func:`project_box_halfspace` on plain float lists (the feedback phase's version)."""
    n = len(ul)
    v0 = [min(u_max, max(-u_max, c)) for c in ul]
    g_lo = -b
    for i in range(n):
        g_lo += al[i] * v0[i]
    if g_lo <= 0.0:
        return v0
    # fast path (a small violation, the usual case after an OSQP solve): the root lies on the
    # first linear piece, along which the coordinates free at lam = 0+ move along -a
    inside = True
    slope = 0.0
    first_bp = math.inf
    for i in range(n):
        ai, ui = al[i], ul[i]
        if ui < -u_max or ui > u_max:
            inside = False
            break
        if ai > 1e-200:
            if ui <= -u_max:
                continue
            bp = (ui + u_max) / ai
        elif ai < -1e-200:
            if ui >= u_max:
                continue
            bp = (ui - u_max) / ai
        else:  # (a subnormal coefficient never reaches a bound, as in the general path)
            continue
        slope += ai * ai
        first_bp = min(first_bp, bp)
    if inside and slope > 0.0:
        lam = g_lo / slope
        if lam <= first_bp:
            return [min(u_max, max(-u_max, ul[i] - lam * al[i])) for i in range(n)]

    def clip_at(lam: float) -> list[float]:
        return [min(u_max, max(-u_max, ul[i] - lam * al[i])) for i in range(n)]

    def g(v: list[float]) -> float:
        return sum(al[i] * v[i] for i in range(n)) - b

    bps = sorted(
        {
            bp
            for i in range(n)
            if abs(al[i]) > 1e-200  # (a subnormal coefficient never reaches a bound)
            for bp in ((ul[i] - u_max) / al[i], (ul[i] + u_max) / al[i])
            if 0.0 < bp < math.inf
        }
    )
    lo = 0.0
    for hi in bps:
        g_hi = g(clip_at(hi))
        if g_hi <= 0.0:
            lam = lo + (hi - lo) * g_lo / (g_lo - g_hi) if g_lo != g_hi else hi
            return clip_at(lam)
        lo, g_lo = hi, g_hi
    return clip_at(lo)


def vdot_bound_condition(
    f_bar: float,
    s_bar: float,
    eta1_bar: float,
    eta2_bar: float,
    z1_0: float,
    z2_0: float,
    alpha1: float,
    alpha2: float,
) -> float:
    """Right-hand side of (D8): an upper bound on |h(x)|_inf along the closed loop.

    ``f_bar = |F^-1|_inf``, ``s_bar = |S|_inf``, ``eta1_bar``/``eta2_bar`` bound
    ``|eta_r_dot|_inf``/``|eta_r_ddot|_inf``, ``z1_0``/``z2_0`` are ``|z1(t0)|_2``/``|z2(t0)|_2``.
    Recursive feasibility (Theorem 1) holds if the result is ``<= u_max``.
    """
    ell = eta1_bar + z2_0 + alpha1 * z1_0
    m = (alpha1 + alpha2) * z2_0 + (1.0 - alpha1 * alpha1) * z1_0
    return math.sqrt(2.0) * f_bar * (s_bar * ell + eta2_bar + 2.0 * math.sqrt(2.0) * ell * ell + m)


def row_scalar(
    x: Array,
    eta_r: Array,
    eta_r_dot: Array,
    eta_r_ddot: Array,
    s_diag: Array,
    f_diag: Array,
    alpha1: float,
    alpha2: float,
) -> tuple[list[float], float, float, list[float], float]:
    """Hot-path version of :func:`terms` + :func:`stability_row` in plain floats.

    Returns ``(a, b, V, h, vdot_lbsc)`` with ``vdot_lbsc = -a1|z1|^2 - a2|z2|^2`` (C8).
    Equal to the array version to rounding (tested).
    """
    x0, x1, x2, x3, u, v, w, r = x.tolist()
    er0, er1, er2, er3 = eta_r.tolist()
    ed0, ed1, ed2, ed3 = eta_r_dot.tolist()
    dd0, dd1, dd2, dd3 = eta_r_ddot.tolist()
    s0, s1, s2, s3 = s_diag.tolist()
    f0, f1, f2, f3 = f_diag.tolist()
    c, s = math.cos(x3), math.sin(x3)
    a1, a2 = alpha1, alpha2
    z10, z11, z12 = er0 - x0, er1 - x1, er2 - x2
    z13 = (er3 - x3 + math.pi) % TWO_PI - math.pi
    rv0, rv1 = c * u - s * v, s * u + c * v
    z20 = ed0 - rv0 + a1 * z10
    z21 = ed1 - rv1 + a1 * z11
    z22 = ed2 - w + a1 * z12
    z23 = ed3 - r + a1 * z13
    k1, k2 = a1 + a2, 1.0 - a1 * a1
    mu0 = dd0 + r * (s * u + c * v) + k1 * z20 + k2 * z10
    mu1 = dd1 - r * (c * u - s * v) + k1 * z21 + k2 * z11
    mu2 = dd2 + k1 * z22 + k2 * z12
    mu3 = dd3 + k1 * z23 + k2 * z13
    # h = F^-1 (-S v_b + R' mu)
    h = [
        (-s0 * u + c * mu0 + s * mu1) / f0,
        (-s1 * v - s * mu0 + c * mu1) / f1,
        (-s2 * w + mu2) / f2,
        (-s3 * r + mu3) / f3,
    ]
    # a = -F R' z2 ;  b = -z2'(mu - R S v_b)
    a = [-f0 * (c * z20 + s * z21), -f1 * (-s * z20 + c * z21), -f2 * z22, -f3 * z23]
    su, sv = s0 * u, s1 * v
    b = -(
        z20 * (mu0 - (c * su - s * sv))
        + z21 * (mu1 - (s * su + c * sv))
        + z22 * (mu2 - s2 * w)
        + z23 * (mu3 - s3 * r)
    )
    z1sq = z10 * z10 + z11 * z11 + z12 * z12 + z13 * z13
    z2sq = z20 * z20 + z21 * z21 + z22 * z22 + z23 * z23
    return a, b, 0.5 * (z1sq + z2sq), h, -a1 * z1sq - a2 * z2sq
