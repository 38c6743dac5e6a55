"""Offset-free tracking in the offline simulation (issue 10): floors on metrics, the log and
the figure of the estimate."""

from dataclasses import replace

import numpy as np
import pytest

from rti_nmpc.vehicle import load_vehicle
from sim import plots
from sim.log import SimLog
from sim.metrics import compute_metrics, disturbance_error_m_s, max_error_in_wind_m
from sim.plant import Gust
from sim.scenario import Scenario, load_scenario
from sim.simulation import run


def _with(sc: Scenario, **nmpc: object) -> Scenario:
    return replace(sc, nmpc=sc.nmpc.with_(**nmpc))


@pytest.fixture(scope="module")
def breeze() -> tuple[SimLog, SimLog]:
    sc = load_scenario("circle-breeze")
    return run(sc), run(_with(sc, disturbance="off"))


def test_circle_in_a_breeze_meets_the_floor_and_off_has_the_offset(breeze):
    on, off = (compute_metrics(lg) for lg in breeze)
    assert on["rmse_pos_tail_m"] <= 0.01
    assert on["saturation_fraction"] <= off["saturation_fraction"]
    assert off["rmse_pos_tail_m"] >= 0.05  # the 0.090 m


def test_the_breeze_estimate_converges_to_the_true_wind_and_is_logged(breeze, tmp_path):
    on, off = breeze
    assert on.meta["controller"]["disturbance"] == "velocity"
    # 2 rad/s: within 0.01 m/s of the wind (0.2-0.3 m/s in y) from 5 s on
    err = disturbance_error_m_s(on, 5.0)
    assert err is not None and err <= 0.01
    assert disturbance_error_m_s(off) is None  # off: NaN in the log
    p = on.save(tmp_path / "b.npz")
    back = SimLog.load(p)
    np.testing.assert_array_equal(back.disturbance, on.disturbance)
    on.save_csv(tmp_path / "b.csv")
    assert "dist_y_m_s" in (tmp_path / "b.csv").read_text().splitlines()[0]


# slow: draws every figure of a run
@pytest.mark.slow
@pytest.mark.skipif(not plots.available(), reason="matplotlib not installed")
def test_the_figures_show_the_estimate_against_the_wind(breeze, tmp_path):
    paths = plots.save_figures(list(breeze), tmp_path, prefix="b")
    assert (tmp_path / "b_disturbance.png").is_file()
    assert len(paths) == 6  # with the stability figure
    fig = plots.disturbance_figure(list(breeze))
    labels = [ln.get_label() for ln in fig.axes[1].get_lines()]
    assert "true wind" in labels and len(labels) == 2  # the wind and the one estimate


def test_sine_gust_n7_error_during_the_gusts_meets_the_floor():
    sc = load_scenario("sine-gust")
    assert sc.nmpc.horizon == 7 and sc.nmpc.disturbance == "off"  # the paper's: off
    on = max_error_in_wind_m(run(_with(sc, disturbance="velocity")))
    off = max_error_in_wind_m(run(sc))
    assert on is not None and off is not None
    assert on <= 0.04 < 0.06 <= off  # the 0.072 m without the estimator


def test_lemniscate_noise_raises_input_changes_by_at_most_20_percent():
    sc = load_scenario("lemniscate")
    on = compute_metrics(run(_with(sc, disturbance="velocity")))
    off = compute_metrics(run(sc))
    assert on["mean_abs_du"] <= 1.2 * off["mean_abs_du"]
    # the noise does reach the commands through the estimate: without it they change less
    quiet = replace(sc, plant=replace(sc.plant, noise_std=0.0))
    assert compute_metrics(run(_with(quiet, disturbance="velocity")))["mean_abs_du"] < (
        0.8 * on["mean_abs_du"]
    )


