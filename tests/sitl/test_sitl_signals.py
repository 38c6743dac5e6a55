"""SIGTERM mid-flight on ArduCopter SITL (marker ``sitl``): the vehicle ends landed and disarmed.

``rti-nmpc fly`` (``python -m cli fly``) flies the circle at ``--speedup 10``; once it is
flying, the test sends the process SIGTERM (what a service manager, ``kill`` or a container
stop sends). Checked: exit 143, the zero-velocity hold and LAND in the bridge's own .tlog, the
logs on disk (.npz, .csv, JSON), and, read back from the autopilot over another link, the
vehicle in LAND and disarmed. SITL runs in a temporary directory on loopback and is always
stopped (tests/sitl_support.py); wall-time bounds only catch hangs.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from pathlib import Path

import pytest
from sitl_support import arducopter_sitl, fly_cli, tlog_messages
from test_sitl_fence import COPTER_LAND, vehicle_state

from bridge import dialect as dl
from bridge._simapi import SimLog

pytestmark = [pytest.mark.sitl, pytest.mark.usefixtures("sitl_dir")]


def test_sigterm_mid_flight_holds_lands_and_disarms(tmp_path: Path) -> None:
    procs: list[subprocess.Popen[bytes]] = []
    timers: list[threading.Timer] = []
    with arducopter_sitl(10.0) as ac:

        def on_line(line: str) -> None:
            if "flying circle" in line and not timers and procs:  # 0.5 s wall = 5 s of flight
                t = threading.Timer(0.5, procs[0].send_signal, (signal.SIGTERM,))
                t.start()
                timers.append(t)

        run = fly_cli(
            [
                "--connect", ac.serial0, "--scenario", "circle", "--vehicle", "arducopter-sitl",
                "--duration", "40", "--json", str(tmp_path / "flight.json"),
                "--log", str(tmp_path / "log"),
            ],
            timeout_s=150,
            on_line=on_line,
            on_start=procs.append,
        )  # fmt: skip
        for t in timers:
            t.join(5.0)
        mode, armed = vehicle_state(ac.serial2)
    assert run.returncode == 143, run.output
    assert "interrupted (SIGTERM)" in run.output
    doc = json.loads((tmp_path / "flight.json").read_text())
    assert doc["flight"]["exit_code"] == 143
    assert doc["flight"]["landing"]["accepted"] is True
    log = SimLog.load(tmp_path / "log" / "circle-flight.npz")
    assert 2.0 <= len(log) * 0.1 <= 30.0  # stopped mid-flight, not at the 40 s end
    assert SimLog.load_csv(tmp_path / "log" / "circle-flight.csv").t.size == len(log)
    msgs = tlog_messages(tmp_path / "log" / "circle-flight.tlog")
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
    hold = ours[-8:]  # the hold: 1 s of vehicle time at 10 Hz
    assert len(hold) == 8 and all((s.vx, s.vy, s.vz, s.yaw_rate) == (0, 0, 0, 0) for s in hold)
    # landed: the autopilot itself says LAND and disarmed
    assert (mode, armed) == (COPTER_LAND, False)
