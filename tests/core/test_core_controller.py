"""Closed-loop and failure behaviour of the RTI, SQP and LBSC controllers."""

import math
from dataclasses import replace

import numpy as np
import pytest

from rti_nmpc import (
    ConfigError,
    Fallback,
    LbscController,
    NmpcConfig,
    Obstacle,
    OsqpSettings,
    Reference,
    RtiController,
    SqpController,
    Status,
    Vehicle,
    lyapunov,
)
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle, Line
from rti_nmpc.qp import QpSolution
from rti_nmpc.sqp import TIGHT_OSQP

VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
S, F = VEH.s_diag, VEH.f_diag


def exact_row(x, t, cfg=NmpcConfig()):
    s = REF.sample(np.array([t]), psi_hint=float(x[3]))
    lt = lyapunov.terms(
        x, s.state[0, :4].copy(), s.eta_dot[0], s.eta_ddot[0], S, F, cfg.alpha1, cfg.alpha2
    )
    a, b = lyapunov.stability_row(x, lt, S, F)
    return a, b, lt


def run_closed_loop(ctrl, plant, steps, x0=None, check=None):
    x = np.zeros(8) if x0 is None else x0.copy()
    results = []
    for k in range(steps):
        t = k * 0.1
        res = ctrl.step(x, t)
        if check is not None:
            check(x, t, res)
        results.append(res)
        x = rk4_step(plant, x, res.u0, 0.1, 10)
    return x, results


@pytest.mark.parametrize(
    "row_mode,gain", [("predicted", 1.0), ("measured", 1.0), ("predicted", 0.7)]
)
def test_stability_row_holds_for_every_feasible_step(row_mode, gain):
    counts = {}
    for enabled in (True, False):
        cfg = NmpcConfig(stability_row=row_mode, stability_constraint=enabled)
        ctrl = RtiController(VEH, REF, cfg)
        c = counts[enabled] = {"feasible": 0, "active": 0, "violated": 0}

        def check(x, t, res, c=c, cfg=cfg):
            a, b, _ = exact_row(x, t, cfg)
            assert np.all(np.isfinite(res.u0)) and np.all(np.abs(res.u0) <= cfg.u_max)
            if lyapunov.row_feasible(a, b, cfg.u_max):
                c["feasible"] += 1
                c["violated"] += a @ res.u0 > b + 1e-9 * (1 + abs(b))
                c["active"] += res.stability.active
                if cfg.stability_constraint:
                    assert res.stability.feasible
                    # the reported V_dot under u0 is no larger than the LBSC decrease (1d)
                    assert res.stability.vdot <= res.stability.vdot_lbsc + 1e-8

        run_closed_loop(ctrl, VEH.with_gain_error(gain), 150, check=check)
    assert counts[True]["feasible"] > 100
    assert counts[True]["violated"] == 0  # (1d) holds at every feasible step
    assert counts[True]["active"] > 10  # and binds
    assert counts[False]["violated"] > 20  # without it the same flight breaks (1d): not vacuous


@pytest.mark.parametrize("obstacles", [(), (Obstacle((0.3, 0.3), 0.25),)])
def test_qp_pattern_is_fixed_and_setup_runs_once(obstacles):
    cfg = NmpcConfig(obstacles=obstacles)
    ctrl = RtiController(VEH, REF, cfg)
    x = np.zeros(8)
    patterns = []
    for k in range(100):
        res = ctrl.step(x, 0.1 * k)
        x = rk4_step(VEH, x, res.u0, 0.1, 5)
        qp = ctrl.qp
        patterns.append(
            (
                qp.P.indices.copy(),
                qp.P.indptr.copy(),
                qp.A.indices.copy(),
                qp.A.indptr.copy(),
                qp._ps.indices.copy(),
                qp._as.indptr.copy(),
            )
        )
    first = patterns[0]
    for p in patterns[1:]:
        for a, b in zip(first, p, strict=True):
            np.testing.assert_array_equal(a, b)
    assert ctrl.qp.setup_count == 1
    if obstacles:  # the (x, y) Hessian blocks are part of the pattern and change value
        assert ctrl.qp.p_pos_xy.size == cfg.horizon


def test_closed_loop_tracks_circle_on_nominal_model():
    ctrl = RtiController(VEH, REF, NmpcConfig())
    x, results = run_closed_loop(ctrl, VEH, 300)
    p_ref = REF.sample(np.array([30.0])).state[0, :3]
    assert np.linalg.norm(x[:3] - p_ref) < 0.01
    assert max(np.abs(r.u0).max() for r in results) <= 1.0
    assert sum(r.used_fallback for r in results) <= 3
    # the start is 1.1 m off the path: the controller really had to work (saturates early on)
    assert max(np.abs(r.u0).max() for r in results[:10]) == pytest.approx(1.0)


