"""SimLog round trips and the metrics' definitions on synthetic logs (no controller)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sim.log import COLUMNS, LogRecorder, SimLog
from sim.metrics import compute_metrics, converge_time, json_safe


def synthetic(
    err: np.ndarray,
    dt: float = 0.1,
    obstacles: list | None = None,
    inputs: np.ndarray | None = None,
) -> SimLog:
    """Reference at the origin; the vehicle at x = err."""
    rec = LogRecorder({"name": "syn", "dt_s": dt, "u_max": 1.0, "obstacles": obstacles or []})
    for k, e in enumerate(err):
        st = np.zeros(8)
        st[0] = e
        u = np.zeros(4) if inputs is None else inputs[k]
        rec.add(k * dt, st, np.zeros(8), u)
    return rec.finish()


def test_converge_time_definition() -> None:
    t = np.arange(6) * 1.0
    assert converge_time(t, np.array([1.0, 0.5, 0.05, 0.2, 0.05, 0.01])) == 4.0
    assert converge_time(t, np.array([0.01] * 6)) == 0.0
    assert (
        converge_time(t, np.array([1.0, 0.5, 0.05, 0.2, 0.05, 0.1])) is None
    )  # not below at the end
    assert converge_time(t, np.array([1.0] * 5 + [np.nan])) is None


def test_metrics_rmse_tail_divergence_and_saturation() -> None:
    err = np.concatenate([np.full(30, 1.0), np.full(10, 0.0)])
    u = np.zeros((40, 4))
    u[:4, 2] = -1.0
    u[4, 1] = 0.5
    m = compute_metrics(synthetic(err, inputs=u))
    assert m["rmse_pos_m"] == pytest.approx(math.sqrt(30 / 40))
    assert m["rmse_pos_tail_m"] == 0.0  # last 25 % = last 10 samples
    assert m["converge_time_s"] == pytest.approx(3.0)
    assert m["max_abs_u"] == 1.0 and m["saturation_fraction"] == pytest.approx(4 / 40)
    assert m["max_abs_u_per_axis"] == [0.0, 0.5, 1.0, 0.0]
    assert not m["diverged"] and m["min_obstacle_clearance_m"] is None and not m["collided"]
    assert compute_metrics(synthetic(np.array([0.0, 2.0, 5.01])))["diverged"]
    assert not compute_metrics(synthetic(np.array([0.0, 2.0, 4.99])))["diverged"]
    assert compute_metrics(synthetic(np.array([0.0, np.nan])))["diverged"]


def test_clearance_is_checked_between_samples() -> None:
    # the vehicle jumps from x = -1 to x = +1 across an obstacle at the origin (y = 0.1):
    # both samples are far from it, the segment between them is not
    rec = LogRecorder({"name": "jump", "obstacles": [{"center_m": [0.0, 0.1], "radius_m": 0.25}]})
    for k, x in enumerate((-1.0, 1.0)):
        st = np.zeros(8)
        st[0] = x
        rec.add(0.1 * k, st, st, np.zeros(4))
    m = compute_metrics(rec.finish())
    assert m["min_obstacle_clearance_m"] == pytest.approx(0.1 - 0.25)
    assert m["collided"]
    far = synthetic(np.array([3.0, 3.0]), obstacles=[{"center_m": [0.0, 0.0], "radius_m": 0.25}])
    assert compute_metrics(far)["min_obstacle_clearance_m"] == pytest.approx(2.75)


def test_simlog_save_load_roundtrip_and_csv(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 7
    kwargs: dict[str, Any] = {}
    for name, shape, kind in COLUMNS:
        if kind == "f":
            kwargs[name] = rng.normal(size=(n, *shape))
        elif kind == "i":
            kwargs[name] = rng.integers(0, 100, size=(n, *shape))
        elif kind == "b":
            kwargs[name] = rng.integers(0, 2, size=(n, *shape)).astype(bool)
        else:
            kwargs[name] = np.array(["solved"] * n)
    meta = {"name": "rt", "u_max": 0.8, "obstacles": [{"center_m": [1.0, 2.0], "radius_m": 0.3}]}
    log = SimLog(meta=meta, **kwargs)
    p = log.save(tmp_path / "a.npz")
    back = SimLog.load(p)
    for name, _, _ in COLUMNS:
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name))
    assert back.meta == meta and back.u_max == 0.8 and back.obstacles == [((1.0, 2.0), 0.3)]
    pc = log.save_csv(tmp_path / "a.csv")
    with pc.open() as fh:
        rows = list(csv.reader(fh))
    assert len(rows) == n + 1
    assert rows[0][:2] == ["t_s", "x"] and "V" in rows[0] and "total_ms" in rows[0]
    assert float(rows[1][0]) == pytest.approx(log.t[0], abs=1e-6)
    with pytest.raises(ValueError, match="state"):
        SimLog(meta={}, **{**kwargs, "state": np.zeros((n, 7))})


def test_json_safe_metrics_are_strict_json() -> None:
    m = compute_metrics(synthetic(np.array([0.0, np.inf])))
    json.dumps(json_safe(m), allow_nan=False)


def test_a_row_cut_short_by_a_signal_is_dropped_not_a_reshape_error():
    """A signal raised inside ``add`` (SIGHUP during identify --connect) leaves some columns
    one value longer than the others: the log keeps the complete rows."""
    rec = LogRecorder({"name": "cut", "dt_s": 0.1})
    for k in range(3):
        rec.add(0.1 * k, np.zeros(8), np.zeros(8), np.zeros(4))
    rec._rows["t"].append(0.3)  # the fourth add stopped after its first column
    rec._rows["state"].append(np.zeros(8))
    assert len(rec) == 3
    log = rec.finish()
    assert len(log) == 3 and log.state.shape == (3, 8)
