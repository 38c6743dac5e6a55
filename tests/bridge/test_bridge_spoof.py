"""A second source under the vehicle's id, implausible telemetry, a key only on the vehicle
(issue 12, items 2 and 4): the bridge notices, says so, and answers with the safe action.

The "spoofer" is a second UDP socket on loopback sending unsigned frames with the vehicle's
system/component id straight to the bridge's port, while the ArduPilot stub (the real vehicle)
keeps flying. Every flight is bounded (the harness' watchdog).
"""

from __future__ import annotations

import socket
import time

import pytest

from bridge import dialect as dl
from bridge._simapi import load_scenario
from bridge.mavlink_io import mavutil_v2
from bridge.testing import fly_against_stub, wait_until

SPEED = 6.0
STUB = {"ready_after_s": 1.0}


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle").with_overrides(duration_s=8.0)


def spoofer(make_frames, *, after_samples: int = 20, period_s: float = 0.05, count: int = 400):
    """A ``during`` helper: once the flight has ``after_samples`` control samples, send the
    frames ``make_frames(fake_mav, flight)`` from a second socket every ``period_s``."""
    mavutil = mavutil_v2()

    def run(stub, flight):
        if not wait_until(lambda: len(flight.samples["t"]) >= after_samples, 30.0):
            return
        port = flight.link.local_port
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        fake = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the vehicle's ids
        try:
            for _ in range(count):
                if flight.stop_requested:
                    break
                for m in make_frames(fake, flight):
                    sock.sendto(m.pack(fake), ("127.0.0.1", port))
                time.sleep(period_s)
        finally:
            sock.close()

    return run


def test_spoofed_heartbeat_in_another_mode_is_a_conflict_answered_by_hold_and_land(circle):
    loiter = dl.COPTER_MODES["LOITER"]
    during = spoofer(
        lambda fake, flight: [fake.heartbeat_encode(2, 3, 217, loiter, 4)], period_s=0.3
    )
    result, stub = fly_against_stub(
        "ardupilot", circle, duration_s=8.0, speedup=SPEED, stub_overrides=STUB, during=during
    )
    assert result.exit_code == 8, result.message + result.output
    assert "two sources claim to be system 1" in result.message
    assert "signing recommended" in result.message
    assert "GUIDED armed" in result.message and "LOITER armed" in result.message
    assert result.link["heartbeat_conflicts"] >= 1 and "conflict" in result.link
    # the safe action on the real vehicle: zero-velocity hold, then LAND, landed and disarmed
    t_land = next(t for t, e in stub.events if "-> LAND" in e)
    before = [s for s in stub.setpoints if t_land - 0.8 < s.t_s < t_land]
    assert before and all((s.vx, s.vy, s.vz, s.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for s in before)
    assert any("disarmed (landed)" in e for _, e in stub.events), stub.events


def test_a_real_mode_change_still_stops_commanding_with_exit_3(circle):
    def pilot(stub, flight):
        if wait_until(lambda: len(flight.samples["t"]) >= 20, 30.0):
            stub.set_mode_external("LOITER")

    result, stub = fly_against_stub(
        "ardupilot", circle, duration_s=8.0, speedup=SPEED, stub_overrides=STUB, during=pilot
    )
    assert result.exit_code == 3, result.message + result.output
    assert result.link["heartbeat_conflicts"] == 0
    assert not any("-> LAND" in e for _, e in stub.events)


@pytest.mark.parametrize("time_ms", ["real", "future"])
def test_implausible_telemetry_is_rejected_counted_and_named(circle, time_ms):
    def frames(fake, flight):
        lp = flight.link.state.local_position
        if time_ms == "future":  # a plausible position 1000 s ahead of the vehicle's clock
            return [fake.local_position_ned_encode(10**6, 50.0, 50.0, -20.0, 0, 0, 0)]
        t = lp.msg.time_boot_ms if lp else 0
        return [fake.local_position_ned_encode(t, 1e20, 1e20, -1e20, 0, 0, 0)]

    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=8.0,
        speedup=SPEED,
        stub_overrides=STUB,
        during=spoofer(frames, period_s=0.02),
    )
    assert result.exit_code == 0, result.message + result.output
    assert result.link["rx_implausible"] > 20
    assert "rejected as implausible" in result.output
    why = " ".join(result.link["implausible"])
    assert ("position 1e+20 m" if time_ms == "real" else "off the vehicle clock") in why
    assert "no vehicle HEARTBEAT" not in result.output
    assert result.metrics["rmse_pos_tail_m"] < 0.05


def test_signing_key_only_on_the_vehicle_is_named(circle):
    key = bytes(range(7, 39))
    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=2.0,
        speedup=SPEED,
        stub_overrides={**STUB, "signing_key": key},
        fly_overrides={"stream_timeout_s": 0.3, "ready_timeout_s": 1.5},
    )
    assert result.exit_code != 0
    assert "signed" in result.message and "no signing key" in result.message, result.message
    assert "--signing-key" in result.message
    assert "SRx_" not in result.message


def test_missed_samples_are_warned_about_while_flying_and_in_the_summary(circle):
    """A controller step slowed to 30 ms of wall time, at x6 (a 0.1 s sample is 17 ms): the
    loop runs late and skips samples; the console says so while flying and at the end, and
    names the speed-up."""

    def slow(stub, flight):
        orig = flight._controller_step

        def slowed(*args, **kwargs):
            time.sleep(0.03)
            return orig(*args, **kwargs)

        flight._controller_step = slowed

    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=6.0,
        speedup=SPEED,
        stub_overrides=STUB,
        during=slow,
        out=None,
        fly_overrides={"quiet": True},
    )
    assert result.exit_code == 0, result.message + result.output
    missed = result.loop["missed_samples"]
    assert missed >= 10, result.loop
    out = result.output
    assert "WARNING: missed" in out and "so far" in out  # while flying
    assert f"missed {missed} of" in out  # in the summary
    assert "cannot keep up with the vehicle clock at x" in out
    assert out.count("so far") <= 3  # rate-limited


class _Hb:
    def __init__(self, mode: int, armed: bool) -> None:
        self.custom_mode = mode
        self.base_mode = dl.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0

    def get_srcSystem(self) -> int:
        return 1

    def get_srcComponent(self) -> int:
        return 1


def test_conflict_watch_flip_flop_versus_the_bridges_own_changes():
    """A state that comes back within 3 s is a conflict; arming and the mode switch the bridge
    made itself are forgotten when control starts, so a pilot taking over right after them is
    a mode change (exit 3), not a conflict (found on PX4 SITL: armed in HOLD, OFFBOARD, then
    the GCS chose HOLD)."""
    from bridge.mavlink_io import Link

    hold, offboard = 50593792, 393216  # PX4 AUTO.LOITER, OFFBOARD
    link = Link("udpin:127.0.0.1:0")
    try:
        seq = [(hold, False), (hold, True), (offboard, True)]
        for i, (m, a) in enumerate(seq):
            link._note_heartbeat(_Hb(m, a), 100.0 + 0.5 * i)
        link.forget_heartbeat_states()  # control starts
        link._note_heartbeat(_Hb(offboard, True), 101.6)
        link._note_heartbeat(_Hb(hold, True), 102.0)  # the pilot: HOLD
        link._note_heartbeat(_Hb(hold, True), 103.0)
        assert link.conflict is None and link.stats.heartbeat_conflicts == 0
        link._note_heartbeat(_Hb(offboard, True), 103.5)  # ... and back: two sources
        assert link.conflict is not None and link.conflict_states[0] == (offboard, True)
    finally:
        link.close()
