"""Offset-free tracking (issue 10): the disturbance estimate of rti_nmpc.disturbance.

The plant here is the model itself with a wind added to the inertial velocity (10 RK4 substeps
a sample); the estimate's truth is that wind."""

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from rti_nmpc import (
    LbscController,
    NmpcConfig,
    Reference,
    RtiController,
    SqpController,
    Vehicle,
    load_vehicle,
    lyapunov,
)
from rti_nmpc.config import weight_profile
from rti_nmpc.deadtime import DeadTime
from rti_nmpc.disturbance import DisturbanceEstimator
from rti_nmpc.errors import ConfigError, FileFormatError
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle

VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
DT = 0.1
X0 = np.array([0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # on the circle's start, at rest
NOISE = np.array([0.005, 0.005, 0.005, 0.002, 0.01, 0.01, 0.01, 0.005])  # the lemniscate's
Wind = Callable[[float], np.ndarray]


def _fly(
    wind: Wind,
    n: int,
    mode: str = "velocity",
    gain: float = 1.0,
    noise: np.ndarray | None = None,
    bandwidth: float = 2.0,
    controller: str = "rti",
    **extra: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed loop on the circle: (estimates (n, 4), winds (n, 4), position errors (n,))."""
    cfg = NmpcConfig(disturbance=mode, disturbance_bandwidth_rad_s=bandwidth, **extra)
    ctrl: RtiController | LbscController = (
        LbscController(VEH, REF, cfg) if controller == "lbsc" else RtiController(VEH, REF, cfg)
    )
    plant = VEH.with_gain_error(gain)
    rng = np.random.default_rng(3)
    x = X0.copy()
    ds, ws, es = [], [], []
    for k in range(n):
        t = DT * k
        y = x if noise is None else x + rng.normal(size=8) * noise
        res = ctrl.step(y, t)
        ds.append(np.zeros(4) if res.disturbance is None else res.disturbance.copy())
        ws.append(wind(t))
        es.append(float(np.linalg.norm(x[:3] - REF.sample(np.array([t])).state[0, :3])))
        for j in range(10):
            x = rk4_step(plant, x, res.u0, DT / 10, 1)
            x[:4] += DT / 10 * wind(t + j * DT / 10)
    return np.array(ds), np.array(ws), np.array(es)


def _const(t: float) -> np.ndarray:
    return np.array([0.3, 0.3, 0.0, 0.0])


def _rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e * e)))


# -- convergence to the truth -------------------------------------------------------------------
def test_constant_wind_in_x_and_y_is_estimated_within_the_bandwidth_time():
    d, w, e = _fly(_const, 200)
    # first order at omega = 2 rad/s: 5 % left after 3 / omega = 1.5 s, 0.25 % after 3 s
    assert np.abs(d[15:, :2] - w[15:, :2]).max() <= 0.02
    assert np.abs(d[30:, :2] - w[30:, :2]).max() <= 0.002
    assert np.abs(d[30:, 2:]).max() <= 0.002  # no wind in z, none on the yaw
    assert e[-50:].max() <= 0.01
    # without the estimator the offset is back
    _, _, e_off = _fly(_const, 200, mode="off")
    assert e_off[-50:].max() >= 0.05


def test_a_step_in_wind_is_followed_as_a_first_order_lag():
    def step(t: float) -> np.ndarray:
        return np.array([0.3 if t >= 5.0 else 0.0, 0.0, 0.0, 0.0])

    d, _, _ = _fly(step, 90)
    assert np.abs(d[:50, 0]).max() <= 0.002  # no wind, no estimate
    assert d[55, 0] == pytest.approx(0.3 * (1 - math.exp(-1.0)), abs=0.02)  # 0.5 s = 1/omega
    assert np.abs(d[65:, 0] - 0.3).max() <= 0.02  # within 1.5 s: 95 %


def test_a_slow_ramp_is_tracked_with_the_lag_of_the_bandwidth():
    def ramp(t: float) -> np.ndarray:
        return np.array([0.0, min(0.3, 0.015 * t), 0.0, 0.0])  # 0.015 m/s per s

    d, w, e = _fly(ramp, 240)
    # a first-order observer lags a ramp by rate / omega = 0.0075 m/s
    lag = np.abs(d[50:200, 1] - w[50:200, 1])
    assert lag.max() <= 0.01 and lag.max() >= 0.005
    assert np.abs(d[230:, 1] - 0.3).max() <= 0.002
    assert e[-30:].max() <= 0.005


@pytest.mark.parametrize("gain", [0.7, 1.3])
def test_gain_error_is_not_wind_for_the_kinematic_estimate_and_is_absorbed_by_the_model_one(gain):
    zero: Wind = lambda t: np.zeros(4)  # noqa: E731
    d_v, _, e_v = _fly(zero, 400, mode="velocity", gain=gain)
    d_m, _, e_m = _fly(zero, 400, mode="model", gain=gain)
    _, _, e_off = _fly(zero, 400, mode="off", gain=gain)
    # the truth is "no wind": the kinematic estimate stays at it, and changes nothing
    assert np.abs(d_v[100:]).max() <= 0.005
    assert _rmse(e_v[-100:]) == pytest.approx(_rmse(e_off[-100:]), rel=0.15)
    # the model's estimate absorbs the gain error: the tail error falls by half or more
    assert _rmse(e_m[-100:]) <= 0.5 * _rmse(e_off[-100:])
    assert 0.002 <= np.abs(d_m[-100:]).max() <= 0.05


def test_measurement_noise_stays_below_its_bound_in_the_estimate():
    d, _, e = _fly(_const, 300, noise=NOISE)
    # sqrt(2) L sigma / h with L = 1 - exp(-0.2) and sigma_v ~ 0.01: about 0.01 m/s
    assert np.all(d[100:, :2].std(axis=0) <= 0.015)
    assert np.all(np.abs(d[100:, :2].mean(axis=0) - 0.3) <= 0.005)
    assert e[-50:].max() <= 0.03


def test_lbsc_uses_the_estimate_too():
    d, _, e = _fly(_const, 200, controller="lbsc")
    _, _, e_off = _fly(_const, 200, controller="lbsc", mode="off")
    assert np.abs(d[50:, :2] - 0.3).max() <= 0.01
    assert _rmse(e[-50:]) <= 0.25 * _rmse(e_off[-50:])


# -- bounds: saturation, reset, freeze -----------------------------------------------------------
def _estimator(mode: str = "velocity", max_abs: float = 0.5) -> DisturbanceEstimator:
    return DisturbanceEstimator(DeadTime(VEH, 0.0, DT), DT, 2.0, max_abs, mode)


def _drift(est: DisturbanceEstimator, v: float, n: int, t0: float = 0.0) -> None:
    """Feed measurements of a vehicle at rest (zero body velocity) moving at ``v`` m/s in x."""
    for k in range(n):
        x = np.zeros(8)
        x[0] = v * (t0 + DT * k)
        est.update(x, t0 + DT * k)


def test_the_estimate_saturates_at_its_bound():
    est = _estimator(max_abs=0.5)
    _drift(est, 2.0, 50)
    assert est.estimate[0] == pytest.approx(0.5)
    est = _estimator(max_abs=3.0)
    _drift(est, 2.0, 50)
    assert est.estimate[0] == pytest.approx(2.0, abs=1e-3)


def test_invalid_measurement_and_reset_zero_the_estimate():
    est = _estimator()
    _drift(est, 0.3, 30)
    assert est.estimate[0] == pytest.approx(0.3, abs=0.01)
    est.update(np.full(8, np.nan), 3.0)
    assert not np.any(est.estimate)
    _drift(est, 0.3, 30, t0=3.1)
    est.reset()
    assert not np.any(est.estimate)


def test_a_long_gap_freezes_the_estimate():
    est = _estimator()
    _drift(est, 0.3, 30)
    before = est.estimate.copy()
    n0 = est.updates
    x = np.zeros(8)
    x[0] = 100.0  # far away after a gap of 2 s: no update from it
    est.update(x, 2.9 + 2.0)
    assert est.updates == n0
    np.testing.assert_array_equal(est.estimate, before)


def test_a_hold_noted_by_the_caller_resets_the_controllers_estimate():
    for ctrl in (
        RtiController(VEH, REF, NmpcConfig(disturbance="velocity")),
        LbscController(VEH, REF, NmpcConfig(disturbance="velocity")),
    ):
        ctrl.disturbance.estimate[:] = 0.2
        ctrl.note_sent(np.zeros(4), 1.0)
        assert np.all(ctrl.disturbance.estimate == 0.2)  # a plain command: kept
        ctrl.note_sent(np.zeros(4), 1.1, holding=True)
        assert not np.any(ctrl.disturbance.estimate)
        ctrl.disturbance.estimate[:] = 0.2
        ctrl.reset()
        assert not np.any(ctrl.disturbance.estimate)


def test_off_is_the_nominal_controller():
    a = RtiController(VEH, REF, NmpcConfig())
    b = RtiController(VEH, REF, NmpcConfig(disturbance="off", disturbance_bandwidth_rad_s=3.0))
    x = X0.copy()
    for k in range(20):
        ra, rb = a.step(x, DT * k), b.step(x, DT * k)
        np.testing.assert_array_equal(ra.u0, rb.u0)
        assert ra.disturbance is None
        x = rk4_step(VEH, x, ra.u0, DT, 5)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("disturbance", "wind"),
        ("disturbance_bandwidth_rad_s", 0.0),
        ("disturbance_bandwidth_rad_s", 20.0),
        ("disturbance_bandwidth_rad_s", math.nan),
        ("disturbance_max_m_s", -1.0),
        ("disturbance_max_m_s", 0.0),
        ("disturbance_lead_s", -0.1),
        ("disturbance_lead_s", 3.0),
        ("disturbance_lead_s", math.inf),
        ("disturbance_rate_bandwidth_rad_s", 0.0),
        ("disturbance_rate_bandwidth_rad_s", 20.0),
    ],
)
def test_config_rejects_bad_disturbance_settings(field, value):
    with pytest.raises(ConfigError, match=field):
        NmpcConfig(**{field: value})


# -- the model with the estimate: prediction and the stability row ------------------------------
def test_dead_time_prediction_carries_the_estimate():
    dist = np.array([0.2, -0.1, 0.05, 0.02])
    dtm = DeadTime(VEH, (0.3, 0.25, 0.2, 0.1), DT)
    rng = np.random.default_rng(5)
    for k in range(5):
        dtm.record(rng.uniform(-1, 1, 4), DT * k)
    x0 = rng.normal(size=8) * 0.3
    fast = dtm.advance(x0, 0.4, 0.3, dist)
    # reference: a fine RK4 of the model with the disturbance, inputs per axis delayed
    x = x0.copy()
    n = 3000
    h = 0.3 / n
    sent = dtm._sent_u[: dtm._n]
    for i in range(n):
        s = 0.4 + (i + 0.5) * h
        u = np.array(
            [
                sent[min(math.floor((s - d) / DT + 1e-9), 4), a]
                for a, d in enumerate((0.3, 0.25, 0.2, 0.1))
            ]
        )
        x = rk4_step(VEH, x, u, h, 1)
        x[:4] += h * dist
    np.testing.assert_allclose(fast, x, atol=2e-6)
    nominal = dtm.advance(x0, 0.4, 0.3)
    assert np.abs(fast[:2] - nominal[:2]).max() > 0.02


def test_the_row_is_the_lyapunov_decrease_of_the_model_with_the_estimate():
    """Under u = h(x), V of the model with d decreases exactly as -a1|z1|^2 - a2|z2|^2 (C11):
    d/dt V along eta_dot = R v_b + d, v_b_dot = S v_b + F h, with V built from eta_r_dot - d."""
    d = np.array([0.25, -0.15, 0.05, 0.03])
    x = np.array([0.3, 0.2, 1.2, 0.4, 0.1, -0.05, 0.02, 0.01])
    t, eps = 2.0, 1e-6

    def v_at(xx: np.ndarray, tt: float) -> tuple[float, lyapunov.LyapunovTerms]:
        s = REF.sample(np.array([tt]))
        erd, erdd = lyapunov.with_disturbance(xx, s.eta_dot[0], s.eta_ddot[0], d)
        lt = lyapunov.terms(xx, s.state[0, :4].copy(), erd, erdd, VEH.s_diag, VEH.f_diag, 0.45, 1.0)
        return lt.value, lt

    _, lt = v_at(x, t)
    c, s = math.cos(x[3]), math.sin(x[3])
    rot = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    xdot = np.concatenate([rot @ x[4:] + d, VEH.s_diag * x[4:] + VEH.f_diag * lt.h])
    v1, _ = v_at(x + eps * xdot, t + eps)
    vm, _ = v_at(x - eps * xdot, t - eps)
    vdot_num = (v1 - vm) / (2 * eps)
    bound = -0.45 * float(lt.z1 @ lt.z1) - 1.0 * float(lt.z2 @ lt.z2)
    assert vdot_num == pytest.approx(bound, rel=1e-5, abs=1e-8)
    # and the controller's reported V at that state uses the same terms
    ctrl = RtiController(VEH, REF, NmpcConfig(disturbance="velocity"))
    ctrl.step(x, t)
    ctrl.disturbance.estimate[:] = d
    ctrl.disturbance._t_prev = math.nan  # no update from the next measurement
    res = ctrl.step(x, t + DT)
    v_ref, _ = v_at(x, t + DT)
    assert res.stability.v == pytest.approx(v_ref, rel=1e-9)
    np.testing.assert_array_equal(res.disturbance, d)


def test_sqp_uses_the_estimate_in_its_dynamics():
    cfg = NmpcConfig(disturbance="velocity", horizon=5)
    ctrl = SqpController(VEH, REF, cfg)
    ctrl.step(X0, 0.0)
    ctrl.disturbance.estimate[:] = [0.2, 0.0, 0.0, 0.0]
    ctrl.disturbance._t_prev = math.nan
    res = ctrl.step(X0, DT)
    assert res.x_pred is not None and res.u_pred is not None
    # the converged plan satisfies the model with the estimate
    for i in range(5):
        nxt = rk4_step(VEH, res.x_pred[i], res.u_pred[i], DT, cfg.model_substeps)
        nxt[0] += DT * 0.2
        np.testing.assert_allclose(res.x_pred[i + 1], nxt, atol=1e-6)


def test_a_longer_kinematic_baseline_averages_the_noise():
    """A vehicle drifting at 0.2 m/s in x with 2 cm of position noise: a 0.5 s baseline lowers
    the estimate's scatter about as the square root of the number of samples (5), and keeps
    its mean."""
    rng = np.random.default_rng(11)
    stds, means = [], []
    for window in (0.0, 0.5):
        est = DisturbanceEstimator(DeadTime(VEH, 0.0, DT), DT, 2.0, 1.0, "velocity", window)
        assert est.window_samples == (1 if window == 0 else 5)
        ds = []
        for k in range(600):
            x = np.zeros(8)
            x[0] = 0.2 * DT * k + rng.normal() * 0.02
            ds.append(est.update(x, DT * k)[0])
        stds.append(float(np.std(ds[100:])))
        means.append(float(np.mean(ds[100:])))
    assert stds[1] <= 0.5 * stds[0]  # about 1 / sqrt(5)
    assert means == pytest.approx([0.2, 0.2], abs=0.01)
    with pytest.raises(ConfigError, match="disturbance_window_s"):
        NmpcConfig(disturbance_window_s=-0.1)


# -- the lead: the planning estimate extrapolated along the estimate's rate ---------------------
def test_a_lead_of_one_over_omega_cancels_the_ramp_lag():
    def ramp(t: float) -> np.ndarray:
        return np.array([0.0, min(0.3, 0.015 * t), 0.0, 0.0])  # 0.015 m/s per s

    d0, w, _ = _fly(ramp, 200)
    d1, _, e1 = _fly(ramp, 200, disturbance_lead_s=0.5)  # 1 / omega at 2 rad/s
    lag0 = np.abs(d0[100:190, 1] - w[100:190, 1])
    lag1 = np.abs(d1[100:190, 1] - w[100:190, 1])
    assert lag0.min() >= 0.005  # the first-order lag, rate / omega = 0.0075 m/s
    assert lag1.max() <= 0.002  # led by rate * L: the lag is gone
    assert e1[-30:].max() <= 0.005


def test_the_lead_leaves_a_constant_wind_alone_and_respects_the_bound():
    d, w, _ = _fly(_const, 200, disturbance_lead_s=0.5)
    assert np.abs(d[60:, :2] - w[60:, :2]).max() <= 0.002  # no rate, no lead
    cfg = NmpcConfig(disturbance_lead_s=2.0, disturbance_max_m_s=0.2)
    est = DisturbanceEstimator.for_config(DeadTime(VEH, 0.0, DT), cfg)
    x = np.zeros(8)
    for k in range(40):  # the position runs away at 1 m/s with zero velocity measured
        x[0] = 0.1 * k
        out = est.update(x, 0.1 * k)
        assert np.all(np.abs(out) <= 0.2)
    assert out[0] == pytest.approx(0.2)
    est.reset()
    assert np.all(est.estimate == 0.0) and np.all(est.rate == 0.0)


def test_the_autopilot_profile_takes_a_vehicle_files_disturbance_settings(tmp_path):
    px4 = load_vehicle("px4-sih")
    assert px4.disturbance_settings == {
        "disturbance_bandwidth_rad_s": 5.0,
        "disturbance_lead_s": 0.3,
    }
    assert load_vehicle("arducopter-sitl").disturbance_settings == {}
    prof = weight_profile("autopilot", px4)
    assert prof["disturbance_bandwidth_rad_s"] == 5.0 and prof["disturbance_lead_s"] == 0.3
    plain = weight_profile("autopilot", load_vehicle("arducopter-sitl"))
    assert plain["disturbance_bandwidth_rad_s"] == 3.0 and plain["disturbance_lead_s"] == 0.0
    assert "disturbance_lead_s" not in weight_profile("paper", px4)  # only the autopilot's
    # round trip through the file, and a bad value named by its key
    path = tmp_path / "v.toml"
    path.write_text(px4.to_toml())
    assert Vehicle.from_toml(path).disturbance_settings == px4.disturbance_settings
    path.write_text(px4.to_toml().replace("disturbance_lead_s = 0.3", "disturbance_lead_s = -1"))
    with pytest.raises(FileFormatError, match="disturbance_lead_s"):
        Vehicle.from_toml(path)


def test_a_scenario_with_the_px4_file_flies_its_settings_unless_it_says_otherwise(tmp_path):
    from sim.scenario import load_scenario

    sc = load_scenario("circle-arducopter")
    assert sc.nmpc.disturbance_lead_s == 0.0 and sc.nmpc.disturbance_bandwidth_rad_s == 3.0
    text = (Path(__file__).parents[2] / "sim" / "scenarios" / "circle-arducopter.toml").read_text()
    px4 = text.replace('vehicle = "arducopter-sitl"', 'vehicle = "px4-sih"')
    (tmp_path / "a.toml").write_text(px4)
    sc = load_scenario(tmp_path / "a.toml")
    assert sc.nmpc.disturbance_lead_s == 0.3 and sc.nmpc.disturbance_bandwidth_rad_s == 5.0
    (tmp_path / "b.toml").write_text(px4 + "disturbance_lead_s = 0.1\n")
    assert load_scenario(tmp_path / "b.toml").nmpc.disturbance_lead_s == 0.1
