"""The plant stub's autopilot rules, driven by a bare MAVLink client over loopback (bounded).

The client's Link and the stub share a lockstep clock (bridge.lockstep): every wait of the
client is simulated time, so the rules are checked at exact simulated times whatever the
load; one live test runs the stub in its own thread at a speed-up against the wall clock.
"""

import math
import time

import numpy as np
import pytest

from bridge import dialect as dl
from bridge import setpoint as sp
from bridge.lockstep import LockstepClock
from bridge.mavlink_io import Link
from bridge.testing import make_stub, start_stub


@pytest.fixture
def make():
    made = []

    def _make(dialect="ardupilot", **kw):
        kw.setdefault("ready_after_s", 0.5)
        client_key = kw.pop("client_key", None)
        stub = make_stub(dialect, "circle", **kw)
        clock = LockstepClock(stub)
        link = Link(f"udpout:127.0.0.1:{stub.local_port}", signing_key=client_key, clock=clock)
        made.append((stub, link))
        link.wait_heartbeat(3.0)
        return stub, link

    yield _make
    for stub, link in made:
        link.close()
        stub.stop()


def vwait(link, pred, sim_s):
    """Wait at most ``sim_s`` simulated seconds for ``pred`` (the link's clock is the stub's)."""
    return link.wait_for(pred, sim_s)


def send_velocity(link, cmd_flu, psi=0.0, frame=sp.MAV_FRAME_LOCAL_NED, mask=None):
    f = sp.velocity_setpoint(
        np.asarray(cmd_flu, float),
        psi,
        frame=frame,
        target_system=link.tsys,
        target_component=link.tcomp,
    )
    msg = sp.encode(link.mav, f)
    if mask is not None:
        msg.type_mask = mask
    link.mav.send(msg)


def stream_for(link, cmd, sim_s, **kw):
    """Send ``cmd`` at 10 Hz of simulated time for ``sim_s`` simulated seconds."""
    for _ in range(round(sim_s / 0.1)):
        send_velocity(link, cmd, **kw)
        link.wait_for(lambda: False, 0.1)


def test_ardupilot_streams_off_until_requested(make):
    _stub, link = make("ardupilot")
    link.poll(0.3)
    assert link.state.local_position is None  # only HEARTBEAT until asked
    assert (
        link.request_message_interval(dl.MSG_ID_LOCAL_POSITION_NED, 20.0) == dl.MAV_RESULT_ACCEPTED
    )
    assert vwait(link, lambda: link.state.local_position is not None, 0.5)
    t1 = link.state.local_position.msg.time_boot_ms
    assert vwait(link, lambda: link.state.local_position.msg.time_boot_ms >= t1 + 200, 1.0)
    assert link.state.heartbeat.msg.autopilot == dl.MAV_AUTOPILOT_ARDUPILOTMEGA


def test_ardupilot_request_data_stream_fallback(make):
    _stub, link = make("ardupilot", refuse_message_interval=True)
    assert link.request_message_interval(dl.MSG_ID_ATTITUDE, 20.0) == dl.MAV_RESULT_UNSUPPORTED
    link.request_data_stream(dl.MAV_DATA_STREAM_EXTRA1, 20)
    assert vwait(link, lambda: link.state.attitude is not None, 1.0)


def test_ardupilot_guided_rules(make):
    stub, link = make("ardupilot", ready_after_s=2.0)
    link.request_streams([(dl.MSG_ID_LOCAL_POSITION_NED, 20.0), (dl.MSG_ID_EKF_STATUS_REPORT, 5.0)])
    guided = dl.ARDUPILOT.set_mode_command(dl.COPTER_MODES["GUIDED"])
    if stub.t < 1.5:  # before the simulated EKF is ready: refused
        assert vwait(link, lambda: link.state.ekf_flags is not None, 0.5)
        assert not dl.ekf_can_fly(link.state.ekf_flags)
        assert link.command(guided) == dl.MAV_RESULT_FAILED
    assert vwait(
        link, lambda: link.state.ekf_flags is not None and dl.ekf_can_fly(link.state.ekf_flags), 3.0
    )
    assert link.command(guided) == dl.MAV_RESULT_ACCEPTED
    # velocity setpoints do nothing before arming and take-off
    stream_for(link, [1.0, 0, 0, 0], 0.5)
    assert abs(stub.state[0]) < 1e-9 and abs(stub.state[1]) < 1e-9
    assert link.command(dl.arm_command()) == dl.MAV_RESULT_ACCEPTED
    assert link.command(dl.takeoff_command(1.5)) == dl.MAV_RESULT_ACCEPTED
    assert vwait(link, lambda: stub.takeoff_target is None and stub.airborne, 8.0)
    assert stub.state[2] == pytest.approx(1.5, abs=0.05)
    # heading north (ENU yaw pi/2): 1 m/s north in LOCAL_NED moves the vehicle along +y (ENU)
    psi = float(stub.state[3])
    y0 = float(stub.state[1])
    stream_for(link, [1.0, 0, 0, 0], 1.0, psi=psi)
    assert stub.state[1] - y0 > 0.3 and abs(stub.state[0]) < 0.05
    # GUID_TIMEOUT: 3 s without setpoints -> the vehicle stops
    assert vwait(link, lambda: any("timeout" in e for _, e in stub.events), 4.0)
    t_stop = next(t for t, e in stub.events if "timeout" in e)
    assert t_stop == pytest.approx(3.0 + stub.last_setpoint_t, abs=0.015)
    assert vwait(link, lambda: abs(stub.state[4]) < 0.05, 6.0)  # (2 m/s, tau ~1.1 s: ~4.5 s)


