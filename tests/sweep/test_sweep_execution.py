"""The sweep's execution loop without a cluster: what a done future means (fakes of Dask's
client and futures, so each case is deterministic)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed", reason="the sweep runs on Dask: pip install 'rti-nmpc[sweep]'")

from sweep_support import write_sweep

from sweep.engine import ExecOptions, ExecStats, SweepError, _Execution
from sweep.spec import load_sweep


class FakeFuture:
    def __init__(self, key: str, status: str) -> None:
        self.key, self.status = key, status

    def release(self) -> None:
        pass


class FakeClient:
    def __init__(self, status: str) -> None:
        self.status = status


class FakeStore:
    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def add(self, rows: list[dict[str, Any]]) -> None:
        self.rows += rows


def _execution(tmp_path: Path, client_status: str) -> _Execution:
    sw = load_sweep(write_sweep(tmp_path))
    return _Execution(
        sw,
        FakeStore(),  # type: ignore[arg-type]
        ExecOptions(progress=False),
        FakeClient(client_status),  # type: ignore[arg-type]
        1,
        set(),
        sw.n_rows,
        ExecStats(rows_total=sw.n_rows),
        None,
    )


def test_tasks_cancelled_because_the_scheduler_went_away_are_a_lost_connection(
    tmp_path: Path,
) -> None:
    """Dask's client cancels every future when it loses the scheduler (status 'connecting'),
    which can be seen before the closed connection: the same message as a closed one."""
    ex = _execution(tmp_path, "connecting")
    fut = FakeFuture("k1", "cancelled")
    ex.pending.add(fut)  # type: ignore[arg-type]
    ex.ids_of["k1"] = [{"run": 0, "controller": "a"}]
    with pytest.raises(SweepError, match="lost the connection to the Dask scheduler"):
        ex.collect(fut)  # type: ignore[arg-type]


def test_a_task_cancelled_on_a_live_scheduler_is_reported_as_such(tmp_path: Path) -> None:
    ex = _execution(tmp_path, "running")
    fut = FakeFuture("k1", "cancelled")
    ex.ids_of["k1"] = [{"run": 0, "controller": "a"}]
    with pytest.raises(SweepError, match="a task was cancelled"):
        ex.collect(fut)  # type: ignore[arg-type]


def test_a_lost_result_is_waited_for_again(tmp_path: Path) -> None:
    ex = _execution(tmp_path, "running")
    fut = FakeFuture("k1", "lost")
    ex.pending.add(fut)  # type: ignore[arg-type]
    ex.collect(fut)  # type: ignore[arg-type]
    assert fut in ex.pending and ex.stats.rows_run == 0
