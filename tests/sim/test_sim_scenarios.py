"""Scenario files: every built-in runs end to end from its TOML; strict parsing; overrides."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rti_nmpc import FileFormatError
from sim.metrics import compute_metrics
from sim.scenario import builtin_scenarios, load_scenario, loads_scenario
from sim.simulation import run

BUILTINS = ["circle", "sine-gust", "gap", "helix", "lemniscate", "waypoints", "sine-gust-unstable"]


def test_builtins_are_shipped() -> None:
    assert set(BUILTINS) <= set(builtin_scenarios())


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_runs_end_to_end(name: str) -> None:
    sc = load_scenario(name).with_overrides(duration_s=3.0)
    log = run(sc)
    assert len(log) == 30
    assert np.all(np.isfinite(log.state))
    m = compute_metrics(log)
    assert m["max_abs_u"] <= sc.nmpc.u_max + 1e-12
    assert m["samples"] == 30 and m["fallback_steps"] <= 2
    assert log.meta["scenario"]["name"] == sc.name
    assert (m["min_obstacle_clearance_m"] is None) == (not sc.obstacles)


def test_paper_values_in_the_builtins() -> None:
    c = load_scenario("circle")
    assert c.v_t == pytest.approx(np.pi / 20) and c.plant.gain_error == 1.3
    assert c.x0 == (0.0,) * 8 and c.nmpc.horizon == 7
    assert c.nmpc.q_diag == (1e3, 1e3, 1e3, 10.0, 10.0, 10.0, 10.0, 10.0)
    s = load_scenario("sine-gust")
    assert [(g.axis, g.t_start_s, g.duration_s, g.v_max_m_s) for g in s.plant.gusts] == [
        ("y", 5.0, 3.0, 0.2),
        ("y", 15.0, 3.0, 0.2),
        ("y", 22.0, 3.0, 0.2),
    ]
    assert s.x0[:3] == (0.0, 0.0, 1.0) and s.v_t == 0.2
    g = load_scenario("gap")
    assert g.x0[:3] == (0.3, 0.0, 1.0) and len(g.obstacles) == 1
    ob = g.obstacles[0]
    assert ob.radius_m == 0.25
    assert abs(ob.center_m[1] - (-1.0)) > ob.radius_m  # beside the safe line y = -1, outside r_s
    assert g.nmpc.obstacles == g.obstacles and g.nmpc.obstacle_weight == 2000.0


def test_overrides() -> None:
    sc = load_scenario("gap").with_overrides(
        controller="lbsc",
        horizon=3,
        stability_constraint=False,
        obstacle_cost=False,
        v_t=0.3,
        duration_s=2.0,
        gain_error=0.7,
        seed=5,
    )
    assert sc.controller_kind == "lbsc" and sc.nmpc.horizon == 3
    assert not sc.nmpc.stability_constraint and not sc.nmpc.obstacle_cost
    assert (
        sc.v_t == 0.3 and sc.duration_s == 2.0 and sc.plant.gain_error == 0.7 and sc.plant.seed == 5
    )
    assert sc.controller_mapping() == {
        "kind": "lbsc",
        "vehicle": sc.controller_mapping()["vehicle"],
        "alpha1": 0.45,
        "alpha2": 1.0,
        "u_max": 1.0,
    }


MINIMAL = '[scenario]\nduration_s = 2.0\n[path]\nkind = "line"\n'


def test_all_sections_parse(tmp_path: Path) -> None:
    veh = tmp_path / "veh.toml"
    veh.write_text('[vehicle]\nname = "toy"\ngain = [1, 1, 1, 1]\ntau_s = [0.5, 0.5, 0.5, 0.2]\n')
    text = (
        MINIMAL
        + """
[timing]
v_t = 0.4
t0_s = -1.0
[initial]
state = [0, 0, 1, 0, 0, 0, 0, 0]
[plant]
vehicle = "veh.toml"
gain_error = [1.3, 1.3, 0.7, 1.0]
noise = 0.001
seed = 3
delay_s = 0.02
substeps = 4
[[plant.gusts]]
axis = "z"
t_start_s = 0.5
duration_s = 1.0
v_max_m_s = -0.1
[[obstacles]]
center_m = [1.0, 0.5]
[controller]
kind = "sqp"
vehicle = { name = "model", gain = [1, 1, 1, 1], tau_s = [0.5, 0.5, 0.5, 0.2] }
horizon = 4
r_diag = [2, 2, 2, 2]
osqp = { max_iter = 100 }
sqp_max_iterations = 5
"""
    )
    p = tmp_path / "s.toml"
    p.write_text(text)
    sc = load_scenario(str(p))
    assert (
        sc.name == "s" and sc.plant.vehicle.name == "toy" and sc.controller_vehicle.name == "model"
    )
    assert sc.plant.gain_error == (1.3, 1.3, 0.7, 1.0) and sc.plant.delay_s == 0.02
    assert sc.obstacles[0].radius_m == 0.25 and sc.nmpc.osqp.max_iter == 100
    assert sc.controller_kind == "sqp" and sc.sqp_max_iterations == 5 and sc.nmpc.horizon == 4
    log = run(sc.with_overrides(duration_s=0.5))
    assert len(log) == 5 and np.all(np.isfinite(log.state))


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ("[timing]\nvt = 1\n", "'vt'"),
        ("[plant]\ngain = 1.3\n", "'gain'"),
        ("[[plant.gusts]]\naxis = 'y'\nstart = 1\n", "'start'"),
        ("[[obstacles]]\ncenter_m = [0, 0]\nr_s = 0.3\n", "'r_s'"),
        ("[controller]\nhorizn = 3\n", "'horizn'"),
        ("[controller]\ndt_s = 0.05\n", "'dt_s'"),
        ("[initial]\npos = [0, 0, 0]\n", "'pos'"),
        ("[extra]\na = 1\n", "'extra'"),
    ],
)
def test_unknown_keys_name_the_key_and_the_allowed_ones(extra: str, needle: str) -> None:
    with pytest.raises(FileFormatError) as exc:
        loads_scenario(MINIMAL + extra, "x.toml")
    msg = str(exc.value)
    assert needle in msg and "x.toml" in msg
    if needle != "'dt_s'":
        assert "allowed" in msg
