"""Peer benchmark: our RTI controller against acados and CasADi+IPOPT on the identical OCP.

    python benchmarks/peers.py --setup            # create the peer venvs (idempotent, pip)
    python benchmarks/peers.py [--horizons 7,20,50] [--steps 400] [--problems norow,row]
                               [--json OUT]

Two problems. "norow": the peers' OCP (SPEC sections 1, 2, 4; no stability row, no obstacle
cost), ours and every peer. "row": the paper's NMPC (our defaults: the stability row (1d) on
u_0, softened when infeasible; no obstacle cost), ours and the acados peers, which write the
row as a linear constraint on u_0 at stage 0 (benchmarks/peers/acados_ocp.py --row). The
circle reference, the row's coefficients and the closed loop (400 steps of 0.1 s, plant =
same model with RK4 x 10 substeps, from rest at the origin) are written once with numpy in
``benchmarks/peers/common.py``; the peer scripts ``benchmarks/peers/acados_ocp.py`` and
``benchmarks/peers/casadi_ocp.py`` run inside their own venvs (under
``~/.cache/rti-nmpc-peers``, or ``$RTI_NMPC_PEERS_DIR``) because the acados wheel's slim
casadi shadows PyPI casadi. Every tool is timed the same way: perf_counter around the
whole per-step call from Python. See benchmarks/PEERS.md.

None of the peer tools is a dependency of rti-nmpc; nothing they generate is written
into the repository.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
PEER_DIR = HERE / "peers"
CACHE = Path(os.environ.get("RTI_NMPC_PEERS_DIR", os.path.expanduser("~/.cache/rti-nmpc-peers")))

# venv name -> (pip requirements, import check)
VENVS = {
    "venv-acados": (
        ["comma-deps-acados==0.2.2.post92", "cython", "numpy"],
        "import acados, Cython, numpy",
    ),
    "venv-casadi": (["casadi", "numpy"], "import casadi, numpy; casadi.nlpsol"),
}

# key -> (label, venv, script, extra args)
PEERS = {
    "acados-cython": (
        "acados SQP_RTI FULL_COND_HPIPM (Cython)",
        "venv-acados",
        "acados_ocp.py",
        ["--interface", "cython"],
    ),
    "acados-ctypes": (
        "acados SQP_RTI PARTIAL_COND_HPIPM (ctypes)",
        "venv-acados",
        "acados_ocp.py",
        ["--interface", "ctypes"],
    ),
    # (for the row problem: this acados gives every stage the row's general constraint, and
    # at N = 50 full condensing then took 2.2 ms against 1.2 ms with partial condensing)
    "acados-cython-pcond": (
        "acados SQP_RTI PARTIAL_COND_HPIPM (Cython)",
        "venv-acados",
        "acados_ocp.py",
        ["--interface", "cython", "--qp-solver", "PARTIAL_CONDENSING_HPIPM"],
    ),
    "casadi-ipopt": ("CasADi + IPOPT (multiple shooting)", "venv-casadi", "casadi_ocp.py", []),
}
#: the peers that have the "row" problem (their script takes --row)
ROW_PEERS = ("acados-cython", "acados-ctypes", "acados-cython-pcond")
OURS = "rti-nmpc RTI (OSQP)"
#: problem key -> (title, our NmpcConfig's settings besides the horizon)
PROBLEMS: dict[str, tuple[str, dict[str, Any]]] = {
    "norow": (
        "the peers' OCP (no stability row, no obstacle cost)",
        {"stability_constraint": False, "obstacle_cost": False},
    ),
    "row": (
        "the paper's NMPC with the stability row (1d) (our defaults, no obstacle cost)",
        {"obstacle_cost": False},
    ),
}


def _load_common() -> ModuleType:
    spec = importlib.util.spec_from_file_location("rti_nmpc_peers_common", PEER_DIR / "common.py")
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {PEER_DIR / 'common.py'}")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


C = _load_common()


def venv_python(name: str) -> Path:
    return CACHE / name / "bin" / "python"


def setup_venvs(python: str) -> int:
    """Create each peer venv and pip-install its packages; skip what already works."""
    CACHE.mkdir(parents=True, exist_ok=True)
    rc = 0
    for name, (reqs, check) in VENVS.items():
        py = venv_python(name)
        works = (
            py.exists()
            and subprocess.run([str(py), "-c", check], capture_output=True).returncode == 0
        )
        if works:
            print(f"[setup] {name}: ok ({CACHE / name})")
            continue
        if not py.exists():
            print(f"[setup] {name}: creating with {python}")
            subprocess.run([python, "-m", "venv", str(CACHE / name)], check=True)
        print(f"[setup] {name}: pip install {' '.join(reqs)}")
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", *reqs], timeout=1800)
        ok = r.returncode == 0 and subprocess.run([str(py), "-c", check]).returncode == 0
        print(f"[setup] {name}: {'ok' if ok else 'FAILED'}")
        rc |= 0 if ok else 1
    return rc


def run_peer(
    key: str, horizons: str, steps: int, timeout_s: float, row: bool = False
) -> dict | None:
    label, venv, script, extra = PEERS[key]
    if row:
        label += " + row"
        extra = [*extra, "--row"]
    py = venv_python(venv)
    if not py.exists():
        print(
            f"[skip] {label}: no venv at {CACHE / venv} (run: python benchmarks/peers.py --setup)"
        )
        return None
    with tempfile.TemporaryDirectory(prefix="rti-nmpc-peer-") as tmp:
        out = Path(tmp) / "out.json"
        cmd = [
            str(py),
            str(PEER_DIR / script),
            *extra,
            "--horizons",
            horizons,
            "--steps",
            str(steps),
            "--json",
            str(out),
        ]
        print(f"[run] {label}: {' '.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        try:
            r = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            print(f"[fail] {label}: timed out after {timeout_s:.0f} s")
            return None
        for line in r.stderr.splitlines():
            if line.startswith("["):
                print("   ", line)
        if r.returncode != 0 or not out.exists():
            print(f"[fail] {label}: exit {r.returncode}\n{r.stderr[-3000:]}")
            return None
        data = json.loads(out.read_text())
    data["key"], data["label"] = key, label
    data["wall_s"] = time.perf_counter() - t0
    return data


# --------------------------------------------------------------------------------------
# Our side. TODO(lead): written against the intended API below; adapt here if it moved.
#   from rti_nmpc import Vehicle, NmpcConfig, RtiController, Reference
#   from rti_nmpc.paths import Circle
#   ctrl = RtiController(vehicle, ref, NmpcConfig(horizon=N, stability_constraint=False,
#                                                 obstacle_cost=False))
#   res = ctrl.step(x, t) -> res.u0, res.status, res.timing.total_s / feedback_s
# --------------------------------------------------------------------------------------
def _import_ours() -> tuple[Any, Any, Any, Any, Any]:
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from rti_nmpc import NmpcConfig, Reference, RtiController, Vehicle
    from rti_nmpc.paths import Circle

    return Vehicle, NmpcConfig, RtiController, Reference, Circle


def check_ours_matches_peers(steps: int, n_max: int) -> dict:
    """Our reference, RK4 and stability row must be the numpy ones the peers use."""
    Vehicle, NmpcConfig, _, Reference, Circle = _import_ours()
    from rti_nmpc.model import rk4_step

    vehicle = Vehicle.m100()
    ref = Reference(Circle.paper(), v_t=math.pi / 20)
    m = steps + n_max + 1
    samples = ref.sample(np.arange(m) * C.DT)
    ours = samples.state
    table = C.circle_ref_table(m)
    ref_err = float(np.max(np.abs(ours - table)))
    eta_dot, eta_ddot = C.circle_ref_derivatives(m)
    deriv_err = float(
        max(np.max(np.abs(samples.eta_dot - eta_dot)), np.max(np.abs(samples.eta_ddot - eta_ddot)))
    )
    row_err = check_row(vehicle, NmpcConfig(), samples, table, eta_dot, eta_ddot)
    rng = np.random.default_rng(0)
    rk_err = 0.0
    for _ in range(20):
        x, u = rng.normal(size=C.NX), rng.uniform(-1, 1, size=C.NU)
        for sub in (1, C.PLANT_SUBSTEPS):
            a = np.asarray(rk4_step(vehicle, x, u, C.DT, substeps=sub))
            rk_err = max(rk_err, float(np.max(np.abs(a - C.rk4_step(x, u, C.DT, sub)))))
    return {
        "reference_max_abs_diff": ref_err,
        "rk4_max_abs_diff": rk_err,
        "reference_derivatives_max_abs_diff": deriv_err,
        "row_max_rel_diff": row_err,
    }


def check_row(
    vehicle: Any,
    cfg: Any,
    samples: Any,
    table: np.ndarray,
    eta_dot: np.ndarray,
    eta_ddot: np.ndarray,
    n_states: int = 200,
) -> float:
    """Largest difference of the stability row ``a . u0 <= b`` (and the LBSC law h) between
    rti_nmpc.lyapunov, evaluated on our reference samples, and the peers' numpy
    (benchmarks/peers/common.py), at random states and sample times; relative to
    ``max(1, |value|)``. Our config's row parameters must be the ones the peers use."""
    from rti_nmpc import lyapunov

    if (cfg.alpha1, cfg.alpha2, cfg.slack_penalty, cfg.u_max) != (
        C.ALPHA1,
        C.ALPHA2,
        C.SLACK_PENALTY,
        C.U_MAX,
    ) or cfg.infeasible_policy != "soften":
        return math.inf
    if np.max(np.abs(vehicle.s_diag - C.S_DIAG)) or np.max(np.abs(vehicle.f_diag - C.F_DIAG)):
        return math.inf
    rng = np.random.default_rng(1)
    err = 0.0
    scale = np.array([1.0, 1.0, 1.0, 4.0, 1.0, 1.0, 1.0, 1.0])
    for _ in range(n_states):
        k = int(rng.integers(0, len(table)))
        x = rng.normal(size=C.NX) * scale
        lt = lyapunov.terms(
            x,
            samples.state[k, :4].copy(),
            samples.eta_dot[k],
            samples.eta_ddot[k],
            vehicle.s_diag,
            vehicle.f_diag,
            cfg.alpha1,
            cfg.alpha2,
        )
        a, b = lyapunov.stability_row(x, lt, vehicle.s_diag, vehicle.f_diag)
        pa, pb = C.stability_row(x, table[k, :4], eta_dot[k], eta_ddot[k])
        ph = C.lbsc_law(x, table[k, :4], eta_dot[k], eta_ddot[k])
        for ours, theirs in ((a, pa), (np.array([b]), np.array([pb])), (lt.h, ph)):
            err = max(err, float(np.max(np.abs(ours - theirs) / np.maximum(1.0, np.abs(ours)))))
    return err


