"""Flights of the bridge against the plant stub over loopback (both dialects), and the faults.

Every flight runs in lockstep with the stub (``bridge.testing``: one virtual clock that
advances only while the flight waits), so CPU load cannot change a flight's outcome (checked
by ``test_the_same_flight_gives_the_same_log_under_cpu_load``); faults are injected at exact
virtual times by tick hooks. A watchdog stops any flight after 60 s of wall time (bounded).

Tolerance vs the offline simulation (``sim.simulation.run`` of the same scenario and plant):
the bridge's position RMSE must be within 5 % of the offline RMSE, its tail RMSE below
2 cm and the two trajectories within 1 cm of each other once converged (t >= 3 s).
Why not tighter: over MAVLink each command reaches the plant at the next physics tick (up to
10 ms of simulated time) after its sample, where the offline simulation applies it at the
sample instant; an offline run with 10-30 ms of delay moves the RMSE by up to 3 %.
Measured (lockstep, 12 s circle): -0.5 % (ArduPilot), +0.8 % (PX4), 2 mm after 3 s.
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
from bridge.lockstep import LockstepClock
from bridge.mavlink_io import mavutil_v2
from bridge.testing import control_s, fly_against_stub, make_stub, once

DURATION = 12.0
STUB = {"ready_after_s": 1.0}


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle").with_overrides(duration_s=DURATION)


@pytest.fixture(scope="module")
def offline(circle):
    log = offline_run(circle)
    return log, compute_metrics(log)


def fly(*args, **kw):
    return fly_against_stub(*args, **kw)  # lockstep (the default)


def after_control_s(t_s, action):
    """A tick hook: ``action(stub, flight)`` once the control loop has run ``t_s`` seconds."""
    return once(lambda stub, flight: control_s(flight) >= t_s, action)


def check_close_to_offline(result, offline):
    log_off, m_off = offline
    m = result.metrics
    assert m["rmse_pos_m"] == pytest.approx(m_off["rmse_pos_m"], rel=0.05)
    assert m["rmse_pos_tail_m"] < 0.02
    assert m["max_abs_u"] <= 1.0 + 1e-12
    lg = result.log
    n = min(len(lg), len(log_off))
    dev = np.linalg.norm(lg.state[:n, :3] - log_off.state[:n, :3], axis=1)
    assert float(dev[lg.t[:n] >= 3.0].max()) < 0.01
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
    assert len(result.log) == round(DURATION / 0.1)
    assert result.loop["missed_samples"] == 0  # lockstep: no sample is ever late
    assert result.loop["hold_samples"] == 0
    check_close_to_offline(result, offline)
    # what the vehicle received: velocity + yaw-rate setpoints in LOCAL_NED, about every 0.1 s
    obeyed = [s for s in stub.setpoints if s.obeyed and s.t_s >= stub.control_start_t]
    assert {s.type_mask for s in obeyed} == {sp.TYPE_MASK_VELOCITY_YAW_RATE}
    assert {s.frame for s in obeyed} == {sp.MAV_FRAME_LOCAL_NED}
    gaps = np.diff([s.t_s for s in obeyed])
    assert np.median(gaps) == pytest.approx(0.1, abs=1e-9)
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


def _replay(result, stub):
    """What must be the same in two runs of one lockstep flight: the log's arrays, the loop's
    counts, and every setpoint the stub received (time and values)."""
    lg = result.log
    arrays = {k: getattr(lg, k) for k in ("t", "state", "measured", "reference", "input")}
    arrays["status"] = lg.status
    arrays["fallback"] = lg.fallback
    arrays["setpoints"] = np.array([(s.t_s, s.vx, s.vy, s.vz, s.yaw_rate) for s in stub.setpoints])
    counts = {k: result.loop[k] for k in ("missed_samples", "hold_samples")}
    return arrays, counts, [e for _, e in stub.events]


def test_the_same_flight_gives_the_same_log_under_cpu_load(circle, cpu_hog):
    """Lockstep: a flight (with a telemetry pause, so holds too) run twice, the second time
    with both cores busy, gives identical state/command arrays and setpoint streams."""

    def run():
        pause = after_control_s(2.0, lambda stub, flight: stub.pause_telemetry(0.8))
        r, stub = fly("px4", circle, duration_s=5.0, stub_overrides=STUB, each_tick=pause)
        assert r.exit_code == 0, r.message + r.output
        return _replay(r, stub)

    quiet = run()
    with cpu_hog():
        loaded = run()
    arrays_q, counts_q, events_q = quiet
    arrays_l, counts_l, events_l = loaded
    assert counts_q == counts_l and counts_q["hold_samples"] > 0
    assert events_q == events_l
    for k, a in arrays_q.items():
        np.testing.assert_array_equal(a, arrays_l[k], err_msg=k)


def test_telemetry_pause_holds_then_recovers(circle):
    pause = after_control_s(4.0, lambda stub, flight: stub.pause_telemetry(1.0))
    result, stub = fly("px4", circle, duration_s=10.0, stub_overrides=STUB, each_tick=pause)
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
    pilot = after_control_s(3.0, lambda stub, flight: stub.set_mode_external("LOITER"))
    t0 = time.monotonic()
    result, stub = fly("ardupilot", circle, duration_s=10.0, stub_overrides=STUB, each_tick=pilot)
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
        stub = make_stub("ardupilot", circle)
        stub.stop()  # no vehicle at all: the virtual clock runs on without a stub behind it
        clock = LockstepClock(stub)
        flight = Flight(
            FlyOptions(
                connect=f"udpout:127.0.0.1:{port}",
                scenario=circle,
                heartbeat_timeout_s=1.0,
                quiet=True,
            ),
            clock=clock,
        )
        result = flight.run()
    finally:
        silent.close()
    assert result.exit_code == 4
    assert "no vehicle HEARTBEAT" in result.message and "1.0 s" in result.message
    assert clock.t_s == pytest.approx(1.0, abs=0.05)  # gave up once the timeout (clock s) ran out


def _injector(sock, mavutil):
    """A tick hook: every 2nd tick (20 ms) garbage bytes, a foreign vehicle (sys 42) and a
    foreign component of sys 1, sent from ``sock`` to the flight's link, from the moment the
    bridge has locked onto the vehicle (sys 1) until the end."""
    foreign = mavutil.mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    other_comp = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=99)
    rng = np.random.default_rng(3)
    ticks = 0

    def hook(stub, flight):
        nonlocal ticks
        link = getattr(flight, "link", None)
        if link is None or link.target_system != 1 or not link.local_port:
            return
        ticks += 1
        if ticks % 2:
            return
        frames = [
            bytes(rng.integers(0, 256, 40, dtype=np.uint8)),
            b"\xfd\x09\x00\x00\x00\x01\x01" + bytes(20),  # truncated/bad-CRC MAVLink 2 frame
            foreign.heartbeat_encode(2, 3, 217, 5, 4).pack(foreign),  # sys 42 in LOITER
            foreign.local_position_ned_encode(10**6, 100.0, 100.0, -50.0, 9.0, 9.0, 9.0).pack(
                foreign
            ),
            other_comp.heartbeat_encode(2, 3, 217, 9, 4).pack(other_comp),  # "LAND", comp 99
            other_comp.local_position_ned_encode(10**6, -7.0, 7.0, -9.0, 0, 0, 0).pack(other_comp),
        ]
        for f in frames:
            sock.sendto(f, ("127.0.0.1", link.local_port))
        hook.rounds += 1

    hook.rounds = 0
    return hook


def test_malformed_bytes_and_other_systems_are_ignored(circle, offline):
    mavutil = mavutil_v2()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    inject = _injector(sock, mavutil)
    try:
        result, _stub = fly(
            "ardupilot", circle, duration_s=DURATION, stub_overrides=STUB, each_tick=inject
        )
    finally:
        sock.close()
    assert result.exit_code == 0, result.message + result.output
    # every foreign frame counted (4 a round), and at least the two broken ones of each round
    assert inject.rounds > 1000 and result.link["rx_other_system"] >= 4 * inject.rounds
    assert result.link["rx_bad"] >= 2 * inject.rounds
    check_close_to_offline(result, offline)


def test_signing_rejects_an_unsigned_spoofer(circle, tmp_path):
    key = bytes(range(100, 132))
    keyfile = tmp_path / "key.bin"
    keyfile.write_bytes(key)
    mavutil = mavutil_v2()

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fake = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the vehicle's own ids
    sent = 0

    def spoof(stub, flight):  # every 2nd tick (20 ms) once the link is up
        nonlocal sent
        link = getattr(flight, "link", None)
        if link is None or not link.local_port or stub.next_tick_s * 100 % 2 > 0.5:
            return
        for m in (
            fake.heartbeat_encode(2, 3, 217, 5, 4),  # "LOITER": would stop the flight
            fake.local_position_ned_encode(10**6, 50.0, 50.0, -20.0, 0, 0, 0),
        ):
            sock.sendto(m.pack(fake), ("127.0.0.1", link.local_port))
            sent += 1

    try:
        result, stub = fly(
            "px4",
            circle,
            duration_s=6.0,
            stub_overrides={**STUB, "signing_key": key},
            fly_overrides={"signing_key": str(keyfile), "frame": "body"},
            each_tick=spoof,
        )
    finally:
        sock.close()
    assert result.exit_code == 0, result.message + result.output
    assert sent > 500 and result.link["rx_unsigned_rejected"] > 500
    assert result.metrics["rmse_pos_tail_m"] < 0.02
    obeyed = [s for s in stub.setpoints if s.obeyed and s.t_s >= stub.control_start_t]
    assert {s.frame for s in obeyed} == {sp.MAV_FRAME_BODY_NED}


def test_ctrl_c_holds_then_lands(circle):
    interrupt = after_control_s(2.0, lambda stub, flight: flight.request_stop())
    result, stub = fly(
        "ardupilot", circle, duration_s=10.0, stub_overrides=STUB, each_tick=interrupt
    )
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
        res = flight.controller_step(bad, lbsc, x, 1.0, prepared=False)
        np.testing.assert_allclose(res.u0, expect)
        assert res.fallback.value == "bridge_lbsc" and np.all(np.abs(res.u0) <= 1.0)
    assert "raised RuntimeError: boom; LBSC fallback" in out.getvalue()
    assert "non-finite command: LBSC fallback" in out.getvalue()


def test_a_sitl_style_stub_pushing_to_the_bridges_udpin_port(circle, tmp_path):
    """The stub sends to the bridge's udpin port (ArduPilot SITL's udpclient output), the exit
    action LOITER (the lockstep twin of the live ``fly`` CLI test)."""
    result, stub = fly(
        "ardupilot",
        circle,
        duration_s=4.0,
        stub_pushes=True,
        stub_overrides=STUB,
        fly_overrides={"takeoff_alt_m": 1.5, "on_exit": "loiter", "log_dir": str(tmp_path)},
    )
    assert result.exit_code == 0, result.message + result.output
    assert len(result.log) == 40 and result.loop["missed_samples"] == 0
    assert result.metrics["rmse_pos_m"] < 0.6
    assert (tmp_path / "circle-flight.csv").is_file() and "tlog" in result.files
    assert any("LOITER" in e for _, e in stub.events)


def test_set_message_interval_refused_falls_back_to_request_data_stream(circle):
    result, _stub = fly(
        "ardupilot",
        circle,
        duration_s=3.0,
        stub_overrides={**STUB, "refuse_message_interval": True},
        out=None,
        fly_overrides={"quiet": False},
    )
    assert result.exit_code == 0, result.message + result.output
    out = result.output
    assert "SET_MESSAGE_INTERVAL not accepted" in out and "REQUEST_DATA_STREAM" in out
    assert len(result.log) == 30 and result.loop["missed_samples"] == 0


def test_px4_flight_on_odometry_telemetry(circle):
    result, stub = fly(
        "px4", circle, duration_s=3.0, stub_overrides=STUB, fly_overrides={"telemetry": "odometry"}
    )
    assert result.exit_code == 0, result.message + result.output
    assert dl.MSG_ID_ODOMETRY in stub.streams  # asked for, and flown on
    assert len(result.log) == 30 and result.metrics["rmse_pos_m"] < 0.6
    assert any("AUTO.LAND" in e for _, e in stub.events)


def test_the_vehicle_clock_runs_at_the_rate_of_the_lockstep_clock(circle):
    """The link's vehicle clock estimate sees rate 1.0 (telemetry stamped with the stub's time,
    received at the same virtual time) and predicts the stub's clock exactly."""
    rates, offsets = [], []

    def watch(stub, flight):
        link = flight.link
        if link is not None and link.vclock.known and link.vclock.span_s() >= 0.5:
            rates.append(link.vclock.rate)
            offsets.append(link.vclock.now() - stub.t)

    result, _ = fly("px4", circle, duration_s=3.0, stub_overrides=STUB, each_tick=watch)
    assert result.exit_code == 0, result.message + result.output
    assert len(rates) > 500
    np.testing.assert_allclose(rates, 1.0, atol=1e-9)
    assert max(abs(o) for o in offsets) <= 0.0105  # at most one 10 ms tick behind
