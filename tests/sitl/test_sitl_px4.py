"""The bridge (``python -m cli fly``) against PX4 SITL with its built-in quadrotor (SIH).

PX4 SIH runs in real time only, so the flights are short (a few seconds of control each;
about 30-40 s per test with the boot, the OFFBOARD climb and the landing). The bridge uses the
offboard link (``udpin:127.0.0.1:14540+N``); a second client on the GCS link
(``udpout:127.0.0.1:18570+N``) changes the mode behind its back. Checked: exit codes, command
validity, the landing and disarm at the end, mode change -> exit 3, PX4 killed -> exit 4.
Bounds on wall time here only catch hangs.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import pytest
from sitl_support import fly_cli, px4_sitl, sent_setpoints, tlog_messages

from bridge import dialect as dl
from bridge import setpoint as sp
from bridge.mavlink_io import mavutil_v2

FENCE = "margin:3"
pytestmark = [pytest.mark.sitl, pytest.mark.usefixtures("px4_tree")]

SCALE_M100 = 1.0  # circle's default vehicle (m100) has input_scale 1 on every axis


def fly_args(connect: str, tmp: Path, duration_s: float, *extra: str) -> list[str]:
    return [
        "--connect",
        connect,
        "--scenario",
        "circle",
        "--duration",
        f"{duration_s:g}",
        "--json",
        str(tmp / "flight.json"),
        "--log",
        str(tmp / "log"),
        # links, faults and landing here, not tracking: a wider fence than the default 1 m
        # margin (the SIH vehicle drifts; test_sitl_fence.py tests the fence itself)
        "--fence",
        FENCE,
        *extra,
    ]


def check_setpoints(tlog: Path, min_count: int) -> None:
    sps = sent_setpoints(tlog)
    assert len(sps) >= min_count
    for _, m in sps:
        assert m.type_mask == sp.TYPE_MASK_VELOCITY_YAW_RATE
        assert m.coordinate_frame == sp.MAV_FRAME_LOCAL_NED
        assert math.hypot(m.vx, m.vy) <= math.sqrt(2) * SCALE_M100 * (1 + 1e-6)
        assert abs(m.vz) <= SCALE_M100 * (1 + 1e-6)
        assert abs(m.yaw_rate) <= SCALE_M100 * (1 + 1e-6)


def test_px4_short_flight_lands_and_disarms(tmp_path):
    with px4_sitl() as px:
        run = fly_cli(fly_args(px.offboard, tmp_path, 6.0), timeout_s=150)
        assert run.returncode == 0, run.output + px.output()[-3000:]
    doc = json.loads((tmp_path / "flight.json").read_text())
    fl = doc["flight"]
    assert fl["dialect"] == "px4"
    assert doc["metrics"]["max_abs_u"] <= 1.0 + 1e-9
    land = fl["landing"]
    assert land["accepted"] and land["touchdown"] and land["disarmed"], land
    assert not land["timed_out"]
    assert 0.0 <= land["touchdown_after_s"] <= land["disarmed_after_s"] <= 60.0
    assert "touchdown" in run.output and "disarmed" in run.output
    check_setpoints(tmp_path / "log" / "circle-flight.tlog", 60)


def gcs_set_mode(url: str, system_id: int, custom_mode: int, result: dict) -> None:
    """A GCS (sys 255) on PX4's GCS link asks for ``custom_mode`` (bounded, 10 s)."""
    mavutil = mavutil_v2()
    gcs = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    cmd = dl.DIALECTS["px4"].set_mode_command(custom_mode)
    try:
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            gcs.mav.heartbeat_send(6, 8, 0, 0, 4)  # PX4 answers the sender of this link
            gcs.mav.command_long_send(system_id, 1, cmd.command, 0, *cmd.params)
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
                if ack is not None and ack.command == cmd.command:
                    result["ack"] = int(ack.result)
                    return
    finally:
        gcs.close()


def test_px4_hold_from_the_gcs_link_stops_commanding_exit_3(tmp_path):
    result: dict = {}
    timers: list[threading.Timer] = []
    with px4_sitl() as px:

        def on_line(line: str) -> None:
            if "flying circle" in line and not timers:
                args = (px.gcs, px.system_id, dl.PX4_HOLD, result)
                timers.append(threading.Timer(2.0, gcs_set_mode, args))
                timers[0].start()

        run = fly_cli(fly_args(px.offboard, tmp_path, 20.0), on_line=on_line, timeout_s=150)
        for t in timers:
            t.join(12.0)
    assert result.get("ack") == dl.MAV_RESULT_ACCEPTED, result
    assert run.returncode == 3, run.output
    assert "left OFFBOARD" in run.output and "stopped commanding" in run.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    assert doc["flight"]["exit_code"] == 3 and doc["flight"]["landing"] == {}
    tlog = tmp_path / "log" / "circle-flight.tlog"
    check_setpoints(tlog, 10)
    msgs = tlog_messages(tlog)
    px4 = dl.DIALECTS["px4"]
    modes = [
        (i, int(m.custom_mode))
        for i, (_, m) in enumerate(msgs)
        if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
    ]
    i_offboard = next(i for i, mode in modes if px4.same_mode(mode, dl.PX4_OFFBOARD))
    # the first heartbeat in HOLD after OFFBOARD (PX4 boots in HOLD too)
    i_hold = next(i for i, mode in modes if i > i_offboard and px4.same_mode(mode, dl.PX4_HOLD))
    after = [m for _, m in msgs[i_hold:] if m.get_srcComponent() == 191]
    # the bridge steers no more: while it checks for heartbeats that contradict the change
    # (mode_change_confirm_s = 2.5 s, 10 Hz; issue 12 item 2) it sends only zero-velocity
    # setpoints, which HOLD ignores, then nothing
    sps = [m for m in after if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert all((m.vx, m.vy, m.vz, m.yaw_rate) == (0, 0, 0, 0) for m in sps)
    assert len(sps) <= 30
    assert not any(m.get_type() == "COMMAND_LONG" for m in after)


def test_px4_killed_mid_flight_exits_4_within_link_lost(tmp_path):
    link_lost_s = 2.0  # PX4 runs in real time: vehicle s = wall s
    killed: dict = {}
    timers: list[threading.Timer] = []
    with px4_sitl() as px:

        def kill() -> None:
            px.kill()
            killed["t"] = time.monotonic()

        def on_line(line: str) -> None:
            if "flying circle" in line and not timers:
                timers.append(threading.Timer(2.0, kill))
                timers[0].start()

        t0 = time.monotonic()
        run = fly_cli(
            fly_args(px.offboard, tmp_path, 30.0, "--link-lost", f"{link_lost_s:g}"),
            on_line=on_line,
            timeout_s=150,
        )
        for t in timers:
            t.join(5.0)
    assert "t" in killed
    after_kill_s = t0 + run.wall_s - killed["t"]
    print(f"PX4 killed -> bridge exit after {after_kill_s:.2f} s (link lost {link_lost_s:g} s)")
    assert run.returncode == 4, run.output
    assert after_kill_s < link_lost_s + 5.0, (after_kill_s, run.output)
    assert "link lost" in run.output and "exit action" in run.output
    fl = json.loads((tmp_path / "flight.json").read_text())["flight"]
    assert fl["exit_code"] == 4 and fl["landing"]["link_lost"] is True
    assert fl["loop"]["hold_samples"] >= 1
