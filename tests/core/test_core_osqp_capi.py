"""OSQP's C API path (rti_nmpc.osqp_capi, issue 13): ``CSolver`` against the ``osqp`` Python
interface (the same C code: equal to the last bits), the ``SolverHandle`` views of OSQP's
memory, the layout check and the fallback to ``osqp.OSQP``, closed loops with the C API, with
it off and with the numpy kernels, C error codes, memory, and rho put back at every
preparation."""

from __future__ import annotations

import gc
import math
import sys
import types
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from numpy.typing import NDArray

from rti_nmpc import (
    NmpcConfig,
    OsqpSettings,
    Reference,
    RtiController,
    Status,
    Vehicle,
    capi_kernels,
    kernels,
    load_vehicle,
    osqp_capi,
)
from rti_nmpc.model import rk4_step
from rti_nmpc.osqp_capi import CApiError, CSolver
from rti_nmpc.paths import Circle
from rti_nmpc.qp import QpSolution, ShootingQp

Array = NDArray[np.float64]
needs_capi = pytest.mark.skipif(
    not osqp_capi.available(), reason=f"OSQP's C API is not usable: {osqp_capi.layout_problem()}"
)
needs_numba = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba is not installed")
needs_capi_kernels = pytest.mark.skipif(
    not capi_kernels.CAPI, reason="the compiled kernels cannot call OSQP's C API here"
)

VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
INF = 1e30  # OSQP_INFTY
#: the closed loops run without OSQP's wall-clock cap (20 ms by default): on a loaded machine
#: the cap could stop a solve of one run early and not the same solve of the other
NO_TIME_LIMIT = OsqpSettings(time_limit_s=0.0, max_iter=400, stage_iterations=0)
#: settings for CSolver vs osqp.OSQP (keyword arguments as for ``osqp.OSQP.setup``)
SETTINGS: list[dict[str, Any]] = [
    {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 4000, "time_limit": 1e10},
    {
        "eps_abs": 1e-5,
        "eps_rel": 1e-5,
        "rho": 0.3,
        "alpha": 1.2,
        "scaling": 0,
        "adaptive_rho_interval": 10,
        "polishing": True,
        "check_termination": 5,
        "time_limit": 1e10,
    },
]


# ---- random sparse convex QPs -----------------------------------------------------------------
def random_qp(seed: int, n: int = 14, m_eq: int = 4, m_in: int = 10) -> dict[str, Any]:
    """A feasible sparse convex QP: ``P`` upper triangular CSC (positive definite), ``m_eq``
    equality rows and ``m_in`` inequality rows, one row without a lower and one without an
    upper bound (+-1e30)."""
    rng = np.random.default_rng(seed)
    g = sp.random(n, n, density=0.3, random_state=rng)
    p = sp.triu(g @ g.T + 0.5 * sp.eye(n), format="csc")
    p.sort_indices()
    a = sp.random(m_eq + m_in, n, density=0.35, random_state=rng, format="csc")
    a = (a + sp.eye(m_eq + m_in, n, format="csc")).tocsc()  # (no empty row)
    a.sort_indices()
    ax = a @ rng.normal(size=n)
    lo = np.r_[ax[:m_eq], ax[m_eq:] - rng.uniform(0.0, 1.0, m_in)]
    hi = np.r_[ax[:m_eq], ax[m_eq:] + rng.uniform(0.0, 1.0, m_in)]
    lo[m_eq] = -INF
    hi[m_eq + 1] = INF
    return {"P": p, "q": rng.normal(size=n), "A": a, "l": lo, "u": hi}


def both(qp: dict[str, Any], settings: dict[str, Any]) -> tuple[osqp.OSQP, CSolver]:
    """The same QP set up through the ``osqp`` Python interface and through :class:`CSolver`."""
    py = osqp.OSQP()
    py.setup(qp["P"], qp["q"], qp["A"], qp["l"], qp["u"], verbose=False, **settings)
    c = CSolver(qp["P"], qp["q"], qp["A"], qp["l"], qp["u"], settings)
    return py, c


