"""A second source under the vehicle's id, implausible telemetry, a key only on the vehicle
(issue 12, items 2 and 4): the bridge notices, says so, and answers with the safe action.

The "spoofer" is a second UDP socket on loopback sending unsigned frames with the vehicle's
system/component id straight to the bridge's port, while the ArduPilot stub (the real vehicle)
keeps flying. The flights run in lockstep with the stub (bridge.testing) and the spoofer sends
from a tick hook, at exact virtual times. Every flight is bounded (the harness' watchdog).
"""

from __future__ import annotations

import socket

import pytest

from bridge import dialect as dl
from bridge._simapi import load_scenario
from bridge.mavlink_io import mavutil_v2
from bridge.testing import control_s, fly_against_stub, once

STUB = {"ready_after_s": 1.0}


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle").with_overrides(duration_s=8.0)


@pytest.fixture
def sock():
    """The spoofer's UDP socket (closed after the test)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield s
    s.close()


def spoofer(sock, make_frames, *, after_samples=20, period_s=0.05, count=400):
    """A tick hook: once the flight has ``after_samples`` control samples, send the frames
    ``make_frames(fake_mav, flight)`` from ``sock`` every ``period_s`` (virtual s), at most
    ``count`` times."""
    mavutil = mavutil_v2()
    fake = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)  # the vehicle's ids
    state = {"next_s": None, "sent": 0}

    def hook(stub, flight):
        if state["sent"] >= count or len(flight.samples["t"]) < after_samples:
            return
        if state["next_s"] is not None and stub.t < state["next_s"] - 1e-9:
            return
        state["next_s"] = stub.t + period_s
        state["sent"] += 1
        for m in make_frames(fake, flight):
            sock.sendto(m.pack(fake), ("127.0.0.1", flight.link.local_port))

    hook.state = state
    return hook


def test_spoofed_heartbeat_in_another_mode_is_a_conflict_answered_by_hold_and_land(circle, sock):
    loiter = dl.COPTER_MODES["LOITER"]
    hook = spoofer(
        sock, lambda fake, flight: [fake.heartbeat_encode(2, 3, 217, loiter, 4)], period_s=0.3
    )
    result, stub = fly_against_stub(
        "ardupilot", circle, duration_s=8.0, stub_overrides=STUB, each_tick=hook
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
    pilot = once(
        lambda stub, flight: control_s(flight) >= 2.0,
        lambda stub, flight: stub.set_mode_external("LOITER"),
    )
    result, stub = fly_against_stub(
        "ardupilot", circle, duration_s=8.0, stub_overrides=STUB, each_tick=pilot
    )
    assert result.exit_code == 3, result.message + result.output
    assert result.link["heartbeat_conflicts"] == 0
    assert not any("-> LAND" in e for _, e in stub.events)


@pytest.mark.parametrize("time_ms", ["real", "future"])
def test_implausible_telemetry_is_rejected_counted_and_named(circle, time_ms, sock):
    def frames(fake, flight):
        lp = flight.link.state.local_position
        if time_ms == "future":  # a plausible position 1000 s ahead of the vehicle's clock
            return [fake.local_position_ned_encode(10**6, 50.0, 50.0, -20.0, 0, 0, 0)]
        t = lp.msg.time_boot_ms if lp else 0
        return [fake.local_position_ned_encode(t, 1e20, 1e20, -1e20, 0, 0, 0)]

    hook = spoofer(sock, frames, period_s=0.02)
    result, _ = fly_against_stub(
        "ardupilot", circle, duration_s=8.0, stub_overrides=STUB, each_tick=hook
    )
    assert result.exit_code == 0, result.message + result.output
    # every one of the ~300 sent (6 s of control at 50 Hz) is rejected (the "future" ones
    # up to CLOCK_JUMP_CONFIRM in a row: the stub's own telemetry in between resets the count)
    assert hook.state["sent"] > 250
    assert result.link["rx_implausible"] == hook.state["sent"]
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
        stub_overrides={**STUB, "signing_key": key},
        fly_overrides={"stream_timeout_s": 0.3, "ready_timeout_s": 1.5},
    )
    assert result.exit_code != 0
    assert "signed" in result.message and "no signing key" in result.message, result.message
    assert "--signing-key" in result.message
    assert "SRx_" not in result.message


def test_missed_samples_are_warned_about_while_flying_and_in_the_summary(circle):
    """A controller step slowed to 180 ms of the flight's clock (lockstep: the stub flies on
    meanwhile), a 0.1 s sample period: the loop runs late and skips samples; the console says
    so while flying and at the end, and names the vehicle clock's rate."""

    def slow(stub, flight):
        orig = flight.controller_step

        def slowed(*args, **kwargs):
            flight.clock.sleep(0.18)
            return orig(*args, **kwargs)

        flight.controller_step = slowed

    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=6.0,
        stub_overrides=STUB,
        each_tick=once(lambda stub, flight: True, slow),
        out=None,
        fly_overrides={"quiet": True},
    )
    assert result.exit_code == 0, result.message + result.output
    missed = result.loop["missed_samples"]
    assert missed >= 10, result.loop
    out = result.output
    assert "WARNING: missed" in out and "so far" in out  # while flying
    assert f"missed {missed} of" in out  # in the summary
    assert "cannot keep up with the control period" in out  # a vehicle clock at x1
    assert out.count("so far") <= 3  # rate-limited


@pytest.mark.live  # the stub paced by the wall clock at x6: the speed-up is named
def test_missed_samples_against_a_faster_vehicle_clock_name_its_speed_up(circle):
    """A controller step slowed to 30 ms of wall time, at x6 (a 0.1 s sample is 17 ms)."""
    import time

    def slow(stub, flight):
        orig = flight.controller_step

        def slowed(*args, **kwargs):
            time.sleep(0.03)
            return orig(*args, **kwargs)

        flight.controller_step = slowed

    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=6.0,
        lockstep=False,
        speedup=6.0,
        stub_overrides=STUB,
        during=slow,
        fly_overrides={"quiet": True},
    )
    assert result.exit_code == 0, result.message + result.output
    missed = result.loop["missed_samples"]
    assert missed >= 10, result.loop
    assert f"missed {missed} of" in result.output
    assert "cannot keep up with the vehicle clock at x" in result.output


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