@pytest.mark.parametrize("gain", [0.7, 1.3])
def test_circle_with_a_gain_error_and_the_model_estimate(gain):
    sc = load_scenario("circle").with_overrides(gain_error=gain)
    off = compute_metrics(run(sc))
    model = compute_metrics(run(_with(sc, disturbance="model")))
    kin = compute_metrics(run(_with(sc, disturbance="velocity")))
    assert model["rmse_pos_tail_m"] <= 0.5 * off["rmse_pos_tail_m"]
    assert kin["rmse_pos_tail_m"] <= 1.15 * off["rmse_pos_tail_m"]
    assert model["saturation_fraction"] <= off["saturation_fraction"] + 0.01


def test_vehicle_scenarios_fly_with_the_estimator():
    for name in ("circle-arducopter", "lemniscate-arducopter", "circle-breeze"):
        assert load_scenario(name).nmpc.disturbance == "velocity", name
    for name in ("circle", "sine-gust", "gap", "lemniscate", "helix", "waypoints"):
        assert load_scenario(name).nmpc.disturbance == "off", name


# -- a PX4-SIH-like drift: the position estimate wanders against the velocity ----------------
def _wander(seed: int, std_m_s: float = 0.12) -> tuple[Gust, ...]:
    """Overlapping raised-cosine gusts of 2-8 s on x, y (z at 0.6 x): a band-limited wander
    of about 0.1-0.5 Hz, like PX4 SIH's position estimate against its velocity (the PX4 SITL
    logs: ``dp/dt - R v_b`` has a scatter of 0.1-0.2 m/s, periods over 1 s)."""
    rng = np.random.default_rng(seed)
    gusts = []
    for axis, scale in (("x", 1.0), ("y", 1.0), ("z", 0.6)):
        t = -5.0
        while t < 45.0:
            dur = float(rng.uniform(2.0, 8.0))
            amp = float(rng.normal(0.0, 1.6 * std_m_s * scale))
            gusts.append(Gust(axis=axis, t_start_s=t, duration_s=dur, v_max_m_s=amp))
            t += dur * float(rng.uniform(0.3, 0.7))
    return tuple(gusts)


def _px4_like(seed: int, **nmpc: object) -> dict:
    """circle-arducopter's set-up on the px4-sih file (plant = model, its per-axis dead times),
    the autopilot profile with px4-sih's disturbance settings, in the wander of ``seed``."""
    sc = load_scenario("circle-arducopter")
    px4 = load_vehicle("px4-sih")
    sc = replace(
        sc,
        controller_vehicle=px4,
        plant=replace(sc.plant, vehicle=px4, delay_s=None, gusts=_wander(seed)),
    ).with_overrides(profile="autopilot", dead_time="auto")  # px4-sih's settings
    return compute_metrics(run(replace(sc, nmpc=sc.nmpc.with_(**nmpc))))


# slow: six 40 s wanders, each flown with three settings
@pytest.mark.slow
def test_the_px4_settings_follow_a_wandering_estimate():
    """px4-sih's settings in the autopilot profile (5 rad/s, a lead of 0.3 s along the
    estimate's rate) against the same estimate without the lead, and against the profile's own
    (3 rad/s, no lead); two wanders."""
    for seed in (0, 3):
        new = _px4_like(seed)
        nolead = _px4_like(seed, disturbance_lead_s=0.0)
        old = _px4_like(seed, disturbance_lead_s=0.0, disturbance_bandwidth_rad_s=3.0)
        # measured (seeds 0-5): new / no lead 0.59-0.66, new / old 0.47-0.55, new 0.019-0.052 m
        assert new["rmse_pos_tail_m"] <= 0.06, (seed, new["rmse_pos_tail_m"])
        assert new["rmse_pos_tail_m"] <= 0.75 * nolead["rmse_pos_tail_m"], seed
        assert new["rmse_pos_tail_m"] <= 0.65 * old["rmse_pos_tail_m"], seed
        assert new["saturation_fraction"] <= old["saturation_fraction"] + 0.015, seed
