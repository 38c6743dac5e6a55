"""Every signal that ends ``fly`` / ``identify --connect`` / ``plant`` (SIGINT, SIGTERM, SIGHUP)
ends like Ctrl-C: zero-velocity hold, then the exit action (LAND), the logs on disk, and an exit
code of 128 + the signal number (issue 12, item 1).

The CLI runs in a subprocess (``python -m cli ...`` as a user would start it) against the
plant stub in a thread of the test process, so the test sees what the stub received. Every wait
is bounded (the subprocess is killed after its timeout). Real processes, real signals and the
stub paced by the wall clock: these carry ``@pytest.mark.live`` (the in-process twin of the
hold-then-land path, lockstep, is test_bridge_flight.py::test_ctrl_c_holds_then_lands).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bridge._simapi import SimLog, load_scenario
from bridge.signals import exit_code_for
from bridge.testing import LOOPBACK, start_stub, wait_until
from identify.logs import read_any

ROOT = Path(__file__).resolve().parents[2]
SPEED = 5.0  # x10 was too fast for a process under a CPU hog (breaks in the setpoint stream)
SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP]


def start_cli(args: list[str]) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def finish(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> tuple[int, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate(timeout=10.0)
        pytest.fail(f"the CLI did not end within {timeout_s} s after the signal:\n{err}")
    return int(proc.returncode), out + err


def signal_when(proc: subprocess.Popen[str], ready, sig: int, what: str) -> tuple[int, str]:
    """Send ``sig`` once ``ready()`` holds (bounded: 60 s); (exit code, output). Fails with the
    CLI's output when it ended before, or never got ready."""
    started = wait_until(lambda: ready() or proc.poll() is not None, 60.0)
    if not started or proc.poll() is not None:
        proc.kill()
        _, text = finish(proc)
        pytest.fail(f"{what} never happened (exit {proc.returncode}):\n{text[-4000:]}")
    proc.send_signal(sig)
    return finish(proc)


def controlled_for(stub, seconds: float) -> bool:
    """The stub has obeyed setpoints for ``seconds`` of its time since control started."""
    t0 = stub.control_start_t
    return t0 is not None and stub.t - t0 >= seconds


def check_hold_then_land(stub) -> None:
    """The stub saw zero-velocity setpoints right before LAND, then landed and disarmed."""
    assert wait_until(lambda: any("disarmed" in e for _, e in stub.events), 10.0), stub.events
    t_land = next(t for t, e in stub.events if "-> LAND" in e)
    before = [s for s in stub.setpoints if t_land - 0.8 < s.t_s < t_land]
    assert before, "no setpoints in the 0.8 s before LAND"
    assert all((s.vx, s.vy, s.vz, s.yaw_rate) == (0.0, 0.0, 0.0, 0.0) for s in before)
    assert any("disarmed (landed)" in e for _, e in stub.events)
    assert float(stub.state[2]) < 0.2


