"""Fits that must not be written as values (issue 12, item 9): structured residuals (the
response lags or leads the fitted one), a delay at the top of its search, a low R^2. Synthetic
first-order data on a uniform grid, as in tests/identify/test_identify.py; the CLI on a .npz log.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import lfilter

from cli.main import main as rti_main
from identify.fit import FitSettings, fit_axis, residual_shift
from sim.log import LogRecorder

DT = 0.02
RNG_SEED = 1


def steps(n: int, dt: float, period_s: float = 6.0, amp: float = 0.5) -> np.ndarray:
    t = np.arange(n) * dt
    ph = t % period_s
    return np.where(
        ph < period_s / 4, amp, np.where((ph >= period_s / 2) & (ph < 0.75 * period_s), -amp, 0.0)
    )


def lag(u: np.ndarray, dt: float, gain: float, tau_s: float, delay_s: float) -> np.ndarray:
    """First-order lag of ``u`` (zero-order hold) delayed by a whole number of samples."""
    m = round(delay_s / dt)
    ud = np.concatenate([np.zeros(m), u[: u.size - m]]) if m else u
    a = math.exp(-dt / tau_s)
    y = lfilter([0.0, gain * (1.0 - a)], [1.0, -a], ud)
    return np.asarray(y, dtype=float)


def fit(u, y, dt=DT, **settings):
    return fit_axis("u", np.arange(u.size) * dt, u, y, dt, settings=FitSettings(**settings))


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(RNG_SEED)
    u = steps(2500, DT)
    noise = rng.normal(0.0, 0.02, u.size)
    return u, noise


def test_good_fits_are_accepted_with_no_shift(data):
    u, noise = data
    for delay in (0.2, 0.0):
        f = fit(u, lag(u, DT, 1.2, 0.43, delay) + noise)
        assert f.ok, f.reason
        assert abs(f.residual_shift_s) < 0.005 and f.gain == pytest.approx(1.2, rel=0.02)
    # an unmodelled second lag: not first order, but no time shift is left in the residuals
    a = math.exp(-DT / 0.3)
    y2 = lfilter([1 - a], [1, -a], lfilter([1 - a], [1, -a], 1.2 * u)) + noise
    f = fit(u, y2)
    assert f.ok, f.reason
    assert abs(f.residual_shift_s) < 0.01


def test_response_leading_its_command_is_refused_as_structured_residuals(data):
    """Setpoints stamped 0.15 s late against a vehicle without delay: the best fit puts the
    delay at 0 (the search bound) and the response leads the fitted one."""
    u, noise = data
    n = round(0.15 / DT)
    late = np.concatenate([np.zeros(n), u[:-n]])
    f = fit(late, lag(u, DT, 1.2, 0.43, 0.0) + noise)
    assert not f.ok
    assert f.delay_s < 0.01 and f.residual_shift_s < -0.02
    assert "structured residuals" in f.reason and "leads" in f.reason
    assert "at the search bound" in f.reason and "clocks disagree" in f.reason
    assert fit(late, lag(u, DT, 1.2, 0.43, 0.0) + noise, max_shift_s=None).ok  # can be accepted


def test_delay_at_the_top_of_its_search_is_refused(data):
    u, noise = data
    f = fit(u, lag(u, DT, 1.2, 0.43, 1.3) + noise)
    assert not f.ok and f.delay_s == pytest.approx(1.0, abs=0.011)
    assert "search limit (1 s, --max-delay)" in f.reason
    assert fit(u, lag(u, DT, 1.2, 0.43, 1.3) + noise, max_delay_s=2.0).ok


def test_an_r2_of_0_65_is_a_refusal_not_a_value(data):
    u, _ = data
    y = lag(u, DT, 1.85, 0.43, 0.2)
    rng = np.random.default_rng(3)
    y = y + rng.normal(0.0, 0.41 * float(np.std(y)) * 1.4, y.size)
    f = fit(u, y)
    assert 0.5 < f.r2 < 0.8
    assert not f.ok and "poor fit: R^2" in f.reason and "< 0.8" in f.reason
    assert fit(u, y, min_r2=0.5).ok


def test_residual_shift_measures_a_pure_time_shift():
    t = np.arange(0.0, 20.0, DT)
    sim = np.sin(t)
    shift, share = residual_shift(np.sin(t - 0.05), sim, DT)
    assert shift == pytest.approx(0.05, rel=0.05) and share > 0.99


def write_npz(path, u, y, dt=0.1):
    """A log in the simulator's format: forward speed y (body u), normalized input u."""
    rec = LogRecorder({"name": "q", "dt_s": dt, "u_max": 1.0, "obstacles": []})
    for k in range(u.size):
        x = np.zeros(8)
        x[4] = y[k]
        rec.add(k * dt, x, np.zeros(8), np.array([u[k], 0.0, 0.0, 0.0]))
    rec.finish().save(path)


def test_cli_refuses_a_leading_response_with_exit_2_naming_the_axis(tmp_path, capsys):
    dt = 0.1
    rng = np.random.default_rng(5)
    u = steps(1200, dt)
    late = np.concatenate([np.zeros(2), u[:-2]])  # setpoints 0.2 s late
    y = lag(u, dt, 1.2, 0.43, 0.0) + rng.normal(0.0, 0.02, u.size)
    log = tmp_path / "late.npz"
    write_npz(log, late, y, dt)
    out = tmp_path / "v.toml"
    code = rti_main(["identify", "--log", str(log), "--axes", "u", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "axis u refused" in err and "structured residuals" in err and "leads" in err
    assert not out.exists()
    code = rti_main(
        ["identify", "--log", str(log), "--axes", "u", "--out", str(out), "--max-shift", "inf"]
    )
    assert code == 0 and out.exists()
