"""Sweeps on the embedded Dask cluster: the rows equal the same runs done one by one here,
whatever the number of workers and the batch size; results, summary and figures are written;
the worst runs' commands reproduce them; Ctrl-C keeps what is done and --resume adds exactly
the missing rows; a run that raises is recorded and the sweep goes on; CSV without pyarrow."""

from __future__ import annotations

import csv
import json
import logging
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("distributed", reason="the sweep runs on Dask: pip install 'rti-nmpc[sweep]'")

from distributed import Client, LocalCluster
from sweep_support import TINY, assert_same_rows, rows_by_key, serial_rows, write_sweep

from cli.main import main
from sweep.engine import (
    ExecOptions,
    SweepInterrupted,
    execute,
    result_columns,
)
from sweep.spec import load_sweep
from sweep.store import ResultStore

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    p = write_sweep(d)
    sw = load_sweep(p)
    return p, sw, serial_rows(sw)


@pytest.fixture(scope="module")
def client():
    """One embedded 2-worker cluster for the tests that call the engine directly."""
    with (
        LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster, timeout=30) as c,
    ):
        yield c


def _store(sw, out: Path, fmt: str = "parquet") -> ResultStore:
    st = ResultStore(out, result_columns(sw), fmt=fmt)
    st.open({"name": sw.name, "fingerprint": sw.fingerprint()}, resume=True)
    return st


def test_cli_sweep_writes_rows_summary_and_reproducible_worst_runs(tiny, tmp_path, capsys):
    p, sw, want = tiny
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "2", "--no-plots", "-q"]) == 0
    stdout = capsys.readouterr().out
    assert "| NMPC |" in stdout and "| LBSC |" in stdout
    st = ResultStore(out, result_columns(sw))
    assert st.results_path.is_file() and not list(st.parts_dir.glob("part-*"))
    got = rows_by_key(st.read_all())
    assert_same_rows(sw, got, want)
    assert all(r["status"] == "ok" for r in got.values())

    summary = json.loads((out / "summary.json").read_text())
    for g in summary["groups"]:
        rows = [r for r in want.values() if r["controller"] == g["controller"]]
        assert g["rows"] == len(rows) == 8
        assert g["successes"] == sum(bool(r["success"]) for r in rows)
        tails = sorted(r["rmse_pos_tail_m"] for r in rows)
        assert g["tail_rmse_m"]["max"] == tails[-1]
        assert g["worst"][0]["rmse_pos_tail_m"] == max(
            r["rmse_pos_tail_m"] for r in rows if r["success"] == g["worst"][0]["success"]
        )
    md = (out / "summary.md").read_text()
    assert "rti-nmpc sim circle --key plant.seed=" in md

    # the worst LBSC run, run alone with the printed command, gives the same numbers
    worst = next(g for g in summary["groups"] if g["controller"] == "LBSC")["worst"][0]
    argv = shlex.split(worst["command"])
    assert argv[:2] == ["rti-nmpc", "sim"]
    js = tmp_path / "alone.json"
    assert main([*argv[1:], "-q", "--json", str(js)]) == 0
    alone = json.loads(js.read_text())["metrics"]
    row = got[(worst["run"], "LBSC")]
    assert alone["rmse_pos_tail_m"] == row["rmse_pos_tail_m"] == worst["rmse_pos_tail_m"]
    assert alone["max_abs_u"] == row["max_abs_u"]

    # without --resume the output directory is not overwritten
    assert main(["sweep", str(p), "--out", str(out), "-q"]) == 2
    assert "pass --resume" in capsys.readouterr().err


def test_figures_and_summary_from_rows(tiny, tmp_path):
    """The heat maps and CDFs (the CLI draws them after the sweep) from the rows."""
    from sweep.plots import save_figures
    from sweep.summary import markdown, summarize, write_summary

    _, sw, want = tiny
    cols = {n: [r.get(n) for r in want.values()] for n, _ in result_columns(sw)}
    figs = save_figures(sw, cols, tmp_path)
    assert sorted(f.name for f in figs) == [
        "cdf-tail-rmse-circle.png",
        "heatmap-success-circle.png",
        "heatmap-tail-rmse-circle.png",
    ]
    for f in figs:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s = summarize(sw, cols)
    files = write_summary(tmp_path, sw, s, figs)
    md = files[1].read_text()
    for f in figs:
        assert f"]({f.name})" in md
    assert markdown(s, sw, worst=False).count("rti-nmpc sim") == 0
    assert md.count("rti-nmpc sim") == 2 * min(sw.worst, sw.n_runs)