def test_rti_converges_to_the_fully_iterated_sqp():
    cfg = NmpcConfig(osqp=TIGHT_OSQP)
    plant = VEH.with_gain_error(1.3)
    ctrl = RtiController(VEH, REF, cfg)
    x, _ = run_closed_loop(ctrl, plant, 60)
    t = 6.0
    x = x + np.array([0.05, -0.04, 0.03, 0.1, 0.05, 0.0, 0.0, 0.0])  # off the predicted state
    for _ in range(30):  # repeated RTI iterations at the same state and time
        res = ctrl.step(x, t)
    sqp = SqpController(VEH, REF, cfg, tol=1e-11)
    ref_res = sqp.step(x, t)
    assert ref_res.status.ok and sqp.last_step_norm < 1e-9
    assert np.max(np.abs(res.u0 - ref_res.u0)) < 1e-6
    assert ctrl.kkt_residual(x, t) < 1e-6
    assert sqp.kkt_residual(x, t) < 1e-6
    # a single RTI step from a stale guess is not converged (the test above is not vacuous)
    fresh = RtiController(VEH, REF, cfg)
    first = fresh.step(x, t)
    assert np.max(np.abs(first.u0 - ref_res.u0)) > 1e-4


def test_invalid_measurement_holds_and_recovers():
    ctrl = RtiController(VEH, REF, NmpcConfig())
    x, _ = run_closed_loop(ctrl, VEH, 20)
    bad = x.copy()
    bad[2] = np.nan
    res = ctrl.step(bad, 2.0)
    assert res.status is Status.INVALID_MEASUREMENT and res.fallback is Fallback.INVALID_MEASUREMENT
    np.testing.assert_array_equal(res.u0, np.zeros(4))
    assert ctrl.step(np.zeros(7), 2.0).status is Status.INVALID_MEASUREMENT  # wrong shape, no raise
    res2 = ctrl.step(x, 2.1)
    assert res2.status.ok and not res2.used_fallback
    assert (
        np.all(np.isfinite(ctrl.X)) and np.all(np.isfinite(ctrl.U)) and np.all(np.isfinite(ctrl.y))
    )


