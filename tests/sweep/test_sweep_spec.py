"""Sweep files and scenario keys: parsing, numbering and seeds, the reproduce command, and the
CLI's bad-input policy (one line, exit 2). No Dask here: nothing runs on a cluster."""

from __future__ import annotations

import json
import math
import shlex
import textwrap
from pathlib import Path

import numpy as np
import pytest

from cli.main import main
from rti_nmpc.errors import RtiNmpcError
from sim.metrics import compute_metrics
from sim.overrides import (
    apply_keys,
    assignment_text,
    load_scenario_with_keys,
    parse_assignment,
    parse_value,
)
from sim.scenario import load_scenario
from sim.simulation import run
from sweep.spec import (
    Link,
    SweepFileError,
    builtin_studies,
    load_sweep,
    loads_sweep,
)
from sweep.task import covered_metric_keys, flatten_metrics

BASIC = """
[sweep]
name = "basic"
scenario = "circle"
seed = 7
runs = 2

[set]
"scenario.duration_s" = 2.0

[[controllers]]
name = "NMPC"

[[controllers]]
name = "LBSC"
kind = "lbsc"

[[grid]]
key = "plant.gain_error"
values = [0.8, 1.3]

[[grid]]
key = "plant.delay_s"
range = [0.0, 0.3]
steps = 4

[[random]]
key = "initial.state[0]"
distribution = "uniform"
low = -0.2
high = 0.2
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


# -- scenario keys (sim.overrides) ------------------------------------------------------------
def test_keys_set_nested_indexed_and_spread_values():
    sc = load_scenario_with_keys(
        "sine-gust",
        [
            ("plant.gain_error[1]", 1.5),  # 1.3 in the file: spread over 4 axes first
            ("plant.gusts[*].v_max_m_s", 0.3),
            ("plant.gusts[2].t_start_s", 30.0),
            ("initial.position_m[2]", 2.0),
            ("controller.horizon", 4),
            ("controller.kind", "lbsc"),
        ],
    )
    assert sc.plant.gain_error == (1.3, 1.5, 1.3, 1.3)
    assert [g.v_max_m_s for g in sc.plant.gusts] == [0.3, 0.3, 0.3]
    assert [g.t_start_s for g in sc.plant.gusts] == [5.0, 15.0, 30.0]
    assert sc.x0[2] == 2.0
    assert sc.nmpc.horizon == 4 and sc.controller_kind == "lbsc"
    # the file itself is not changed by applying keys to its data
    assert load_scenario("sine-gust").plant.gain_error == 1.3


def test_keys_create_a_missing_table_and_default_per_axis_values():
    data = {"scenario": {"name": "x"}, "path": {"kind": "line"}}
    out = apply_keys(data, [("controller.horizon", 3), ("plant.gain_error[0]", 2.0)])
    assert out["controller"] == {"horizon": 3}
    assert out["plant"]["gain_error"] == [2.0, 1.0, 1.0, 1.0]
    assert "controller" not in data


@pytest.mark.parametrize(
    ("key", "fragment"),
    [
        ("plant.gusts[0].v_max_m_s", "plant.gusts is missing"),  # circle has no gusts
        ("plant.delay_s[1]", "set all of it first"),
        ("plant..x", "dotted TOML names"),
        ("plant.gain_error.x", "plant.gain_error is not a table"),
        ("plant.gain_error[7]", "has 4 entries"),
    ],
)
def test_bad_keys_say_why(key, fragment):
    with pytest.raises(RtiNmpcError, match=fragment.replace(".", r"\.").replace("[", r"\[")):
        load_scenario_with_keys("circle", [(key, 1.0)])


def test_values_round_trip_through_assignment_text():
    for v in (0.1 + 0.2, 1e-300, 3, True, "off", "lbsc", [1.3, 1.0, 1.0, 1.0], "a b", "true"):
        key, back = parse_assignment(assignment_text("controller.x", v))
        assert key == "controller.x" and back == v and type(back) is type(v)
    assert parse_value("lbsc") == "lbsc" and parse_value("1e3") == 1000.0


def test_sim_cli_key_is_the_same_as_the_file_value(tmp_path, capsys):
    """`--key plant.gain_error=0.7` gives the same run as a file that says 0.7."""
    src = (Path(load_scenario("circle").source).name, None)
    del src
    text = (Path(__file__).parents[2] / "sim" / "scenarios" / "circle.toml").read_text()
    p = tmp_path / "c07.toml"
    p.write_text(
        text.replace("gain_error = 1.3", "gain_error = 0.7").replace(
            "duration_s = 40.0", "duration_s = 3.0"
        )
    )
    ja, jb = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["sim", str(p), "-q", "--json", str(ja)]) == 0
    assert (
        main(
            [
                "sim",
                "circle",
                "-q",
                "--json",
                str(jb),
                "--key",
                "plant.gain_error=0.7",
                "--key",
                "scenario.duration_s=3.0",
            ]
        )
        == 0
    )
    a, b = json.loads(ja.read_text())["metrics"], json.loads(jb.read_text())["metrics"]
    assert a["rmse_pos_m"] == b["rmse_pos_m"]
    assert a["rmse_pos_tail_m"] == b["rmse_pos_tail_m"]


def test_sim_cli_bad_key_is_one_line_exit_2(capsys):
    assert main(["sim", "circle", "--key", "plant.gain_eror=1.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("rti-nmpc: error:")
    assert "gain_eror" in err and "allowed keys" in err


# -- sweep files --------------------------------------------------------------------------------
def test_sweep_size_numbering_and_keys():
    sw = loads_sweep(BASIC)
    assert sw.grid[1].values == (0.0, 0.1, 0.2, 0.3)  # rounded, not 0.30000000000000004
    assert sw.n_runs == 2 * 4 * 2 and sw.n_rows == sw.n_runs * 2
    assert sw.swept_keys == ("plant.gain_error", "plant.delay_s", "initial.state[0]")
    p = sw.point(5)  # last axis fastest, then replicate
    assert dict(p.values)["plant.gain_error"] == 0.8
    assert dict(p.values)["plant.delay_s"] == 0.2 and p.replicate == 1
    keys = sw.row_keys(5, 1)
    assert keys[0] == ("plant.seed", p.plant_seed)
    assert keys[1] == ("scenario.duration_s", 2.0)
    assert keys[-1] == ("controller.kind", "lbsc")


def test_seeds_come_from_the_sweep_seed_and_the_run_index_only():
    a, b = loads_sweep(BASIC), loads_sweep(BASIC)
    pts = [a.point(i) for i in range(a.n_runs)]
    assert [b.point(i) for i in reversed(range(b.n_runs))][::-1] == pts  # any order
    ss = np.random.SeedSequence([7, 3, 0])
    x = float(np.random.default_rng(ss).uniform(-0.2, 0.2))
    assert dict(pts[3].values)["initial.state[0]"] == x
    assert len({p.plant_seed for p in pts}) == len(pts)  # every run its own noise seed
    c = loads_sweep(BASIC.replace("seed = 7", "seed = 8"))
    assert c.point(3).plant_seed != pts[3].plant_seed
    assert c.fingerprint() != a.fingerprint() and a.fingerprint() == b.fingerprint()


def test_same_as_links_a_controller_key_to_the_runs_value():
    sw = loads_sweep(
        BASIC
        + """