def assert_same_solve(py: osqp.OSQP, c: CSolver) -> Any:
    """Solve both; the same status, iterations, residual, solution and rho. Returns the
    Python interface's result."""
    res = py.solve(raise_error=False)
    c.solve()
    info = c.info
    assert (info.status_val, info.iter) == (res.info.status_val, res.info.iter)
    assert info.prim_res == pytest.approx(res.info.prim_res, rel=1e-12, abs=1e-300)
    sol = c.solution
    np.testing.assert_allclose(sol.x, res.x, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(sol.y, res.y, rtol=0.0, atol=1e-12)
    assert c.get_settings().rho == pytest.approx(py._solver.get_settings().rho, rel=1e-14)
    return res


@needs_capi
@pytest.mark.parametrize("settings", SETTINGS, ids=["adaptive", "fixed-scaling-polish"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_csolver_solves_as_the_python_interface(seed: int, settings: dict[str, Any]) -> None:
    qp = random_qp(seed)
    py, c = both(qp, settings)
    res = assert_same_solve(py, c)
    assert res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
    assert res.info.iter > 0
    rng = np.random.default_rng(100 + seed)
    # new vectors (all three, then only the bounds: None leaves a vector)
    q2 = qp["q"] + rng.normal(scale=0.3, size=qp["q"].size)
    shift = qp["A"] @ rng.normal(scale=0.1, size=qp["q"].size)
    lo2 = np.where(qp["l"] > -INF, qp["l"] + shift, -INF)
    hi2 = np.where(qp["u"] < INF, qp["u"] + shift, INF)
    py.update(q=q2, l=lo2, u=hi2)
    c.update_data_vec(q=q2, l=lo2, u=hi2)
    assert_same_solve(py, c)
    py.update(l=qp["l"], u=qp["u"])
    c.update_data_vec(q=None, l=qp["l"], u=qp["u"])
    assert_same_solve(py, c)
    # new matrix values (same pattern; P stays positive definite)
    px2 = qp["P"].data * 1.5
    ax2 = qp["A"].data * (1.0 + rng.uniform(-0.2, 0.2, qp["A"].nnz))
    py.update(Px=px2, Ax=ax2)
    c.update_data_mat(P_x=px2, P_i=None, A_x=ax2, A_i=None)
    assert_same_solve(py, c)
    py.update(Ax=qp["A"].data)
    c.update_data_mat(P_x=None, P_i=None, A_x=qp["A"].data, A_i=None)
    assert_same_solve(py, c)
    # a warm start from elsewhere, and another rho
    x_ws = rng.normal(size=qp["q"].size)
    y_ws = rng.normal(size=qp["l"].size)
    py.warm_start(x=x_ws, y=y_ws)
    c.warm_start(x_ws, y_ws)
    assert_same_solve(py, c)
    py.update_settings(rho=0.7)
    c.update_rho(0.7)
    assert c.get_settings().rho == 0.7
    assert_same_solve(py, c)


@needs_capi
def test_csolver_reports_infeasibility_and_the_cap_as_the_python_interface() -> None:
    qp = random_qp(5)
    hi = qp["u"].copy()
    lo = qp["l"].copy()
    lo[0], hi[0] = 1.0, 1.0
    a = sp.vstack([qp["A"], qp["A"][0]]).tocsc()  # row 0 twice, at 1 and at 2: infeasible
    a.sort_indices()
    bad = {**qp, "A": a, "l": np.r_[lo, 2.0], "u": np.r_[hi, 2.0]}
    py, c = both(bad, SETTINGS[0])
    res = assert_same_solve(py, c)
    assert res.info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE
    py, c = both(qp, {"max_iter": 5, "check_termination": 1, "time_limit": 1e10})
    res = assert_same_solve(py, c)
    assert res.info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED
    assert c.info.iter == 5


@needs_capi
def test_csolver_solution_and_info_are_copies_of_the_last_solve() -> None:
    qp = random_qp(3)
    _, c = both(qp, SETTINGS[0])
    c.solve()
    sol, info = c.solution, c.info
    x_first = sol.x.copy()
    sol.x[:] = 123.0  # a copy: OSQP's memory is not written
    np.testing.assert_array_equal(c.solution.x, x_first)
    c.update_data_vec(q=-qp["q"], l=None, u=None)
    c.solve()
    np.testing.assert_array_equal(sol.x, 123.0)  # the earlier copy did not follow
    assert not np.allclose(c.solution.x, x_first)
    assert isinstance(info.status_val, int) and isinstance(info.iter, int)


# ---- the SolverHandle views -------------------------------------------------------------------
@needs_capi
def test_solver_handle_reads_what_osqp_wrote() -> None:
    qp = random_qp(7)
    settings = {**SETTINGS[0], "rho": 0.05}
    py, c = both(qp, settings)
    h = c.handle
    assert h.address == c.address != 0
    assert h.rho0 == 0.05 and h.rho[0] == 0.05
    assert (h.x.shape, h.y.shape) == ((qp["q"].size,), (qp["l"].size,))

    def check(res: Any) -> None:
        assert int(h.info_i[0]) == res.info.status_val
        assert int(h.info_i[1]) == res.info.iter
        assert float(h.info_f[0]) == pytest.approx(res.info.prim_res, rel=1e-12, abs=1e-300)
        np.testing.assert_allclose(h.x, res.x, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(h.y, res.y, rtol=0.0, atol=1e-12)
        assert float(h.rho[0]) == py._solver.get_settings().rho

    check(assert_same_solve(py, c))
    # the same views follow the next solves, and a capped solve's status
    q2 = 3.0 * qp["q"]
    py.update(q=q2)
    c.update_data_vec(q=q2, l=None, u=None)
    check(assert_same_solve(py, c))
    py.update_settings(rho=2.0)
    c.update_rho(2.0)
    assert h.rho[0] == 2.0 and h.rho0 == 0.05  # rho0: the configured value, kept
    cap = CSolver(qp["P"], q2, qp["A"], qp["l"], qp["u"], {**settings, "max_iter": 3})
    cap.solve()
    assert int(cap.handle.info_i[0]) == osqp.SolverStatus.OSQP_MAX_ITER_REACHED
    assert int(cap.handle.info_i[1]) == 3
    check(assert_same_solve(py, c))


# ---- the layout check and the fallback to osqp.OSQP --------------------------------------------
@pytest.fixture
def patch_capi(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[str, Any], None]]:
    """``patch(name, value)``: set ``osqp_capi.<name>`` for this test, seen by
    ``layout_problem`` (its cache is cleared after each change, and after the undo)."""

    def patch(name: str, value: Any) -> None:
        monkeypatch.setattr(osqp_capi, name, value)
        osqp_capi.layout_problem.cache_clear()

    yield patch
    monkeypatch.undo()
    osqp_capi.layout_problem.cache_clear()


def fake_extension(**changes: Any) -> types.SimpleNamespace:
    """The osqp extension as ``layout_problem`` reads it, with its default settings changed
    (``changes``: field -> value) and its build flags ``OSQP_USE_LONG`` / ``OSQP_USE_FLOAT``
    (0 unless given)."""
    ext = osqp_capi._ext
    assert ext is not None
    changes = dict(changes)  # (the parameter's dict stays as it is)
    flags = {k: changes.pop(k, 0) for k in ("OSQP_USE_LONG", "OSQP_USE_FLOAT")}

    def defaults(s: Any) -> None:
        ext.osqp_set_default_settings(s)
        for k, v in changes.items():
            setattr(s, k, v)

    return types.SimpleNamespace(
        OSQPSettings=ext.OSQPSettings, osqp_set_default_settings=defaults, **flags
    )


@needs_capi
def test_layout_fits_this_osqp_build() -> None:
    osqp_capi.layout_problem.cache_clear()
    assert osqp_capi.layout_problem() is None
    assert osqp_capi.available()
    assert osqp_capi.library_path() == osqp.ext_builtin.__file__


@needs_capi
@pytest.mark.parametrize(
    "changes,expected",
    [
        ({"rho": 0.2}, "OSQPSettings.rho reads 0.1"),
        ({"max_iter": 123}, "OSQPSettings.max_iter reads 4000"),
        ({"polish_refine_iter": 7}, "OSQPSettings.polish_refine_iter"),
        ({"OSQP_USE_LONG": 1}, "long integers"),
        ({"OSQP_USE_FLOAT": 1}, "single floats"),
    ],
)
def test_a_wrong_layout_is_detected(
    patch_capi: Callable[[str, Any], None], changes: dict[str, Any], expected: str
) -> None:
    patch_capi("_ext", fake_extension(**changes))
    problem = osqp_capi.layout_problem()
    assert problem is not None and expected in problem
    assert not osqp_capi.available()
    qp = random_qp(0)
    with pytest.raises(CApiError, match="not usable here"):
        CSolver(qp["P"], qp["q"], qp["A"], qp["l"], qp["u"], {})


@needs_capi
def test_missing_symbols_are_detected(patch_capi: Callable[[str, Any], None]) -> None:
    patch_capi("_lib", lambda: None)
    problem = osqp_capi.layout_problem()
    assert problem is not None and "not available" in problem
    assert not osqp_capi.available()


@needs_numba
@needs_capi_kernels
def test_with_a_wrong_layout_the_controller_falls_back_to_the_python_interface(
    patch_capi: Callable[[str, Any], None],
) -> None:
    with_capi = run_mode("capi", horizon=7, stability_constraint=True)
    patch_capi("_ext", fake_extension(rho=0.2))
    ctrl = make_controller("capi", horizon=7, stability_constraint=True)
    assert ctrl.qp.use_capi  # asked for ...
    without = closed_loop(ctrl)
    assert ctrl.qp.capi is None  # ... but not available
    assert isinstance(ctrl.qp._solver, osqp.OSQP)
    assert without.fused_solves > 50
    assert without.statuses.count(Status.SOLVED) > 50
    with_capi.assert_same(without, atol=0.0)


# ---- closed loops: the C API, the extension object, the numpy kernels --------------------------
class Loop:
    """One closed loop's commands, statuses and QP iterations, and how often the QP was solved
    from Python (the C API path solves in compiled code: neither count)."""

    def __init__(self) -> None:
        self.u: list[Array] = []
        self.statuses: list[Status] = []
        self.iterations: list[int] = []
        self.fused_solves = 0  # ShootingQp.solve_fused calls (the extension object's path)
        self.generic_solves = 0  # ShootingQp.solve_feedback calls (numpy path, fallbacks)

    def assert_same(self, other: Loop, atol: float) -> None:
        np.testing.assert_allclose(np.array(other.u), np.array(self.u), rtol=0.0, atol=atol)
        assert other.statuses == self.statuses
        assert other.iterations == self.iterations


def make_controller(mode: str, vehicle: Vehicle = VEH, **config: Any) -> RtiController:
    """The RTI controller with OSQP's C API (``"capi"``, the default with numba), with it off
    (``"extension"``: the compiled kernels and the osqp extension object) or with the numpy
    kernels (``"numpy"``)."""
    config.setdefault("inexact_prim_res", 0.0)
    cfg = NmpcConfig(kernels="numpy" if mode == "numpy" else "numba", osqp=NO_TIME_LIMIT, **config)
    ctrl = RtiController(vehicle, REF, cfg)
    if mode == "extension":
        ctrl.qp.use_capi = False
    else:
        assert ctrl.qp.use_capi == (mode == "capi")
    return ctrl


def closed_loop(
    ctrl: RtiController,
    steps: int = 60,
    plant: Vehicle | None = None,
    delay_steps: int = 0,
    wind_m_s: Array | None = None,
    check: Callable[[RtiController, int], None] | None = None,
) -> Loop:
    """Fly ``ctrl`` on the circle from rest for ``steps`` samples of 0.1 s (as in
    tests/core/test_core_kernels.py): the plant ``plant`` (the model's vehicle with a 1.3 gain
    error by default) applies each command ``delay_steps`` samples late and drifts by
    ``0.1 * wind_m_s`` per sample."""
    loop = Loop()
    fused, generic = ShootingQp.solve_fused, ShootingQp.solve_feedback

    def counted_fused(qp: ShootingQp) -> QpSolution:
        loop.fused_solves += 1
        return fused(qp)

    def counted_generic(qp: ShootingQp, x0: Array, row_hi: float, slack_hi: float) -> QpSolution:
        loop.generic_solves += 1
        return generic(qp, x0, row_hi, slack_hi)

    real = plant if plant is not None else ctrl.vehicle.with_gain_error(1.3)
    drift = np.zeros(8) if wind_m_s is None else 0.1 * wind_m_s
    x = np.zeros(8)
    ctrl.initialize(x, 0.0)
    sent = [np.zeros(4)] * delay_steps
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(ShootingQp, "solve_fused", counted_fused)
        mp.setattr(ShootingQp, "solve_feedback", counted_generic)
        for i in range(steps):
            res = ctrl.step(x, 0.1 * i)
            loop.u.append(res.u0)
            loop.statuses.append(res.status)
            loop.iterations.append(res.qp_iterations)
            if check is not None:
                check(ctrl, i)
            sent.append(res.u0)
            x = rk4_step(real, x, sent[-1 - delay_steps], 0.1, 5) + drift
    return loop


def run_mode(mode: str, vehicle: Vehicle = VEH, **kwargs: Any) -> Loop:
    """:func:`closed_loop` of :func:`make_controller` (``kwargs``: the loop's ``plant`` /
    ``delay_steps`` / ``wind_m_s`` / ``steps``; the rest goes to ``NmpcConfig``)."""
    loop_args = {
        k: kwargs.pop(k) for k in ("plant", "delay_steps", "wind_m_s", "steps") if k in kwargs
    }
    ctrl = make_controller(mode, vehicle, **kwargs)
    loop = closed_loop(ctrl, **loop_args)
    assert (ctrl.qp.capi is not None) == (mode == "capi")
    return loop


def assert_three_paths_agree(vehicle: Vehicle = VEH, **kwargs: Any) -> Loop:
    """The C API, the extension object and the numpy kernels: the same closed loop (the first
    two to the last bit, the numpy kernels to ~1e-9: rounding). Returns the C API's loop."""
    capi = run_mode("capi", vehicle, **dict(kwargs))
    ext = run_mode("extension", vehicle, **dict(kwargs))
    ref = run_mode("numpy", vehicle, **dict(kwargs))
    steps = len(capi.u)
    # each took its path (a fallback step goes through the generic code)
    assert capi.fused_solves == 0 and capi.generic_solves <= 5
    assert ext.fused_solves >= steps - 5 and ext.generic_solves <= 5
    assert ref.fused_solves == 0 and ref.generic_solves >= steps
    capi.assert_same(ext, atol=0.0)  # the same C code on the same numbers
    capi.assert_same(ref, atol=1e-8)  # (the estimator's loop: 1.1e-9 once)
    assert capi.statuses.count(Status.SOLVED) >= steps - 5
    return capi


@needs_numba
@needs_capi_kernels
@pytest.mark.parametrize("row", [True, False], ids=["row", "no-row"])
@pytest.mark.parametrize("horizon", [7, 20])
def test_closed_loop_is_the_same_with_and_without_the_c_api(horizon: int, row: bool) -> None:
    loop = assert_three_paths_agree(horizon=horizon, stability_constraint=row)
    if row or horizon == 20:  # (the saturated start-up is in these 60 steps)
        assert max(loop.iterations) > 100


@needs_numba
@needs_capi_kernels
def test_closed_loop_with_a_dead_time_is_the_same_with_and_without_the_c_api() -> None:
    veh = load_vehicle("arducopter-sitl")
    assert_three_paths_agree(veh, dead_time=0.2, delay_steps=2, plant=veh.with_gain_error(1.2))


@needs_numba
@needs_capi_kernels
def test_closed_loop_with_the_estimator_is_the_same_with_and_without_the_c_api() -> None:
    wind = np.array([0.0, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert_three_paths_agree(disturbance="velocity", wind_m_s=wind)


# ---- C error codes ------------------------------------------------------------------------------
@needs_capi
def test_a_c_error_code_raises_naming_the_call() -> None:
    qp = random_qp(4)
    c = CSolver(qp["P"], qp["q"], qp["A"], qp["l"], qp["u"], {})
    nnz_a, nnz_p = qp["A"].nnz, qp["P"].nnz
    # wrong sizes are refused before the call (OSQP would read past a short array: a
    # zero-length one means "all values" to it), naming the call and the size
    for px, ax in ((None, nnz_a + 1), (None, nnz_a - 1), (None, 0), (nnz_p - 1, None)):
        with pytest.raises(CApiError, match=r"update_data_mat: expected \d+ values"):
            c.update_data_mat(
                P_x=None if px is None else np.ones(px),
                P_i=None,
                A_x=None if ax is None else np.ones(ax),
                A_i=None,
            )
    with pytest.raises(CApiError, match=r"update_data_vec: expected \d+ values"):
        c.update_data_vec(q=np.zeros(30)[:3])
    # a strided vector is read as its values, not as the memory under it
    c.update_data_vec(q=np.repeat(qp["q"], 2)[::2])
    with pytest.raises(CApiError, match="setting 'rho': 'x' is not a number"):
        CSolver(qp["P"], qp["q"], qp["A"], qp["l"], qp["u"], {"rho": "x"})
    # a code OSQP itself returns
    with pytest.raises(CApiError, match="update_rho failed"):
        c.update_rho(-1.0)
    # the solver is still usable and solves the original problem
    py, _ = both(qp, {})
    c.solve()
    res = py.solve(raise_error=False)
    assert c.info.iter == res.info.iter
    np.testing.assert_allclose(c.solution.x, res.x, rtol=0.0, atol=1e-12)


@needs_capi
def test_a_bad_setup_raises_naming_the_setting_or_the_call() -> None:
    qp = random_qp(4)
    args = (qp["P"], qp["q"], qp["A"], qp["l"], qp["u"])
    with pytest.raises(CApiError, match="unknown OSQP setting 'rhoo'"):
        CSolver(*args, {"rhoo": 0.1})
    with pytest.raises(CApiError, match="setup failed with error code"):
        CSolver(qp["P"], qp["q"], qp["A"], qp["u"] + 1.0, qp["u"], {})  # l > u


# ---- memory -------------------------------------------------------------------------------------
def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096  # (resident pages; 4 KiB on Linux x86-64)


@needs_capi
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm")
def test_dropped_solvers_are_freed() -> None:
    # 200 solvers of 200 variables: leaked (no osqp_cleanup), they would hold ~50 MB
    n = 200
    rng = np.random.default_rng(0)
    g = sp.random(n, n, density=0.02, random_state=rng)
    p = sp.triu(g + g.T + n * sp.eye(n), format="csc")
    a = sp.vstack([sp.eye(n), sp.random(50, n, density=0.05, random_state=rng)]).tocsc()
    q, lo, hi = rng.normal(size=n), -np.ones(a.shape[0]), np.ones(a.shape[0])
    for _ in range(20):  # (the allocator's own growth first)
        CSolver(p, q, a, lo, hi, {}).solve()
    gc.collect()
    before = _rss_bytes()
    for _ in range(200):
        c = CSolver(p, q, a, lo, hi, {})
        finalizer = c._finalizer
        del c
        assert not finalizer.alive  # osqp_cleanup ran when the last reference went
    gc.collect()
    assert _rss_bytes() - before < 8e6


# ---- rho back at settings.rho at every preparation ----------------------------------------------
def current_rho(ctrl: RtiController) -> float:
    """OSQP's rho now (through the C API's view, or the extension object)."""
    if ctrl.qp.capi is not None:
        return float(ctrl.qp.capi.rho[0])
    return float(ctrl.qp._raw.get_settings().rho)


@needs_numba
@pytest.mark.parametrize("row", [False, True], ids=["no-row", "row"])
@pytest.mark.parametrize("mode", ["capi", "extension", "numpy"])
def test_every_preparation_puts_rho_back(mode: str, row: bool) -> None:
    if mode == "capi" and not capi_kernels.CAPI:
        pytest.skip("the compiled kernels cannot call OSQP's C API here")
    ctrl = make_controller(mode, horizon=20, stability_constraint=row)
    rho0 = ctrl.config.osqp.rho
    adapted: list[float] = []  # rho before each preparation (as the last solve left it)
    after_prepare: list[float] = []
    iterations: list[int] = []
    x = np.zeros(8)
    ctrl.initialize(x, 0.0)
    ctrl._cold_start_qp()  # (initialize solved the first QP, the start-up's hardest: undo)
    for i in range(121):
        t = 0.1 * i
        if i:
            adapted.append(current_rho(ctrl))
        ctrl.prepare(t)
        after_prepare.append(current_rho(ctrl))
        res = ctrl.feedback(x, t)
        assert res.status.ok
        iterations.append(res.qp_iterations)
        x = rk4_step(VEH, x, res.u0, 0.1, 5)
    assert (ctrl.qp.capi is not None) == (mode == "capi")
    # the saturated start-up's solves adapted rho far from 0.1 ...
    assert iterations[0] > 100 and max(adapted[:3]) > 10 * rho0
    # ... and each preparation put it back
    assert after_prepare == [rho0] * 121
    # with rho left where the start-up put it, the median here is 21 without the row (9 with)
    assert np.median(iterations[20:121]) <= 9