def test_px4_offboard_needs_a_stream_and_is_left_when_it_stops(make):
    stub, link = make("px4")
    assert vwait(link, lambda: link.state.local_position is not None, 0.5)  # streams by default
    off = dl.PX4.set_mode_command(dl.PX4_OFFBOARD)
    assert link.command(off) == dl.MAV_RESULT_DENIED  # no setpoint stream yet
    assert any("Offboard" in t for t in link.state.statustext)
    stream_for(link, [0, 0, 0, 0], 1.3)
    assert link.command(dl.arm_command()) == dl.MAV_RESULT_ACCEPTED
    send_velocity(link, [0, 0, 0, 0])
    assert link.command(off) == dl.MAV_RESULT_ACCEPTED
    stream_for(link, [0, 0, 1.0, 0], 1.0)  # climbs in OFFBOARD with velocity setpoints
    assert stub.state[2] > 0.2
    assert dl.PX4.same_mode(link.state.custom_mode, dl.PX4_OFFBOARD)
    # stop streaming: after the loss timeout PX4 leaves OFFBOARD (Hold)
    assert vwait(link, lambda: link.state.custom_mode == dl.PX4_HOLD, 2.0)


def test_type_mask_and_frames_honoured(make):
    stub, link = make("px4")
    stream_for(link, [0, 0, 0, 0], 1.3)
    assert link.command(dl.arm_command()) == dl.MAV_RESULT_ACCEPTED
    send_velocity(link, [0, 0, 0, 0])
    assert link.command(dl.PX4.set_mode_command(dl.PX4_OFFBOARD)) == dl.MAV_RESULT_ACCEPTED
    stream_for(link, [0, 0, 1.0, 0], 1.5)
    psi0 = float(stub.state[3])
    # yaw rate ignored (0x0DC7): no turning although yaw_rate = 0.5
    stream_for(link, [0, 0, 0, 0.5], 0.5, mask=sp.TYPE_MASK_VELOCITY_ONLY)
    assert abs(stub.state[3] - psi0) < 1e-6
    # yaw rate used (0x05C7): turns counter-clockwise (ENU) for a positive FLU yaw rate
    stream_for(link, [0, 0, 0, 0.5], 0.5)
    assert stub.state[3] - psi0 > 0.05
    # body frame: forward 1 m/s moves along the current heading
    psi = float(stub.state[3])
    p0 = stub.state[:2].copy()
    stream_for(link, [1.0, 0, 0, 0], 1.0, frame=sp.MAV_FRAME_BODY_NED)
    d = stub.state[:2] - p0
    heading = math.atan2(d[1], d[0])
    assert np.linalg.norm(d) > 0.3 and abs(math.remainder(heading - psi, 2 * math.pi)) < 0.2
    # an unsupported frame (BODY_FRD = 12) is ignored by PX4 (not counted, not obeyed)
    n_before = sum(s.obeyed for s in stub.setpoints)
    stream_for(link, [1.0, 0, 0, 0], 0.2, frame=sp.MAV_FRAME_BODY_NED)
    msg = sp.encode(
        link.mav, sp.velocity_setpoint(np.zeros(4), 0.0, target_system=1, target_component=1)
    )
    msg.coordinate_frame = 12
    link.mav.send(msg)
    # the stub reads it at the link's next wait (lockstep: delivered before time moves on)
    assert link.wait_for(lambda: stub.setpoints[-1].frame == 12, 0.01)
    assert sum(s.obeyed for s in stub.setpoints) >= n_before
    assert not stub.setpoints[-1].obeyed and stub.setpoints[-1].frame == 12


def test_signed_stub_ignores_unsigned_client(make):
    key = bytes(range(32))
    stub, signed = make("px4", signing_key=key, client_key=key)  # the signed client works
    assert (
        signed.command(dl.message_interval_command(dl.MSG_ID_ATTITUDE, 5.0))
        == dl.MAV_RESULT_ACCEPTED
    )
    unsigned = Link(f"udpout:127.0.0.1:{stub.local_port}", clock=signed.clock)
    try:
        rejected_before = stub.rx_rejected
        with pytest.raises(Exception, match="no COMMAND_ACK"):
            unsigned.command(dl.arm_command(), timeout_s=0.2, retries=1)
        assert not stub.armed and stub.rx_rejected > rejected_before
    finally:
        unsigned.close()


@pytest.mark.live  # the stub's own thread, paced by the wall clock
def test_the_thread_paced_stub_runs_at_its_speed_up():
    """``speedup`` 8: the telemetry's boot clock runs ~8x the wall clock (the link's estimate);
    bounds wide enough for a loaded machine (a stub that falls behind re-anchors, slower)."""
    stub = start_stub("px4", "circle", speedup=8.0, ready_after_s=0.5)
    link = Link(f"udpout:127.0.0.1:{stub.local_port}")
    try:
        link.wait_heartbeat(5.0)
        assert link.wait_for(lambda: link.vclock.span_s() >= 1.0, 10.0)
        t0 = time.monotonic()
        link.wait_for(lambda: False, 0.5)
        assert time.monotonic() - t0 >= 0.5  # a wall-clock wait
        assert 3.0 < link.vclock.rate <= 8.5
    finally:
        link.close()
        stub.stop()
