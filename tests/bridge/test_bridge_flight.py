"""Flights of the bridge against the plant stub over loopback (both dialects), and the faults.

Every flight runs the stub 6x faster than real time, paced by the stub's clock; a watchdog
stops any flight after 60 s of wall time (bounded).

Tolerance vs the offline simulation (``sim.simulation.run`` of the same scenario and plant):
the bridge's position RMSE must be within 15 % of the offline RMSE, its tail RMSE below
2 cm and the two trajectories within 5 cm of each other once converged (t >= 3 s).
Why not tighter: over MAVLink each command reaches the plant one or two physics ticks
(10-20 ms of simulated time) plus the wall latency times the speed-up after its sample,
where the offline simulation applies it at the sample instant; an offline run with 10-30 ms
of delay moves the RMSE by up to 3 %, and on a loaded 2-core machine a few samples can be
late (also counted in the flight's loop statistics). Measured: within 1-8 %.
"""

import math
import socket
import time

import numpy as np
import pytest

from bridge import dialect as dl
from bridge import setpoint as sp
from bridge._simapi import compute_metrics, load_scenario, offline_run
from bridge.flight import Flight, FlyOptions
from bridge.mavlink_io import mavutil_v2
from bridge.testing import fly_against_stub, wait_until

DURATION = 12.0
SPEED = 6.0
STUB = {"ready_after_s": 1.0}


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle").with_overrides(duration_s=DURATION)


@pytest.fixture(scope="module")
def offline(circle):
    log = offline_run(circle)
    return log, compute_metrics(log)


def fly(*args, **kw):
    return fly_against_stub(*args, speedup=SPEED, **kw)


def control_time(stub, flight, t_s, timeout_s=20.0):
    """Wait until the flight's control loop has run ``t_s`` seconds (its sample count)."""
    return wait_until(lambda: len(flight.samples["t"]) * 0.1 >= t_s, timeout_s)


def check_close_to_offline(result, offline):
    log_off, m_off = offline
    m = result.metrics
    assert m["rmse_pos_m"] == pytest.approx(m_off["rmse_pos_m"], rel=0.15)
    assert m["rmse_pos_tail_m"] < 0.02
    assert m["max_abs_u"] <= 1.0 + 1e-12
    lg = result.log
    n = min(len(lg), len(log_off))
    dev = np.linalg.norm(lg.state[:n, :3] - log_off.state[:n, :3], axis=1)
    assert float(dev[lg.t[:n] >= 3.0].max()) < 0.05
    return dev


@pytest.mark.parametrize("dialect", ["ardupilot", "px4"])
def test_flight_tracks_like_the_offline_simulation(dialect, circle, offline, tmp_path):
    result, stub = fly(
        dialect,
        circle,
        duration_s=DURATION,
        stub_overrides=STUB,
        fly_overrides={"log_dir": str(tmp_path), "json_path": str(tmp_path / "m.json")},
    )
    assert result.exit_code == 0, result.message + result.output
    assert result.dialect == dialect
    assert len(result.log) + result.loop["missed_samples"] == round(DURATION / 0.1)
    assert result.loop["missed_samples"] <= 2
    assert result.loop["hold_samples"] == 0
    check_close_to_offline(result, offline)
    # what the vehicle received: velocity + yaw-rate setpoints in LOCAL_NED, about every 0.1 s
    obeyed = [s for s in stub.setpoints if s.obeyed and s.t_s >= stub.control_start_t]
    assert {s.type_mask for s in obeyed} == {sp.TYPE_MASK_VELOCITY_YAW_RATE}
    assert {s.frame for s in obeyed} == {sp.MAV_FRAME_LOCAL_NED}
    gaps = np.diff([s.t_s for s in obeyed])
    assert np.median(gaps) == pytest.approx(0.1, abs=0.011)
    # the end: hold, then LAND; the vehicle lands
    assert any(
        dl.DIALECTS[dialect].mode_name(dl.DIALECTS[dialect].land_mode) in e for _, e in stub.events
    )
    # outputs: the simulator's log format, the JSON, the tlog
    assert {"npz", "csv", "json", "tlog", "bridge_npz"} <= set(result.files)
    from sim.log import SimLog

    again = SimLog.load(result.files["npz"])
    assert compute_metrics(again)["rmse_pos_m"] == pytest.approx(result.metrics["rmse_pos_m"])
    import json

    doc = json.loads((tmp_path / "m.json").read_text())
    assert {"scenario", "controller", "metrics", "flight"} <= set(doc)
    assert doc["flight"]["loop"]["period_jitter_ms"]["p50"] is not None
    if dialect == "ardupilot":
        mavutil = mavutil_v2()
        tl = mavutil.mavlink_connection(result.files["tlog"])
        seen = set()
        for _ in range(200_000):
            m = tl.recv_match(blocking=False)
            if m is None:
                break
            seen.add(m.get_type())
        tl.close()
        assert {
            "SET_POSITION_TARGET_LOCAL_NED",
            "LOCAL_POSITION_NED",
            "HEARTBEAT",
            "COMMAND_ACK",
        } <= seen


