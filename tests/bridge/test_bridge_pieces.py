"""The flight's pieces on their own (no link, no stub): the dialects' procedures, the typed
telemetry sample, the results the bridge logs for its own holds and fallbacks, the log
metadata and the fence syntax's parts."""

from __future__ import annotations

import io
import math
from types import SimpleNamespace

import numpy as np
import pytest

from bridge import dialect as dl
from bridge import fence as fz
from bridge import frames
from bridge import procedures as pr
from bridge.control_loop import hold_result
from bridge.flight import Flight, FlyOptions
from bridge.telemetry import TelemetrySample, local_state, sample_time
from bridge.vehicle_state import Stamped, VehicleState
from rti_nmpc import LbscController
from rti_nmpc.result import Fallback, Status, StepResult
from sim.log import LogRecorder
from sim.metrics import compute_metrics
from sim.scenario import load_scenario
from sim.simulation import log_meta


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle").with_overrides(duration_s=2.0)


def test_each_dialect_owns_its_procedures_and_the_unread_flags_are_gone():
    ardu, px4 = dl.ARDUPILOT.procedures, dl.PX4.procedures
    assert isinstance(ardu, pr.ArduPilotProcedures) and isinstance(px4, pr.Px4Procedures)
    for d in (dl.ARDUPILOT, dl.PX4):  # read by nothing before: now the procedures decide
        assert not hasattr(d, "takeoff_by_command") and not hasattr(d, "arm_before_mode")
    wanted, legacy = ardu.streams("position", 50.0)
    assert [m for m, _ in wanted] == [
        dl.MSG_ID_LOCAL_POSITION_NED,
        dl.MSG_ID_ATTITUDE,
        dl.MSG_ID_EKF_STATUS_REPORT,
        dl.MSG_ID_SYS_STATUS,
    ]
    assert [g for g, _ in legacy] == [
        dl.MAV_DATA_STREAM_POSITION,
        dl.MAV_DATA_STREAM_EXTRA1,
        dl.MAV_DATA_STREAM_EXTRA3,
        dl.MAV_DATA_STREAM_EXTENDED_STATUS,
    ]
    wanted, legacy = px4.streams("odometry", 30.0)
    assert wanted == [(dl.MSG_ID_ODOMETRY, 30.0), (dl.MSG_ID_SYS_STATUS, 1.0)] and legacy == []
    assert "EKF origin" in ardu.no_position_hint() and "EKF" not in px4.no_position_hint()


def _state(x_local, t_pos_s, t_att_s):
    """A VehicleState holding LOCAL_POSITION_NED + ATTITUDE of the ENU state ``x_local``."""
    tel = frames.ned_from_state(np.asarray(x_local, dtype=float))
    lp = SimpleNamespace(
        time_boot_ms=round(t_pos_s * 1e3),
        x=tel.pos_ned[0],
        y=tel.pos_ned[1],
        z=tel.pos_ned[2],
        vx=tel.vel_ned[0],
        vy=tel.vel_ned[1],
        vz=tel.vel_ned[2],
    )
    at = SimpleNamespace(
        time_boot_ms=round(t_att_s * 1e3), yaw=tel.yaw_ned, yawspeed=tel.yawspeed_frd
    )
    return VehicleState(local_position=Stamped(lp, 7.0), attitude=Stamped(at, 7.5))


def test_a_telemetry_sample_is_typed_and_round_trips_the_state():
    x = np.array([1.0, -2.0, 3.0, 0.4, 0.5, -0.1, 0.2, 0.05])
    st = _state(x, 12.34, 12.30)
    s = local_state(st, "position")
    assert isinstance(s, TelemetrySample)
    np.testing.assert_allclose(s.x_local, x, atol=1e-9)
    assert s.t_meas == pytest.approx(12.34) and s.wall_in == 7.5  # the newer arrival
    # the attitude may lag one telemetry period (1/50 s): the position drives the sample
    assert sample_time(st, "position", 50.0) == pytest.approx(12.32)
    assert local_state(VehicleState(), "position") is None
    assert local_state(st, "odometry") is None


def test_a_stale_hold_is_a_real_step_result_logged_as_before_and_not_a_fallback():
    res = hold_result(1.5)
    assert isinstance(res, StepResult)
    assert res.status is Status.TELEMETRY_STALE and res.fallback is Fallback.NONE
    assert not res.used_fallback and res.t_s == 1.5 and not np.any(res.u0)
    rec = LogRecorder({"name": "t", "dt_s": 0.1})
    rec.add(1.5, np.zeros(8), np.zeros(8), np.zeros(4), res)
    log = rec.finish()
    assert log.status[0] == "telemetry_stale" and log.fallback[0] == "none"
    assert math.isnan(log.V[0]) and math.isnan(log.total_s[0]) and not log.stab_enabled[0]
    assert int(log.qp_iterations[0]) == 0
    assert compute_metrics(log)["fallback_steps"] == 0


class _Raises:
    def step(self, x, t):
        raise RuntimeError("boom")

    feedback = step


def test_the_bridge_lbsc_fallback_is_a_real_step_result(circle):
    out = io.StringIO()
    flight = Flight(FlyOptions(connect="udpout:127.0.0.1:9", scenario=circle), out=out)
    lbsc = LbscController(circle.controller_vehicle, circle.reference(), circle.nmpc)
    x = np.array([0.3, -0.2, 0.5, 0.1, 0.0, 0.0, 0.0, 0.0])
    for prepared in (False, True):  # feedback when prepared, step otherwise: both fall back
        res = flight.controller_step(_Raises(), lbsc, x, 1.0, prepared)
        assert isinstance(res, StepResult)
        assert res.status is Status.LBSC and res.fallback is Fallback.BRIDGE_LBSC
        assert res.x_pred is None and res.qp_iterations == 0 and res.sqp_iterations == 0
    assert "raised RuntimeError: boom; LBSC fallback" in out.getvalue()


def test_log_meta_takes_the_flight_s_keys(circle):
    meta = log_meta(
        circle, "circle-flight", source="mavlink", connect="udpout:127.0.0.1:9", origin="start"
    )
    assert meta["name"] == "circle-flight" and meta["scenario_name"] == "circle"
    assert meta["source"] == "mavlink" and meta["connect"] == "udpout:127.0.0.1:9"
    assert meta["origin"] == "start" and meta["scenario"] == circle.to_mapping()
    assert log_meta(circle)["source"] == "sim" and "connect" not in log_meta(circle)


@pytest.mark.parametrize(
    ("text", "fix"),
    [
        ("box:1,2,3", "give box:H, box:HX,HY or box:X0..X1,Y0..Y1"),
        ("box:-1", "give half-widths > 0 m (box:HX,HY)"),
        ("radius:0", "give a radius > 0 m (radius:R)"),
        ("alt:..", "give at least one end: alt:MIN..MAX"),
        ("margin:-0.5", "give a margin >= 0 m (margin:M)"),
        ("box:2 radius:3", "shape is given twice; give it once"),
        ("wall:3", "unknown part 'wall'"),
    ],
)
def test_each_fence_part_names_its_fix(text, fix):
    with pytest.raises(fz.FenceError, match="--fence") as ei:
        fz.parse_fence_spec(text)
    assert fix in str(ei.value)


def test_fence_parts_combine():
    spec = fz.parse_fence_spec("box:-1..2,3 alt:0.5.. margin:2")
    assert spec.shape == "box" and spec.x_m == (-1.0, 2.0) and spec.y_m == (-3.0, 3.0)
    assert spec.min_alt_m == 0.5 and spec.max_alt_m is None and spec.margin_m == 2.0
