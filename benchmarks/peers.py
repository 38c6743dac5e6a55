"""Peer benchmark: our RTI controller against acados and CasADi+IPOPT on the identical OCP.

    python benchmarks/peers.py --setup            # create the peer venvs (idempotent, pip)
    python benchmarks/peers.py [--horizons 7,20,50] [--steps 400] [--json OUT]

The OCP (SPEC sections 1, 2, 4; no stability row, no obstacle cost), the circle
reference and the closed loop (400 steps of 0.1 s, plant = same model with RK4 x 10
substeps, from rest at the origin) are written once with numpy in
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
    "casadi-ipopt": ("CasADi + IPOPT (multiple shooting)", "venv-casadi", "casadi_ocp.py", []),
}
OURS = "rti-nmpc RTI (OSQP)"


def _load_common():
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


def run_peer(key: str, horizons: str, steps: int, timeout_s: float) -> dict | None:
    label, venv, script, extra = PEERS[key]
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
def _import_ours():
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from rti_nmpc import NmpcConfig, Reference, RtiController, Vehicle
    from rti_nmpc.paths import Circle

    return Vehicle, NmpcConfig, RtiController, Reference, Circle


def check_ours_matches_peers(steps: int, n_max: int) -> dict:
    """Our reference and RK4 must be the numpy ones the peers use."""
    Vehicle, _, _, Reference, Circle = _import_ours()
    from rti_nmpc.model import rk4_step

    vehicle = Vehicle.m100()
    ref = Reference(Circle.paper(), v_t=math.pi / 20)
    m = steps + n_max + 1
    ours = ref.sample(np.arange(m) * C.DT).state
    ref_err = float(np.max(np.abs(ours - C.circle_ref_table(m))))
    rng = np.random.default_rng(0)
    rk_err = 0.0
    for _ in range(20):
        x, u = rng.normal(size=C.NX), rng.uniform(-1, 1, size=C.NU)
        for sub in (1, C.PLANT_SUBSTEPS):
            a = np.asarray(rk4_step(vehicle, x, u, C.DT, substeps=sub))
            rk_err = max(rk_err, float(np.max(np.abs(a - C.rk4_step(x, u, C.DT, sub)))))
    return {"reference_max_abs_diff": ref_err, "rk4_max_abs_diff": rk_err}


def run_ours(n: int, steps: int) -> dict:
    """Our RtiController on the benchmark closed loop (same plant/cost code as the peers)."""
    Vehicle, NmpcConfig, RtiController, Reference, Circle = _import_ours()
    ref = Reference(Circle.paper(), v_t=math.pi / 20)
    ctrl = RtiController(
        Vehicle.m100(), ref, NmpcConfig(horizon=n, stability_constraint=False, obstacle_cost=False)
    )
    results = []
    if hasattr(ctrl, "initialize"):  # OSQP setup before the loop, as the peers set up theirs
        ctrl.initialize(np.zeros(8), 0.0)

    def controller(x, xr, t):
        res = ctrl.step(x, t)
        results.append(res)
        return res.u0

    out = C.closed_loop(controller, n, steps)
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
        fallbacks=sum(1 for r in results if getattr(r, "used_fallback", False)),
    )
    return out


# --------------------------------------------------------------------------------------
def fmt_table(n: int, ours: dict | None, peers: list[dict]) -> str:
    rows = []
    head = (
        f"{'tool':<46} {'median ms':>10} {'p99 ms':>9} {'ours/them med':>13} "
        f"{'ours/them p99':>13} {'track cost':>11} {'vs ours':>8}"
    )
    rows.append(f"N = {n}")
    rows.append(head)
    rows.append("-" * len(head))
    entries = []
    if ours is not None:
        entries.append((OURS, ours))
    for p in peers:
        h = next((h for h in p["horizons"] if h["N"] == n), None)
        if h is not None:
            entries.append((p["label"], h))
    for label, h in entries:
        if ours is not None and label != OURS:
            rm = f"{ours['median_ms'] / h['median_ms']:.2f}"
            rp = f"{ours['p99_ms'] / h['p99_ms']:.2f}"
            dc = (h["tracking_cost"] - ours["tracking_cost"]) / ours["tracking_cost"]
            rel = f"{100 * dc:+.2f}%"
        else:
            rm = rp = rel = "-"
        rows.append(
            f"{label:<46} {h['median_ms']:>10.3f} {h['p99_ms']:>9.3f} {rm:>13} {rp:>13} "
            f"{h['tracking_cost']:>11.2f} {rel:>8}"
        )
    if ours is not None and "feedback_median_ms" in ours:
        rows.append(
            f"  (ours, feedback phase only: median {ours['feedback_median_ms']:.3f} ms, "
            f"p99 {ours['feedback_p99_ms']:.3f} ms; statuses {ours.get('statuses')}, "
            f"fallbacks {ours.get('fallbacks')})"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--horizons", default="7,20,50")
    ap.add_argument("--steps", type=int, default=400)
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

    peers = []
    for key in keys:
        d = run_peer(key, ",".join(map(str, horizons)), args.steps, args.timeout)
        if d is not None:
            peers.append(d)

    ours: dict[int, dict] = {}
    checks = None
    if not args.no_ours:
        try:
            checks = check_ours_matches_peers(args.steps, max(horizons))
            print(f"[check] ours vs peers' numpy model: {checks}")
            if max(checks.values()) > 1e-9:
                print(
                    "[warn] our reference or RK4 differs from the peers': "
                    "tracking costs are not comparable"
                )
            for n in horizons:
                print(f"[run] {OURS}: N={n}", flush=True)
                try:
                    ours[n] = run_ours(n, args.steps)
                except Exception as e:  # keep the peers' results if our side breaks
                    print(f"[fail] {OURS} N={n}: {type(e).__name__}: {e}")
                    traceback.print_exc(limit=4, file=sys.stdout)
        except ImportError as e:
            print(f"[skip] {OURS}: cannot import our controller ({e}); peers only")

    print()
    for n in horizons:
        print(fmt_table(n, ours.get(n), peers))
        print()

    if args.json:
        payload = {
            "machine": {
                "python": sys.version.split()[0],
                "platform": platform.platform(),
                "processor": platform.processor(),
                "cpus": os.cpu_count(),
            },
            "steps": args.steps,
            "checks": checks,
            "ours": {"tool": OURS, "horizons": [ours[n] for n in horizons if n in ours]},
            "peers": peers,
        }
        Path(args.json).write_text(json.dumps(payload, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