def test_telemetry_pause_holds_then_recovers(circle):
    def pause(stub, flight):
        if control_time(stub, flight, 4.0):
            stub.pause_telemetry(1.0)

    result, stub = fly("px4", circle, duration_s=10.0, stub_overrides=STUB, during=pause)
    assert result.exit_code == 0, result.message + result.output  # PX4 stayed in OFFBOARD
    holds = result.loop["hold_samples"]
    assert 4 <= holds <= 12
    assert "WARNING: telemetry is" in result.output and "holding zero velocity" in result.output
    assert "resuming control" in result.output
    t_pause = next(t for t, e in stub.events if "paused" in e)
    during = [s for s in stub.setpoints if t_pause + 0.4 < s.t_s < t_pause + 0.95]
    assert during and all((s.vx, s.vy, s.vz, s.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for s in during)
    assert max(np.diff([s.t_s for s in during] or [0.0])) < 0.5  # hold stream kept PX4 alive
    err = result.log.position_error
    assert float(err[result.log.t >= 8.0].max()) < 0.05  # recovered


def test_mode_changed_by_someone_else_stops_commanding(circle):
    def pilot(stub, flight):
        if control_time(stub, flight, 3.0):
            stub.set_mode_external("LOITER")

    t0 = time.monotonic()
    result, stub = fly("ardupilot", circle, duration_s=10.0, stub_overrides=STUB, during=pilot)
    assert result.exit_code == 3
    assert "left GUIDED" in result.message and "LOITER" in result.message
    assert "stopped commanding" in result.message
    t_change = next(t for t, e in stub.events if "externally" in e)
    # the next heartbeat (1 Hz) shows the change; after it the bridge steers no more: while it
    # checks for contradicting heartbeats (mode_change_confirm_s = 2.5 s, issue 12 item 2) it
    # sends only zero-velocity setpoints, which LOITER ignores, then nothing at all
    late = [s for s in stub.setpoints if s.t_s > t_change + 1.2]
    assert all((s.vx, s.vy, s.vz, s.yaw_rate, s.obeyed) == (0, 0, 0, 0, False) for s in late)
    assert [s for s in late if s.t_s > t_change + 1.2 + 2.5 + 0.3] == []
    assert not any("LAND" in e for _, e in stub.events)  # no exit action: the pilot has control
    assert time.monotonic() - t0 < 30


def test_offboard_refused_is_a_clear_error(circle):
    result, stub = fly(
        "px4", circle, duration_s=5.0, stub_overrides={**STUB, "refuse_offboard": True}
    )
    assert result.exit_code == 5
    assert "OFFBOARD refused" in result.message and "DENIED" in result.message
    assert result.log is None
    assert not stub.armed and any(
        "disarmed" in e for _, e in stub.events
    )  # left safe on the ground


def test_vehicle_never_ready_is_a_clear_error(circle):
    result, stub = fly(
        "ardupilot",
        circle,
        duration_s=5.0,
        stub_overrides={"ready_after_s": 1e6},
        fly_overrides={"ready_timeout_s": 3.0},
    )
    assert result.exit_code == 5
    assert "EKF_POS_HORIZ_ABS" in result.message and "3 s (vehicle time)" in result.message
    assert not stub.armed and stub.mode_name == "STABILIZE"


def test_no_heartbeat_is_a_clear_error_within_the_timeout(circle):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a port where nobody answers
    silent.bind(("127.0.0.1", 0))
    try:
        port = silent.getsockname()[1]
        flight = Flight(
            FlyOptions(
                connect=f"udpout:127.0.0.1:{port}",
                scenario=circle,
                heartbeat_timeout_s=1.0,
                quiet=True,
            )
        )
        t0 = time.monotonic()
        result = flight.run()
        elapsed = time.monotonic() - t0
    finally:
        silent.close()
    assert result.exit_code == 4
    assert "no vehicle HEARTBEAT" in result.message and "1.0 s" in result.message
    assert elapsed < 5.0  # includes the controller warm-up


def _injector(port, flight, mavutil):
    """Garbage bytes, a foreign vehicle (sys 42) and a foreign component of sys 1, sent to ``port``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foreign = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    other_comp = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=99)
    rng = np.random.default_rng(3)
    n = 0
    try:
        while not flight.stop_requested and n < 2000:
            frames = [
                bytes(rng.integers(0, 256, 40, dtype=np.uint8)),
                b"\xfd\x09\x00\x00\x00\x01\x01" + bytes(20),  # truncated/bad-CRC MAVLink 2 frame
                foreign.heartbeat_encode(2, 3, 217, 5, 4).pack(foreign),  # sys 42 in LOITER
                foreign.local_position_ned_encode(10**6, 100.0, 100.0, -50.0, 9.0, 9.0, 9.0).pack(
                    foreign
                ),
                other_comp.heartbeat_encode(2, 3, 217, 9, 4).pack(
                    other_comp
                ),  # "LAND" from comp 99
                other_comp.local_position_ned_encode(10**6, -7.0, 7.0, -9.0, 0, 0, 0).pack(
                    other_comp
                ),
            ]
            for f in frames:
                sock.sendto(f, ("127.0.0.1", port))
            n += 1
            time.sleep(0.02)
    finally:
        sock.close()


def test_malformed_bytes_and_other_systems_are_ignored(circle, offline):
    mavutil = mavutil_v2()

    def inject(stub, flight):
        # from the moment the bridge has locked onto the vehicle (sys 1) until the end
        if not wait_until(
            lambda: (
                flight.link is not None
                and flight.link.target_system == 1
                and flight.link.local_port
            ),
            10.0,
        ):
            return
        _injector(flight.link.local_port, flight, mavutil)

    result, _stub = fly(
        "ardupilot", circle, duration_s=DURATION, stub_overrides=STUB, during=inject
    )
    assert result.exit_code == 0, result.message + result.output
    assert result.link["rx_bad"] > 100 and result.link["rx_other_system"] > 100
    check_close_to_offline(result, offline)


def test_signing_rejects_an_unsigned_spoofer(circle, tmp_path):
    key = bytes(range(100, 132))
    keyfile = tmp_path / "key.bin"
    keyfile.write_bytes(key)
    mavutil = mavutil_v2()

    def spoof(stub, flight):
        if not wait_until(lambda: flight.link is not None and flight.link.local_port, 10.0):
            return
        port = flight.link.local_port
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fake = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the vehicle's own ids
        try:
            for _ in range(1000):
                if flight.stop_requested:
                    break
                for m in (
                    fake.heartbeat_encode(2, 3, 217, 5, 4),  # "LOITER": would stop the flight
                    fake.local_position_ned_encode(10**6, 50.0, 50.0, -20.0, 0, 0, 0),
                ):
                    sock.sendto(m.pack(fake), ("127.0.0.1", port))
                time.sleep(0.02)
        finally:
            sock.close()

    result, stub = fly(
        "px4",
        circle,
        duration_s=6.0,
        stub_overrides={**STUB, "signing_key": key},
        fly_overrides={"signing_key": str(keyfile), "frame": "body"},
        during=spoof,
    )
    assert result.exit_code == 0, result.message + result.output
    assert result.link["rx_unsigned_rejected"] > 50
    assert result.metrics["rmse_pos_tail_m"] < 0.02
    obeyed = [s for s in stub.setpoints if s.obeyed and s.t_s >= stub.control_start_t]
    assert {s.frame for s in obeyed} == {sp.MAV_FRAME_BODY_NED}


def test_ctrl_c_holds_then_lands(circle):
    def interrupt(stub, flight):
        if control_time(stub, flight, 2.0):
            flight.request_stop()

    result, stub = fly("ardupilot", circle, duration_s=10.0, stub_overrides=STUB, during=interrupt)
    assert result.exit_code == 130
    t_land = next(t for t, e in stub.events if "-> LAND" in e)
    before = [s for s in stub.setpoints if t_land - 0.8 < s.t_s < t_land]
    assert before and all((s.vx, s.vy, s.vz, s.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for s in before)
    assert math.isclose(len(result.log) * 0.1, 2.0, abs_tol=0.5)


class _Exploding:
    """A controller that raises (controllers must not, but the bridge must survive one)."""

    def step(self, x, t):
        raise RuntimeError("boom")

    feedback = step


class _NaN:
    def step(self, x, t):
        from types import SimpleNamespace

        return SimpleNamespace(u0=np.full(4, np.nan))


def test_controller_failure_falls_back_to_saturated_lbsc(circle):
    import io

    from rti_nmpc import LbscController

    out = io.StringIO()
    flight = Flight(FlyOptions(connect="udpout:127.0.0.1:9", scenario=circle, quiet=True), out=out)
    lbsc = LbscController(circle.controller_vehicle, circle.reference(), circle.nmpc)
    x = np.array([0.3, -0.2, 0.5, 0.1, 0.0, 0.0, 0.0, 0.0])
    expect = (
        LbscController(circle.controller_vehicle, circle.reference(), circle.nmpc).step(x, 1.0).u0
    )
    for bad in (_Exploding(), _NaN()):
        res = flight._controller_step(bad, lbsc, x, 1.0, prepared=False)
        np.testing.assert_allclose(res.u0, expect)
        assert res.fallback.value == "bridge_lbsc" and np.all(np.abs(res.u0) <= 1.0)
    assert "raised RuntimeError: boom; LBSC fallback" in out.getvalue()
    assert "non-finite command: LBSC fallback" in out.getvalue()
