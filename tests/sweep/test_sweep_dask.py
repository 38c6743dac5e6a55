"""The same sweep on a real Dask cluster: a ``dask scheduler`` and two ``dask worker``
processes started here on loopback (free ports) and always stopped. The rows equal the ones
computed in this process; a worker killed mid-sweep costs only its tasks, which the scheduler
runs again on the other worker, and the sweep completes."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

pytest.importorskip("distributed", reason="the sweep runs on Dask: pip install 'rti-nmpc[sweep]'")

from distributed import Client
from sweep_support import (
    TINY,
    assert_same_rows,
    dask_cluster,
    rows_by_key,
    serial_rows,
    write_sweep,
)

from cli.main import main
from sweep.engine import ExecOptions, execute, result_columns
from sweep.spec import load_sweep
from sweep.store import ResultStore


def test_same_rows_through_a_dask_scheduler_and_two_workers(tmp_path, capsys):
    p = write_sweep(tmp_path)
    sw = load_sweep(p)
    want = serial_rows(sw)
    out = tmp_path / "out"
    with dask_cluster(tmp_path, n_workers=2) as (address, _):
        code = main(
            ["sweep", str(p), "--scheduler", address, "--out", str(out), "--no-plots", "-q"]
        )
        assert code == 0, capsys.readouterr().err
    got = rows_by_key(ResultStore(out, result_columns(sw)).read_all())
    assert_same_rows(sw, got, want)
    ex = json.loads((out / "summary.json").read_text())["execution"]
    assert ex["workers"] == 2 and ex["rows_run"] == sw.n_rows and ex["rows_lost"] == 0


# live: real Dask worker processes, one killed mid-sweep: paced by the wall clock
@pytest.mark.live
def test_a_worker_killed_mid_sweep_and_the_sweep_completes(tmp_path):
    # 3 x 2 grid x 2 runs x 2 controllers = 24 rows of 2 s, two per task
    text = TINY.replace("values = [0.8, 1.3]", "values = [0.8, 1.0, 1.3]")
    sw = load_sweep(write_sweep(tmp_path, text, "kill.toml"))
    want = serial_rows(sw)
    st = ResultStore(tmp_path / "out", result_columns(sw))
    st.open({"name": sw.name, "fingerprint": sw.fingerprint()}, resume=False)
    with dask_cluster(tmp_path, n_workers=2) as (address, procs), Client(address) as spy:
        victim = procs[2]
        info = spy.scheduler_info(n_workers=-1)["workers"]
        victim_addr = next(a for a, w in info.items() if w["name"] == "w1")
        rows_done = [0]
        first_rows, done = threading.Event(), threading.Event()
        killed: dict[str, int] = {}

        def on_rows(n_done: int) -> None:
            rows_done[0] = n_done
            if n_done >= 2:
                first_rows.set()

        def killer() -> None:
            """Once rows come in, kill the victim while it runs a task (bounded waits)."""
            if not first_rows.wait(timeout=60):
                return
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and not done.is_set():
                busy = len(spy.processing().get(victim_addr, ()))
                if busy:
                    killed.update(busy=busy, rows_done=rows_done[0])
                    os.killpg(victim.pid, signal.SIGKILL)  # no goodbye: the process is gone
                    victim.wait(timeout=10)
                    return
                time.sleep(0.002)

        t = threading.Thread(target=killer, daemon=True)
        t.start()
        opts = ExecOptions(scheduler=address, batch_size=2, progress=False, connect_timeout_s=30)
        try:
            stats = execute(sw, st, opts, on_rows=on_rows)
        finally:
            done.set()
            first_rows.set()
            t.join(timeout=40)
        left = len(spy.scheduler_info(n_workers=-1)["workers"])
    assert victim.returncode == -signal.SIGKILL
    assert killed.get("busy", 0) >= 1  # killed while running a task, which ran again elsewhere
    assert killed["rows_done"] < sw.n_rows  # mid-sweep
    assert left == 1  # the sweep finished on the remaining worker
    assert stats.rows_run == sw.n_rows and stats.rows_lost == 0 and stats.rows_error == 0
    assert stats.tasks == sw.n_rows // 2  # no task was added: only the killed one's re-ran
    st.finalize([c.name for c in sw.controllers])
    got = rows_by_key(st.read_all())
    assert_same_rows(sw, got, want)


def test_an_unreachable_scheduler_is_one_line_and_exit_2(tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a free loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = write_sweep(tmp_path)
    argv = ["sweep", str(p), "--out", str(tmp_path / "o"), "-q", "--connect-timeout", "1"]
    assert main([*argv, "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no Dask scheduler answered within 1 s" in err, err
    assert "dask scheduler" in err


# live: a real Dask scheduler shut down mid-sweep: paced by the wall clock
@pytest.mark.live
def test_a_lost_scheduler_keeps_the_rows_and_resume_completes_them(tmp_path, capsys):
    from sweep.engine import SweepError

    p = write_sweep(tmp_path)
    sw = load_sweep(p)
    out = tmp_path / "out"
    st = ResultStore(out, result_columns(sw))
    st.open({"name": sw.name, "fingerprint": sw.fingerprint()}, resume=False)
    with dask_cluster(tmp_path, n_workers=2) as (address, procs):

        def kill_scheduler(n_done: int) -> None:
            if procs[0].poll() is None and n_done >= 2:
                os.killpg(procs[0].pid, signal.SIGKILL)
                procs[0].wait(timeout=10)

        opts = ExecOptions(scheduler=address, batch_size=2, progress=False, stall_timeout_s=60)
        with pytest.raises(SweepError, match="lost the connection to the Dask scheduler"):
            execute(sw, st, opts, on_rows=kill_scheduler)
    kept = rows_by_key(st.read_all())
    assert 2 <= len(kept) < sw.n_rows
    assert main(["sweep", str(p), "--out", str(out), "--resume", "--no-plots", "-q"]) == 0
    assert_same_rows(
        sw, rows_by_key(ResultStore(out, result_columns(sw)).read_all()), serial_rows(sw)
    )