@pytest.mark.live
@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_fly_signal_holds_lands_and_writes_the_logs(sig, tmp_path):
    stub = start_stub("ardupilot", "circle", speedup=SPEED, ready_after_s=1.0)
    try:
        logdir, js = tmp_path / "logs", tmp_path / "flight.json"
        proc = start_cli(
            [
                "fly",
                "--connect",
                f"udpout:{LOOPBACK}:{stub.local_port}",
                "--scenario",
                "circle",
                "--duration",
                "30",
                "--log",
                str(logdir),
                "--json",
                str(js),
                "--heartbeat-timeout",
                "30",
            ]
        )
        code, text = signal_when(proc, lambda: controlled_for(stub, 5.0), sig, "5 s of control")
        assert code == exit_code_for(sig), text
        assert f"interrupted ({signal.Signals(sig).name}" in text, text
        assert "Traceback" not in text
        check_hold_then_land(stub)
    finally:
        stub.stop()
    # the logs are on disk and loadable
    doc = json.loads(js.read_text())
    assert doc["flight"]["exit_code"] == exit_code_for(sig)
    log = SimLog.load(logdir / "circle-flight.npz")
    assert 4.0 <= len(log) * log.meta["dt_s"] <= 15.0
    csv_rows = (logdir / "circle-flight.csv").read_text().splitlines()
    assert len(csv_rows) == len(log) + 1
    assert not (logdir / "circle-flight.journal").exists()
    # the .tlog is complete and identify reads it
    tlog = logdir / "circle-flight.tlog"
    rec = read_any(tlog)
    assert rec.cmd_t.size > 40 and rec.meas[0][0].size > 100
    if sig != signal.SIGINT:
        return  # the identification of the log, once (a process of its own: seconds)
    ident = subprocess.run(
        [sys.executable, "-m", "cli", "identify", "--log", str(tlog), "--axes", "u,v"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ident.returncode == 0, ident.stdout + ident.stderr
    assert "u: K =" in ident.stdout


@pytest.mark.live
@pytest.mark.parametrize("sig", SIGNALS, ids=lambda s: signal.Signals(s).name)
def test_identify_connect_signal_holds_lands_and_keeps_the_tlog(sig, tmp_path):
    stub = start_stub("ardupilot", None, speedup=SPEED, ready_after_s=1.0)
    try:
        out = tmp_path / "quad.toml"
        proc = start_cli(
            [
                "identify",
                "--connect",
                f"udpout:{LOOPBACK}:{stub.local_port}",
                "--out",
                str(out),
                "--heartbeat-timeout",
                "30",
            ]
        )
        code, text = signal_when(proc, lambda: controlled_for(stub, 3.0), sig, "the excitation")
        assert code == exit_code_for(sig), text
        assert "Traceback" not in text
        check_hold_then_land(stub)
    finally:
        stub.stop()
    assert not out.exists()
    tlog = tmp_path / "quad.tlog"
    assert tlog.exists(), text
    assert read_any(tlog).cmd_t.size > 20  # complete records: readable
    assert str(tlog) in text


@pytest.mark.live
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_plant_stops_on_signal_with_its_code(sig):
    proc = start_cli(["plant", "--listen", f"udpin:{LOOPBACK}:0", "--speedup", "5"])
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()  # the start line (bounded: the process prints it first)
        assert "test double" in line
        time.sleep(0.3)
        proc.send_signal(sig)
    finally:
        code, text = finish(proc, 20.0)
    assert code == exit_code_for(sig), text
    assert "[plant] stopped" in text and "Traceback" not in text


def test_streamed_log_holds_the_rows_on_disk_before_the_end(tmp_path):
    """The flight log is streamed: during the flight the .csv on disk grows (a crash loses at
    most the last second) and the recorder holds only the rows since its last flush (lockstep:
    looked at after exactly 80 samples)."""
    from bridge.testing import fly_against_stub, once

    sc = load_scenario("circle").with_overrides(duration_s=12.0)
    seen: dict[str, int] = {}

    def watch(stub, flight):
        csv = tmp_path / "circle-flight.csv"
        rec = flight.recorder
        seen["in_memory"] = len(rec._rows["t"])
        seen["total"] = len(rec)
        seen["csv_rows"] = len(csv.read_text().splitlines()) - 1 if csv.exists() else 0

    result, _ = fly_against_stub(
        "ardupilot",
        sc,
        duration_s=12.0,
        stub_overrides={"ready_after_s": 1.0},
        fly_overrides={"log_dir": str(tmp_path)},
        each_tick=once(lambda stub, flight: len(flight.samples["t"]) >= 80, watch),
    )
    assert result.exit_code == 0, result.message + result.output
    assert seen["total"] == 80
    # flushed once a second of the flight's clock: 10 samples (plus one) at most only in memory
    assert seen["in_memory"] <= 11, seen
    assert seen["csv_rows"] == seen["total"] - seen["in_memory"] and seen["csv_rows"] > 0, seen
    log = SimLog.load(tmp_path / "circle-flight.npz")
    np.testing.assert_array_equal(log.t, result.log.t)
    assert len(log) == 120


@pytest.mark.live
def test_a_killed_flight_leaves_the_csv_and_tlog_up_to_the_last_second(tmp_path):
    """SIGKILL cannot be handled: what is on disk then is what streaming left there, the rows
    up to about the last second (x6: ~60 samples) in the .csv and whole records in the .tlog."""
    stub = start_stub("ardupilot", "circle", speedup=6.0, ready_after_s=1.0)
    try:
        logdir = tmp_path / "logs"
        proc = start_cli(
            [
                "fly", "--connect", f"udpout:{LOOPBACK}:{stub.local_port}", "--scenario",
                "circle", "--duration", "30", "--log", str(logdir), "--heartbeat-timeout", "30",
            ]
        )  # fmt: skip
        signal_when(proc, lambda: controlled_for(stub, 15.0), signal.SIGKILL, "15 s of control")
        t_kill = stub.t
        sent = [s for s in stub.setpoints if stub.control_start_t <= s.t_s <= t_kill]
    finally:
        stub.stop()
    rows = (logdir / "circle-flight.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,")
    assert len(rows) - 1 >= len(sent) - 90, (len(rows), len(sent))
    log = SimLog.load_csv(logdir / "circle-flight.csv")
    assert len(log) == len(rows) - 1
    assert read_any(logdir / "circle-flight.tlog").cmd_t.size > 30


def test_journal_with_a_cut_last_chunk_reads_back_the_whole_chunks(tmp_path):
    from types import SimpleNamespace

    from bridge.flightlog import StreamingRecorder, _read_journal

    rec = StreamingRecorder({"name": "j"}, journal_path=tmp_path / "j.journal", flush_every_s=1e9)
    res = SimpleNamespace(status=SimpleNamespace(value="solved"), qp_iterations=3)
    for k in range(25):
        rec.add(0.1 * k, np.full(8, float(k)), np.zeros(8), np.zeros(4), res)
        if k in (9, 19):
            rec.flush()
    full = rec.finish()
    assert len(full) == 25 and full.t[24] == pytest.approx(2.4)
    assert list(full.status) == ["solved"] * 25 and int(full.qp_iterations[3]) == 3
    rec.close()
    data = (tmp_path / "j.journal").read_bytes()
    (tmp_path / "cut.journal").write_bytes(data[: len(data) - 17])  # a crash mid-write
    parts = _read_journal(tmp_path / "cut.journal")
    assert [len(p) for p in parts] == [10, 10]
    np.testing.assert_array_equal(parts[1].state[:, 0], np.arange(10, 20))