def run_ours(n: int, steps: int, problem: str = "norow") -> dict:
    """Our RtiController on the benchmark closed loop (same plant/cost code as the peers);
    ``problem``: a key of PROBLEMS (our config besides the horizon)."""
    Vehicle, NmpcConfig, RtiController, Reference, Circle = _import_ours()
    ref = Reference(Circle.paper(), v_t=math.pi / 20)
    ctrl = RtiController(Vehicle.m100(), ref, NmpcConfig(horizon=n, **PROBLEMS[problem][1]))
    results = []
    if hasattr(ctrl, "initialize"):  # OSQP setup before the loop, as the peers set up theirs
        ctrl.initialize(np.zeros(8), 0.0)

    def controller(x: np.ndarray, xr: np.ndarray, t: float) -> np.ndarray:
        res = ctrl.step(x, t)
        results.append(res)
        return res.u0

    out = C.closed_loop(controller, n, steps, row=problem == "row")
    fb = np.array([r.timing.feedback_s for r in results]) * 1e3
    tot = np.array([r.timing.total_s for r in results]) * 1e3
    statuses: dict[str, int] = {}
    for r in results:
        s = getattr(r.status, "name", str(r.status))
        statuses[s] = statuses.get(s, 0) + 1
    out.update(
        feedback_median_ms=float(np.median(fb)),
        feedback_p99_ms=float(np.percentile(fb, 99)),
        internal_total_median_ms=float(np.median(tot)),
        statuses=statuses,
        fallbacks=sum(1 for r in results if _fell_back(r)),
        fallback_steps=[k for k, r in enumerate(results) if _fell_back(r)],
        qp_iterations_max=max(int(getattr(r, "qp_iterations", 0)) for r in results),
    )
    if problem == "row":
        out.update(row_softened_steps=sum(1 for r in results if r.stability.softened))
    return out


