"""Peer benchmark: the benchmark OCP solved to convergence by CasADi + IPOPT.

Run with the CasADi venv's python (see benchmarks/PEERS.md), e.g.

    ~/.cache/rti-nmpc-peers/venv-casadi/bin/python benchmarks/peers/casadi_ocp.py \
        --horizons 7,20,50 --steps 400 --json out.json

Multiple shooting with nlpsol('ipopt') (exact Hessian, MUMPS), decision vector
w = [x_0, u_0, x_1, u_1, ..., x_N], parameters p = [x(t_k), xr_0..xr_N], one RK4 step
per sample, |u| <= 1 as variable bounds. Each step is warm-started from the previous
solution shifted by one stage (primal only). The timed call covers building the
argument vectors, the solver call and extracting u_0. Needs full PyPI casadi (the
acados wheel's slim casadi has no IPOPT), hence its own venv. Does not import rti_nmpc.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C


def rk4_sym(ca, f, x, u, h):
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def build_solver(n: int, ipopt_opts: dict):
    import casadi as ca

    xs = ca.SX.sym("x", C.NX)
    us = ca.SX.sym("u", C.NU)
    c, s = ca.cos(xs[3]), ca.sin(xs[3])
    fx = ca.vertcat(
        c * xs[4] - s * xs[5],
        s * xs[4] + c * xs[5],
        xs[6],
        xs[7],
        *[(-xs[4 + i] + C.K[i] * us[i]) / C.TAU[i] for i in range(4)],
    )
    f = ca.Function("f", [xs, us], [fx])
    F = ca.Function("F", [xs, us], [rk4_sym(ca, f, xs, us, C.DT)])

    nw = (n + 1) * C.NX + n * C.NU
    w = ca.SX.sym("w", nw)
    p = ca.SX.sym("p", C.NX * (n + 2))
    X = [w[i * (C.NX + C.NU) : i * (C.NX + C.NU) + C.NX] for i in range(n + 1)]
    U = [w[i * (C.NX + C.NU) + C.NX : (i + 1) * (C.NX + C.NU)] for i in range(n)]
    x0 = p[: C.NX]
    XR = [p[(i + 1) * C.NX : (i + 2) * C.NX] for i in range(n + 1)]
    Qd, Rd = ca.DM(C.Q), ca.DM(C.R)
    J = 0
    g = [X[0] - x0]
    for i in range(n):
        e = X[i] - XR[i]
        J += ca.mtimes([e.T, Qd, e]) + ca.mtimes([U[i].T, Rd, U[i]])
        g.append(F(X[i], U[i]) - X[i + 1])
    e = X[n] - XR[n]
    J += ca.mtimes([e.T, Qd, e])
    nlp = {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)}
    opts = {"ipopt": ipopt_opts, "print_time": False}
    solver = ca.nlpsol("solver", "ipopt", nlp, opts)

    lbw = np.full(nw, -np.inf)
    ubw = np.full(nw, np.inf)
    for i in range(n):
        o = i * (C.NX + C.NU) + C.NX
        lbw[o : o + C.NU] = -C.U_MAX
        ubw[o : o + C.NU] = C.U_MAX
    ng = (n + 1) * C.NX
    return solver, lbw, ubw, np.zeros(ng)


def unpack(w: np.ndarray, n: int):
    blk = C.NX + C.NU
    xs = np.array([w[i * blk : i * blk + C.NX] for i in range(n + 1)])
    us = np.array([w[i * blk + C.NX : (i + 1) * blk] for i in range(n)])
    return xs, us


def shift(w: np.ndarray, n: int) -> np.ndarray:
    """Shift a solution one stage: (x_1,u_1,...,x_N) then repeat u_{N-1} and x_N."""
    blk = C.NX + C.NU
    out = np.empty_like(w)
    out[: (n - 1) * blk] = w[blk : n * blk]
    out[(n - 1) * blk : (n - 1) * blk + C.NX] = w[n * blk :]  # x_N -> x_{N-1}
    out[(n - 1) * blk + C.NX : n * blk] = w[(n - 1) * blk + C.NX : n * blk]  # u_{N-1} kept
    out[n * blk :] = w[n * blk :]  # x_N kept
    return out


def run_horizon(n: int, steps: int, ipopt_opts: dict) -> dict:
    t0 = time.perf_counter()
    solver, lbw, ubw, g0 = build_solver(n, ipopt_opts)
    build_s = time.perf_counter() - t0
    state: dict = {"w": None, "fail": 0, "iters": []}
    blk = C.NX + C.NU

    def controller(x, xr, t=0.0):
        p = np.concatenate([x, xr.ravel()])
        if state["w"] is None:
            w0 = np.zeros(lbw.size)
            w0[: C.NX] = x
        else:
            w0 = shift(state["w"], n)
            w0[: C.NX] = x
        sol = solver(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=g0, ubg=g0)
        w = sol["x"].full().ravel()
        state["w"] = w
        # IPOPT may overshoot a bound by its bound_relax_factor (1e-8): clip to the box
        return np.clip(w[C.NX : blk], -C.U_MAX, C.U_MAX)

    # Check the OCP at rest at the origin (converged solution, RK4 consistency).
    table = C.circle_ref_table(n + 1)
    controller(np.zeros(C.NX), table)
    xs, us = unpack(state["w"], n)
    defect = C.dyn_defect(xs, us)
    ocp_cost = sum(C.stage_cost(xs[i], table[i], us[i]) for i in range(n))
    e = xs[n] - table[n]
    ocp_cost += float(e @ C.Q @ e)
    state["w"] = None  # closed loop starts cold, like the others

    def after():  # solver statistics, outside the timer
        st = solver.stats()
        state["iters"].append(int(st.get("iter_count", -1)))
        if not st.get("success", False):
            state["fail"] += 1

    out = C.closed_loop(controller, n, steps, after)
    out.update(
        build_s=build_s,
        check_rk4_defect=defect,
        check_u0_converged=us[0].tolist(),
        check_ocp_cost_converged=ocp_cost,
        ipopt_failures=state["fail"],
        ipopt_iter_median=float(np.median(state["iters"])),
        ipopt_iter_max=int(max(state["iters"])),
    )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--horizons", default="7,20,50")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--json", default=None, help="output file (default: stdout)")
    args = ap.parse_args(argv)
    import casadi as ca

    ipopt_opts = {"print_level": 0, "sb": "yes"}
    results = []
    for n in C.parse_horizons(args.horizons):
        r = run_horizon(n, args.steps, ipopt_opts)
        print(
            f"[casadi {ca.__version__} ipopt] N={n}: median {r['median_ms']:.3f} ms, "
            f"p99 {r['p99_ms']:.3f} ms, tracking cost {r['tracking_cost']:.2f}, "
            f"iters {r['ipopt_iter_median']:.0f} (max {r['ipopt_iter_max']}), "
            f"failures {r['ipopt_failures']}",
            file=sys.stderr,
        )
        results.append(r)
    tool = f"CasADi {ca.__version__} + IPOPT (multiple shooting, warm-started)"
    C.write_json(args.json, {"tool": tool, "horizons": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
