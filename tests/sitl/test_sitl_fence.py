"""The geofence of ``fly`` on ArduCopter SITL (marker ``sitl``): crossed in flight -> hold, land.

SITL runs at ``--speedup 10`` in a temporary directory on loopback and is always stopped
(tests/sitl_support.py). The circle is flown with a tight fence (``box:0.75``: the path stays
0.25 m inside it). To make the crossing certain whatever the controller's tracking, a second
client on SERIAL1 (as a misbehaving script on a GCS link would) streams velocity setpoints of
2 m/s east from shortly after control starts, faster than the bridge's 10 Hz, until the bridge
reports the breach. Checked: the bridge's own breach line and exit 7, the JSON breach record
(bound, margin < 0, time), zero-velocity setpoints for the hold, LAND and nothing sent after it,
and, read back from the autopilot over a third link, the vehicle in LAND and disarmed (landed).
Wall-time bounds only catch hangs.
"""

from __future__ import annotations

import json
import re
import threading
import time
from pathlib import Path

import pytest
from sitl_support import arducopter_sitl, fly_cli, sent_setpoints, tlog_messages

from bridge import dialect as dl
from bridge import setpoint as sp
from bridge.mavlink_io import mavutil_v2

pytestmark = [pytest.mark.sitl, pytest.mark.usefixtures("sitl_dir")]

SPEEDUP = 10.0
COPTER_LAND = 9
PUSH_EAST_M_S = 2.0
BOUNDS = ("x max", "x min", "y max", "y min", "min altitude", "max altitude")


def push_east(url: str, stop: threading.Event, out: dict, max_wall_s: float = 10.0) -> None:
    """Stream LOCAL_NED velocity setpoints of 2 m/s east to the vehicle (sys 1, comp 1) from
    another link until ``stop`` (bounded: ``max_wall_s``)."""
    mavutil = mavutil_v2()
    c = mavutil.mavlink_connection(url, source_system=250, source_component=190)
    n = 0
    try:
        end = time.monotonic() + max_wall_s
        while not stop.is_set() and time.monotonic() < end:
            c.mav.set_position_target_local_ned_send(
                0,
                1,
                1,
                sp.MAV_FRAME_LOCAL_NED,
                sp.TYPE_MASK_VELOCITY_YAW_RATE,
                0.0,
                0.0,
                0.0,
                0.0,
                PUSH_EAST_M_S,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
            n += 1
            c.recv_match(blocking=False)  # drain what SITL sends on this link
            time.sleep(0.001)
    finally:
        out["sent"] = n
        out["stopped_by_fence"] = stop.is_set()
        c.close()


def vehicle_state(url: str, timeout_s: float = 20.0) -> tuple[int, bool]:
    """(custom mode, armed) once the vehicle's heartbeat shows it disarmed (bounded), read over
    another SITL serial port; the last heartbeat seen if it never disarms."""
    mavutil = mavutil_v2()
    c = mavutil.mavlink_connection(url, source_system=251, source_component=190)
    last = (-1, True)
    try:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is None or hb.get_srcSystem() != 1 or hb.get_srcComponent() != 1:
                continue
            last = (int(hb.custom_mode), bool(hb.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED))
            if not last[1]:
                break
    finally:
        c.close()
    return last


def test_tight_fence_crossed_in_flight_holds_lands_exit_7(tmp_path: Path) -> None:
    stop = threading.Event()
    pushed: dict = {}
    threads: list[threading.Thread] = []
    with arducopter_sitl(SPEEDUP) as ac:

        def on_line(line: str) -> None:
            if "flying circle" in line and not threads:  # 0.3 s wall = 3 s of vehicle time
                th = threading.Timer(0.3, push_east, (ac.serial1, stop, pushed))
                th.start()
                threads.append(th)
            if "FENCE: geofence:" in line:
                stop.set()

        run = fly_cli(
            [
                "--connect",
                ac.serial0,
                "--scenario",
                "circle",
                "--vehicle",
                "arducopter-sitl",
                "--duration",
                "30",
                "--fence",
                "box:0.75 alt:..7",
                "--json",
                str(tmp_path / "flight.json"),
                "--log",
                str(tmp_path / "log"),
            ],
            timeout_s=120,
            on_line=on_line,
        )
        stop.set()
        for th in threads:
            th.join(12.0)
        mode, armed = vehicle_state(ac.serial2)
    assert run.returncode == 7, run.output
    assert pushed.get("stopped_by_fence") and pushed.get("sent", 0) > 10
    # the line at the breach and the final message: where, why, when
    assert "geofence: box x -0.75..+0.75 m, y -0.75..+0.75 m" in run.output
    m = re.search(r"FENCE: geofence: (.+?) left the fence at t = ([\d.]+) s: (.+)", run.output)
    assert m is not None, run.output
    assert any(f"fence's {b}" in m.group(3) for b in BOUNDS), m.group(3)
    assert "holding zero velocity, then land" in m.group(3)
    t_breach = float(m.group(2))
    assert 2.0 <= t_breach <= 15.0  # after the push began (3 s), well before the 30 s end
    doc = json.loads((tmp_path / "flight.json").read_text())
    fl = doc["flight"]
    assert fl["exit_code"] == 7
    breach = fl["fence"]["breach"]
    assert breach["bound"] in BOUNDS and breach["margin_m"] < 0.0
    assert breach["t_s"] == pytest.approx(t_breach, abs=0.01)
    assert fl["fence"]["fence"]["x_m"] == [-0.75, 0.75]
    assert fl["landing"]["action"] == "land" and fl["landing"]["accepted"] is True
    # what the bridge sent: velocity-only setpoints; zero for the hold; LAND; nothing after it
    tlog = tmp_path / "log" / "circle-flight.tlog"
    sps = sent_setpoints(tlog)
    assert all(s.type_mask == sp.TYPE_MASK_VELOCITY_YAW_RATE for _, s in sps)
    msgs = tlog_messages(tlog)
    i_land = next(
        i
        for i, (_, s) in enumerate(msgs)
        if s.get_type() == "COMMAND_LONG"
        and s.get_srcComponent() == 191
        and s.command == dl.MAV_CMD_DO_SET_MODE
        and round(s.param2) == COPTER_LAND
    )
    ours = [
        s
        for _, s in msgs[:i_land]
        if s.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and s.get_srcComponent() == 191
    ]
    hold = ours[-8:]  # the hold is 1 s of vehicle time at 10 Hz
    assert len(hold) == 8 and all((s.vx, s.vy, s.vz, s.yaw_rate) == (0, 0, 0, 0) for s in hold)
    assert any(abs(s.vx) + abs(s.vy) > 0.05 for s in ours)  # it was flying before
    assert not any(
        s.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and s.get_srcComponent() == 191
        for _, s in msgs[i_land:]
    )
    # landed: the autopilot itself says LAND and disarmed (ArduCopter disarms after touchdown)
    assert (mode, armed) == (COPTER_LAND, False)