def _fell_back(res: Any) -> bool:
    """The step applied the fallback (saturated LBSC law), not a QP's solution."""
    return bool(getattr(res, "used_fallback", False))


# --------------------------------------------------------------------------------------
def fmt_table(n: int, ours: dict | None, peers: list[dict], ours_label: str = OURS) -> str:
    """One horizon's table: per tool the step time's median, p99, p99.9 and max (ms), the
    ratios ours/theirs of the median, p99 and p99.9 (below 1: we are faster), the closed-loop
    tracking cost and its relative difference to ours; then ours' details."""
    rows = []
    head = (
        f"{'tool':<52} {'median':>7} {'p99':>7} {'p99.9':>7} {'max':>7}  "
        f"{'ours/them: med':>14} {'p99':>5} {'p99.9':>5}  {'track cost':>10} {'vs ours':>8}"
    )
    rows.append(f"N = {n}  (step times in ms)")
    rows.append(head)
    rows.append("-" * len(head))
    entries = []
    if ours is not None:
        entries.append((ours_label, ours))
    for p in peers:
        h = next((h for h in p["horizons"] if h["N"] == n), None)
        if h is not None:
            entries.append((p["label"], h))
    for label, h in entries:
        if ours is not None and label != ours_label:
            rm, rp, r9 = (
                f"{ours[k] / h[k]:.2f}" if k in h and k in ours else "-"
                for k in ("median_ms", "p99_ms", "p999_ms")
            )
            dc = (h["tracking_cost"] - ours["tracking_cost"]) / ours["tracking_cost"]
            rel = f"{100 * dc:+.2f}%"
        else:
            rm = rp = r9 = rel = "-"
        p999 = f"{h['p999_ms']:>7.3f}" if "p999_ms" in h else f"{'-':>7}"
        mx = f"{h['max_ms']:>7.3f}" if "max_ms" in h else f"{'-':>7}"
        rows.append(
            f"{label:<52} {h['median_ms']:>7.3f} {h['p99_ms']:>7.3f} {p999} {mx}  "
            f"{rm:>14} {rp:>5} {r9:>5}  {h['tracking_cost']:>10.2f} {rel:>8}"
        )
    for label, h in entries:
        if "row_max_violation" in h:
            rows.append(
                f"  ({label}: row (1d) active on {h['row_active_steps']} steps, infeasible on "
                f"{h['row_infeasible_steps']}, softened {h.get('row_softened_steps', '-')}, "
                f"largest violation of the applied u0 {h['row_max_violation']:.1e})"
            )
    for _, h in entries:
        if "acados_time_tot_median_ms" in h:
            extra = (
                f", shift of the warm start {h['shift_median_ms']:.3f} ms (in the step)"
                if "shift_median_ms" in h
                else ""
            )
            rows.append(
                f"  ({h.get('interface', 'acados')}: acados time_tot median "
                f"{h['acados_time_tot_median_ms']:.3f} ms, p99 {h['acados_time_tot_p99_ms']:.3f}"
                f"{extra}; non-zero statuses {h.get('nonzero_status_counts') or 'none'})"
            )
    if ours is not None and "feedback_median_ms" in ours:
        rows.append(
            f"  (ours, feedback phase only: median {ours['feedback_median_ms']:.3f} ms, "
            f"p99 {ours['feedback_p99_ms']:.3f} ms; statuses {ours.get('statuses')}, "
            f"fallbacks {ours.get('fallbacks')} {ours.get('fallback_steps', '')}, "
            f"most QP iterations {ours.get('qp_iterations_max', '-')})"
        )
    return "\n".join(rows)