def test_rows_do_not_depend_on_workers_or_batches(tiny, tmp_path, client):
    _, sw, want = tiny
    for batch in (1, 5):
        st = _store(sw, tmp_path / f"b{batch}")
        stats = execute(sw, st, ExecOptions(batch_size=batch, progress=False), client=client)
        assert stats.rows_run == sw.n_rows and stats.workers == 2
        assert stats.tasks == -(-sw.n_rows // batch)
        st.finalize([c.name for c in sw.controllers])
        assert_same_rows(sw, rows_by_key(st.read_all()), want)


def test_one_worker_gives_the_same_rows(tiny, tmp_path):
    p, sw, want = tiny
    out = tmp_path / "w1"
    assert main(["sweep", str(p), "--out", str(out), "--workers", "1", "--no-plots", "-q"]) == 0
    got = rows_by_key(ResultStore(out, result_columns(sw)).read_all())
    assert_same_rows(sw, got, want)
    ex = json.loads((out / "summary.json").read_text())["execution"]
    assert ex["workers"] == 1 and ex["rows_run"] == sw.n_rows


def test_interrupted_then_resume_adds_exactly_the_missing_rows(tiny, tmp_path, client, capsys):
    p, sw, want = tiny
    out = tmp_path / "cut"
    st = ResultStore(out, result_columns(sw))
    st.open({"name": sw.name, "fingerprint": sw.fingerprint()}, resume=False)

    def ctrl_c(n_done: int) -> None:
        if n_done >= 5:
            raise KeyboardInterrupt

    with pytest.raises(SweepInterrupted) as info:
        execute(sw, st, ExecOptions(batch_size=1, progress=False), client=client, on_rows=ctrl_c)
    kept = rows_by_key(st.read_all())
    assert info.value.stats.rows_run == len(kept) >= 5
    assert len(kept) < sw.n_rows
    assert_same_rows(sw, kept, {k: want[k] for k in kept})

    assert main(["sweep", str(p), "--out", str(out), "--resume", "--no-plots", "-q"]) == 0
    capsys.readouterr()
    ex = json.loads((out / "summary.json").read_text())["execution"]
    assert ex["rows_skipped"] == len(kept)
    assert ex["rows_run"] == sw.n_rows - len(kept)
    final = ResultStore(out, result_columns(sw)).read_all()
    assert len(final["run"]) == sw.n_rows  # one row per (run, controller), none twice
    assert_same_rows(sw, rows_by_key(final), want)
    # a complete sweep resumed runs nothing
    assert main(["sweep", str(p), "--out", str(out), "--resume", "--no-plots", "-q"]) == 0
    assert json.loads((out / "summary.json").read_text())["execution"]["rows_run"] == 0


def test_resume_refuses_rows_of_another_sweep(tiny, tmp_path, capsys):
    p, sw, _ = tiny
    out = tmp_path / "other"
    st = ResultStore(out, result_columns(sw))
    st.open({"name": sw.name, "fingerprint": "something-else"}, resume=False)
    st.add([{"run": 0, "controller": "NMPC", "status": "ok"}])
    st.flush()
    assert main(["sweep", str(p), "--out", str(out), "--resume", "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "different sweep" in err


def test_a_run_that_raises_is_recorded_and_the_sweep_goes_on_csv(tmp_path, client):
    """Gain errors drawn from N(0.2, 1) are often negative: those runs raise in the loader on the
    worker; their rows say so, the others ran (CSV table, as without pyarrow)."""
    text = TINY.replace(
        '[[random]]\nkey = "plant.noise"\ndistribution = "uniform"\nlow = 0.0\nhigh = 0.002',
        '[[random]]\nkey = "plant.gain_error[0]"\ndistribution = "normal"\nmean = 0.2\nstd = 1.0',
    ).replace("values = [0.8, 1.3]", "values = [1.3]")
    sw = load_sweep(write_sweep(tmp_path, text, "raises.toml"))
    st = _store(sw, tmp_path / "csv", fmt="csv")
    stats = execute(sw, st, ExecOptions(progress=False), client=client)
    path = st.finalize([c.name for c in sw.controllers])
    with path.open(newline="") as fh:
        recs = list(csv.DictReader(fh))
    assert len(recs) == sw.n_rows == stats.rows_run
    bad = [r for r in recs if r["status"] == "error"]
    good = [r for r in recs if r["status"] == "ok"]
    draws = {r["run"]: float(r["plant.gain_error[0]"]) for r in recs}
    assert bad and good and stats.rows_error == len(bad)
    for r in bad:
        assert draws[r["run"]] <= 0 and "gain_error" in r["error"] and r["success"] == "False"
        assert r["rmse_pos_m"] == ""
    for r in good:
        assert draws[r["run"]] > 0 and float(r["rmse_pos_m"]) > 0
    assert_same_rows(sw, rows_by_key(st.read_all()), serial_rows(sw))


def test_without_dask_the_message_says_what_to_install(tiny, monkeypatch, capsys):
    p, _, _ = tiny
    monkeypatch.setitem(sys.modules, "distributed", None)
    assert main(["sweep", str(p), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'rti-nmpc[sweep]'" in err


def test_sim_and_the_core_do_not_import_dask():
    code = (
        "import sys; import rti_nmpc, sim, sim.cli, sim.simulation, sim.overrides; "
        "import sweep.cli, sweep.spec, sweep.task, sweep.store, sweep.summary; "
        "from cli.main import main; main(['scenarios']); main(['--help']); "
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert r.returncode == 0, r.stdout + r.stderr


# live: a real SIGINT to an `rti-nmpc sweep` process once rows are on disk
@pytest.mark.live
def test_ctrl_c_keeps_the_rows_done_and_says_how_to_resume(tmp_path):
    """A real SIGINT to `rti-nmpc sweep` (python -m cli) as soon as the first rows are on disk:
    exit 130, the rows kept, the execution recorded, the --resume command printed (what
    --resume then does: test_interrupted_then_resume_adds_exactly_the_missing_rows)."""
    import os
    import signal
    import time

    text = TINY.replace('"scenario.duration_s" = 2.0', '"scenario.duration_s" = 10.0').replace(
        "runs = 2", "runs = 64"
    )  # 512 rows of 100 samples: the store writes its first part after 200 rows or 2 s,
    # well before the end even on a fast machine
    p = write_sweep(tmp_path, text, "long.toml")
    sw = load_sweep(p)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cli", "sweep", str(p), "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(
        [*cmd, "--no-plots", "-q"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        # as from a terminal: Ctrl-C not ignored (a test run started in the background by a
        # non-interactive shell inherits SIGINT ignored, and Python then keeps ignoring it)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            if list((out / "rows").glob("part-*.parquet")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: the whole group
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    assert proc.returncode == 130, err
    assert "interrupted:" in err and "--resume" in err and err.count("Traceback") == 0, err
    kept = ResultStore(out, result_columns(sw)).read_all()
    assert 0 < len(kept["run"]) < sw.n_rows
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["executions"][0]["interrupted"] is True


def test_rows_of_a_task_dask_gave_up_on_are_lost_and_resume_runs_them(
    tiny, tmp_path, client, monkeypatch
):
    from sweep_support import batch_of_a_dying_worker

    import sweep.engine

    _, sw, want = tiny
    st = _store(sw, tmp_path / "lost")
    monkeypatch.setattr(sweep.engine, "run_batch", batch_of_a_dying_worker)
    stats = execute(sw, st, ExecOptions(retries=0, progress=False), client=client)
    cols = st.read_all()
    assert stats.rows_lost == sw.n_rows == len(cols["run"])
    assert set(cols["status"]) == {"lost"} and "KilledWorker" in cols["error"][0]
    assert st.done_keys() == set()  # lost rows count as missing
    monkeypatch.undo()
    stats = execute(sw, st, ExecOptions(progress=False), client=client)
    assert stats.rows_skipped == 0 and stats.rows_run == sw.n_rows
    st.finalize([c.name for c in sw.controllers])
    assert_same_rows(sw, rows_by_key(st.read_all()), want)
