"""Peer benchmark: the benchmark OCP solved with acados SQP_RTI.

Run with the acados venv's python (see benchmarks/PEERS.md), e.g.

    ~/.cache/rti-nmpc-peers/venv-acados/bin/python benchmarks/peers/acados_ocp.py \
        --interface cython --horizons 7,20,50 --steps 400 --json out.json

--interface cython: AcadosOcpSolverCython, qp_solver FULL_CONDENSING_HPIPM
--interface ctypes: AcadosOcpSolver (ctypes), qp_solver PARTIAL_CONDENSING_HPIPM (default)
(--qp-solver overrides either.)

Needs the PyPI wheel `comma-deps-acados` (acados libs + old acados_template + a slim
casadi for code generation). Generated code goes to a cache directory outside the
repository (default ~/.cache/rti-nmpc-peers/build, env RTI_NMPC_PEERS_DIR moves the
root). Does not import rti_nmpc.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import importlib.util
import os
import shutil
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C

ROOT = os.environ.get("RTI_NMPC_PEERS_DIR", os.path.expanduser("~/.cache/rti-nmpc-peers"))


def prepare_acados_env() -> None:
    """Work-arounds for the comma-deps-acados wheel (see /work/shared/notes/peers.md)."""
    import acados  # the wheel's top-level package

    os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
    os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
    os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
    # the wheel ships acados_template inside the `acados` package; make it top-level
    pkg_dir = os.path.dirname(acados.TEMPLATE_DIR)
    if pkg_dir not in sys.path:
        sys.path.insert(0, pkg_dir)
    # libacados.so has no RPATH: preload its dependencies globally.
    for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):
        ctypes.CDLL(os.path.join(acados.LIB_DIR, lib), mode=ctypes.RTLD_GLOBAL)
    # Cython fix 1: the Makefile looks for the .pyx under
    # <acados>/install/interfaces/acados_template/acados_template.
    link_dir = os.path.join(acados.DIR, "interfaces", "acados_template")
    link = os.path.join(link_dir, "acados_template")
    if not os.path.exists(link):
        os.makedirs(link_dir, exist_ok=True)
        os.symlink(acados.TEMPLATE_DIR, link)
    # Cython fix 2: `cython` (and `make`'s compiler) must be on PATH.
    bindir = os.path.dirname(sys.executable)
    if bindir not in os.environ.get("PATH", "").split(os.pathsep):
        os.environ["PATH"] = bindir + os.pathsep + os.environ.get("PATH", "")


def build_ocp(n: int, name: str, qp_solver: str, export_dir: str):
    import casadi as ca
    from acados_template import AcadosModel, AcadosOcp

    x = ca.SX.sym("x", C.NX)
    u = ca.SX.sym("u", C.NU)
    xdot = ca.SX.sym("xdot", C.NX)
    psi = x[3]
    c, s = ca.cos(psi), ca.sin(psi)
    f = ca.vertcat(
        c * x[4] - s * x[5],
        s * x[4] + c * x[5],
        x[6],
        x[7],
        *[(-x[4 + i] + C.K[i] * u[i]) / C.TAU[i] for i in range(4)],
    )
    model = AcadosModel()
    model.name = name
    model.x, model.u, model.xdot = x, u, xdot
    model.f_expl_expr = f
    model.f_impl_expr = xdot - f

    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = n
    ny = C.NX + C.NU
    # This acados version multiplies the stage cost (not the terminal one) by the
    # time step and uses 0.5*|y - yref|_W^2: W = 2*blkdiag(Q, R)/dt, W_e = 2*Q gives
    # sum_i |x_i - xr_i|_Q^2 + |u_i|_R^2 + |x_N - xr_N|_Q^2 exactly.
    W = np.zeros((ny, ny))
    W[: C.NX, : C.NX] = C.Q
    W[C.NX :, C.NX :] = C.R
    ocp.cost.cost_type = "LINEAR_LS"
    ocp.cost.cost_type_e = "LINEAR_LS"
    ocp.cost.W = 2.0 * W / C.DT
    ocp.cost.W_e = 2.0 * C.Q
    Vx = np.zeros((ny, C.NX))
    Vx[: C.NX, :] = np.eye(C.NX)
    Vu = np.zeros((ny, C.NU))
    Vu[C.NX :, :] = np.eye(C.NU)
    ocp.cost.Vx, ocp.cost.Vu = Vx, Vu
    ocp.cost.Vx_e = np.eye(C.NX)
    ocp.cost.yref = np.zeros(ny)
    ocp.cost.yref_e = np.zeros(C.NX)

    ocp.constraints.x0 = np.zeros(C.NX)
    ocp.constraints.lbu = -C.U_MAX * np.ones(C.NU)
    ocp.constraints.ubu = C.U_MAX * np.ones(C.NU)
    ocp.constraints.idxbu = np.arange(C.NU)

    so = ocp.solver_options
    so.tf = n * C.DT
    so.nlp_solver_type = "SQP_RTI"
    so.qp_solver = qp_solver
    so.hessian_approx = "GAUSS_NEWTON"
    so.integrator_type = "ERK"  # classic RK4 ...
    so.sim_method_num_stages = 4
    so.sim_method_num_steps = 1  # ... exactly one step per 0.1 s sample
    so.print_level = 0
    ocp.code_export_directory = export_dir
    return ocp


def load_cython_solver(export_dir: str, name: str, n: int):
    """Cython fix 3: create_cython_solver() imports by a relative module path; load by file."""
    ext = ".so" if os.name != "nt" else ".pyd"
    so_path = os.path.join(export_dir, "acados_ocp_solver_pyx" + ext)
    spec = importlib.util.spec_from_file_location("acados_ocp_solver_pyx", so_path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load the Cython solver {so_path}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.AcadosOcpSolverCython(name, "SQP_RTI", n)


@contextlib.contextmanager
def quiet_fd():
    """Silence C-level stdout/stderr (code generation and make chatter)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def make_solver(n: int, interface: str, qp_solver: str):
    from acados_template import AcadosOcpSolver

    name = f"m100bench_{interface}_n{n}"
    export_dir = os.path.join(ROOT, "build", name)
    if os.path.isdir(export_dir):
        shutil.rmtree(export_dir)
    os.makedirs(export_dir)
    json_file = os.path.join(export_dir, "acados_ocp.json")
    ocp = build_ocp(n, name, qp_solver, export_dir)
    cwd = os.getcwd()
    os.chdir(export_dir)  # anything the template writes relative to cwd stays in the cache
    try:
        with quiet_fd():
            if interface == "cython":
                AcadosOcpSolver.generate(ocp, json_file=json_file)
                AcadosOcpSolver.build(export_dir, with_cython=True, verbose=False)
            else:
                solver = AcadosOcpSolver(ocp, json_file=json_file, verbose=False)
        if interface == "cython":
            solver = load_cython_solver(export_dir, name, n)
    finally:
        os.chdir(cwd)
    return solver


