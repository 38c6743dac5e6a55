"""Files and the command line as a new user meets them (issue 12, items 7, 8, 11-14).

Damaged logs and scenario files end in one line ``rti-nmpc: error: ...`` (exit 2) that names
the file and the key or option, never a traceback; output paths are checked before a run;
``compare`` prints the claims table; ``scenarios --new`` starts one's own scenario; figure
names agree between ``sim --plot`` and ``plot``; summaries print numbers for people.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cli.main import main
from sim.log import LogFormatError, SimLog, read_log
from sim.scenario import MAX_SAMPLES, load_scenario

CircleLog = tuple[Path, Path]


def one_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("rti-nmpc: error: ") and "Traceback" not in err[0]
    return err[0]


@pytest.fixture(scope="module")
def circle_log(tmp_path_factory: pytest.TempPathFactory) -> CircleLog:
    out = tmp_path_factory.mktemp("circle")
    assert main(["sim", "circle", "--duration", "3", "--out", str(out), "-q"]) == 0
    return out / "circle.npz", out / "circle.csv"


# -- item 7: damaged logs, sample bound, output paths ---------------------------------------------
def _damaged(npz: Path, tmp: Path) -> dict[str, Path]:
    data = npz.read_bytes()
    flipped = bytearray(data)
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(flipped), 40):
        flipped[int(i)] ^= 0xFF
    files = {"truncated": data[: len(data) // 3], "empty": b"", "flipped": bytes(flipped)}
    out = {}
    for name, blob in files.items():
        p = tmp / f"{name}.npz"
        p.write_bytes(blob)
        out[name] = p
    return out


@pytest.mark.parametrize("case", ["truncated", "empty", "flipped"])
def test_plot_on_a_damaged_npz_is_one_line_naming_the_file(
    case: str, circle_log: CircleLog, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _damaged(circle_log[0], tmp_path)[case]
    assert main(["plot", str(path), "--out", str(tmp_path / "fig")]) == 2
    assert f"{case}.npz" in one_error(capsys)


def test_plot_reads_the_csv_the_simulator_writes_even_cut_mid_line(
    circle_log: CircleLog, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    npz, csv = circle_log
    full = read_log(csv)
    ref = SimLog.load(npz)
    assert len(full) == len(ref) == 30
    assert np.allclose(full.state, ref.state, atol=1e-8)
    assert np.allclose(full.input, ref.input, atol=1e-8)
    assert np.array_equal(full.stab_active, ref.stab_active)
    text = csv.read_text()
    cut = tmp_path / "cut.csv"
    cut.write_text(text[: text.index("\n", len(text) // 2) + 40])  # last line cut mid-way
    log = read_log(cut)
    assert 0 < len(log) < 30 and log.meta["csv_skipped_rows"] == 1
    assert main(["plot", str(cut), "--out", str(tmp_path / "fig")]) == 0
    assert (tmp_path / "fig" / "cut_trajectory.png").is_file()
    capsys.readouterr()


@pytest.mark.parametrize("suffix", [".csv", ".tlog", ".bin", ".txt"])
def test_plot_never_suggests_unsafe_loading(
    suffix: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / f"junk{suffix}"
    p.write_bytes(b"\xfe\x09garbage,1,2\n" * 20)
    assert main(["plot", str(p)]) == 2
    line = one_error(capsys)
    assert f"junk{suffix}" in line and "pickle" not in line


def test_npz_holding_pickles_is_refused_without_pointing_to_allow_pickle(tmp_path: Path) -> None:
    p = tmp_path / "obj.npz"
    np.savez(p, meta=np.array([{"a": 1}], dtype=object), t=np.zeros(3))
    with pytest.raises(LogFormatError) as exc:
        SimLog.load(p)
    assert "obj.npz" in str(exc.value) and "allow_pickle" not in str(exc.value)


def test_identify_csv_cut_mid_line_is_read_not_a_type_error(
    circle_log: CircleLog, tmp_path: Path
) -> None:
    pytest.importorskip("pymavlink")
    from identify.logs import LogError, read_csv

    lines = circle_log[1].read_text().splitlines(keepends=True)
    for cut in range(0, len(lines[11]), 9):  # every place in the row (first columns included)
        p = tmp_path / "cut.csv"
        p.write_text("".join(lines[:11]) + lines[11][:cut])
        try:
            rec = read_csv(p)
        except LogError:
            continue
        assert rec is not None


def test_duration_over_the_sample_limit_names_the_option(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["sim", "circle", "--duration", "1e9", "-q"]) == 2
    line = one_error(capsys)
    assert "--duration" in line and f"{MAX_SAMPLES:,}" in line


@pytest.mark.parametrize(
    ("scenario", "needle"),
    [
        ("duration_s = 1e9\ndt_s = 0.1", "[scenario] duration_s"),
        ("duration_s = 40.0\ndt_s = 1e-7", "dt_s = 1e-07"),
    ],
)
def test_duration_over_the_sample_limit_in_a_file_names_the_key_and_the_file(
    scenario: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "long.toml"
    p.write_text(f'[scenario]\n{scenario}\n[path]\nkind = "circle"\n')
    assert main(["sim", str(p), "-q"]) == 2
    line = one_error(capsys)
    assert needle in line and "long.toml" in line and "samples" in line


def _no_run(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*a: Any, **k: Any) -> Any:
        raise AssertionError("the run started before the output path was checked")

    monkeypatch.setattr("sim.simulation.run", boom)


def test_output_paths_are_checked_before_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _no_run(monkeypatch)
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [
        (["--json", str(afile / "x.json")], "--json"),
        (["--json", str(tmp_path)], "--json"),
        (["--out", str(afile)], "--out"),
        (["--out", str(afile / "sub")], "--out"),
    ]
    for extra, option in cases:
        assert main(["sim", "circle", "--duration", "1", "-q", *extra]) == 2
        line = one_error(capsys)
        assert (option in line and "afile" in line) or str(tmp_path) in line
        assert "File exists" not in line


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full on this system")
def test_json_to_a_full_device_names_the_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "circle", "--duration", "0.5", "-q", "--json", "/dev/full"]) == 2
    line = one_error(capsys)
    assert "--json /dev/full" in line and "No space left" in line


def test_fly_output_paths_are_checked_before_connecting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("pymavlink")
    afile = tmp_path / "afile"
    afile.write_text("x")
    for option in ("--json", "--log"):
        target = str(afile / "x.json") if option == "--json" else str(afile)
        rc = main(["fly", "--connect", "udpin:127.0.0.1:1", option, target])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and option in err[0] and "afile" in err[0]


# -- item 8: messages that name the file, the key with its table, the option --------------------
SCEN = '[scenario]\nduration_s = 1.0\n[path]\nkind = "circle"\n'
MESSAGES = {
    "table for a number": (
        SCEN + "radius_m = {a = 1}\n",
        "[path] radius_m: expected a number, got a table",
    ),
    "number for an array": (
        SCEN + "center_m = 5\n",
        "[path] center_m: expected an array, got an integer",
    ),
    "waypoints not an array": (
        '[scenario]\nduration_s = 1.0\n[path]\nkind = "waypoints"\npoints_m = 5\n',
        "[path] points_m: expected an array",
    ),
    "q_diag a number": (
        SCEN + "[controller]\nq_diag = 5\n",
        "[controller] q_diag: expected an array",
    ),
    "q_diag a table": (SCEN + "[controller]\nq_diag = {a = 1}\n", "[controller] q_diag: expected"),
    "osqp a number": (SCEN + "[controller]\nosqp = 5\n", "[controller] osqp: expected a table"),
    "horizon a string": (SCEN + '[controller]\nhorizon = "3"\n', "[controller] horizon"),
    "gust axis": (SCEN + "[[plant.gusts]]\naxis = 5\n", "[plant.gusts[0]] axis"),
    "obstacle radius": (
        SCEN + "[[obstacles]]\ncenter_m = [1, 2]\nradius_m = {}\n",
        "[obstacles[0]] radius_m: expected a number, got a table",
    ),
}


@pytest.mark.parametrize("case", sorted(MESSAGES))
def test_wrong_types_are_named_by_table_and_key(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text, needle = MESSAGES[case]
    p = tmp_path / "mine.toml"
    p.write_text(text)
    assert main(["sim", str(p), "-q"]) == 2
    line = one_error(capsys)
    assert needle in line and "mine.toml" in line
    for leak in ("unhashable", "object is not iterable", "shape ()", "OsqpSettings"):
        assert leak not in line


def test_binary_garbage_and_a_directory_as_the_scenario_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    g = tmp_path / "garbage.toml"
    g.write_bytes(b"name\x00\xff\xfe\x01 = 3")
    assert main(["sim", str(g), "-q"]) == 2
    assert "garbage.toml" in one_error(capsys)
    d = tmp_path / "adir.toml"
    d.mkdir()
    assert main(["sim", str(d), "-q"]) == 2
    line = one_error(capsys)
    assert "adir.toml" in line and "directory" in line and "no such" not in line


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--duration", "-1"], "--duration"),
        (["--duration", "nan"], "--duration"),
        (["--vt", "0"], "--vt"),
        (["--gain-error", "inf"], "--gain-error"),
        (["--horizon", "900"], "--horizon"),
        (["--plant-delay", "-0.1"], "--plant-delay"),
    ],
)
def test_cli_overrides_are_named_by_the_option(
    argv: list[str], option: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "circle", "-q", *argv]) == 2
    line = one_error(capsys)
    assert option in line and "scenario.duration_s" not in line and "timing.v_t" not in line


@pytest.mark.parametrize("value", ["nan", "-5", "0", "inf"])
def test_profile_budget_must_be_a_positive_number(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["profile", "--budget-ms", value, "--steps", "2", "--horizons", "2"]) == 2
    assert "--budget-ms" in capsys.readouterr().err


# -- item 11: compare prints the claims table; metrics.md is valid Markdown ----------------------
def _cells(line: str) -> int:
    return len(re.split(r"(?<!\\)\|", line.strip().strip("|")))


def test_compare_prints_the_claims_table_and_valid_markdown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cmp"
    assert (
        main(["compare", "circle", "--duration", "8", "--out", str(out), "-q", "--no-plots"]) == 0
    )
    text = capsys.readouterr().out
    for cid in ("| C1 |", "| C2 |", "| C3 |"):
        assert cid in text
    assert "Reproduced" in text
    md = (out / "metrics.md").read_text()
    for block in md.split("\n\n"):
        rows = [ln for ln in block.splitlines() if ln.startswith("|")]
        if rows:
            assert len({_cells(r) for r in rows}) == 1, block
    claims = json.loads((out / "metrics.json").read_text())["claims"]
    c1 = next(c for c in claims if c["id"] == "C1")
    assert c1["holds"] is True  # NMPC converges at 1.2 s, LBSC not within 8 s
    assert next(c for c in claims if c["id"] == "C3")["holds"] is True


# -- item 12: one's own scenario from a built-in -------------------------------------------------
def test_scenarios_new_writes_a_renamed_builtin_that_runs_identically(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "my-gust.toml"
    assert main(["scenarios", "--new", "sine-gust", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("#") and 'name = "my-gust"' in text
    mine, builtin = load_scenario(out), load_scenario("sine-gust")
    assert mine.name == "my-gust"
    assert mine.to_mapping() | {"name": "", "source": ""} == builtin.to_mapping() | {
        "name": "",
        "source": "",
    }
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["sim", str(out), "--duration", "2", "--out", str(a), "-q"]) == 0
    assert main(["sim", "sine-gust", "--duration", "2", "--out", str(b), "-q"]) == 0
    la, lb = SimLog.load(a / "my-gust.npz"), SimLog.load(b / "sine-gust.npz")
    assert np.array_equal(la.state, lb.state) and np.array_equal(la.input, lb.input)
    assert main(["scenarios", "--new", "sine-gust", str(out)]) == 2  # no silent overwrite
    assert "--force" in one_error(capsys)
    assert main(["scenarios", "--show", "gap"]) == 0
    assert capsys.readouterr().out == (Path("sim/scenarios/gap.toml")).read_text()


# -- item 13: figure names, input units, the stability figure ------------------------------------
def test_sim_plot_and_plot_write_the_same_figure_names(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    # the names are under test here, not the drawing (test_sim_cli draws them): no rendering
    monkeypatch.setattr(Figure, "savefig", lambda self, path, **kw: Path(path).write_bytes(b""))
    a = tmp_path / "a"
    argv = ["sim", "sine-gust", "--horizon", "2", "--duration", "3", "--out", str(a), "--plot"]
    assert main([*argv, "-q"]) == 0
    sim_names = sorted(p.name for p in a.glob("*.png"))
    assert "sine-gust_stability.png" in sim_names
    b = tmp_path / "b"
    assert main(["plot", str(a / "sine-gust.npz"), "--out", str(b)]) == 0
    assert sorted(p.name for p in b.glob("*.png")) == sim_names
    capsys.readouterr()


def test_input_axes_carry_units_and_the_stability_figure_marks_the_row() -> None:
    pytest.importorskip("matplotlib")
    from sim.plots import inputs_figure, stability_figure
    from sim.simulation import run

    sc = load_scenario("sine-gust").with_overrides(horizon=2, duration_s=3.0)
    log = run(sc)
    fig = inputs_figure([log])
    labels = [a.get_ylabel() for ax in fig.axes for a in (ax, *ax.child_axes)]
    assert "u_x [normalized]" in labels and "setpoint [m/s]" in labels
    assert "setpoint [rad/s]" in labels
    sfig = stability_figure([log])
    legends = [lg for lg in (ax.get_legend() for ax in sfig.axes) if lg is not None]
    legend = " ".join(t.get_text() for lg in legends for t in lg.get_texts())
    assert "V_dot(x, h(x))" in legend and "V_dot(x, u0)" in legend
    n_active = int(np.sum(log.stab_active & np.isfinite(log.vdot)))
    assert n_active > 0 and f"active ({n_active} steps)" in legend


# -- item 14: numbers for people, one spelling, help text, -V ------------------------------------
LONG_FLOAT = re.compile(r"\d\.\d{6,}")


def test_summary_numbers_are_for_people_and_never_converged_is_spelled_once(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["sim", "circle", "--controller", "lbsc", "--duration", "3"]) == 0
    out = capsys.readouterr().out
    assert not LONG_FLOAT.search(out), out
    assert "never converged" in out and "n/a s" not in out
    from sim.textfmt import converged_text, num

    assert num(12.600000000000001, "s") == "12.6 s"
    assert num(3.3561322708807877) == "3.36" and num(None) == "n/a"
    assert converged_text(None) == "never converged"
    assert converged_text(1.2000000000000002) == "converged at 1.2 s"


def test_help_has_no_rest_markup_and_descriptions_are_wrapped(
    capsys: pytest.CaptureFixture[str],
) -> None:
    for cmd in (["profile", "--help"], ["fly", "--help"], ["scenarios", "--help"]):
        if cmd[0] == "fly":
            pytest.importorskip("pymavlink")
        assert main(cmd) == 0
        text = capsys.readouterr().out
        assert "``" not in text and ":mod:" not in text and ":class:" not in text, cmd
        desc = text.split("\n\n")[1]  # the description, after the usage
        assert max(len(ln) for ln in desc.splitlines()) <= 100, (cmd, desc)
    assert main(["-V"]) == 0
    assert capsys.readouterr().out.startswith("rti-nmpc ")


@pytest.mark.parametrize("table", ["plant", "controller"])
def test_an_inline_vehicle_table_is_named_with_its_prefix(tmp_path: Path, table: str) -> None:
    from rti_nmpc.errors import FileFormatError

    text = (Path(__file__).parents[2] / "sim" / "scenarios" / "circle.toml").read_text()
    text += f'\n[{table}.vehicle]\nname = "x"\ngain = [1.0, 1.0, -1.0, 1.0]\n'
    text += "tau_s = [0.5, 0.5, 0.5, 0.5]\n"
    text = text.replace('vehicle = "m100"\n', "", 2)
    p = tmp_path / "inline.toml"
    p.write_text(text)
    with pytest.raises(FileFormatError, match=rf"\[{table}\.vehicle\] gain\[w\]"):
        load_scenario(p)
