"""Hostile measurements (issue 12, items 5 and 6): rejected by the plausibility bounds, never
raised, never sticky.

Floor: after any sequence of hostile measurements (NaN, inf, huge finite, plausible extremes,
wrong shapes, bad times) the next valid measurement is solved -- status solved, no fallback --
for RTI, SQP and LBSC, with and without dead time and disturbance estimation.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rti_nmpc import (
    ConfigError,
    Fallback,
    LbscController,
    NmpcConfig,
    OsqpSettings,
    Reference,
    RtiController,
    SqpController,
    Status,
    Vehicle,
)
from rti_nmpc.errors import MeasurementError
from rti_nmpc.measurement import MAX_ABS_TIME_S, measurement_problem
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle

VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
DT = 0.1
KINDS = ("rti", "sqp", "lbsc")
CONFIGS = {
    "plain": {},
    "dead-time": {"dead_time": 0.3},
    "disturbance": {"disturbance": "velocity"},
    "both": {"dead_time": 0.3, "disturbance": "model"},
}


def make(kind: str, **cfg: object):
    # no wall-clock limit on a solve (as offline in sim.simulation): the outcome must not depend on
    # how loaded the machine is; the iteration cap still bounds every solve
    cfg.setdefault("osqp", OsqpSettings(time_limit_s=0.0))
    config = NmpcConfig(**cfg)  # type: ignore[arg-type]
    if kind == "rti":
        return RtiController(VEH, REF, config)
    if kind == "sqp":
        return SqpController(VEH, REF, config, max_iterations=10)
    return LbscController(VEH, REF, config)


def fly(ctrl, x: np.ndarray, k0: int, steps: int) -> tuple[np.ndarray, list]:
    """``steps`` valid closed-loop samples from ``x`` at sample ``k0`` (nominal plant)."""
    results = []
    for k in range(k0, k0 + steps):
        res = ctrl.step(x, DT * k)
        results.append(res)
        x = rk4_step(VEH, x, res.u0, DT, 10)
    return x, results


def solved(res) -> bool:
    """The step's command is the controller's own solution (no fallback): solved, or cut short
    by the iteration cap and applied (``NmpcConfig.inexact_prim_res``)."""
    if res.status is Status.LBSC:
        return res.fallback is Fallback.NONE
    return (res.status.ok or res.status.capped) and res.fallback is Fallback.NONE


def rejected(res) -> bool:
    return (
        res.status is Status.INVALID_MEASUREMENT
        and res.fallback is Fallback.INVALID_MEASUREMENT
        and np.array_equal(res.u0, np.zeros(4))
    )


def _with(x: np.ndarray, idx: slice | int, value: float) -> np.ndarray:
    y = np.array(x, dtype=float)
    y[idx] = value
    return y


# the issue's measurements: one step of each, then valid ones
ISSUE_CASES = {
    "x=1e300": lambda x: np.full(8, 1e300),
    "x=1e20": lambda x: np.full(8, 1e20),
    "x=1e6": lambda x: np.full(8, 1e6),
    "position=1e9": lambda x: _with(x, slice(0, 3), 1e9),
    "velocity=1e9": lambda x: _with(x, slice(4, 8), 1e9),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("case", sorted(ISSUE_CASES))
def test_an_absurd_state_is_rejected_and_the_next_valid_ones_are_solved(
    kind: str, case: str, capfd: pytest.CaptureFixture[str]
) -> None:
    ctrl = make(kind)
    x, _ = fly(ctrl, np.zeros(8), 0, 20)
    res = ctrl.step(ISSUE_CASES[case](x), DT * 20)
    assert rejected(res), res
    _, after = fly(ctrl, x, 21, 30 if kind != "sqp" else 8)
    assert all(solved(r) for r in after), [(r.status.value, r.fallback.value) for r in after]
    out = capfd.readouterr()
    assert "ERROR" not in out.out + out.err  # OSQP never saw a non-finite value


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("config", sorted(CONFIGS))
@pytest.mark.parametrize("t_bad", [math.nan, math.inf, -math.inf, 1e300, None, "soon"])
def test_a_bad_time_never_raises_and_says_so(kind: str, config: str, t_bad: object) -> None:
    ctrl = make(kind, **CONFIGS[config])
    x, _ = fly(ctrl, np.zeros(8), 0, 3)
    if t_bad is None and kind == "rti":
        pytest.skip("RtiController.feedback(x) without t means the prepared time")
    res = ctrl.step(x, t_bad)  # type: ignore[arg-type]
    assert rejected(res)
    assert math.isnan(res.t_s)
    if kind == "rti":  # the two phases on their own too
        ctrl.prepare(t_bad)  # type: ignore[arg-type]
        assert rejected(ctrl.feedback(x, t_bad))  # type: ignore[arg-type]
    if ctrl.dead_time.active:  # nothing recorded at a time that is not one
        assert np.all(np.isfinite(ctrl.dead_time._sent_t[: ctrl.dead_time._n]))
    _, after = fly(ctrl, x, 4, 3)
    assert all(solved(r) for r in after)


@pytest.mark.parametrize("kind", ["rti", "sqp"])
def test_a_plausible_but_far_measurement_is_solved_and_so_is_the_next_one(kind: str) -> None:
    """Within the bounds a measurement is trusted: solved there; the jump back to the true
    state starts the next solve cold instead of from the guess made for the far state (today:
    the next step is primal infeasible or capped, issue 12)."""
    ctrl = make(kind)
    x, _ = fly(ctrl, np.zeros(8), 0, 20)
    far = _with(x, slice(0, 3), 1e4)
    assert solved(ctrl.step(far, 2.0))
    n0 = ctrl.cold_restarts
    _, after = fly(ctrl, x, 21, 5)
    assert all(solved(r) for r in after)
    assert ctrl.cold_restarts == n0 + 1  # the jump back: one cold start, then warm again


@pytest.mark.parametrize("kind", ["rti", "sqp"])
def test_a_failed_warm_solve_is_retried_cold_in_the_same_step(kind: str, monkeypatch) -> None:
    """A solver left unusable (here: one solve reporting 'non convex') does not cost the
    step: it is solved once more from a cold start; a capped solve is not retried."""
    from rti_nmpc.qp import QpSolution

    ctrl = make(kind)
    x, _ = fly(ctrl, np.zeros(8), 0, 10)
    qp = ctrl.qp
    real_run = qp._run
    calls = {"n": 0}

    def once_non_convex() -> QpSolution:
        sol = real_run()
        calls["n"] += 1
        if calls["n"] == 1:
            return QpSolution(9, sol.iterations, sol.z, sol.y, sol.prim_res)  # non_convex
        return sol

    monkeypatch.setattr(qp, "_run", once_non_convex)
    if kind == "rti":  # (the fused path solves through solve_fused, not _run)
        ctrl._fused_ok = False
    res = ctrl.step(x, 1.0)
    assert solved(res), (res.status, res.fallback)
    assert ctrl.cold_restarts == 1 and calls["n"] >= 2


def test_the_bounds_are_configurable_and_validated() -> None:
    x = np.zeros(8)
    x[0] = 5e4
    assert rejected(make("rti").step(x, 0.0))
    assert solved(make("lbsc", measurement_max_position_m=1e5).step(x, 0.0))
    for name in (
        "measurement_max_position_m",
        "measurement_max_yaw_rad",
        "measurement_max_velocity_m_s",
        "measurement_max_yaw_rate_rad_s",
    ):
        for bad in (0.0, -1.0, math.nan, math.inf, True, "1e4", 1e13):
            with pytest.raises(ConfigError, match=name):
                NmpcConfig(**{name: bad})  # type: ignore[arg-type]
    cfg = NmpcConfig.from_mapping({"measurement_max_velocity_m_s": 30.0})
    assert cfg.measurement_bounds.tolist() == [1e4, 1e4, 1e4, 1e6, 30.0, 30.0, 30.0, 100.0]


def test_measurement_problem_names_what_is_wrong() -> None:
    b = NmpcConfig().measurement_bounds
    assert measurement_problem(np.zeros(8), 0.0, b) is None
    assert "state v = 150" in str(measurement_problem(_with(np.zeros(8), 5, 150.0), 0.0, b))
    assert "+-100" in str(measurement_problem(_with(np.zeros(8), 5, 150.0), 0.0, b))
    assert "psi = nan is not finite" in str(
        measurement_problem(_with(np.zeros(8), 3, math.nan), 0, b)
    )
    assert "8 numbers" in str(measurement_problem(np.zeros(7), 0.0, b))
    assert "8 numbers" in str(measurement_problem("abc", 0.0, b))
    assert "8 numbers" in str(measurement_problem([1.0, [2.0]], 0.0, b))
    assert "time t = nan" in str(measurement_problem(np.zeros(8), math.nan, b))
    assert measurement_problem(np.zeros(8), MAX_ABS_TIME_S, b) is None
    with pytest.raises(MeasurementError, match="measurement_max"):
        RtiController(VEH, REF).initialize(_with(np.zeros(8), 0, 2e4), 0.0)
    with pytest.raises(MeasurementError, match="time t"):
        RtiController(VEH, REF).initialize(np.zeros(8), math.inf)


@pytest.mark.parametrize("kind", KINDS)
def test_a_rejected_measurement_leaves_the_estimate_and_the_guess_alone(kind: str) -> None:
    ctrl = make(kind, disturbance="velocity", dead_time=0.3)
    wind = np.array([0.3, -0.2, 0.0, 0.0])
    x = np.zeros(8)
    for k in range(30):  # a steady wind: the estimate converges to it
        res = ctrl.step(x, DT * k)
        x = rk4_step(VEH, x, res.u0, DT, 10)
        x[:4] += DT * wind
    est = ctrl.disturbance.estimate.copy()
    updates = ctrl.disturbance.updates
    if kind == "rti":
        ctrl.prepare(DT * 30)  # (preparation comes before the measurement, whatever it is)
    guess = ctrl.X.copy() if kind != "lbsc" else None
    for bad in (np.full(8, np.nan), _with(x, 0, 1e9), np.zeros(5)):
        res = ctrl.feedback(bad, DT * 30) if kind == "rti" else ctrl.step(bad, DT * 30)
        assert rejected(res)
    np.testing.assert_array_equal(ctrl.disturbance.estimate, est)
    assert ctrl.disturbance.updates == updates
    if guess is not None:
        np.testing.assert_array_equal(ctrl.X, guess)
        assert ctrl.y is not None  # the warm start is kept
    x = rk4_step(VEH, x, np.zeros(4), DT, 10)  # the plant held (u0 = 0) over that sample
    x[:4] += DT * wind
    res = ctrl.step(x, DT * 31)
    assert solved(res)
    # the next valid one updates the estimate over the gap: still the wind (a reset would have
    # dropped it to zero, a rejected value taken in would have saturated it)
    np.testing.assert_allclose(ctrl.disturbance.estimate[:2], est[:2], atol=0.02)


# -- the property -------------------------------------------------------------------------------
#: examples per (controller, configuration); RTI_NMPC_HOSTILE_EXAMPLES=500 for a long run
EXAMPLES = int(os.environ.get("RTI_NMPC_HOSTILE_EXAMPLES", "30"))
_BIG = st.floats(min_value=1e4 * (1 + 1e-9), max_value=1e308) | st.sampled_from(
    [math.inf, -math.inf, math.nan, 1e5, 1e20, 1e300]
)


@st.composite
def hostile(draw: st.DrawFn) -> tuple[object, float | None]:
    """A hostile measurement ``(x, t)``; ``t`` None: the sample's own time."""
    kind = draw(st.sampled_from(["non-finite", "huge", "extreme", "shape", "time"]))
    base = np.zeros(8)
    if kind == "non-finite":
        idx = draw(st.lists(st.integers(0, 7), min_size=1, max_size=8, unique=True))
        base[idx] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        return base, None
    if kind == "huge":  # outside the bounds, finite or not
        i = draw(st.integers(0, 7))
        sign = draw(st.sampled_from([-1.0, 1.0]))
        lim = NmpcConfig().measurement_bounds[i]
        base[i] = sign * draw(_BIG) * float(lim / 1e4)  # (python floats: inf, no warning)
        return base, None
    if kind == "extreme":  # inside the bounds: accepted and solved there
        bounds = NmpcConfig().measurement_bounds
        frac = draw(st.lists(st.sampled_from([-1.0, -0.5, 0.0, 0.5, 1.0]), min_size=8, max_size=8))
        return np.array(frac) * bounds, None
    if kind == "shape":
        return draw(
            st.sampled_from([np.zeros(7), np.zeros(9), np.zeros((8, 1)), np.zeros(0), "x", None])
        ), None
    return np.zeros(8), draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e300]))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("config", sorted(CONFIGS))
@settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(seq=st.lists(hostile(), min_size=1, max_size=4), lead=st.integers(1, 5))
def test_any_hostile_sequence_then_the_next_valid_measurement_is_solved(
    kind: str, config: str, seq: list, lead: int, capfd: pytest.CaptureFixture[str]
) -> None:
    ctrl = make(kind, **CONFIGS[config])
    x, _ = fly(ctrl, np.array([0.5, -0.3, 1.0, 0.2, 0, 0, 0, 0]), 0, lead)
    k = lead
    for meas, t in seq:
        res = ctrl.step(meas, DT * k if t is None else t)
        assert np.all(np.isfinite(res.u0)) and np.all(np.abs(res.u0) <= 1.0)
        x = rk4_step(VEH, x, res.u0, DT, 10)  # the plant flies what was returned
        k += 1
    res = ctrl.step(x, DT * k)
    assert solved(res), (res.status.value, res.fallback.value, seq)
    out = capfd.readouterr()
    assert "ERROR" not in out.out + out.err


@pytest.mark.parametrize("kind", ["nmpc", "lbsc"])
def test_a_scenario_starting_outside_the_bounds_is_a_clear_error(
    kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from cli.main import main

    far = "initial.state=[20000.0, 0, 0, 0, 0, 0, 0, 0]"
    args = ["sim", "circle", "--duration", "0.3", "--controller", kind, "--key", far, "-q"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "rejects the initial state: state x = 20000" in err
    assert "measurement_max_position_m" in err and "Traceback" not in err
    wide = ["--key", "controller.measurement_max_position_m=1e5"]
    assert main(args + wide) == 0


@pytest.mark.parametrize("kind", KINDS)
def test_a_bad_note_sent_is_not_recorded(kind: str) -> None:
    ctrl = make(kind, dead_time=0.3)
    fly(ctrl, np.zeros(8), 0, 3)
    n = ctrl.dead_time._n
    for u, t in ((np.full(4, np.nan), 0.35), (np.zeros(3), 0.35), (np.zeros(4), math.nan)):
        ctrl.note_sent(u, t)  # type: ignore[arg-type]
    assert ctrl.dead_time._n == n
    assert np.all(np.isfinite(ctrl.dead_time._sent_t[:n]))
    assert np.all(np.isfinite(ctrl.dead_time._sent_u[:n]))
