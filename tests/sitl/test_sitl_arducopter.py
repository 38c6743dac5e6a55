"""The bridge (``python -m cli fly``) against ArduCopter SITL (marker ``sitl``).

SITL runs at ``--speedup 10`` (the bridge paces itself on ``time_boot_ms``), in a temporary
directory, on loopback, always stopped (tests/sitl_support.py). Checked here: exit codes,
command validity (every setpoint velocity + yaw rate only, within the input scale), the
landing and disarm at the end, the faults (mode change from a second link -> exit 3; SITL
killed over TCP and UDP -> exit 4 within the link-lost time, with the exit action attempted and
the JSON written), a real-time start right after boot, and a flight routed through MAVProxy.
Tracking quality is asserted elsewhere (it depends on the core's dead-time compensation).
Bounds on wall time here only catch hangs (they are several times the expected durations).
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import pytest
from sitl_support import (
    arducopter_sitl,
    check_holds_are_not_fallbacks,
    find_mavproxy,
    fly_cli,
    free_udp_port,
    mavproxy,
    sent_setpoints,
    tlog_messages,
)

from bridge import dialect as dl
from bridge import setpoint as sp
from bridge._simapi import SimLog
from bridge.mavlink_io import mavutil_v2
from rti_nmpc import load_vehicle

FENCE = "margin:3"
pytestmark = [pytest.mark.sitl, pytest.mark.usefixtures("sitl_dir")]

SPEEDUP = 10.0
VEHICLE = "arducopter-sitl"
COPTER_LOITER = 5


def fly_args(connect: str, tmp: Path, *extra: str, duration_s: float = 15.0) -> list[str]:
    return [
        "--connect",
        connect,
        "--scenario",
        "circle",
        "--duration",
        f"{duration_s:g}",
        "--vehicle",
        VEHICLE,
        "--json",
        str(tmp / "flight.json"),
        "--log",
        str(tmp / "log"),
        # these tests are about links, faults and landing, not tracking (test_sitl_fence.py
        # tests the fence): a wider fence than the default 1 m margin keeps it on as a safety
        # bound without making them depend on how well the circle is tracked today
        "--fence",
        FENCE,
        *extra,
    ]


def check_setpoints(tlog: Path, min_count: int, metrics: dict | None = None) -> list:
    """Every setpoint the bridge sent: velocity + yaw rate only, LOCAL_NED, within the input
    scale (the body-frame command |u|, |v| <= 1 rotated into NED: horizontal norm <= the
    scale's; vertical and yaw rate per axis), and the logged normalized input within u_max."""
    sps = sent_setpoints(tlog)
    assert len(sps) >= min_count
    scale = load_vehicle(VEHICLE).input_scale
    for _, m in sps:
        assert m.type_mask == sp.TYPE_MASK_VELOCITY_YAW_RATE
        assert m.coordinate_frame == sp.MAV_FRAME_LOCAL_NED
        assert math.hypot(m.vx, m.vy) <= math.hypot(scale[0], scale[1]) * (1 + 1e-6)
        assert abs(m.vz) <= scale[2] * (1 + 1e-6) and abs(m.yaw_rate) <= scale[3] * (1 + 1e-6)
    if metrics is not None:
        assert metrics["max_abs_u"] <= 1.0 + 1e-9
    return sps


def test_circle_flight_velocity_only_lands_and_disarms(tmp_path):
    with arducopter_sitl(SPEEDUP) as ac:
        run = fly_cli(fly_args(ac.serial0, tmp_path), timeout_s=120)
        assert run.returncode == 0, run.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    fl = doc["flight"]
    assert fl["exit_code"] == 0 and fl["dialect"] == "ardupilot"
    # 150 samples of 0.1 s; on a loaded machine at x10 a few can be missed (late telemetry)
    n_ctl = fl["loop"]["control_samples"]
    assert 0.8 * 150 <= n_ctl <= fl["loop"]["samples"] <= 150
    # (holds / controller fallbacks are the tracking checks' business, not asserted here)
    # the end: LAND, then touchdown and disarm reported (console and JSON)
    land = fl["landing"]
    print(f"landing: {land}")
    assert land["action"] == "land" and land["accepted"] is True
    assert land["touchdown"] and land["disarmed"] and not land["timed_out"]
    assert 0.0 <= land["touchdown_after_s"] <= land["disarmed_after_s"] <= 60.0
    assert land["final_altitude_m"] < 0.2
    assert "touchdown" in run.output and "disarmed" in run.output
    sps = check_setpoints(tmp_path / "log" / "circle-flight.tlog", n_ctl, doc["metrics"])
    assert max(abs(m.vx) + abs(m.vy) for _, m in sps) > 0.05  # it really commanded motion
    # nothing was sent after LAND was commanded (ArduCopter lands by itself)
    msgs = tlog_messages(tmp_path / "log" / "circle-flight.tlog")
    i_land = next(
        i
        for i, (_, m) in enumerate(msgs)
        if m.get_type() == "COMMAND_LONG"
        and m.command == dl.MAV_CMD_DO_SET_MODE
        and round(m.param2) == 9
    )
    assert not any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for _, m in msgs[i_land:])


