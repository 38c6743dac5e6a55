"""The simulator's subcommands (sim / compare / plot) through the front door; errors exit 2 in one
line (the front door itself: tests/cli)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from cli.main import main
from sim.log import SimLog
from sim.simulation import ProgressBar

METRIC_KEYS = {
    "rmse_pos_m",
    "rmse_pos_tail_m",
    "converge_time_s",
    "max_abs_u",
    "saturation_fraction",
    "diverged",
    "min_obstacle_clearance_m",
    "collided",
    "fallback_steps",
    "stability_row_infeasible_steps",
    "step_time_ms",
}


def test_sim_json_log_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    js = tmp_path / "m.json"
    rc = main(
        [
            "sim",
            "gap",
            "--duration",
            "2",
            "--vt",
            "0.3",
            "--no-obstacle-cost",
            "--horizon",
            "5",
            "--out",
            str(out),
            "--json",
            str(js),
            "--plot",
        ]
    )
    assert rc == 0
    data = json.loads(js.read_text())
    assert {"scenario", "controller", "metrics"} <= set(data)
    assert set(data["metrics"]) >= METRIC_KEYS
    assert set(data["metrics"]["step_time_ms"]) == {"median", "p99", "max"}
    assert data["controller"]["kind"] == "nmpc" and data["controller"]["horizon"] == 5
    assert data["controller"]["obstacle_cost"] is False and data["scenario"]["timing"]["v_t"] == 0.3
    assert data["metrics"]["min_obstacle_clearance_m"] is not None
    for f in (
        "gap.npz",
        "gap.csv",
        "gap_trajectory.png",
        "gap_states.png",
        "gap_inputs.png",
        "gap_lyapunov_error.png",
    ):
        assert (out / f).is_file(), f
    log = SimLog.load(out / "gap.npz")
    assert len(log) == 20 and log.meta["controller"]["horizon"] == 5
    assert "gap (nmpc" in capsys.readouterr().out


def test_sim_json_to_stdout_is_only_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "circle", "--controller", "lbsc", "--duration", "1", "--json", "-"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["controller"]["kind"] == "lbsc" and data["metrics"]["samples"] == 10


# slow: the whole comparison set of the circle, with its figures
@pytest.mark.slow
def test_compare_writes_logs_metrics_and_figures(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cmp"
    assert (
        main(["compare", "circle", "--duration", "2", "--out", str(out), "--format", "svg", "-q"])
        == 0
    )
    text = capsys.readouterr().out
    assert "| NMPC N=7 |" in text and "| LBSC |" in text
    data = json.loads((out / "metrics.json").read_text())
    assert [r["label"] for r in data["runs"]] == ["NMPC N=7", "LBSC"]
    assert (out / "metrics.md").read_text().count("\n| ") >= 3
    for f in ("nmpc-n-7.npz", "lbsc.csv", "circle_trajectory.svg", "circle_inputs.svg"):
        assert (out / f).is_file(), f
    # figures can be redrawn from the saved logs alone
    assert (
        main(
            [
                "plot",
                str(out / "nmpc-n-7.npz"),
                str(out / "lbsc.npz"),
                "--out",
                str(tmp_path / "re"),
                "--prefix",
                "again",
            ]
        )
        == 0
    )
    assert (tmp_path / "re" / "again_states.png").is_file()


BAD = {
    "unknown key": '[scenario]\nduration_s = 5.0\ndurration = 3\n[path]\nkind = "circle"\n',
    "wrong type": '[scenario]\nduration_s = "five"\n[path]\nkind = "circle"\n',
    "negative duration": '[scenario]\nduration_s = -5.0\n[path]\nkind = "circle"\n',
    "obstacle radius 0": (
        '[scenario]\nduration_s = 5.0\n[path]\nkind = "circle"\n'
        "[[obstacles]]\ncenter_m = [1, 2]\nradius_m = 0\n"
    ),
    "negative radius": (
        '[scenario]\nduration_s = 5.0\n[path]\nkind = "circle"\n'
        "[[obstacles]]\ncenter_m = [1, 2]\nradius_m = -0.3\n"
    ),
    "unknown path kind": '[scenario]\nduration_s = 5.0\n[path]\nkind = "spiral"\n',
    "unknown path key": '[scenario]\nduration_s = 5.0\n[path]\nkind = "circle"\nradius = 1\n',
    "controller type": '[scenario]\nduration_s = 5.0\n[path]\nkind = "line"\n[controller]\nhorizon = "3"\n',
    "controller kind": '[scenario]\nduration_s = 5.0\n[path]\nkind = "line"\n[controller]\nkind = "pid"\n',
    "bad weight": '[scenario]\nduration_s = 5.0\n[path]\nkind = "line"\n[controller]\nobstacle_weight = "x"\n',
    "syntax": "[scenario\nduration_s = 5.0\n",
    "missing path": "[scenario]\nduration_s = 5.0\n",
}
NEEDLE = {
    "unknown key": "durration",
    "wrong type": "duration_s",
    "negative duration": "duration_s",
    "obstacle radius 0": "radius_m",
    "negative radius": "radius_m",
    "unknown path kind": "spiral",
    "unknown path key": "radius",
    "controller type": "horizon",
    "controller kind": "pid",
    "bad weight": "obstacle_weight",
    "syntax": "TOML",
    "missing path": "[path]",
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_files_give_one_error_line_and_exit_2(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(BAD[case])
    rc = main(["sim", str(p), "-q"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("rti-nmpc: error: ") and "Traceback" not in err
    assert NEEDLE[case] in lines[0] and "bad.toml" in lines[0]


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "no-such-scenario"],
        ["sim", "circle", "--horizon", "0"],
        ["sim", "circle", "--duration", "-1"],
        ["sim", "circle", "--vt", "0"],
        ["compare", "circle", "--set", "nope"],
    ],
)
def test_bad_arguments_exit_2_in_one_line(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rti-nmpc: error: ")


def test_progress_bar_only_on_a_tty() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    plain, tty = io.StringIO(), Tty()
    for stream in (plain, tty):
        bar = ProgressBar("run", stream=stream)
        for k in range(1, 11):
            bar(k, 10)
    assert plain.getvalue() == ""
    # tqdm's bar: the count, the rate, a newline at the end
    out = tty.getvalue()
    assert "100%" in out and "10/10" in out and "step/s" in out and out.endswith("\n")


def test_quiet_sim_writes_nothing_to_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "circle", "--duration", "0.5", "-q"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
