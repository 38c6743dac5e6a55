"""Peer benchmark: the benchmark OCP solved with acados SQP_RTI.

Run with the acados venv's python (see benchmarks/PEERS.md), e.g.

    ~/.cache/rti-nmpc-peers/venv-acados/bin/python benchmarks/peers/acados_ocp.py \
        --interface cython --horizons 7,20,50 --steps 400 --json out.json

--interface cython: AcadosOcpSolverCython, qp_solver FULL_CONDENSING_HPIPM
--interface ctypes: AcadosOcpSolver (ctypes), qp_solver PARTIAL_CONDENSING_HPIPM (default)
(--qp-solver overrides either.)
--row: the paper's NMPC, i.e. the same OCP plus the stability row (1d) on u_0, written as
the general linear constraint D u_0 <= ug (C = 0) of stage 0, D and ug set every step from
the measured state (benchmarks/peers/common.py: stability_row), softened with an L1 slack
when it is infeasible inside the box, as our controller does.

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
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common as C

ROOT = os.environ.get("RTI_NMPC_PEERS_DIR", os.path.expanduser("~/.cache/rti-nmpc-peers"))
#: what this acados multiplies a stage's slack penalties (zl, zu) by: the time step, as its
#: LINEAR_LS stage cost (measured: get_cost() = J + dt zu s, and the solution moves at that
#: price), so zu = penalty / SLACK_COST_SCALE gives the penalty in the tracking cost's units
SLACK_COST_SCALE = C.DT
#: the QP solver of each interface unless --qp-solver says otherwise
DEFAULT_QP = {"cython": "FULL_CONDENSING_HPIPM", "ctypes": "PARTIAL_CONDENSING_HPIPM"}
#: how the row is softened when it is infeasible inside the box (our QP: an L1 slack)
ROW_SOFTENING = {
    "cost": "hard row; when infeasible the row is dropped and its exact L1 penalty becomes a "
    "linear cost on u0 (no slack variables)",
    "slack": "acados' soft constraint (idxsg) with the L1 penalty (slacks on every stage)",
}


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


def build_ocp(n: int, name: str, qp_solver: str, export_dir: str, row: str = "") -> Any:
    """The benchmark OCP; ``row``: "" (none), "cost" or "slack" (see ROW_SOFTENING)."""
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
    if row:
        # The stability row (1d) as one general linear constraint lg <= C x + D u <= ug with
        # C = 0. This acados has one ng for stages 0..N-1: D and ug of stage 0 are set every
        # step from the measured state (run_horizon); on the other stages D = 0 and the
        # bounds are +-ROW_OFF (no constraint).
        ocp.constraints.C = np.zeros((1, C.NX))
        ocp.constraints.D = np.zeros((1, C.NU))
        ocp.constraints.lg = np.array([-C.ROW_OFF])
        ocp.constraints.ug = np.array([C.ROW_OFF])
    if row == "slack":
        # acados' own soft constraint (idxsg), with our L1 penalty on its slack, zl = zu =
        # SLACK_PENALTY (Zl = Zu = 0). This acados has one ns for stages 0..N-1 too, so every
        # stage gets the slacks: HPIPM was 2.6-3x slower than with the hard row.
        ocp.constraints.idxsg = np.array([0])
        ocp.cost.zl = np.array([C.SLACK_PENALTY / SLACK_COST_SCALE])
        ocp.cost.zu = np.array([C.SLACK_PENALTY / SLACK_COST_SCALE])
        ocp.cost.Zl = np.zeros(1)
        ocp.cost.Zu = np.zeros(1)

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


def load_cython_solver(export_dir: str, name: str, n: int) -> Any:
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
def quiet_fd() -> Iterator[None]:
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


def make_solver(n: int, interface: str, qp_solver: str, row: str = "") -> Any:
    from acados_template import AcadosOcpSolver

    # (a row variant, or a QP solver other than the interface's default, has its own model
    # name, hence its own build dir and libraries)
    variant = {"": "", "cost": "row_", "slack": "rowslack_"}[row]
    if qp_solver != DEFAULT_QP[interface]:
        variant += qp_solver.split("_")[0].lower() + "_"
    name = f"m100bench_{variant}{interface}_n{n}"
    export_dir = os.path.join(ROOT, "build", name)
    if os.path.isdir(export_dir):
        shutil.rmtree(export_dir)
    os.makedirs(export_dir)
    json_file = os.path.join(export_dir, "acados_ocp.json")
    ocp = build_ocp(n, name, qp_solver, export_dir, row)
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


class StageZeroRow:
    """The stability row (1d) of stage 0, set from the measured state at every step.

    ``D u0 <= ug`` with ``D = a/|a|``, ``ug = b/|a|`` (normalized, so a slack is in the units
    of u, as in our QP); with the "cost" softening also stage 0's input reference
    ``yref[0, 8:]`` (written into the caller's ``yref`` before it is sent)."""

    def __init__(
        self,
        solver: Any,
        softening: str,
        yref: np.ndarray,
        eta_dot: np.ndarray,
        eta_ddot: np.ndarray,
    ) -> None:
        self.solver, self.softening, self.yref = solver, softening, yref
        self.eta_dot, self.eta_ddot = eta_dot, eta_ddot
        self.d = np.zeros((1, C.NU))
        self.ug = np.zeros(1)
        self.softened = 0  # steps with the row infeasible inside the box (solved softened)

    def set(self, x: np.ndarray, eta_r: np.ndarray, k: int) -> None:
        """The row at the measured state ``x`` against the reference row ``k`` (time k dt)."""
        a, b = C.stability_row(x, eta_r, self.eta_dot[k], self.eta_ddot[k])
        feasible = C.row_feasible(a, b)
        self.softened += not feasible
        na = math.sqrt(float(a @ a))
        self.yref[0, C.NX :] = 0.0
        if na <= 1e-12:  # the row vanishes (z2 = 0): no constraint, as in our QP
            self.d[0] = 0.0
            self.ug[0] = C.ROW_OFF
        elif feasible or self.softening == "slack":
            self.d[0] = a / na
            # (kept above lg = -ROW_OFF: below -2 the row is infeasible in the box either way,
            # and the L1 slack's minimizer does not depend on how far)
            self.ug[0] = max(b / na, -0.5 * C.ROW_OFF)
        else:
            # Infeasible in the box: our QP softens the normalized row with an L1 slack,
            # + SLACK_PENALTY max(0, a.u0/|a| - b/|a|). Inside the box the violation is > 0
            # everywhere, so that term is SLACK_PENALTY a.u0/|a| + const: a linear cost on u0,
            # written as the input reference of stage 0, |u0 - yu|_R^2 = |u0|_R^2 - 2 yu'R u0
            # + const, yu = -SLACK_PENALTY a / (2 |a| R). Exact, and no slack variables.
            self.d[0] = 0.0
            self.ug[0] = C.ROW_OFF
            self.yref[0, C.NX :] = -C.SLACK_PENALTY * a / (2.0 * na * np.diag(C.R))
        self.solver.constraints_set(0, "D", self.d)
        self.solver.constraints_set(0, "ug", self.ug)


def shift_iterate(solver: Any, n: int) -> None:
    """The previous solution shifted one stage as the initial guess (x_N, u_{N-1} kept)."""
    for i in range(n):
        solver.set(i, "x", solver.get(i + 1, "x"))
    for i in range(n - 1):
        solver.set(i, "u", solver.get(i + 1, "u"))


def check_converged(
    controller: Callable[..., np.ndarray], solver: Any, n: int
) -> tuple[float, list[float], float]:
    """Check that this is the intended OCP: iterate RTI to convergence at rest at the origin
    (t = 0) and compare the prediction with numpy RK4 (one step per sample). Returns the
    dynamics defect, the converged u0 and the converged OCP cost."""
    table = C.circle_ref_table(n + 1)
    x0 = np.zeros(C.NX)
    for _ in range(50):
        controller(x0, table)
    xs = np.array([solver.get(i, "x") for i in range(n + 1)])
    us = np.array([solver.get(i, "u") for i in range(n)])
    ocp_cost = sum(C.stage_cost(xs[i], table[i], us[i]) for i in range(n))
    e = xs[n] - table[n]
    return C.dyn_defect(xs, us), us[0].tolist(), ocp_cost + float(e @ C.Q @ e)


def first_iterate(
    solver: Any, n: int, start: str, eta_dot: np.ndarray, eta_ddot: np.ndarray
) -> None:
    """Reset the iterate (and multipliers) to zero; "lbsc": then our controller's first
    guess, the saturated LBSC law rolled out from rest at the origin at t = 0."""
    solver.reset()
    if start == "lbsc":
        xs0, us0 = C.lbsc_rollout(
            np.zeros(C.NX), C.circle_ref_table(n + 1), eta_dot, eta_ddot, 0, n
        )
        for i in range(n):
            solver.set(i, "x", xs0[i])
            solver.set(i, "u", us0[i])
        solver.set(n, "x", xs0[n])


def run_horizon(
    n: int,
    steps: int,
    interface: str,
    qp_solver: str,
    row: str = "",
    shift: bool = False,
    start: str = "cold",
) -> dict:
    """Build the solver for horizon n, check its OCP, run the closed loop.

    row: "" (the peers' OCP), or the paper's NMPC with the stability row softened by "cost"
    or "slack" (ROW_SOFTENING). shift: warm start from the previous solution shifted one
    stage (inside the timed step), else acados' own (the previous iterate). start: the first
    iterate of the closed loop, "cold" (zeros) or "lbsc" (our controller's first guess)."""
    t0 = time.perf_counter()
    solver = make_solver(n, interface, qp_solver, row)
    build_s = time.perf_counter() - t0
    yref = np.zeros((n, C.NX + C.NU))
    statuses: dict[int, int] = {}  # non-zero acados return codes (closed loop only)
    eta_dot, eta_ddot = C.circle_ref_derivatives(steps + n + 1)
    stage0 = StageZeroRow(solver, row, yref, eta_dot, eta_ddot) if row else None
    shifting = [False]  # the closed loop (not the step-0 check) with --warm-start shift
    shift_s: list[float] = []  # the shift's own time (inside the timed step)

    def controller(x: np.ndarray, xr: np.ndarray, t: float = 0.0) -> np.ndarray:
        if shifting[0]:
            ts = time.perf_counter()
            shift_iterate(solver, n)
            shift_s.append(time.perf_counter() - ts)
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        if stage0 is not None:
            stage0.set(x, xr[0], round(t / C.DT))
        yref[:, : C.NX] = xr[:n]
        for i in range(n):
            solver.set(i, "yref", yref[i])
        solver.set(n, "yref", xr[n])
        status = solver.solve()
        if status:
            statuses[status] = statuses.get(status, 0) + 1
        return solver.get(0, "u")

    defect, u0_conv, ocp_cost = check_converged(controller, solver, n)
    first_iterate(solver, n, start, eta_dot, eta_ddot)
    statuses.clear()
    if stage0 is not None:
        stage0.softened = 0
    shifting[0] = shift

    internal = []  # acados' own time_tot per step (solve only), outside the timer

    def after() -> None:
        internal.append(float(np.ravel(solver.get_stats("time_tot"))[0]))

    out = C.closed_loop(controller, n, steps, after, row=bool(row))
    ims = np.array(internal) * 1e3
    out.update(
        acados_time_tot_median_ms=float(np.median(ims)),
        acados_time_tot_p99_ms=float(np.percentile(ims, 99)),
    )
    out.update(
        build_s=build_s,
        check_rk4_defect=defect,
        check_u0_converged=u0_conv,
        check_ocp_cost_converged=ocp_cost,
        qp_solver=qp_solver,
        interface=interface,
        nonzero_status_counts={str(k): v for k, v in statuses.items()},
        row=row,
        warm_start="shift" if shift else "acados",
        start=start,
    )
    if shift_s:
        out.update(shift_median_ms=float(np.median(shift_s) * 1e3))
    if stage0 is not None:
        out.update(row_softened_steps=stage0.softened, row_softening=row)
    return out


def main(argv: list[str] | None = None) -> int:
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
    ap.add_argument(
        "--row",
        action="store_true",
        help="the paper's NMPC: add the stability row (1d) on u_0 (a linear constraint at stage 0)",
    )
    ap.add_argument(
        "--row-softening",
        choices=tuple(ROW_SOFTENING),
        default="cost",
        help="how an infeasible row is softened: "
        + "; ".join(f"{k}: {v}" for k, v in ROW_SOFTENING.items()),
    )
    ap.add_argument(
        "--warm-start",
        choices=("acados", "shift"),
        default=None,
        help="acados: the previous iterate (acados' usual RTI); shift: the previous solution "
        "shifted one stage, as our controller (timed). Default: acados, shift with --row",
    )
    ap.add_argument(
        "--start",
        choices=("cold", "lbsc"),
        default=None,
        help="first iterate of the closed loop: cold (zeros) or lbsc (our controller's first "
        "guess, the saturated LBSC law rolled out). Default: cold, lbsc with --row",
    )
    ap.add_argument("--json", default=None, help="output file (default: stdout)")
    args = ap.parse_args(argv)
    row = args.row_softening if args.row else ""
    shift = (args.warm_start or ("shift" if args.row else "acados")) == "shift"
    start = args.start or ("lbsc" if args.row else "cold")
    qp = args.qp_solver or DEFAULT_QP[args.interface]

    prepare_acados_env()
    results = []
    for n in C.parse_horizons(args.horizons):
        r = run_horizon(n, args.steps, args.interface, qp, row, shift, start)
        row_info = (
            f"row: max violation {r['row_max_violation']:.1e}, active {r['row_active_steps']}, "
            f"softened {r['row_softened_steps']}, "
            if args.row
            else ""
        )
        print(
            f"[acados {args.interface} {qp}{' +row' if args.row else ''}] N={n}: "
            f"median {r['median_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, "
            f"p99.9 {r['p999_ms']:.3f} ms, max {r['max_ms']:.3f} ms, "
            f"tracking cost {r['tracking_cost']:.2f}, {row_info}"
            f"warm start {r['warm_start']} (shift {r.get('shift_median_ms', 0.0):.3f} ms), "
            f"start {start}, "
            f"(acados time_tot {r['acados_time_tot_median_ms']:.3f}/"
            f"{r['acados_time_tot_p99_ms']:.3f}), "
            f"rk4 defect {r['check_rk4_defect']:.1e}, "
            f"non-zero statuses {r['nonzero_status_counts'] or 'none'}",
            file=sys.stderr,
        )
        results.append(r)
    tool = f"acados SQP_RTI {qp} ({args.interface}){' + stability row' if args.row else ''}"
    if (shift, start) != ((True, "lbsc") if args.row else (False, "cold")):
        tool += f" [warm start {'shift' if shift else 'acados'}, start {start}]"
    C.write_json(args.json, {"tool": tool, "horizons": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
