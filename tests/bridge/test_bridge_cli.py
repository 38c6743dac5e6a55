"""``rti-nmpc fly`` / ``rti-nmpc plant`` command lines (in-process, loopback, bounded).

The flights through the command line run in-process in lockstep with the stub
(``bridge.testing.flights_on``: the flight the command builds shares the stub's virtual
clock); the processes (``python -m cli``) and the plant paced by the wall clock are
``@pytest.mark.live``.
"""

import argparse
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from bridge import cli
from bridge.lockstep import LockstepClock
from bridge.testing import flights_on, make_stub
from cli.main import main as front_door

ROOT = Path(__file__).resolve().parents[2]


def free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_parsers_register_with_func():
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    cli.add_fly_parser(sub)
    cli.add_plant_parser(sub)
    a = parser.parse_args(
        [
            "fly",
            "--connect",
            "udpin:127.0.0.1:14550",
            "--scenario",
            "circle",
            "--takeoff-alt",
            "2",
            "--duration",
            "5",
            "--json",
            "x.json",
            "--log",
            "d",
        ]
    )
    assert a.func is cli.run_fly and a.takeoff_alt == 2.0 and a.duration == 5.0 and a.log_dir == "d"
    b = parser.parse_args(
        [
            "plant",
            "--listen",
            "udpin:127.0.0.1:14550",
            "--dialect",
            "px4",
            "--gain-error",
            "1.3",
            "--gust",
            "y:5:3:0.2",
            "--gust",
            "x:1:2:0.1",
            "--noise",
            "0.01",
            "--seed",
            "3",
            "--speedup",
            "5",
        ]
    )
    assert b.func is cli.run_plant and b.dialect == "px4" and len(b.gust) == 2 and b.speedup == 5.0
    with pytest.raises(SystemExit):
        parser.parse_args(["fly", "--connect", "x", "--duration", "-1"])


def test_fly_cli_against_a_sitl_style_stub(tmp_path, capsys):
    """The stub pushes to the bridge's udpin port (like ArduPilot SITL's udpclient output)."""
    port = free_udp_port()
    stub = make_stub("ardupilot", "circle", url=f"udpout:127.0.0.1:{port}", ready_after_s=1.0)
    with flights_on(LockstepClock(stub)):
        try:
            code = front_door(
                [
                    "fly",
                    "--connect",
                    f"udpin:127.0.0.1:{port}",
                    "--scenario",
                    "circle",
                    "--duration",
                    "4",
                    "--takeoff-alt",
                    "1.5",
                    "--json",
                    str(tmp_path / "m.json"),
                    "--log",
                    str(tmp_path / "log"),
                    "--on-exit",
                    "loiter",
                    "--quiet",
                ]
            )
        finally:
            stub.stop()
    assert code == 0, capsys.readouterr().err
    doc = json.loads((tmp_path / "m.json").read_text())
    loop = doc["flight"]["loop"]
    assert doc["flight"]["exit_code"] == 0
    assert doc["metrics"]["samples"] == 40 and loop["missed_samples"] == 0
    assert doc["metrics"]["rmse_pos_m"] < 0.6
    assert any(p.endswith(".tlog") for p in doc["files"])
    assert (tmp_path / "log" / "circle-flight.csv").is_file()
    assert any("LOITER" in e for _, e in stub.events)


def test_fly_cli_falls_back_to_request_data_stream(tmp_path, capsys):
    stub = make_stub("ardupilot", "circle", ready_after_s=1.0, refuse_message_interval=True)
    with flights_on(LockstepClock(stub)):
        try:
            code = front_door(
                [
                    "fly",
                    "--connect",
                    f"udpout:127.0.0.1:{stub.local_port}",
                    "--duration",
                    "3",
                    "--json",
                    str(tmp_path / "m.json"),
                ]
            )
            err = capsys.readouterr().err
        finally:
            stub.stop()
    assert code == 0, err
    assert "SET_MESSAGE_INTERVAL not accepted" in err and "REQUEST_DATA_STREAM" in err
    assert "rmse_pos" in err  # the summary line
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["metrics"]["samples"] + doc["flight"]["loop"]["missed_samples"] == 30


def test_fly_cli_with_odometry(capsys):
    stub = make_stub("px4", "circle", ready_after_s=1.0)
    with flights_on(LockstepClock(stub)):
        try:
            code = front_door(
                [
                    "fly",
                    "--connect",
                    f"udpout:127.0.0.1:{stub.local_port}",
                    "--duration",
                    "3",
                    "--telemetry",
                    "odometry",
                    "--quiet",
                ]
            )
        finally:
            stub.stop()
    assert code == 0, capsys.readouterr().err
    assert any("AUTO.LAND" in e for _, e in stub.events)


def test_fly_cli_bad_scenario_exit_2(capsys):
    args = ["fly", "--connect", "udpout:127.0.0.1:9", "--scenario", "no-such-scenario"]
    assert front_door(args) == 2
    assert "no-such-scenario" in capsys.readouterr().err


@pytest.mark.live
def test_python_dash_m_cli_fly_no_heartbeat_exits_4():
    """``python -m cli fly`` as a process: a clear error and exit code 4 within the timeout."""
    port = free_udp_port()
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "fly",
            "--connect",
            f"udpout:127.0.0.1:{port}",
            "--heartbeat-timeout",
            "0.5",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 4
    assert "no vehicle HEARTBEAT" in proc.stderr and "within 0.5 s" in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.live
def test_plant_cli_runs_bounded(capsys):
    port = free_udp_port()
    code = front_door(
        [
            "plant",
            "--listen",
            f"udpin:127.0.0.1:{port}",
            "--dialect",
            "px4",
            "--scenario",
            "circle",
            "--gust",
            "y:5:3:0.2",
            "--speedup",
            "5",
            "--duration",
            "0.3",
            "--status-period",
            "0.1",
        ]
    )
    err = capsys.readouterr().err
    assert code == 0
    assert "test double" in err and "[plant px4 x5]" in err and "POSCTL" in err


def test_plant_cli_bad_gust_exit_2(capsys):
    assert front_door(["plant", "--listen", "udpin:127.0.0.1:0", "--gust", "q:1:2"]) == 2
    assert "--gust" in capsys.readouterr().err


def test_main_rti_nmpc_cli_dispatches_here():
    """The front door (``rti-nmpc``, :mod:`cli.main`) registers these sub-commands."""
    from cli.main import build_parser

    parser = build_parser()
    a = parser.parse_args(["fly", "--connect", "udpin:127.0.0.1:14550"])
    assert a.func is cli.run_fly
    assert parser.parse_args(["plant", "--listen", "udpin:127.0.0.1:14550"]).func is cli.run_plant