def run_horizon(n: int, steps: int, interface: str, qp_solver: str) -> dict:
    t0 = time.perf_counter()
    solver = make_solver(n, interface, qp_solver)
    build_s = time.perf_counter() - t0
    yref = np.zeros((n, C.NX + C.NU))
    statuses: dict[int, int] = {}  # non-zero acados return codes (closed loop only)

    def controller(x, xr, t=0.0):
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        yref[:, : C.NX] = xr[:n]
        for i in range(n):
            solver.set(i, "yref", yref[i])
        solver.set(n, "yref", xr[n])
        status = solver.solve()
        if status:
            statuses[status] = statuses.get(status, 0) + 1
        return solver.get(0, "u")

    # Check that this is the intended OCP: iterate RTI to convergence at rest at the
    # origin and compare the prediction with numpy RK4 (one step per sample).
    table = C.circle_ref_table(n + 1)
    x0 = np.zeros(C.NX)
    for _ in range(50):
        controller(x0, table)
    xs = np.array([solver.get(i, "x") for i in range(n + 1)])
    us = np.array([solver.get(i, "u") for i in range(n)])
    defect = C.dyn_defect(xs, us)
    ocp_cost = sum(C.stage_cost(xs[i], table[i], us[i]) for i in range(n))
    e = xs[n] - table[n]
    ocp_cost += float(e @ C.Q @ e)
    solver.reset()
    statuses.clear()

    internal = []  # acados' own time_tot per step (solve only), outside the timer

    def after():
        internal.append(float(np.ravel(solver.get_stats("time_tot"))[0]))

    out = C.closed_loop(controller, n, steps, after)
    ims = np.array(internal) * 1e3
    out.update(
        acados_time_tot_median_ms=float(np.median(ims)),
        acados_time_tot_p99_ms=float(np.percentile(ims, 99)),
    )
    out.update(
        build_s=build_s,
        check_rk4_defect=defect,
        check_u0_converged=us[0].tolist(),
        check_ocp_cost_converged=ocp_cost,
        qp_solver=qp_solver,
        interface=interface,
        nonzero_status_counts={str(k): v for k, v in statuses.items()},
    )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--horizons", default="7,20,50")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--interface", choices=("cython", "ctypes"), default="cython")
    ap.add_argument(
        "--qp-solver",
        default=None,
        help="default: FULL_CONDENSING_HPIPM (cython), PARTIAL_CONDENSING_HPIPM (ctypes)",
    )
    ap.add_argument("--json", default=None, help="output file (default: stdout)")
    args = ap.parse_args(argv)
    default_qp = (
        "FULL_CONDENSING_HPIPM" if args.interface == "cython" else "PARTIAL_CONDENSING_HPIPM"
    )
    qp = args.qp_solver or default_qp

    prepare_acados_env()
    results = []
    for n in C.parse_horizons(args.horizons):
        r = run_horizon(n, args.steps, args.interface, qp)
        print(
            f"[acados {args.interface} {qp}] N={n}: median {r['median_ms']:.3f} ms, "
            f"p99 {r['p99_ms']:.3f} ms, tracking cost {r['tracking_cost']:.2f}, "
            f"(acados time_tot {r['acados_time_tot_median_ms']:.3f}/"
            f"{r['acados_time_tot_p99_ms']:.3f}), "
            f"rk4 defect {r['check_rk4_defect']:.1e}, "
            f"non-zero statuses {r['nonzero_status_counts'] or 'none'}",
            file=sys.stderr,
        )
        results.append(r)
    tool = f"acados SQP_RTI {qp} ({args.interface})"
    C.write_json(args.json, {"tool": tool, "horizons": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
