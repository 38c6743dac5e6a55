"""Invalid configuration is rejected with a message naming the field and the fix."""

import pytest

from rti_nmpc import ConfigError, FileFormatError, NmpcConfig, OsqpSettings, Vehicle, load_vehicle


def test_defaults_are_the_papers():
    c = NmpcConfig()
    assert c.horizon == 7 and c.dt_s == 0.1 and c.u_max == 1.0
    assert c.q_diag == (1e3, 1e3, 1e3, 10, 10, 10, 10, 10)
    assert c.r_diag == (1, 1, 1, 1)
    assert (c.alpha1, c.alpha2) == (0.45, 1.0)
    assert c.stability_constraint and c.obstacle_weight == 2000 and c.obstacle_steepness_per_m == 5


@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(horizon=0), "horizon"),
        (dict(horizon=2.5), "horizon"),
        (dict(q_diag=(1.0,) * 7), "q_diag"),
        (dict(q_diag=[[1.0, 2.0], [3.0, 4.0]]), "q_diag"),
        (dict(r_diag=(1.0, 1.0, 1.0, 0.0)), "r_diag"),
        (dict(u_max=-1.0), "u_max"),
        (dict(alpha1=0.0), "alpha1"),
        (dict(dt_s=float("nan")), "dt_s"),
        (dict(infeasible_policy="ignore"), "infeasible_policy"),
        (dict(stability_row="later"), "stability_row"),
        (dict(model_substeps=0), "model_substeps"),
    ],
)
def test_invalid_nmpc_config(kwargs, field):
    with pytest.raises(ConfigError) as err:
        NmpcConfig(**kwargs)
    assert err.value.field == field
    assert field in str(err.value)
    assert isinstance(err.value, ValueError)


def test_invalid_osqp_settings_and_unknown_keys():
    with pytest.raises(ConfigError, match="osqp.max_iter"):
        OsqpSettings(max_iter=0)
    with pytest.raises(ConfigError, match="unknown controller setting; allowed"):
        NmpcConfig.from_mapping({"horizn": 7})
    with pytest.raises(ConfigError, match="osqp.rhoo"):
        NmpcConfig.from_mapping({"osqp": {"rhoo": 0.1}})
    c = NmpcConfig.from_mapping({"horizon": 12, "q_diag": [1.0] * 8, "osqp": {"max_iter": 50}})
    assert c.horizon == 12 and c.osqp.max_iter == 50


def test_vehicle_validation_and_toml(tmp_path):
    with pytest.raises(ConfigError, match=r"tau_s\[w\]"):
        Vehicle(tau_s=(1.0, 1.0, -0.4, 0.3))
    with pytest.raises(ConfigError, match="gain"):
        Vehicle(gain=(1.0, 1.0, 1.0))  # type: ignore[arg-type]
    bad = tmp_path / "bad.toml"
    bad.write_text('[vehicle]\nname = "x"\ngain = [1, 1, 1, 1]\ntau_s = [1, 1, 1, 1]\ntau = 3\n')
    with pytest.raises(FileFormatError, match="unknown key 'tau'.*allowed keys"):
        Vehicle.from_toml(bad)
    neg = tmp_path / "neg.toml"
    neg.write_text('[vehicle]\nname = "x"\ngain = [1, 1, 1, 1]\ntau_s = [1, -1, 1, 1]\n')
    with pytest.raises(FileFormatError, match=r"tau_s\[v\]"):
        Vehicle.from_toml(neg)
    syntax = tmp_path / "syntax.toml"
    syntax.write_text("[vehicle\n")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        Vehicle.from_toml(syntax)
    # round trip
    v = Vehicle(
        "quad", (1.1, 1.2, 1.3, 1.4), (0.5, 0.6, 0.7, 0.2), (2.0, 2.0, 1.0, 0.5), 0.25, "test"
    )
    p = tmp_path / "quad.toml"
    p.write_text(v.to_toml())
    assert load_vehicle(p) == v
    assert load_vehicle("m100") == Vehicle.m100()
    assert load_vehicle("arducopter-sitl").tau_s[3] == 0.092  # the refitted file (issue 9)