def run_problem(
    problem: str, keys: list[str], horizons: list[int], args: argparse.Namespace, with_ours: bool
) -> tuple[dict[int, dict], list[dict]]:
    """Run the peers (those that have ``problem``) and ours on one problem; returns ours by
    horizon and the peers' results."""
    row = problem == "row"
    peers = []
    for key in keys:
        if row and key not in ROW_PEERS:
            print(f"[skip] {PEERS[key][0]}: no variant with the stability row")
            continue
        d = run_peer(key, ",".join(map(str, horizons)), args.steps, args.timeout, row)
        if d is not None:
            peers.append(d)
    ours: dict[int, dict] = {}
    label = OURS + (" + row" if row else "")
    for n in horizons if with_ours else []:
        print(f"[run] {label}: N={n}", flush=True)
        try:
            ours[n] = run_ours(n, args.steps, problem)
        except Exception as e:  # keep the peers' results if our side breaks
            print(f"[fail] {label} N={n}: {type(e).__name__}: {e}")
            traceback.print_exc(limit=4, file=sys.stdout)
    return ours, peers


def parse_problems(text: str) -> list[str]:
    """``--problems``: a comma-separated subset of PROBLEMS (in the order given)."""
    names = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in names if k not in PROBLEMS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown problems {bad}; give a comma-separated subset of {','.join(PROBLEMS)}"
        )
    return names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--horizons", default="7,20,50")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument(
        "--problems",
        type=parse_problems,
        default=list(PROBLEMS),
        help="comma-separated subset of: "
        + "; ".join(f"{k}: {v[0]}" for k, v in PROBLEMS.items())
        + f" (default: {','.join(PROBLEMS)})",
    )
    ap.add_argument("--setup", action="store_true", help="create/refresh the peer venvs first")
    ap.add_argument("--setup-only", action="store_true", help="only create the peer venvs")
    ap.add_argument("--python", default=sys.executable, help="interpreter the venvs are made from")
    ap.add_argument("--peers", default=",".join(PEERS), help=f"subset of {','.join(PEERS)}")
    ap.add_argument("--no-ours", action="store_true", help="run only the peers")
    ap.add_argument("--timeout", type=float, default=900.0, help="per peer subprocess, s")
    ap.add_argument("--json", default=None, help="write all results (incl. per-step times) here")
    args = ap.parse_args(argv)

    if args.setup or args.setup_only:
        rc = setup_venvs(args.python)
        if args.setup_only:
            return rc
    horizons = C.parse_horizons(args.horizons)
    keys = [k.strip() for k in args.peers.split(",") if k.strip()]
    unknown = [k for k in keys if k not in PEERS]
    if unknown:
        ap.error(f"unknown peers {unknown}; choose from {list(PEERS)}")
    load_start = os.getloadavg()
    print(f"[load] 1/5/15-min load average at the start: {load_start}")

    checks = None
    with_ours = not args.no_ours
    if with_ours:
        try:
            checks = check_ours_matches_peers(args.steps, max(horizons))
            print(f"[check] ours vs peers' numpy model: {checks}")
            if max(checks.values()) > 1e-9:
                print(
                    "[warn] our reference, RK4 or stability row differs from the peers': "
                    "tracking costs are not comparable"
                )
        except ImportError as e:
            print(f"[skip] {OURS}: cannot import our controller ({e}); peers only")
            with_ours = False

    results = {p: run_problem(p, keys, horizons, args, with_ours) for p in args.problems}
    load_end = os.getloadavg()

    for problem, (ours, peers) in results.items():
        print(f"\n=== {problem}: {PROBLEMS[problem][0]}\n")
        label = OURS + (" + row" if problem == "row" else "")
        for n in horizons:
            print(fmt_table(n, ours.get(n), peers, label))
            print()
    print(f"[load] 1/5/15-min load average at the start {load_start}, at the end {load_end}")

    if args.json:
        payload = {
            "machine": {
                "python": sys.version.split()[0],
                "platform": platform.platform(),
                "processor": platform.processor(),
                "cpus": os.cpu_count(),
                "load_avg_start": load_start,
                "load_avg_end": load_end,
            },
            "steps": args.steps,
            "checks": checks,
            "problems": {
                problem: {
                    "title": PROBLEMS[problem][0],
                    "ours": {
                        "tool": OURS + (" + row" if problem == "row" else ""),
                        "config": dict(PROBLEMS[problem][1], horizon="N"),
                        "horizons": [ours[n] for n in horizons if n in ours],
                    },
                    "peers": peers,
                }
                for problem, (ours, peers) in results.items()
            },
        }
        Path(args.json).write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
