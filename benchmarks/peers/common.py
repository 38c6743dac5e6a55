"""Shared numpy code for the peer-side benchmark scripts.

Runs inside the peer venvs (acados / CasADi), so it must not import rti_nmpc:
the model, the reference (and its derivatives), the stability row (1d), the LBSC law
and the closed loop are written here again with numpy, following SPEC.md sections 1 to 4
(see benchmarks/PEERS.md; tests/core/test_peer_row.py and benchmarks/peers.py check them
against rti_nmpc).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable

import numpy as np

NX, NU = 8, 4
DT = 0.1
PLANT_SUBSTEPS = 10
K = np.array([1.683, 1.420, 1.068, 1.025])
TAU = np.array([1.137, 0.901, 0.436, 0.303])
Q = np.diag([1e3, 1e3, 1e3, 10.0, 10.0, 10.0, 10.0, 10.0])
R = np.diag([1.0, 1.0, 1.0, 1.0])
U_MAX = 1.0
V_T = math.pi / 20.0  # circle timing law theta = v_t t
# the stability row (1d) of the paper's NMPC (SPEC sections 3, 4; rti_nmpc.NmpcConfig defaults)
ALPHA1, ALPHA2 = 0.45, 1.0  # LBSC gains of (C3) and (C10)
S_DIAG = -1.0 / TAU  # S = diag(-1/tau), 1/s
F_DIAG = K / TAU  # F = diag(K/tau)
SLACK_PENALTY = 1e4  # L1 penalty on the (normalized) row's violation when it is softened
# "no bound" of the normalized row (|a/|a|| = 1, so |a . u| / |a| <= 2 in the box): a bound
# of 1e9 (acados' infinity) doubled HPIPM's time (N = 7 median 0.36 vs 0.17 ms)
ROW_OFF = 10.0
_S_LIST, _F_LIST = S_DIAG.tolist(), F_DIAG.tolist()


def f_cont(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Continuous M100 velocity-command model (SPEC 1)."""
    psi = x[3]
    c, s = math.cos(psi), math.sin(psi)
    ub, vb, wb, rb = x[4], x[5], x[6], x[7]
    dx = np.empty(NX)
    dx[0] = c * ub - s * vb
    dx[1] = s * ub + c * vb
    dx[2] = wb
    dx[3] = rb
    dx[4:8] = (-x[4:8] + K * u) / TAU
    return dx


