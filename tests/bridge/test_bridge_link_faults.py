"""Faults found flying ArduCopter SITL, shown without SITL (loopback TCP server, the plant stub).

* a TCP link whose peer goes away must not hang (pymavlink's autoreconnect retried forever);
* a hold on lost telemetry is not a controller fallback;
* telemetry that starts late (ArduPilot: no LOCAL_POSITION_NED until the EKF origin is set) is
  waited for within --ready-timeout, saying what is missing;
* after LAND the bridge waits (bounded) for touchdown and disarm and reports them.
The SITL versions are in tests/sitl/test_sitl_arducopter.py and tests/sitl/test_sitl_px4.py.
The stub flights run in lockstep (bridge.testing), the faults injected by tick hooks; the TCP
tests are of the Link alone on the wall clock (each bounded, generous bounds: they catch hangs).
"""

from __future__ import annotations

import socket
import threading
import time

import pytest
from sitl_support import check_holds_are_not_fallbacks

from bridge import dialect as dl
from bridge._simapi import load_scenario
from bridge.mavlink_io import BridgeError, Link, mavutil_v2
from bridge.testing import control_s, fly_against_stub, once, wait_until

STUB = {"ready_after_s": 1.0}


@pytest.fixture(scope="module")
def circle():
    return load_scenario("circle").with_overrides(duration_s=8.0)


class TcpVehicle:
    """A loopback TCP 'autopilot' that sends heartbeats to one client until closed."""

    def __init__(self) -> None:
        mavutil = mavutil_v2()
        self.mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", 0))
        self.server.listen(1)
        self.port = int(self.server.getsockname()[1])
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.server.settimeout(5.0)
        try:
            conn, _ = self.server.accept()
        except OSError:
            return
        with conn:
            end = time.monotonic() + 10.0
            while not self.stop.is_set() and time.monotonic() < end:
                hb = self.mav.heartbeat_encode(2, 3, 0, 4, 3)  # quadrotor, ArduPilot
                try:
                    conn.sendall(hb.pack(self.mav))
                except OSError:
                    return
                self.stop.wait(0.05)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.server.close()


def test_tcp_peer_gone_marks_the_link_down_without_hanging_or_printing(capfd):
    veh = TcpVehicle()
    link = Link(f"tcp:127.0.0.1:{veh.port}", reconnect_period_s=0.2, connect_timeout_s=0.1)
    try:
        link.wait_heartbeat(3.0)
        assert link.down is None
        veh.close()  # the autopilot goes away (and nothing listens any more)
        t0 = time.monotonic()
        assert wait_until(lambda: bool(link.poll(0.01)) or link.down is not None, 3.0)
        for _ in range(50):  # keeps polling: every call returns in bounded time
            link.poll(0.01)
        assert time.monotonic() - t0 < 3.0
        assert link.down is not None and "TCP connection" in link.down
        t1 = time.monotonic()
        with pytest.raises(BridgeError, match="cannot send"):
            link.command(dl.arm_command(False), timeout_s=0.2, retries=3, what="disarm")
        assert time.monotonic() - t1 < 1.0  # no ACK wait on a link known to be down
    finally:
        link.close()
    out = capfd.readouterr()
    assert "Attempting reconnect" not in out.out + out.err
    assert "EOF on TCP" not in out.out + out.err


def test_tcp_link_comes_back_when_the_peer_listens_again():
    veh = TcpVehicle()
    port = veh.port
    link = Link(f"tcp:127.0.0.1:{port}", reconnect_period_s=0.1, connect_timeout_s=0.2)
    try:
        link.wait_heartbeat(3.0)
        veh.close()
        assert wait_until(lambda: (bool(link.poll(0.01)) and False) or link.down is not None, 3.0)
        # a new server on the same port (an autopilot restarting)
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", port))
        srv.listen(1)
        try:
            assert wait_until(lambda: (bool(link.poll(0.01)) and False) or link.down is None, 3.0)
            assert link.reconnects == 1
        finally:
            srv.close()
    finally:
        link.close()


def test_stub_gone_mid_flight_exits_4_holds_are_not_fallbacks(circle):
    vanish = once(lambda stub, flight: control_s(flight) >= 3.0, lambda stub, flight: stub.stop())
    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=8.0,
        stub_overrides=STUB,
        each_tick=vanish,
        fly_overrides={"link_lost_s": 2.0},
    )
    assert result.exit_code == 4, result.message + result.output
    assert "link lost" in result.message
    assert result.loop["hold_samples"] >= 1
    check_holds_are_not_fallbacks(result.log, result.loop, result.metrics)
    assert result.landing["link_lost"] is True and result.landing["accepted"] is False
    assert "exit action" in result.output


def test_late_telemetry_is_waited_for_within_the_ready_timeout(circle):
    # from the first tick: 3 s without position/attitude
    late = once(lambda stub, flight: True, lambda stub, flight: stub.pause_telemetry(3.0))
    result, stub = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=2.0,
        stub_overrides=STUB,
        each_tick=late,
        fly_overrides={"stream_timeout_s": 0.5, "quiet": False},
        out=None,
    )
    assert result.exit_code == 0, result.message + result.output
    assert min(s.t_s for s in stub.setpoints) > 3.0  # it waited for the telemetry first


def test_telemetry_never_arriving_names_the_ready_timeout(circle):
    never = once(lambda stub, flight: True, lambda stub, flight: stub.pause_telemetry(1e6))
    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=2.0,
        stub_overrides=STUB,
        each_tick=never,
        fly_overrides={"stream_timeout_s": 0.3, "ready_timeout_s": 1.5},
    )
    assert result.exit_code == 1, result.message
    assert "--ready-timeout 1.5 s" in result.message
    assert "LOCAL_POSITION_NED and ATTITUDE" in result.message


def test_landing_is_waited_for_and_reported(circle):
    result, stub = fly_against_stub("ardupilot", circle, duration_s=3.0, stub_overrides=STUB)
    assert result.exit_code == 0, result.message + result.output
    land = result.landing
    assert land["accepted"] and land["touchdown"] and land["disarmed"], land
    assert not land["timed_out"]
    assert 0.0 < land["touchdown_after_s"] <= land["disarmed_after_s"] < 10.0
    assert land["final_altitude_m"] < 0.2
    assert any("disarmed (landed)" in e for _, e in stub.events)
    assert result.summary()["landing"] == land


def test_landing_timeout_is_reported_and_keeps_the_exit_code(circle):
    result, _ = fly_against_stub(
        "ardupilot",
        circle,
        duration_s=3.0,
        stub_overrides=STUB,
        fly_overrides={"land_timeout_s": 0.05},
    )
    assert result.exit_code == 0, result.message
    assert result.landing["timed_out"] is True and result.landing["disarmed"] is False
    assert "--land-timeout 0.05 s" in result.output
