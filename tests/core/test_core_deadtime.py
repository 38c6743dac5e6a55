"""Dead-time compensation (rti_nmpc.deadtime): the prediction against the simulated plant's
own delayed integration, the controllers' use of it, and the closed-loop floors of issue 9."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rti_nmpc import (
    ConfigError,
    DeadTime,
    LbscController,
    NmpcConfig,
    Reference,
    RtiController,
    SqpController,
    Vehicle,
    load_vehicle,
    lyapunov,
)
from rti_nmpc import deadtime as dtm
from rti_nmpc.kernels import HAVE_NUMBA
from rti_nmpc.paths import Circle
from sim.compare import run_set
from sim.metrics import compute_metrics
from sim.plant import Plant, PlantConfig
from sim.scenario import load_scenario
from sim.simulation import run

VEH = load_vehicle("arducopter-sitl").with_delay(0.3)
DT = 0.1


def _fly_plant(delays, commands, x0=None):
    """A plant with ``delays`` flying ``commands[k]`` sent at ``k dt``; its states at k dt."""
    plant = Plant(PlantConfig(vehicle=VEH, delay_s=delays, substeps=40), x0, DT, 0.0)
    states = [plant.state]
    for k, u in enumerate(commands):
        plant.step(u, k * DT)
        states.append(plant.state)
    return plant, np.array(states)


def _history(delays, commands, upto, horizon=0):
    d = DeadTime(VEH, delays, DT, horizon)
    for k in range(upto):
        d.record(commands[k], k * DT)
    return d


@settings(max_examples=25, deadline=None)
@given(
    delay=st.floats(0.0, 0.6),
    seed=st.integers(0, 10_000),
)
def test_prediction_equals_the_delayed_plant_for_equal_delays(delay, seed):
    """With one dead time D on every axis, x(t + D) depends only on commands sent before t:
    the prediction must reproduce the plant (fractions of a sample included)."""
    rng = np.random.default_rng(seed)
    cmds = rng.uniform(-1, 1, size=(20, 4))
    k = 12
    x0 = np.array([0.3, -0.2, 1.0, 0.4, 0.1, 0.0, -0.1, 0.2])
    _, states = _fly_plant(delay, cmds, x0)
    d = _history(delay, cmds, k)
    pred = d.predict(states[k], k * DT)
    # the plant's state at k dt + D: fly it again to that exact time
    plant2 = Plant(PlantConfig(vehicle=VEH, delay_s=delay, substeps=40), x0, DT, 0.0)
    for j in range(k):
        plant2.step(cmds[j], j * DT)
    plant2.command(cmds[k], k * DT)  # sent at t: acts only after t + D
    plant2.advance(k * DT + delay)
    np.testing.assert_allclose(pred, plant2.state, atol=1e-6)
    if delay > 0.05:  # and it is not the measurement itself
        assert np.abs(pred - states[k]).max() > 1e-3


def test_prediction_with_per_axis_delays_uses_the_plan_exactly_when_it_holds():
    """Per axis, the new command acts before t + max(d): with a plan equal to what is then
    sent the prediction is exact; with a wrong plan it is not (so the plan is used)."""
    delays = (0.23, 0.29, 0.35, 0.17)
    rng = np.random.default_rng(3)
    cmds = rng.uniform(-1, 1, size=(20, 4))
    k = 10
    x0 = np.array([0.0, 0.0, 1.0, 0.2, 0.3, -0.1, 0.0, 0.1])
    d = _history(delays, cmds, k - 1, horizon=5)
    d.record(cmds[k - 1], (k - 1) * DT, plan=cmds[k - 1 : k + 4])  # plan[j]: sent at (k-1+j) dt
    plant = Plant(PlantConfig(vehicle=VEH, delay_s=delays, substeps=40), x0, DT, 0.0)
    for j in range(k):
        plant.step(cmds[j], j * DT)
    xk = plant.state
    for j in range(k, k + 4):
        plant.command(cmds[j], j * DT)
        plant.advance(min((j + 1) * DT, k * DT + 0.35))
    plant.advance(k * DT + 0.35)
    pred = d.predict(xk, k * DT)
    np.testing.assert_allclose(pred, plant.state, atol=1e-6)
    wrong = _history(delays, cmds, k - 1, horizon=5)
    wrong.record(cmds[k - 1], (k - 1) * DT, plan=-cmds[k - 1 : k + 4])
    assert np.abs(wrong.predict(xk, k * DT) - plant.state).max() > 1e-4


def test_no_delay_is_the_identity_and_history_before_the_first_command_is_zero():
    x = np.array([1.0, 2.0, 3.0, 0.5, 0.1, 0.2, 0.3, 0.4])
    assert not DeadTime(VEH, (0.0,) * 4, DT).active
    np.testing.assert_array_equal(DeadTime(VEH, (0.0,) * 4, DT).predict(x, 1.0), x)
    d = DeadTime(VEH, (0.2,) * 4, DT)
    # nothing sent yet: the vehicle coasts on zero commands (velocities decay with tau)
    pred = d.predict(x, 1.0)
    tau = np.asarray(VEH.tau_s)
    np.testing.assert_allclose(pred[4:], x[4:] * np.exp(-0.2 / tau), rtol=1e-6)


def test_hold_noted_by_the_caller_replaces_the_plan():
    d = DeadTime(VEH, (0.3,) * 4, DT, horizon=3)
    d.record(np.ones(4), 0.0, plan=np.ones((3, 4)))
    d.record(np.zeros(4), 0.1)  # a hold sent by the bridge instead
    x = np.zeros(8)
    held = d.predict(x, 0.2)
    d2 = DeadTime(VEH, (0.3,) * 4, DT, horizon=3)
    d2.record(np.ones(4), 0.0)
    d2.record(np.zeros(4), 0.1)
    np.testing.assert_array_equal(held, d2.predict(x, 0.2))
    assert held[4] > 0  # the command of t = 0 still acts over [0.3, 0.5]


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
def test_compiled_prediction_equals_the_python_one():
    delays = np.array([0.23, 0.29, 0.35, 0.17])
    rng = np.random.default_rng(7)
    sent_t = np.arange(6) * DT
    sent_u = rng.uniform(-1, 1, (6, 4))
    plan = rng.uniform(-1, 1, (5, 4))
    x = rng.normal(size=8)
    dist = np.array([0.1, -0.2, 0.05, 0.03])
    args = (x, 0.6, 0.35, delays, sent_t, sent_u, 6, plan, 0.5, 5, DT, VEH.s_diag, VEH.f_diag, dist)
    out_c, out_p = np.zeros(8), np.zeros(8)
    n_c = dtm.predict_kernel(*args, out_c)
    n_p = dtm.predict_kernel.py_func(*args, out_p)
    assert n_c == n_p and n_c > 3
    np.testing.assert_allclose(out_c, out_p, rtol=0, atol=1e-13)


def test_config_and_vehicle_reject_bad_dead_times():
    for bad in ("sometimes", -0.1, math.nan, 6.0):
        with pytest.raises(ConfigError, match="dead_time"):
            NmpcConfig(dead_time=bad)
    for bad in ([0.1, 0.2], -1.0, "x", [0.1, 0.2, 0.3, math.inf]):
        with pytest.raises(ConfigError, match="delay_s"):
            Vehicle(delay_s=bad)
    v = Vehicle(delay_s=[0.1, 0.2, 0.3, 0.1])
    assert v.delays == (0.1, 0.2, 0.3, 0.1) and v.max_delay_s == 0.3
    assert "delay_s = [0.1, 0.2, 0.3, 0.1]" in v.to_toml()
    assert "delay_s = 0.25" in Vehicle(delay_s=0.25).to_toml()


REF = Reference(Circle.paper(), math.pi / 20)


@pytest.mark.parametrize("kind", ["rti", "sqp", "lbsc"])
def test_controllers_pose_the_problem_at_the_predicted_state(kind):
    """Every controller with a dead time equals the same controller without one, fed the
    predicted state and the time t + D (the reference where the command starts to act)."""
    cfg_on = NmpcConfig(dead_time=0.3)
    cfg_off = NmpcConfig(dead_time="off")
    make = {"rti": RtiController, "sqp": SqpController, "lbsc": LbscController}[kind]
    on, off = make(VEH, REF, cfg_on), make(VEH, REF, cfg_off)
    pred = DeadTime(VEH, (0.3,) * 4, DT, 7)
    x = np.array([0.2, 0.1, 0.5, 0.1, 0.3, 0.0, 0.2, 0.0])
    for k in range(6):
        t = k * DT
        xh = pred.predict(x, t)
        r_on = on.step(x, t)
        r_off = off.step(xh, t + 0.3)
        np.testing.assert_allclose(r_on.u0, r_off.u0, atol=1e-9)
        assert r_on.t_s == pytest.approx(t + 0.3)
        pred.record(r_on.u0, t, r_on.u_pred)
        x = x + 0.02 * np.arange(8) / 8  # any measurement sequence will do
    if kind != "lbsc":
        # the stability information refers to the predicted state and the reference at t + D
        s = REF.sample(np.array([t + 0.3]), psi_hint=float(xh[3]))
        lt = lyapunov.terms(
            xh,
            s.state[0, :4].copy(),
            s.eta_dot[0],
            s.eta_ddot[0],
            VEH.s_diag,
            VEH.f_diag,
            0.45,
            1.0,
        )
        assert r_on.stability.v == pytest.approx(lt.value, rel=1e-9)


def test_rti_feedback_without_time_uses_the_prepared_measurement_time():
    a = RtiController(VEH, REF, NmpcConfig(dead_time=0.3))
    b = RtiController(VEH, REF, NmpcConfig(dead_time=0.3))
    x = np.zeros(8)
    for k in range(4):
        a.prepare(k * DT)
        ra = a.feedback(x)
        rb = b.step(x, k * DT)
        np.testing.assert_allclose(ra.u0, rb.u0, atol=1e-12)


# -- closed-loop floors (issue 9, item 5) ---------------------------------------------------------
def _metrics(**overrides):
    sc = load_scenario("circle-arducopter").with_overrides(**overrides)
    return compute_metrics(run(sc))


def test_circle_on_an_arducopter_like_vehicle_meets_the_floors():
    m = _metrics()
    assert m["rmse_pos_tail_m"] <= 0.01
    assert m["saturation_fraction"] <= 0.10
    assert m["converge_time_s"] is not None and m["converge_time_s"] <= 4.0


@pytest.mark.parametrize("plant_delay", [0.15, 0.45])
def test_dead_time_50_percent_off_does_not_limit_cycle(plant_delay):
    m = _metrics(plant_delay_s=plant_delay)
    assert m["rmse_pos_tail_m"] <= 0.03
    assert m["saturation_fraction"] <= 0.15


def test_without_compensation_the_limit_cycle_is_back():
    m = _metrics(dead_time="off")
    assert m["saturation_fraction"] >= 0.5
    assert m["rmse_pos_tail_m"] >= 0.05


def test_paper_weights_limit_cycle_under_mismatch_and_the_autopilot_profile_does_not():
    paper = _metrics(plant_delay_s=0.45, profile="paper")
    auto = _metrics(plant_delay_s=0.45, profile="autopilot")
    assert paper["saturation_fraction"] >= 0.5 > auto["saturation_fraction"]


def test_lemniscate_comparison_compensation_helps_both_controllers():
    res = run_set(load_scenario("lemniscate-arducopter").with_overrides(duration_s=25.0))
    rows = {r["label"]: r["metrics"] for r in res.rows}
    on = rows["NMPC, dead time compensated"]
    off = rows["NMPC, compensation off"]
    assert on["rmse_pos_tail_m"] <= 0.02 < off["rmse_pos_tail_m"]
    assert on["saturation_fraction"] <= 0.10 < off["saturation_fraction"]


@pytest.mark.parametrize("kind", ["rti", "sqp", "lbsc"])
def test_invalid_measurement_with_a_dead_time_is_reported_not_predicted(kind):
    make = {"rti": RtiController, "sqp": SqpController, "lbsc": LbscController}[kind]
    ctrl = make(VEH, REF, NmpcConfig(dead_time=0.3))
    ctrl.step(np.zeros(8), 0.0)
    bad = np.zeros(8)
    bad[5] = np.nan
    for x in (bad, np.zeros(7)):
        res = ctrl.step(x, 0.1)
        assert res.status.value == "invalid_measurement"
        np.testing.assert_array_equal(res.u0, np.zeros(4))
    assert ctrl.step(np.zeros(8), 0.2).status.value in ("solved", "lbsc")
