"""Plant: (F1) gust shape and timing, exact delay, gain error, seeded noise, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rti_nmpc import ConfigError, Vehicle
from sim.plant import Gust, Plant, PlantConfig


def f1(t: np.ndarray, vmax: float, t1: float, tp: float) -> np.ndarray:
    """(F1) written independently: 0 outside (t1, t1 + tp)."""
    out = np.zeros_like(t)
    for i, ti in enumerate(t):
        if t1 < ti < t1 + tp:
            out[i] = vmax / 2.0 * (1.0 - math.cos(2.0 * math.pi * (ti - t1) / tp))
    return out


def test_gust_shape_and_timing_match_f1_exactly() -> None:
    g = Gust("y", t_start_s=5.0, duration_s=3.0, v_max_m_s=0.2)
    t = np.concatenate([np.linspace(0.0, 12.0, 2401), [5.0, 8.0, 6.5, 5.0 + 1e-12, 8.0 - 1e-12]])
    np.testing.assert_array_equal(g.velocity(t), f1(t, 0.2, 5.0, 3.0))
    assert g.velocity(6.5) == pytest.approx(0.2)  # peak Vmax at the window's middle
    assert g.velocity(5.0) == 0.0 and g.velocity(8.0) == 0.0  # open interval
    assert g.velocity(4.999) == 0.0 and g.velocity(8.001) == 0.0
    for tt in (5.3, 6.0, 7.7):
        assert g.velocity_scalar(tt) == pytest.approx(float(g.velocity(tt)), abs=1e-15)


def test_plant_integrates_the_gust_as_inertial_velocity() -> None:
    gusts = (Gust("y", 5.0, 3.0, 0.2), Gust("y", 15.0, 3.0, 0.2), Gust("x", 1.05, 0.5, -0.3))
    x0 = np.array([0.0, 0.0, 1.0, 0.7, 0.0, 0.0, 0.0, 0.0])  # at rest, yawed: wind is inertial
    plant = Plant(PlantConfig(gusts=gusts, substeps=10), x0, dt_s=0.1)
    for k in range(200):
        y = plant.step(np.zeros(4), 0.1 * k)
        t = 0.1 * (k + 1)
        exp_y = sum(float(g.displacement(t)) for g in gusts if g.axis == "y")
        exp_x = sum(float(g.displacement(t)) for g in gusts if g.axis == "x")
        assert y[1] == pytest.approx(exp_y, abs=1e-9)
        assert y[0] == pytest.approx(exp_x, abs=1e-9)
        assert y[2] == 1.0 and y[3] == 0.7
    # each gust displaces by Vmax tp / 2 in total
    assert plant.state[1] == pytest.approx(2 * 0.2 * 3.0 / 2)
    assert plant.state[0] == pytest.approx(-0.3 * 0.5 / 2)
    np.testing.assert_allclose(plant.wind(6.5), [0.0, 0.2, 0.0])


def test_gain_error_and_first_order_response() -> None:
    veh = Vehicle.m100()
    plant = Plant(PlantConfig(vehicle=veh, gain_error=1.3), dt_s=0.1)
    u = np.array([0.5, -0.4, 0.3, 0.2])
    for k in range(10):
        plant.step(u, 0.1 * k)
    t = 1.0
    gain = 1.3 * np.asarray(veh.gain)
    tau = np.asarray(veh.tau_s)
    expected = gain * u * (1.0 - np.exp(-t / tau))
    np.testing.assert_allclose(plant.state[4:], expected, rtol=1e-7)
    per_axis = Plant(PlantConfig(gain_error=(1.3, 0.7, 1.0, 1.0)))
    np.testing.assert_allclose(
        per_axis.config.true_vehicle.gain, np.asarray(veh.gain) * [1.3, 0.7, 1.0, 1.0]
    )


def test_delay_is_exact() -> None:
    veh = Vehicle.m100()
    d = 0.037
    plant = Plant(PlantConfig(vehicle=veh, delay_s=d, substeps=10), dt_s=0.1)
    u1, u2 = np.array([1.0, 0.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0, 0.0])
    plant.step(u1, 0.0)
    k, tau = veh.gain[0], veh.tau_s[0]
    v1 = k * (1.0 - math.exp(-(0.1 - d) / tau))
    assert plant.state[4] == pytest.approx(v1, rel=1e-9)
    plant.step(u2, 0.1)  # u1 still acts on [0.1, 0.1 + d)
    v_sw = k + (v1 - k) * math.exp(-d / tau)
    v2 = -k + (v_sw + k) * math.exp(-(0.1 - d) / tau)
    assert plant.state[4] == pytest.approx(v2, rel=1e-9)
    # without delay the command acts at once
    p0 = Plant(PlantConfig(vehicle=veh), dt_s=0.1)
    p0.step(u1, 0.0)
    assert p0.state[4] == pytest.approx(k * (1.0 - math.exp(-0.1 / tau)), rel=1e-9)


def test_noise_is_seeded_and_only_on_the_measurement() -> None:
    cfg = PlantConfig(noise_std=0.01, seed=7)
    a, b = Plant(cfg), Plant(cfg)
    c = Plant(PlantConfig(noise_std=0.01, seed=8))
    ya = [a.step(np.zeros(4), 0.1 * k) for k in range(20)]
    yb = [b.step(np.zeros(4), 0.1 * k) for k in range(20)]
    yc = [c.step(np.zeros(4), 0.1 * k) for k in range(20)]
    np.testing.assert_array_equal(ya, yb)
    assert not np.allclose(ya, yc)
    np.testing.assert_array_equal(a.state, np.zeros(8))  # the true state is untouched
    assert 0.003 < float(np.std(ya)) < 0.03


@pytest.mark.parametrize(
    "kwargs",
    [
        {"substeps": 0},
        {"delay_s": -0.1},
        {"gain_error": 0.0},
        {"gain_error": (1.0, 1.0)},
        {"noise_std": -1.0},
        {"seed": -1},
    ],
)
def test_plant_config_validation(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        PlantConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs", [{"axis": "q"}, {"duration_s": 0.0}, {"v_max_m_s": float("nan")}]
)
def test_gust_validation(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        Gust(**kwargs)


def test_step_contract() -> None:
    plant = Plant(dt_s=0.1)
    y = plant.step([0.1, 0.0, 0.0, 0.0], 0.0)
    assert y.shape == (8,) and plant.t == pytest.approx(0.1)
    with pytest.raises(ValueError):
        plant.step(np.zeros(4), 0.0)  # before the plant's time
    with pytest.raises(ValueError):
        plant.step([np.nan, 0, 0, 0], 0.1)
    plant.reset(np.ones(8))
    np.testing.assert_array_equal(plant.measure(), np.ones(8))
    assert plant.t == 0.0
