"""The bounded worst case of the paper's NMPC (issue 13): the saturated start-up of the circle.

The circle starts with the vehicle at rest at the origin and the reference moving off at
0.5 m/s: every input saturates, and the stability row (1d) becomes active at vertices of the
input box, where ADMM needs many iterations. The step's budget is OSQP's iteration cap; a solve
it cuts short is applied when its primal residual is within ``inexact_prim_res`` (clipped to
the box and projected onto (1d) like every applied input). The first QP, cold, was the worst at
long horizons: :meth:`RtiController.initialize` solves it outside the loop.
"""

import math

import numpy as np
import pytest

from rti_nmpc import NmpcConfig, OsqpSettings, Reference, RtiController, Status, Vehicle
from rti_nmpc.config import Kernels
from rti_nmpc.kernels import HAVE_NUMBA
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle
from rti_nmpc.result import StepResult

VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
KERNELS: list[Kernels] = ["numpy", "numba"] if HAVE_NUMBA else ["numpy"]


def start_up(cfg: NmpcConfig, steps: int) -> list[StepResult]:
    """The circle from rest: ``steps`` samples on the nominal model, after ``initialize``."""
    ctrl = RtiController(VEH, REF, cfg)
    x = np.zeros(8)
    ctrl.initialize(x, 0.0)
    out = []
    for k in range(steps):
        res = ctrl.feedback(x, 0.1 * k)
        out.append(res)
        x = rk4_step(VEH, x, res.u0, 0.1, 10)
        ctrl.prepare(0.1 * (k + 1))
    return out


@pytest.mark.parametrize("kernels", KERNELS)
def test_initialize_solves_the_first_qp(kernels: Kernels) -> None:
    """The first feedback starts from the first QP's solution: cold, it took 192 ADMM
    iterations at N = 20 (with the row and without), the start-up's worst step."""
    for row in (True, False):
        cfg = NmpcConfig(horizon=20, stability_constraint=row, kernels=kernels)
        first = start_up(cfg, 1)[0]
        assert first.status is Status.SOLVED and not first.used_fallback
        assert first.qp_iterations <= 10
        # a preparation for the same time first restarts from the rollout and that solution's
        # duals (N = 20: 33-39 iterations)
        ctrl = RtiController(VEH, REF, cfg)
        ctrl.initialize(np.zeros(8), 0.0)
        ctrl.prepare(0.0)
        res = ctrl.feedback(np.zeros(8), 0.0)
        assert res.status is Status.SOLVED and res.qp_iterations <= 60


@pytest.mark.parametrize("kernels", KERNELS)
def test_start_up_within_the_budget_without_fallback(kernels: Kernels) -> None:
    """The paper's NMPC (row on), N = 7: no step runs past the default cap of 60 iterations
    (before: 400, with a fallback or a solve inaccurate at 400) and none falls back; the
    applied inputs respect the box and (1d)."""
    cfg = NmpcConfig(kernels=kernels)
    assert cfg.osqp.max_iter == 60 and cfg.inexact_prim_res == 0.1
    results = start_up(cfg, 40)
    assert max(r.qp_iterations for r in results) <= cfg.osqp.max_iter
    assert not any(r.used_fallback for r in results)
    for r in results:
        assert np.all(np.abs(r.u0) <= cfg.u_max)
        s = r.stability
        if s.feasible:
            assert s.vdot <= s.vdot_lbsc + 1e-9 * (1.0 + abs(s.vdot_lbsc))


@pytest.mark.parametrize("kernels", KERNELS)
def test_capped_start_up_steps_are_applied_and_safe(kernels: Kernels) -> None:
    """A tighter cap (40 iterations) cuts more start-up solves short: they are applied
    (status ``max_iter_reached``, no fallback), inside the box and on (1d); with
    ``inexact_prim_res = 0`` the same steps fall back."""
    osqp = OsqpSettings(max_iter=40)
    applied = start_up(NmpcConfig(osqp=osqp, kernels=kernels), 12)
    capped = [r for r in applied if r.status is Status.MAX_ITER_REACHED]
    assert capped and not any(r.used_fallback for r in capped)
    for r in capped:
        assert np.all(np.abs(r.u0) <= 1.0) and r.u_pred is not None
        s = r.stability
        assert not s.feasible or s.vdot <= s.vdot_lbsc + 1e-9 * (1.0 + abs(s.vdot_lbsc))
    strict = start_up(NmpcConfig(osqp=osqp, inexact_prim_res=0.0, kernels=kernels), 12)
    assert any(r.used_fallback for r in strict)


def test_the_iteration_budget_is_work_bounded_at_long_horizons() -> None:
    """The cap is ``min(max_iter, stage_iterations // N)``: an ADMM iteration costs about 0.4 us
    per stage, so a fixed cap of 100 let one step at N = 50 take 2-3 ms (60: 1.3-1.6 ms)."""
    from rti_nmpc.config import WEIGHT_PROFILES, ConfigError

    o = OsqpSettings()
    assert [o.iteration_cap(n) for n in (7, 20, 30, 40, 50, 5000)] == [60, 60, 60, 50, 40, 1]
    assert OsqpSettings(stage_iterations=0).iteration_cap(50) == 60
    assert RtiController(VEH, REF, NmpcConfig(horizon=50)).qp.settings.max_iter == 40
    assert RtiController(VEH, REF, NmpcConfig(horizon=7)).qp.settings.max_iter == 60
    flight = WEIGHT_PROFILES["autopilot"]["osqp"]  # the flights' own budget is unchanged
    assert flight.iteration_cap(50) == flight.max_iter == 4000
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="stage_iterations"):
            OsqpSettings(stage_iterations=bad)  # type: ignore[arg-type]


def test_a_cold_solve_may_take_four_times_the_cap_and_the_cap_comes_back() -> None:
    """A solve with no duals yet (the first, or after a reset or a fallback) starts far from
    its solution: it may take COLD_CAP_FACTOR times the cap; the warm steps keep the cap."""
    from rti_nmpc.rti import COLD_CAP_FACTOR

    x = np.array([30.0, -20.0, 10.0, 2.0, 1.0, 0.0, 0.5, 0.3])  # far from the path
    ctrl = RtiController(VEH, REF, NmpcConfig())
    cap = ctrl.qp.settings.max_iter
    res = ctrl.step(x, 1.0)  # (uninitialized: a cold solve, OSQP set up inside it)
    assert res.status.ok and cap < res.qp_iterations <= COLD_CAP_FACTOR * cap
    assert ctrl.qp.settings.max_iter == cap
    raw = getattr(ctrl.qp._solver, "_st", None)  # (the C API's settings, when it is used)
    if raw is not None:
        assert raw.max_iter == cap
    for k in range(1, 4):  # warm steps: within the cap
        x = rk4_step(VEH, x, res.u0, 0.1, 5)
        res = ctrl.step(x, 1.0 + 0.1 * k)
        assert res.qp_iterations <= cap
