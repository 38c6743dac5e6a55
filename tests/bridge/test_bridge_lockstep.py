"""The lockstep clock (bridge.lockstep): virtual time, the delivery handshake and its guards."""

import struct

import pytest

from bridge import dialect as dl
from bridge import lockstep
from bridge.lockstep import LockstepClock, LockstepError
from bridge.mavlink_io import Link
from bridge.testing import make_stub


@pytest.fixture
def pair():
    """A lockstep stub (ArduPilot, EKF ready after 0.5 s) and a Link on its clock."""
    stub = make_stub("ardupilot", "circle", ready_after_s=0.5)
    clock = LockstepClock(stub, guard_s=0.3)
    link = Link(f"udpout:127.0.0.1:{stub.local_port}", clock=clock)
    yield stub, clock, link
    link.close()
    stub.stop()


def test_virtual_time_advances_only_in_waits_one_tick_at_a_time(pair):
    stub, clock, link = pair
    t0 = clock.monotonic()
    assert clock.monotonic() == t0 and stub.t == 0.0  # reading the clock takes no time
    clock.sleep(0.255)
    assert clock.monotonic() - t0 == pytest.approx(0.255, abs=1e-12)
    assert stub.t == pytest.approx(0.25) and clock.ticks == 25  # whole 10 ms ticks only
    # the stub learns of its client from the link's first datagram (its heartbeat, sent by the
    # wait); the stub's next 1 Hz heartbeat (t = 1 s) then ends the wait at that very tick
    link.wait_heartbeat(2.0)
    assert clock.ticks == 100 and clock.t_s == pytest.approx(1.0)


def test_a_command_is_answered_at_the_same_virtual_instant(pair):
    stub, clock, link = pair
    link.wait_heartbeat(2.0)
    t = clock.t_s
    result = link.request_message_interval(dl.MSG_ID_ATTITUDE, 50.0)
    assert result == dl.MAV_RESULT_ACCEPTED
    assert clock.t_s == t  # the stub read the command and its ACK was read before time moved
    assert link.wait_for(lambda: link.state.attitude is not None, 0.05)
    assert link.state.attitude.msg.time_boot_ms == round(stub.t * 1000)  # no lag: same tick


def test_a_datagram_lost_on_the_way_to_the_stub_is_a_clear_error_not_a_hang(pair):
    stub, clock, link = pair
    link.wait_heartbeat(2.0)
    sock = link.conn.port
    sock.sent[stub.local_port] += 1  # counted as sent, never delivered
    with pytest.raises(LockstepError, match=r"1 datagram\(s\) the flight sent the stub"):
        clock.sleep(0.01)


def test_a_flight_that_never_reads_its_link_is_stopped(pair, monkeypatch):
    _stub, clock, link = pair
    monkeypatch.setattr(lockstep, "STARVED_WAITS", 50)
    link.send_heartbeat()  # the stub now knows its client
    clock.sleep(1.05)  # ... and sent it its heartbeat: unread
    with pytest.raises(LockstepError, match="read none"):
        for _ in range(100):
            clock.wait_readable(link.conn.port.fileno(), 0.1)  # ... and never reads


def test_a_busy_loop_on_the_clock_is_stopped(pair, monkeypatch):
    _stub, clock, _link = pair
    monkeypatch.setattr(lockstep, "BUSY_READS", 1000)
    with pytest.raises(LockstepError, match="without a wait"):
        for _ in range(2000):
            clock.monotonic()
    clock.sleep(0.01)  # a wait resets the count
    for _ in range(900):
        clock.monotonic()


def test_a_started_stub_is_refused():
    stub = make_stub("px4", "circle").start()
    try:
        with pytest.raises(LockstepError, match="not started"):
            LockstepClock(stub)
    finally:
        stub.stop()


def test_the_tlog_and_the_vehicle_clock_run_on_the_lockstep_clock(tmp_path):
    """The .tlog stamps are the link's clock (virtual s on the epoch), the vehicle clock rate
    is 1.0 of it: identification places setpoints by these stamps."""
    stub = make_stub("px4", "circle", ready_after_s=0.5)
    clock = LockstepClock(stub)
    tlog = tmp_path / "l.tlog"
    link = Link(f"udpout:127.0.0.1:{stub.local_port}", clock=clock, tlog=tlog)
    try:
        link.wait_heartbeat(2.0)
        t_first = clock.t_s
        link.wait_for(lambda: False, 2.0)
        assert link.vclock.rate == pytest.approx(1.0, abs=1e-12)
        t_last = clock.t_s
    finally:
        link.close()
        stub.stop()
    data = tlog.read_bytes()
    stamps = []
    i = 0
    while i + 8 < len(data):
        (usec,) = struct.unpack(">Q", data[i : i + 8])
        stamps.append(usec * 1e-6)
        length = data[i + 9] + (12 if data[i + 8] == 0xFD else 8)  # MAVLink 2 / 1 frame
        i += 8 + length + (13 if data[i + 8] == 0xFD and data[i + 10] & 1 else 0)
    span = stamps[-1] - stamps[0]
    assert span == pytest.approx(t_last - t_first, abs=0.03)  # virtual, not wall, seconds