def test_iteration_cap_gives_saturated_lbsc_fallback():
    cfg = NmpcConfig(osqp=OsqpSettings(max_iter=1, check_termination=1))
    ctrl = RtiController(VEH, REF, cfg)
    lbsc = LbscController(VEH, REF, cfg)
    x = np.array([0.2, 0.1, 2.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    for k in range(3):
        t = 0.1 * k
        res = ctrl.step(x, t)
        assert res.status is Status.MAX_ITER_REACHED and res.fallback is Fallback.SOLVER_FAILED
        sat = lbsc.step(x, t).u0
        a, b, _ = exact_row(x, t)
        expected = lyapunov.project_box_halfspace(sat, a, b, 1.0)  # saturated h(x), kept on (1d)
        np.testing.assert_allclose(res.u0, expected, atol=1e-12)
        margin = float(a @ sat - b)
        if abs(margin) > 1e-9 * (np.abs(a).sum() + abs(b)):  # on the row: rounding decides
            assert res.stability.projected == (margin > 0)
        assert res.x_pred is None
        x = rk4_step(VEH, x, res.u0, 0.1, 5)


@pytest.mark.parametrize("kernels", ["auto", "numpy"])
def test_injected_nan_solution_falls_back_then_recovers(monkeypatch, kernels):
    ctrl = RtiController(VEH, REF, NmpcConfig(kernels=kernels))
    x, _ = run_closed_loop(ctrl, VEH, 10)
    qp = ctrl.qp

    def nan_version(fn):
        def broken(*args):
            sol = fn(*args)
            return QpSolution(sol.status_val, sol.iterations, np.full_like(sol.z, np.nan), sol.y)

        return broken

    real = {name: getattr(qp, name) for name in ("solve_feedback", "solve_fused")}
    for name, fn in real.items():
        monkeypatch.setattr(qp, name, nan_version(fn))
    # the compiled path reads OSQP's solution through its C API: there, the dual scaling
    # (which the solution is unscaled with) is made NaN for this step
    s_y = qp.workspace.scaling.s_y if qp.capi is not None else np.zeros(0)
    kept = s_y.copy()
    s_y[:] = np.nan
    res = ctrl.step(x, 1.0)
    assert res.status is Status.NUMERICAL_ERROR and res.fallback is Fallback.NON_FINITE_SOLUTION
    assert np.all(np.isfinite(res.u0)) and np.all(np.abs(res.u0) <= 1.0)
    for name, fn in real.items():
        monkeypatch.setattr(qp, name, fn)
    s_y[:] = kept
    x = rk4_step(VEH, x, res.u0, 0.1, 5)
    res2 = ctrl.step(x, 1.1)
    assert res2.status.ok and not res2.used_fallback
    assert np.all(np.isfinite(ctrl.X)) and np.all(np.isfinite(ctrl.y))
    res3 = ctrl.step(rk4_step(VEH, x, res2.u0, 0.1, 5), 1.2)
    assert res3.status.ok and not res3.used_fallback


def test_infeasible_stability_row_is_softened_or_falls_back():
    x = np.array([30.0, -20.0, 10.0, 2.0, 1.0, 0.0, 0.5, 0.3])  # far away: h(x) far outside the box
    a, b, lt = exact_row(x, 1.0)
    assert not lyapunov.row_feasible(a, b, 1.0)
    soft = RtiController(VEH, REF, NmpcConfig())
    res = soft.step(x, 1.0)
    assert res.status.ok and res.stability.softened and not res.stability.feasible
    assert np.all(np.abs(res.u0) <= 1.0)
    # the softened solution decreases V as much as the box allows along the row direction
    assert a @ res.u0 <= -0.9 * np.abs(a).sum()
    fb = RtiController(VEH, REF, NmpcConfig(infeasible_policy="fallback"))
    res = fb.step(x, 1.0)
    assert res.fallback is Fallback.STABILITY_ROW_INFEASIBLE
    np.testing.assert_allclose(res.u0, np.clip(lt.h, -1, 1))


def test_lbsc_controller_saturates_and_reports():
    ctrl = LbscController(VEH, REF, NmpcConfig())
    _, results = run_closed_loop(ctrl, VEH, 50)
    assert all(r.status is Status.LBSC for r in results)
    assert ctrl.saturated_steps > 0 and ctrl.steps == 50
    assert max(np.abs(r.u0).max() for r in results) <= 1.0
    assert results[-1].stability.v < results[0].stability.v


def test_obstacle_cost_pushes_prediction_away():
    ref = Reference(Line(start_m=(0.0, 0.0, 1.0), direction=(1.0, 0.0, 0.0)), 0.5)
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    base = NmpcConfig(horizon=15, obstacles=(Obstacle((1.0, 0.05), 0.25),))
    clear = []
    for cfg in (replace(base, obstacle_cost=False), base):
        ctrl = RtiController(VEH, ref, cfg)
        x = x0.copy()
        d = []
        for k in range(60):
            res = ctrl.step(x, 0.1 * k)
            x = rk4_step(VEH, x, res.u0, 0.1, 5)
            d.append(np.hypot(x[0] - 1.0, x[1] - 0.05) - 0.25)
        clear.append(min(d))
    assert clear[0] < 0.0 < clear[1]  # without the cost it flies through the region, with it not


def test_capped_qp_is_applied_when_nearly_feasible_and_kept_on_the_row():
    """inexact_prim_res: an iterate stopped by the cap is applied (clipped, projected onto the
    exact row) when its primal residual is within the tolerance; otherwise the fallback."""
    x = np.array([0.2, 0.1, 2.0, 0.3, 0.0, 0.0, 0.0, 0.0])
    osqp = OsqpSettings(max_iter=3, check_termination=1)
    loose = RtiController(VEH, REF, NmpcConfig(osqp=osqp, inexact_prim_res=1e3))
    strict = RtiController(VEH, REF, NmpcConfig(osqp=osqp, inexact_prim_res=1e-14))
    for k in range(3):
        t = 0.1 * k
        r1, r2 = loose.step(x, t), strict.step(x, t)
        assert r1.status is Status.MAX_ITER_REACHED and r1.fallback is Fallback.NONE
        assert r1.u_pred is not None and np.all(np.abs(r1.u0) <= 1.0)
        a, b, _ = exact_row(x, t)
        assert a @ r1.u0 <= b + 1e-9 * (np.abs(a).sum() + abs(b))
        assert r2.status is Status.MAX_ITER_REACHED and r2.fallback is Fallback.SOLVER_FAILED
        x = rk4_step(VEH, x, r1.u0, 0.1, 5)
    with pytest.raises(ConfigError, match="inexact_prim_res"):
        NmpcConfig(inexact_prim_res=-1.0)
