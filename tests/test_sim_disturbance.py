"""Offset-free tracking in the offline simulation (issue 10): floors on metrics, the log and
the figure of the estimate."""

from dataclasses import replace

import numpy as np
import pytest

from sim import plots
from sim.log import SimLog
from sim.metrics import compute_metrics, disturbance_error_m_s, max_error_in_wind_m
from sim.runner import run
from sim.scenario import Scenario, load_scenario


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


@pytest.mark.skipif(not plots.available(), reason="matplotlib not installed")
def test_the_figures_show_the_estimate_against_the_wind(breeze, tmp_path):
    paths = plots.save_figures(list(breeze), tmp_path, prefix="b")
    assert (tmp_path / "b_disturbance.png").is_file()
    assert len(paths) == 5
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
    assert on["mean_abs_du"] > off["mean_abs_du"]  # the noise does reach the commands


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
