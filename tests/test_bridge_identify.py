"""bridge.identify_cli: K/tau recovered from a log of the simulated plant."""

import numpy as np
import pytest

from bridge import identify_cli
from bridge._simapi import LogRecorder, Plant, PlantConfig
from rti_nmpc import Vehicle


def random_log(vehicle, n=600, dt=0.1, seed=1):
    plant = Plant(PlantConfig(vehicle=vehicle, gain_error=1.3, substeps=20), np.zeros(8), dt)
    rng = np.random.default_rng(seed)
    rec = LogRecorder({"dt_s": dt})
    y = plant.measure()
    u = np.zeros(4)
    for k in range(n):
        if k % 8 == 0:
            u = rng.uniform(-1, 1, 4)
        rec.add(k * dt, plant.state, np.zeros(8), u, measured=y)
        y = plant.step(u, k * dt)
    return rec.finish()


def test_identify_recovers_the_plant(tmp_path, capsys):
    veh = Vehicle.m100()
    log = random_log(veh)
    fits = identify_cli.identify(log)
    true = veh.with_gain_error(1.3)
    for f, k, tau in zip(fits, true.gain, true.tau_s, strict=True):
        assert f.excited and f.r2 > 0.999
        assert f.gain == pytest.approx(k, rel=0.01) and f.tau_s == pytest.approx(tau, rel=0.01)
    path = log.save(tmp_path / "log.npz")
    import argparse

    parser = argparse.ArgumentParser()
    identify_cli.add_parser(parser.add_subparsers())
    args = parser.parse_args(["identify", str(path), "--out", str(tmp_path / "v.toml")])
    assert args.func(args) == 0
    back = Vehicle.from_toml(tmp_path / "v.toml")
    assert back.gain == pytest.approx(true.gain, rel=0.01)
    assert "K = " in capsys.readouterr().out
