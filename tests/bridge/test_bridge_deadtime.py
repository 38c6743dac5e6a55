"""The bridge flies a vehicle with a dead time: the stub with the ArduCopter-like vehicle and
0.3 s of delay, the controller compensating it (``circle-arducopter``), over loopback.

Tolerances as in test_bridge_flight.py (the MAVLink path adds a physics tick or two of
latency on top of the 0.3 s, and that latency is not compensated); with the compensation
off the same flight limit-cycles, so the check can tell the difference.
"""

import pytest

from bridge._simapi import compute_metrics, load_scenario, offline_run
from bridge.testing import fly_against_stub

DURATION = 15.0


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle-arducopter").with_overrides(duration_s=DURATION)


def _fly(sc, **fly):
    result, _ = fly_against_stub(
        "ardupilot",
        sc,
        duration_s=DURATION,
        stub_overrides={"ready_after_s": 1.0},
        fly_overrides=fly,
    )
    assert result.exit_code == 0, result.message + result.output
    return result


def test_compensated_flight_tracks_like_the_offline_simulation(circle):
    m_off = compute_metrics(offline_run(circle))
    result = _fly(circle, profile="scenario")
    m = result.metrics
    assert m_off["rmse_pos_tail_m"] < 0.01
    assert m["rmse_pos_tail_m"] <= 2 * m_off["rmse_pos_tail_m"] + 0.02
    assert m["saturation_fraction"] <= 0.15
    assert m["rmse_pos_m"] == pytest.approx(m_off["rmse_pos_m"], rel=0.15)
    assert m["fallback_steps"] <= m_off["fallback_steps"] + 2  # the saturated start: OSQP cap


def test_uncompensated_flight_limit_cycles(circle):
    result = _fly(circle, profile="scenario", dead_time="off")
    assert result.metrics["saturation_fraction"] >= 0.5
    assert result.metrics["rmse_pos_tail_m"] >= 0.05


def test_fly_profile_auto_takes_the_autopilot_weights_for_a_vehicle_with_dead_time():
    from bridge.flight import Flight, FlyOptions

    paper = load_scenario("circle")
    f = Flight(FlyOptions(connect="udpout:127.0.0.1:9", scenario=paper, vehicle="arducopter-sitl"))
    assert f.sc.nmpc.r_diag == (10.0, 10.0, 10.0, 10.0)
    f0 = Flight(FlyOptions(connect="udpout:127.0.0.1:9", scenario=paper))  # m100: no dead time
    assert f0.sc.nmpc.r_diag == (1.0, 1.0, 1.0, 1.0)
    f1 = Flight(
        FlyOptions(
            connect="udpout:127.0.0.1:9", scenario=paper, vehicle="arducopter-sitl", profile="paper"
        )
    )
    assert f1.sc.nmpc.r_diag == (1.0, 1.0, 1.0, 1.0)
