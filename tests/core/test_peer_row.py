"""The peer benchmark's numpy stability row is ours (benchmarks/peers/common.py).

The acados peer writes the paper's stability row (1d) as a linear constraint on ``u_0``
from ``benchmarks/peers/common.py`` (the peer scripts do not import rti_nmpc); these tests
hold that numpy code to rti_nmpc's: the reference derivatives, the row's coefficients, the
LBSC law and our controller's first guess. No acados needed.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from rti_nmpc import NmpcConfig, Reference, RtiController, Vehicle, lyapunov
from rti_nmpc.paths import Circle

COMMON = Path(__file__).resolve().parents[2] / "benchmarks" / "peers" / "common.py"


@pytest.fixture(scope="module")
def peers() -> ModuleType:
    spec = importlib.util.spec_from_file_location("rti_nmpc_peers_common_test", COMMON)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _reference() -> Reference:
    return Reference(Circle.paper(), v_t=math.pi / 20)


def test_row_parameters_are_our_defaults(peers: ModuleType) -> None:
    cfg, vehicle = NmpcConfig(), Vehicle.m100()
    assert (cfg.alpha1, cfg.alpha2) == (peers.ALPHA1, peers.ALPHA2)
    assert cfg.slack_penalty == peers.SLACK_PENALTY
    assert cfg.u_max == peers.U_MAX
    assert cfg.infeasible_policy == "soften"  # what the acados peer reproduces
    np.testing.assert_array_equal(peers.S_DIAG, vehicle.s_diag)
    np.testing.assert_array_equal(peers.F_DIAG, vehicle.f_diag)


def test_reference_derivatives_match_ours(peers: ModuleType) -> None:
    m = 500
    ours = _reference().sample(np.arange(m) * peers.DT)
    eta_dot, eta_ddot = peers.circle_ref_derivatives(m)
    assert np.max(np.abs(ours.eta_dot - eta_dot)) < 1e-12
    assert np.max(np.abs(ours.eta_ddot - eta_ddot)) < 1e-12


def test_row_and_lbsc_law_match_ours(peers: ModuleType) -> None:
    m = 500
    ours = _reference().sample(np.arange(m) * peers.DT)
    table = peers.circle_ref_table(m)
    eta_dot, eta_ddot = peers.circle_ref_derivatives(m)
    vehicle, cfg = Vehicle.m100(), NmpcConfig()
    rng = np.random.default_rng(7)
    worst = 0.0
    infeasible = 0
    for _ in range(300):
        k = int(rng.integers(0, m))
        # yaw far off the reference's branch too (the row wraps the yaw error)
        x = rng.normal(size=8) * np.array([1.0, 1.0, 1.0, 6.0, 1.5, 1.5, 1.5, 1.5])
        lt = lyapunov.terms(
            x,
            ours.state[k, :4].copy(),
            ours.eta_dot[k],
            ours.eta_ddot[k],
            vehicle.s_diag,
            vehicle.f_diag,
            cfg.alpha1,
            cfg.alpha2,
        )
        a, b = lyapunov.stability_row(x, lt, vehicle.s_diag, vehicle.f_diag)
        pa, pb = peers.stability_row(x, table[k, :4], eta_dot[k], eta_ddot[k])
        ph = peers.lbsc_law(x, table[k, :4], eta_dot[k], eta_ddot[k])
        worst = max(worst, float(np.max(np.abs(a - pa))), abs(b - pb) / max(1.0, abs(b)))
        worst = max(worst, float(np.max(np.abs(lt.h - ph) / np.maximum(1.0, np.abs(lt.h)))))
        assert peers.row_feasible(pa, pb) == lyapunov.row_feasible(a, b, cfg.u_max)
        infeasible += not peers.row_feasible(pa, pb)
    assert worst < 1e-12
    assert 0 < infeasible < 300  # both branches of the feasibility test were compared


def test_first_guess_is_our_controllers(peers: ModuleType) -> None:
    """The acados peer's ``--start lbsc`` iterate is RtiController.initialize's guess."""
    n = 20
    ctrl = RtiController(Vehicle.m100(), _reference(), NmpcConfig(horizon=n, obstacle_cost=False))
    ctrl.initialize(np.zeros(8), 0.0)
    eta_dot, eta_ddot = peers.circle_ref_derivatives(n + 1)
    xs, us = peers.lbsc_rollout(np.zeros(8), peers.circle_ref_table(n + 1), eta_dot, eta_ddot, 0, n)
    assert np.max(np.abs(ctrl.X - xs)) < 1e-12
    assert np.max(np.abs(ctrl.U - us)) < 1e-12
    assert np.max(np.abs(us)) == 1.0  # the saturated start: the clip is exercised


def test_closed_loop_reports_the_row(peers: ModuleType) -> None:
    """closed_loop(row=True) measures the applied u0 against the row at the measurement."""

    def lbsc(x: np.ndarray, xr: np.ndarray, t: float) -> np.ndarray:
        k = round(t / peers.DT)
        eta_dot, eta_ddot = peers.circle_ref_derivatives(k + 1)
        return np.clip(peers.lbsc_law(x, xr[0], eta_dot[k], eta_ddot[k]), -1.0, 1.0)

    out = peers.closed_loop(lbsc, 1, 30, row=True)
    # the LBSC law meets the row with equality while it is not saturated; saturated it may not
    assert out["row_active_steps"] > 0
    assert out["row_infeasible_steps"] >= 0
    assert math.isfinite(out["row_max_violation"])
    assert out["max_ms"] >= out["p999_ms"] >= out["p99_ms"] >= out["median_ms"] > 0.0
