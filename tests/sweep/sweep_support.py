"""Helpers for the sweep tests: a tiny sweep, its rows computed in this process without Dask
(the reference every cluster run must equal), and a real ``dask scheduler`` with ``dask
worker`` processes on loopback, always stopped."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from sweep.engine import result_columns
from sweep.spec import Sweep, column_value
from sweep.task import TIMING_COLUMNS, run_row

#: 2 x 2 grid x 2 runs per point x 2 controllers = 16 rows of 2 s (20 samples)
TINY = """
[sweep]
name = "tiny"
scenario = "circle"
seed = 11
runs = 2

[set]
"scenario.duration_s" = 2.0

[[controllers]]
name = "NMPC"
kind = "nmpc"

[[controllers]]
name = "LBSC"
kind = "lbsc"

[[grid]]
key = "plant.gain_error"
values = [0.8, 1.3]

[[grid]]
key = "plant.delay_s"
values = [0.0, 0.2]

[[random]]
key = "plant.noise"
distribution = "uniform"
low = 0.0
high = 0.002
"""

TIMING = {n for n, _ in TIMING_COLUMNS}


def write_sweep(tmp_path: Path, text: str = TINY, name: str = "tiny.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def serial_rows(sweep: Sweep) -> dict[tuple[int, str], dict[str, Any]]:
    """Every row of ``sweep`` computed here, one after the other, without Dask."""
    types = sweep.param_types()
    out: dict[tuple[int, str], dict[str, Any]] = {}
    for run in range(sweep.n_runs):
        p = sweep.point(run)
        for ci, ctrl in enumerate(sweep.controllers):
            keys = sweep.row_keys(run, ci)
            row = run_row(sweep.scenarios[p.scenario], keys)
            row.update(
                run=run,
                scenario=sweep.scenarios[p.scenario].label,
                controller=ctrl.name,
                replicate=p.replicate,
                seed=p.plant_seed,
            )
            for k, v in p.values:
                row[k] = column_value(v, types[k])
            out[(run, ctrl.name)] = row
    return out


def rows_by_key(cols: dict[str, list[Any]]) -> dict[tuple[int, str], dict[str, Any]]:
    n = len(cols["run"])
    return {
        (cols["run"][i], cols["controller"][i]): {c: v[i] for c, v in cols.items()}
        for i in range(n)
    }


def assert_same_rows(sweep: Sweep, got: dict[tuple[int, str], dict[str, Any]], want: dict) -> None:
    """Every row present once, with equal values in every column but the wall-clock ones."""
    assert sorted(got) == sorted(want)
    names = [n for n, _ in result_columns(sweep) if n not in TIMING]
    for key, row in want.items():
        for n in names:
            assert got[key][n] == row.get(n), (key, n, got[key][n], row.get(n))


def dask_exe() -> Path:
    exe = Path(sys.executable).with_name("dask")
    if not exe.exists():
        pytest.skip(f"no dask command next to {sys.executable}: pip install 'rti-nmpc[sweep]'")
    return exe


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is not None:
        return
    try:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=10)
    except (ProcessLookupError, PermissionError):
        return
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)


@contextmanager
def dask_cluster(
    tmp_path: Path, n_workers: int = 2, timeout_s: float = 60.0
) -> Iterator[tuple[str, list[subprocess.Popen[bytes]]]]:
    """A ``dask scheduler`` and ``n_workers`` single-threaded ``dask worker`` processes (no
    nanny) on 127.0.0.1 with free ports; yields (address, [scheduler, worker, ...] processes);
    all are stopped (their process groups) on exit."""
    from distributed import Client

    exe = dask_exe()
    procs: list[subprocess.Popen[bytes]] = []
    logs = tmp_path / "dask-logs"
    logs.mkdir(exist_ok=True)
    try:
        sfile = tmp_path / "scheduler.json"
        procs.append(
            subprocess.Popen(
                [
                    str(exe), "scheduler", "--host", "127.0.0.1", "--port", "0",
                    "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sfile),
                    "--idle-timeout", "600",
                ],
                stdout=(logs / "scheduler.log").open("wb"),
                stderr=subprocess.STDOUT,
                start_new_session=True,
                cwd=tmp_path,
            )
        )  # fmt: skip
        deadline = time.monotonic() + timeout_s
        address = None
        while time.monotonic() < deadline and address is None:
            if procs[0].poll() is not None:
                raise RuntimeError(f"dask scheduler exited: {(logs / 'scheduler.log').read_text()}")
            try:
                address = json.loads(sfile.read_text())["address"]
            except (OSError, ValueError, KeyError):
                time.sleep(0.1)
        if address is None:
            raise RuntimeError(f"dask scheduler did not start within {timeout_s:g} s")
        workers = []
        for i in range(n_workers):
            w = subprocess.Popen(
                [
                    str(exe), "worker", address, "--nthreads", "1", "--nworkers", "1",
                    "--no-nanny", "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0",
                    "--death-timeout", "60", "--name", f"w{i}",
                    "--local-directory", str(tmp_path / f"w{i}"),
                ],
                stdout=(logs / f"worker{i}.log").open("wb"),
                stderr=subprocess.STDOUT,
                start_new_session=True,
                cwd=tmp_path,
            )  # fmt: skip
            procs.append(w)
            workers.append(w)
        with Client(address, timeout=timeout_s) as c:
            c.wait_for_workers(n_workers, timeout=timeout_s)
        yield address, [procs[0], *workers]
    finally:
        for p in reversed(procs):
            _stop(p)


def batch_of_a_dying_worker(rows: Any, bases: Any) -> Any:
    """A task as Dask reports one whose workers kept dying (for the ``lost`` rows test)."""
    from types import SimpleNamespace

    from distributed.scheduler import KilledWorker

    last = SimpleNamespace(address="tcp://127.0.0.1:1")  # stands for the WorkerState
    raise KilledWorker("rti-nmpc-sweep-test", last, 3)  # type: ignore[arg-type]