def rk4_step(x: np.ndarray, u: np.ndarray, dt: float = DT, substeps: int = 1) -> np.ndarray:
    h = dt / substeps
    for _ in range(substeps):
        k1 = f_cont(x, u)
        k2 = f_cont(x + 0.5 * h * k1, u)
        k3 = f_cont(x + 0.5 * h * k2, u)
        k4 = f_cont(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def circle_ref_table(n_samples: int, dt: float = DT) -> np.ndarray:
    """Reference states at t_j = j*dt, j = 0..n_samples-1, shape (n_samples, 8).

    Circle x=0.5 cos th, y=0.5 sin th, z=3-2 cos th, th=v_t t (SPEC 6 'circle');
    augmentation of SPEC 2 with psi_r unwrapped continuously in time.
    """
    t = np.arange(n_samples) * dt
    th = V_T * t
    v = V_T
    px, py, pz = 0.5 * np.cos(th), 0.5 * np.sin(th), 3.0 - 2.0 * np.cos(th)
    xd, yd, zd = -0.5 * np.sin(th) * v, 0.5 * np.cos(th) * v, 2.0 * np.sin(th) * v
    xdd, ydd = -0.5 * np.cos(th) * v * v, -0.5 * np.sin(th) * v * v
    sp2 = xd * xd + yd * yd
    psi = np.arctan2(yd, xd)
    r = np.where(sp2 > 1e-12, (xd * ydd - xdd * yd) / np.maximum(sp2, 1e-12), 0.0)
    # hold the last heading where the horizontal speed vanishes (not hit on the circle)
    for j in range(1, n_samples):
        if sp2[j] <= 1e-12:
            psi[j] = psi[j - 1]
    psi = np.unwrap(psi)
    ref = np.zeros((n_samples, NX))
    ref[:, 0], ref[:, 1], ref[:, 2], ref[:, 3] = px, py, pz, psi
    ref[:, 4] = np.sqrt(sp2)
    ref[:, 5] = 0.0
    ref[:, 6] = zd
    ref[:, 7] = r
    return ref


def circle_ref_derivatives(n_samples: int, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """``eta_r_dot`` and ``eta_r_ddot`` at t_j = j*dt, each (n_samples, 4) (SPEC 2).

    ``eta_r_dot = [x', y', z', r_r]`` (m/s, rad/s), ``eta_r_ddot = [x'', y'', z'', r_r']``
    (m/s^2, rad/s^2) of the circle of :func:`circle_ref_table`, with
    ``r_r = (x' y'' - x'' y') / (x'^2 + y'^2)`` and its exact time derivative (0 where the
    horizontal speed vanishes; not hit on the circle)."""
    th = V_T * np.arange(n_samples) * dt
    v = V_T
    sn, cs = np.sin(th), np.cos(th)
    xd, yd, zd = -0.5 * sn * v, 0.5 * cs * v, 2.0 * sn * v
    xdd, ydd, zdd = -0.5 * cs * v**2, -0.5 * sn * v**2, 2.0 * cs * v**2
    xddd, yddd = 0.5 * sn * v**3, -0.5 * cs * v**3
    sp2 = xd * xd + yd * yd
    ok = sp2 > 1e-12
    safe = np.where(ok, sp2, 1.0)
    num = xd * ydd - xdd * yd
    num_dot = xd * yddd - xddd * yd
    sp2_dot = 2.0 * (xd * xdd + yd * ydd)
    r = np.where(ok, num / safe, 0.0)
    r_dot = np.where(ok, (num_dot * safe - num * sp2_dot) / (safe * safe), 0.0)
    return np.column_stack([xd, yd, zd, r]), np.column_stack([xdd, ydd, zdd, r_dot])


def stability_row(
    x: np.ndarray,
    eta_r: np.ndarray,
    eta_r_dot: np.ndarray,
    eta_r_ddot: np.ndarray,
    alpha1: float = ALPHA1,
    alpha2: float = ALPHA2,
) -> tuple[np.ndarray, float]:
    """The stability constraint (1d) at the measured state ``x`` as the row ``a . u0 <= b``.

    SPEC 3/4 (Appendix C): with ``eta = x[:4]``, ``v_b = x[4:]`` and the reference
    ``eta_r`` (yaw error wrapped), ``eta_r_dot``, ``eta_r_ddot`` (4,) at the measurement's time,
    ``z1 = eta_r - eta``, ``z2 = eta_r_dot - R(psi) v_b + alpha1 z1``,
    ``mu = eta_r_ddot - R_dot(psi) v_b + (alpha1 + alpha2) z2 + (1 - alpha1^2) z1``, and
    ``V_dot(x, u0) <= V_dot(x, h(x))`` reads ``z2' [mu - R(psi)(S v_b + F u0)] <= 0``:
    ``a = -F R(psi)' z2``, ``b = -z2' (mu - R(psi) S v_b)``.

    The arithmetic is on plain floats (a peer computes the row inside its timed step, so it
    should cost microseconds, not numpy's per-call overhead); returns ``a`` as an array (4,)."""
    ub, vb, wb, rb = np.asarray(x, dtype=float)[4:8].tolist()
    c, s, (z20, z21, z22, z23), (mu0, mu1, mu2, mu3) = _z2_mu(
        x, eta_r, eta_r_dot, eta_r_ddot, alpha1, alpha2
    )
    s0, s1, s2, s3 = _S_LIST
    f0, f1, f2, f3 = _F_LIST
    # a = -F R(psi)' z2 ;  b = -z2' (mu - R(psi) S v_b)
    a = np.array([-f0 * (c * z20 + s * z21), -f1 * (-s * z20 + c * z21), -f2 * z22, -f3 * z23])
    su, sv = s0 * ub, s1 * vb
    b = -(
        z20 * (mu0 - (c * su - s * sv))
        + z21 * (mu1 - (s * su + c * sv))
        + z22 * (mu2 - s2 * wb)
        + z23 * (mu3 - s3 * rb)
    )
    return a, b


def _z2_mu(
    x: np.ndarray,
    eta_r: np.ndarray,
    eta_r_dot: np.ndarray,
    eta_r_ddot: np.ndarray,
    alpha1: float,
    alpha2: float,
) -> tuple[float, float, tuple[float, ...], tuple[float, ...]]:
    """``(cos psi, sin psi, z2, mu)`` of (C3) and (C10) at ``x`` (see :func:`stability_row`)."""
    x0, x1, x2, x3, ub, vb, wb, rb = np.asarray(x, dtype=float)[:8].tolist()
    er0, er1, er2, er3 = np.asarray(eta_r, dtype=float)[:4].tolist()
    ed0, ed1, ed2, ed3 = np.asarray(eta_r_dot, dtype=float)[:4].tolist()
    dd0, dd1, dd2, dd3 = np.asarray(eta_r_ddot, dtype=float)[:4].tolist()
    c, s = math.cos(x3), math.sin(x3)
    z10, z11, z12 = er0 - x0, er1 - x1, er2 - x2
    z13 = (er3 - x3 + math.pi) % (2.0 * math.pi) - math.pi  # yaw error wrapped
    # z2 = eta_r_dot - R(psi) v_b + alpha1 z1
    z20 = ed0 - (c * ub - s * vb) + alpha1 * z10
    z21 = ed1 - (s * ub + c * vb) + alpha1 * z11
    z22 = ed2 - wb + alpha1 * z12
    z23 = ed3 - rb + alpha1 * z13
    # mu = eta_r_ddot - R_dot(psi) v_b + (alpha1 + alpha2) z2 + (1 - alpha1^2) z1,
    # R_dot(psi) v_b = r [-s u - c v, c u - s v, 0, 0]
    k1, k2 = alpha1 + alpha2, 1.0 - alpha1 * alpha1
    mu0 = dd0 + rb * (s * ub + c * vb) + k1 * z20 + k2 * z10
    mu1 = dd1 - rb * (c * ub - s * vb) + k1 * z21 + k2 * z11
    mu2 = dd2 + k1 * z22 + k2 * z12
    mu3 = dd3 + k1 * z23 + k2 * z13
    return c, s, (z20, z21, z22, z23), (mu0, mu1, mu2, mu3)


def lbsc_law(
    x: np.ndarray,
    eta_r: np.ndarray,
    eta_r_dot: np.ndarray,
    eta_r_ddot: np.ndarray,
    alpha1: float = ALPHA1,
    alpha2: float = ALPHA2,
) -> np.ndarray:
    """The LBSC law (C9) ``h(x) = F^-1 (-S v_b + R(psi)' mu)`` (4,), not saturated."""
    ub, vb, wb, rb = np.asarray(x, dtype=float)[4:8].tolist()
    c, s, _, (mu0, mu1, mu2, mu3) = _z2_mu(x, eta_r, eta_r_dot, eta_r_ddot, alpha1, alpha2)
    s0, s1, s2, s3 = _S_LIST
    f0, f1, f2, f3 = _F_LIST
    return np.array(
        [
            (-s0 * ub + c * mu0 + s * mu1) / f0,
            (-s1 * vb - s * mu0 + c * mu1) / f1,
            (-s2 * wb + mu2) / f2,
            (-s3 * rb + mu3) / f3,
        ]
    )


def lbsc_rollout(
    x: np.ndarray, table: np.ndarray, eta_dot: np.ndarray, eta_ddot: np.ndarray, k: int, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """The first guess of our controller (``RtiController.initialize``): the model (one RK4
    step per sample) from ``x`` at t_k under the saturated LBSC law against the reference rows
    k..k+n-1. Returns ``(xs (n+1, 8), us (n, 4))``."""
    xs = np.zeros((n + 1, NX))
    us = np.zeros((n, NU))
    xs[0] = x
    for i in range(n):
        j = k + i
        us[i] = np.clip(lbsc_law(xs[i], table[j, :4], eta_dot[j], eta_ddot[j]), -U_MAX, U_MAX)
        xs[i + 1] = rk4_step(xs[i], us[i])
    return xs, us


def row_feasible(a: np.ndarray, b: float, u_max: float = U_MAX) -> bool:
    """``a . u <= b`` has a solution in the box ``|u|_inf <= u_max`` (its minimum there is
    ``-u_max |a|_1``)."""
    return -u_max * float(np.abs(a).sum()) <= b


def horizon_ref(table: np.ndarray, k: int, n: int, psi_meas: float) -> np.ndarray:
    """xr_i = ref(t_k + i*dt), i=0..N, yaw shifted by 2*pi*m to be closest to psi_meas."""
    xr = table[k : k + n + 1].copy()
    m = round((psi_meas - xr[0, 3]) / (2.0 * math.pi))
    if m:
        xr[:, 3] += 2.0 * math.pi * m
    return xr


def wrap(a: float) -> float:
    """Wrap to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


def stage_cost(x: np.ndarray, xr: np.ndarray, u: np.ndarray) -> float:
    e = x - xr
    e[3] = wrap(e[3])
    return float(e @ Q @ e + u @ R @ u)


def closed_loop(
    controller: Callable[[np.ndarray, np.ndarray, float], np.ndarray],
    n: int,
    steps: int,
    after: Callable[[], None] | None = None,
    row: bool = False,
) -> dict:
    """Run the closed loop of the benchmark.

    controller(x, xr, t) -> u0 gets the measured state, the (N+1, 8) horizon
    reference and the time t_k = k*dt; it is timed as a whole with perf_counter.
    The plant is the same model, RK4 with 10 substeps per sample, from rest at the
    origin. after(), if given, runs after each timed call, outside the timer.
    row: also check the applied u0 against the stability row (1d) at the measured state
    (outside the timer): the largest violation ``(a . u0 - b) / |a|`` (normalized, the units
    of u), the steps where the row is infeasible inside the box and where it is active
    (within 1e-4 of |a|_1 + |b|, as rti_nmpc's ``StabilityInfo.active``).
    """
    table = circle_ref_table(steps + n + 1)
    eta_dot, eta_ddot = circle_ref_derivatives(steps + 1)
    row_viol, row_infeasible, row_active = -math.inf, 0, 0
    x = np.zeros(NX)
    step_s = []
    cost = 0.0
    u_max_abs = 0.0
    for k in range(steps):
        xr = horizon_ref(table, k, n, x[3])
        t0 = time.perf_counter()
        u = controller(x, xr, k * DT)
        step_s.append(time.perf_counter() - t0)
        if after is not None:
            after()
        u = np.asarray(u, dtype=float).reshape(NU)
        if not np.all(np.isfinite(u)):
            raise RuntimeError(f"non-finite input at step {k}: {u}")
        cost += stage_cost(x, table[k], u)
        u_max_abs = max(u_max_abs, float(np.max(np.abs(u))))
        if row:
            a, b = stability_row(x, table[k, :4], eta_dot[k], eta_ddot[k])
            na = float(np.linalg.norm(a))
            gap = float(a @ u) - b
            if na > 1e-12:
                row_viol = max(row_viol, gap / na)
            row_infeasible += not row_feasible(a, b)
            row_active += gap >= -1e-4 * (float(np.abs(a).sum()) + abs(b))
        x = rk4_step(x, u, DT, PLANT_SUBSTEPS)
    ms = np.array(step_s) * 1e3
    out = {
        "N": n,
        "step_ms": [float(v) for v in ms],
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "p999_ms": float(np.percentile(ms, 99.9)),
        "max_ms": float(np.max(ms)),
        "tracking_cost": float(cost),
        "u_max_abs": float(u_max_abs),
        "final_pos_err_m": float(np.linalg.norm(x[:3] - table[steps, :3])),
    }
    if row:
        out.update(
            row_max_violation=row_viol,
            row_infeasible_steps=row_infeasible,
            row_active_steps=row_active,
        )
    return out


def dyn_defect(xs: np.ndarray, us: np.ndarray) -> float:
    """max |x_{i+1} - rk4(x_i, u_i)| over a predicted trajectory (one RK4 step per sample)."""
    return float(max(np.max(np.abs(xs[i + 1] - rk4_step(xs[i], us[i]))) for i in range(len(us))))


def parse_horizons(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v.strip()]


def write_json(path: str | None, payload: dict) -> None:
    text = json.dumps(payload, indent=1)
    if path:
        with open(path, "w") as f:
            f.write(text)
    else:
        print(text)