def set_mode_from_second_link(url: str, custom_mode: int, result: dict) -> None:
    """A GCS (sys 255) on another SITL serial port switches the mode (bounded, 10 s)."""
    mavutil = mavutil_v2()
    gcs = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    try:
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 4)
            gcs.mav.command_long_send(
                1, 1, dl.MAV_CMD_DO_SET_MODE, 0, 1, custom_mode, 0, 0, 0, 0, 0
            )
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.3)
            if ack is not None and ack.command == dl.MAV_CMD_DO_SET_MODE:
                result["ack"] = int(ack.result)
                result["t"] = time.monotonic()
                return
    finally:
        gcs.close()


def test_loiter_from_a_second_link_stops_commanding_exit_3(tmp_path):
    result: dict = {}
    threads: list[threading.Thread] = []

    with arducopter_sitl(SPEEDUP) as ac:

        def on_line(line: str) -> None:
            if "flying circle" in line and not threads:
                th = threading.Timer(
                    0.5, set_mode_from_second_link, (ac.serial1, COPTER_LOITER, result)
                )
                th.start()
                threads.append(th)

        run = fly_cli(fly_args(ac.serial0, tmp_path, duration_s=30.0), on_line=on_line)
        for th in threads:
            th.join(12.0)
    assert result.get("ack") == dl.MAV_RESULT_ACCEPTED
    assert run.returncode == 3, run.output
    assert "left GUIDED" in run.output and "LOITER" in run.output
    assert "stopped commanding" in run.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    assert doc["flight"]["exit_code"] == 3 and doc["flight"]["landing"] == {}
    tlog = tmp_path / "log" / "circle-flight.tlog"
    check_setpoints(tlog, 10)
    msgs = tlog_messages(tlog)
    i_loiter = next(
        i
        for i, (_, m) in enumerate(msgs)
        if m.get_type() == "HEARTBEAT"
        and m.get_srcComponent() == 1
        and m.custom_mode == COPTER_LOITER
    )
    after = [m for _, m in msgs[i_loiter:] if m.get_srcComponent() == 191]
    # the bridge steers no more: while it checks for heartbeats that contradict the change
    # (mode_change_confirm_s = 2.5 s of vehicle time, 10 Hz; issue 12 item 2) it sends only
    # zero-velocity setpoints, which LOITER ignores, then nothing
    sps = [m for m in after if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert all((m.vx, m.vy, m.vz, m.yaw_rate) == (0, 0, 0, 0) for m in sps)
    assert len(sps) <= 30
    assert not any(m.get_type() == "COMMAND_LONG" for m in after)  # no LAND: GCS has control


@pytest.mark.parametrize("link", ["tcp", "udp"])
def test_sitl_killed_mid_flight_exits_4_within_link_lost(link, tmp_path):
    link_lost_s = 5.0  # vehicle s; the bridge's clock runs x10 -> 0.5 s of wall time
    killed: dict = {}
    with arducopter_sitl(SPEEDUP, serial0=link) as ac:

        def kill() -> None:
            ac.kill()
            killed["t"] = time.monotonic()

        timers: list[threading.Timer] = []

        def on_line(line: str) -> None:
            if "flying circle" in line and not timers:
                timers.append(threading.Timer(0.5, kill))
                timers[0].start()

        t0 = time.monotonic()
        run = fly_cli(
            fly_args(ac.serial0, tmp_path, "--link-lost", f"{link_lost_s:g}", duration_s=40.0),
            on_line=on_line,
            timeout_s=90,
        )
        for t in timers:
            t.join(5.0)
    assert "t" in killed
    after_kill_s = t0 + run.wall_s - killed["t"]
    print(f"ArduCopter ({link}) killed -> bridge exit after {after_kill_s:.2f} s")
    assert run.returncode == 4, run.output
    # exit 4 within the link-lost time: 0.5 s (vehicle clock x10) + stale detection + one
    # exit-action attempt; the bound only tells a hang (it used to retry forever) from it
    assert after_kill_s < link_lost_s + 5.0, (after_kill_s, run.output)
    assert "link lost" in run.output
    assert "Attempting reconnect" not in run.output and "EOF on TCP" not in run.output
    assert "exit action" in run.output  # the attempt at LAND and its failure are reported
    doc = json.loads((tmp_path / "flight.json").read_text())
    fl = doc["flight"]
    assert fl["exit_code"] == 4 and "link lost" in fl["message"]
    assert fl["landing"]["link_lost"] is True and fl["landing"]["accepted"] is False
    # holds on lost telemetry are counted as holds, not as controller fallbacks
    assert fl["loop"]["hold_samples"] >= 1
    log = SimLog.load(tmp_path / "log" / "circle-flight.npz")
    check_holds_are_not_fallbacks(log, fl["loop"], doc["metrics"])
    assert fl["loop"]["control_samples"] >= 10
    assert (tmp_path / "log" / "circle-flight.npz").exists()


def test_real_time_start_right_after_boot_waits_for_the_ekf_origin(tmp_path):
    """x1: no LOCAL_POSITION_NED for ~20 s after boot; the bridge waits and says why."""
    with arducopter_sitl(1.0) as ac:
        run = fly_cli(
            [*fly_args(ac.serial0, tmp_path, duration_s=3.0), "--hold", "0.5"], timeout_s=240
        )
        assert run.returncode == 0, run.output
    waits = [line for _, line in run.lines if "still waiting for LOCAL_POSITION_NED" in line]
    assert waits, run.output
    assert all("EKF origin" in w and "ready-timeout" in w for w in waits)
    assert "SRx_" not in run.output
    t_first = run.first_time("still waiting")
    t_flow = run.first_time("telemetry flowing")
    assert t_first is not None and t_flow is not None and t_flow > t_first
    land = json.loads((tmp_path / "flight.json").read_text())["flight"]["landing"]
    assert land["touchdown"] and land["disarmed"]


@pytest.mark.skipif(find_mavproxy() is None, reason="mavproxy.py not installed (pip MAVProxy)")
def test_flight_through_mavproxy_with_a_second_client(tmp_path):
    """SITL <- MAVProxy -> the bridge (UDP) and a second client (UDP), as on a companion
    computer with a ground station attached."""
    mavutil = mavutil_v2()
    p_bridge, p_gcs = free_udp_port(), free_udp_port()
    seen: dict[str, int] = {"HEARTBEAT": 0, "LOCAL_POSITION_NED": 0, "ack": -1}
    stop = threading.Event()

    def second_client() -> None:
        c = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{p_gcs}", source_system=254, source_component=190
        )
        try:
            asked = False
            end = time.monotonic() + 120.0
            while not stop.is_set() and time.monotonic() < end:
                m = c.recv_match(blocking=True, timeout=0.2)
                if m is None or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                    continue
                t = m.get_type()
                if t in seen:
                    seen[t] += 1
                if t == "HEARTBEAT" and not asked:  # a GCS request, routed to SITL and back
                    c.mav.command_long_send(1, 1, 512, 0, 1, 0, 0, 0, 0, 0, 0)  # REQUEST_MESSAGE
                    asked = True
                if t == "COMMAND_ACK" and m.command == 512:
                    seen["ack"] = int(m.result)
        finally:
            c.close()

    with arducopter_sitl(SPEEDUP) as ac:
        outs = [f"udp:127.0.0.1:{p_bridge}", f"udp:127.0.0.1:{p_gcs}"]
        with mavproxy(ac.serial0, outs, extra_args=["--streamrate", "-1"]):
            th = threading.Thread(target=second_client, daemon=True)
            th.start()
            try:
                run = fly_cli(fly_args(f"udpin:127.0.0.1:{p_bridge}", tmp_path), timeout_s=120)
            finally:
                stop.set()
                th.join(5.0)
    assert run.returncode == 0, run.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    fl = doc["flight"]
    assert fl["landing"]["touchdown"] and fl["landing"]["disarmed"]
    n_ctl = fl["loop"]["control_samples"]
    assert n_ctl >= 0.8 * 150
    check_setpoints(tmp_path / "log" / "circle-flight.tlog", n_ctl, doc["metrics"])
    assert seen["HEARTBEAT"] >= 3 and seen["LOCAL_POSITION_NED"] >= 10
    assert seen["ack"] == dl.MAV_RESULT_ACCEPTED
