"""Closed-loop regression against the stored traces in ``tests/data/traces``.

If an *intended* change of the controller core or the plant moves these trajectories,
regenerate the traces with ``python tests/sim/regenerate_traces.py`` (and say so in the
commit).

Tolerances (``regression_traces.TOLERANCES``, absolute, max over the run) were set from
measurements on the core of commit 5f1e398 (RTI with ``initialize``):

* rounding-level differences -- the numba vs the numpy kernels, i.e. the same
  arithmetic in another order, as on another machine -- move the stored NMPC runs by at
  most 1e-10 in the states; a perturbation of 1e-9 in the initial state by at most 2e-7;
* behaviour changes move them by much more: plant gain error 1.29 instead of 1.3 ->
  0.034 (gap, sine-gust N = 7), 0.035 (circle), 0.053 (helix), 0.14 (sine-gust N = 2),
  0.019 (LBSC);
* so states must agree within 1e-3 and inputs within 1e-2 (LBSC, which has no solver:
  1e-6).

Runs that are *not* well-conditioned are deliberately not stored: with the stability
row projecting during the saturated start of the circle, numba vs numpy kernels already
differ by 1e-2, and with the obstacle cost on gap a perturbation of 1e-12 in x0 grows to
5e-5 (1e-9 -> 5e-2). Their claims are checked with margins in ``test_sim_claims.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from regression_traces import TOLERANCES, TRACES, trace_path

from sim.log import SimLog
from sim.scenario import load_scenario
from sim.simulation import run


@pytest.mark.parametrize("name", sorted(TRACES))
def test_closed_loop_matches_stored_trace(name: str) -> None:
    stored = SimLog.load(trace_path(name))
    scenario, overrides = TRACES[name]
    assert stored.meta["trace"] == {"name": name, "scenario": scenario, "overrides": overrides}, (
        "trace definition changed: python tests/sim/regenerate_traces.py"
    )
    log = run(load_scenario(scenario).with_overrides(**overrides), label=name)
    assert len(log) == len(stored)
    np.testing.assert_allclose(log.t, stored.t, atol=1e-12)
    np.testing.assert_allclose(log.reference, stored.reference, atol=1e-9)
    x_tol, u_tol = TOLERANCES[name]
    dx = float(np.abs(log.state - stored.state).max())
    du = float(np.abs(log.input - stored.input).max())
    assert dx <= x_tol and du <= u_tol, (
        f"{name}: closed loop moved (max |dx| = {dx:.3g} > {x_tol:g} or max |du| = {du:.3g} > "
        f"{u_tol:g}); if intended, run python tests/sim/regenerate_traces.py"
    )


def test_every_trace_has_a_tolerance_and_a_file() -> None:
    assert set(TOLERANCES) == set(TRACES)
    for name in TRACES:
        assert trace_path(name).is_file(), (
            f"missing trace {name}: python tests/sim/regenerate_traces.py"
        )
