"""Shared numpy code for the peer-side benchmark scripts.

Runs inside the peer venvs (acados / CasADi), so it must not import rti_nmpc:
the model, the reference and the closed loop are written here again with numpy,
following SPEC.md sections 1, 2 and 4 (see benchmarks/PEERS.md).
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
) -> dict:
    """Run the closed loop of the benchmark.

    controller(x, xr, t) -> u0 gets the measured state, the (N+1, 8) horizon
    reference and the time t_k = k*dt; it is timed as a whole with perf_counter.
    The plant is the same model, RK4 with 10 substeps per sample, from rest at the
    origin. after(), if given, runs after each timed call, outside the timer.
    """
    table = circle_ref_table(steps + n + 1)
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
        x = rk4_step(x, u, DT, PLANT_SUBSTEPS)
    ms = np.array(step_s) * 1e3
    return {
        "N": n,
        "step_ms": [float(v) for v in ms],
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "tracking_cost": float(cost),
        "u_max_abs": float(u_max_abs),
        "final_pos_err_m": float(np.linalg.norm(x[:3] - table[steps, :3])),
    }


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