[[controllers]]
name = "NMPC compensated"
dead_time = { same_as = "plant.delay_s" }
"""
    )
    assert sw.controllers[2].keys == (("dead_time", Link("plant.delay_s")),)
    for run_i in range(sw.n_runs):
        keys = dict(sw.row_keys(run_i, 2))
        assert keys["controller.dead_time"] == keys["plant.delay_s"]


def test_the_command_reproduces_the_row_alone(tmp_path):
    sw = loads_sweep(BASIC)
    run_i, ci = 5, 0
    cmd = sw.command(run_i, ci)
    argv = shlex.split(cmd)
    assert argv[:3] == ["rti-nmpc", "sim", "circle"]
    js = tmp_path / "m.json"
    assert main([*argv[1:], "-q", "--json", str(js)]) == 0
    from sweep.task import run_row

    row = run_row(sw.scenarios[0], sw.row_keys(run_i, ci))
    got = json.loads(js.read_text())["metrics"]
    assert row["status"] == "ok"
    assert got["rmse_pos_tail_m"] == row["rmse_pos_tail_m"]
    assert got["saturation_fraction"] == row["saturation_fraction"]


def test_metric_columns_cover_every_metric():
    sc = load_scenario("circle").with_overrides(duration_s=1.0)
    m = compute_metrics(run(sc))
    assert set(m) <= covered_metric_keys(), set(m) - covered_metric_keys()
    flat = flatten_metrics(m)
    assert flat["max_abs_u_u"] == m["max_abs_u_per_axis"][0]
    assert flat["step_time_p99_ms"] == m["step_time_ms"]["p99"]


def test_a_scenario_path_is_relative_to_the_sweep_file(tmp_path):
    sub = tmp_path / "scen"
    sub.mkdir()
    text = (Path(__file__).parents[2] / "sim" / "scenarios" / "circle.toml").read_text()
    (sub / "mine.toml").write_text(text.replace('name = "circle"', 'name = "mine"'))
    p = _write(tmp_path, BASIC.replace('scenario = "circle"', 'scenario = "scen/mine.toml"'))
    sw = load_sweep(p)
    assert sw.scenarios[0].label == "mine"
    assert sw.scenarios[0].command_spec == str((sub / "mine.toml").resolve())


def test_the_builtin_study_loads():
    assert "robustness" in builtin_studies()
    sw = load_sweep("robustness")
    assert {b.label for b in sw.scenarios} == {"circle", "sine-gust"}
    assert sw.heatmap == ("plant.gain_error", "plant.delay_s")
    assert sw.grid_values("plant.gain_error")[0] == 0.5
    assert sw.grid_values("plant.gain_error")[-1] == 2.0
    assert sw.grid_values("plant.delay_s")[-1] == 0.4


# -- bad sweep files: one line, exit 2 ----------------------------------------------------------
BAD = [
    (
        "unknown key",
        BASIC.replace("runs = 2", "runs = 2\nrunz = 3"),
        "unknown key 'runz' in [sweep]",
    ),
    (
        "unknown scenario key",
        BASIC.replace('key = "plant.gain_error"', 'key = "plant.gain_eror"'),
        "unknown key 'gain_eror' in [plant]",
    ),
    (
        "unknown controller key",
        BASIC.replace('kind = "lbsc"', 'kind = "lbsc"\nhorizont = 3'),
        "[[controllers]] 'LBSC'",
    ),
    ("empty range", BASIC.replace("range = [0.0, 0.3]", "range = [0.3, 0.3]"), "is empty"),
    ("empty values", BASIC.replace("values = [0.8, 1.3]", "values = []"), "values is empty"),
    (
        "negative runs",
        BASIC.replace("runs = 2", "runs = -3"),
        "runs = -3: give a whole number >= 1",
    ),
    ("bad value", BASIC.replace("values = [0.8, 1.3]", "values = [0.8, -1.0]"), "-1.0"),
    (
        "bad distribution",
        BASIC.replace('distribution = "uniform"', 'distribution = "gauss"'),
        "distribution = 'gauss'",
    ),
    ("twice", BASIC.replace('"plant.delay_s"', '"plant.gain_error"'), "swept twice"),
    ("not toml", "[sweep\n", "not valid TOML"),
]


@pytest.mark.parametrize(("what", "text", "fragment"), BAD, ids=[b[0] for b in BAD])
def test_a_bad_sweep_file_is_one_line_and_exit_2(tmp_path, capsys, what, text, fragment):
    p = _write(tmp_path, text)
    assert main(["sweep", str(p), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith("rti-nmpc: error: ") and str(p) in err
    assert fragment in err, err
    with pytest.raises(SweepFileError):
        load_sweep(p)


def test_bad_options_are_one_line_exit_2(tmp_path, capsys):
    p = _write(tmp_path, BASIC)
    for argv, fragment in (
        (["--workers", "0"], "--workers 0"),
        (["--axes", "plant.noise"], "not a swept key"),
        (["--key", "plant.gain_eror=1"], "gain_eror"),
        (["--stall-timeout", "0"], "--stall-timeout"),
    ):
        assert main(["sweep", str(p), "--dry-run", *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and fragment in err, err
    assert main(["sweep", "no-such-study"]) == 2
    assert "built-ins: " in capsys.readouterr().err


def test_dry_run_prints_the_size_and_a_command(tmp_path, capsys):
    p = _write(tmp_path, BASIC)
    assert main(["sweep", str(p), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "16 runs x 2 controllers = 32 rows" in out
    assert "rti-nmpc sim circle --key plant.seed=" in out


def test_random_draws_stay_in_their_support():
    sw = loads_sweep(
        BASIC
        + """
[[random]]
key = "plant.gain_error[3]"
distribution = "loguniform"
low = 0.5
high = 2.0

[[random]]
key = "controller.horizon"
distribution = "integers"
low = 2
high = 5

[[random]]
key = "plant.noise"
distribution = "normal"
mean = 0.001
std = 0.01
low = 0.0
"""
    )
    for i in range(sw.n_runs):
        v = dict(sw.point(i).values)
        assert 0.5 <= v["plant.gain_error[3]"] <= 2.0
        assert v["controller.horizon"] in (2, 3, 4, 5)
        assert v["plant.noise"] >= 0.0 and math.isfinite(v["plant.noise"])
    assert sw.param_types()["controller.horizon"] == "int"


def test_the_example_sweep_file_loads(capsys):
    root = Path(__file__).resolve().parents[2]
    assert main(["sweep", str(root / "examples" / "gust_sweep.toml"), "--dry-run"]) == 0
    assert "gust-sweep: 40 runs x 3 controllers = 120 rows" in capsys.readouterr().out
