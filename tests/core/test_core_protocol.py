"""RTI, SQP and LBSC implement the one :class:`~rti_nmpc.controller.Controller` contract
(runtime-checkable, and for mypy: the typed helper below is type-checked with the suite)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rti_nmpc import (
    Fallback,
    LbscController,
    NmpcConfig,
    Reference,
    RtiController,
    SqpController,
    Status,
    Vehicle,
)
from rti_nmpc.controller import Controller
from rti_nmpc.errors import MeasurementError
from rti_nmpc.paths import Circle

VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
CFG = NmpcConfig(horizon=5)


def typed_controllers() -> list[Controller]:
    """mypy checks each assignment: a class that drifts from the protocol fails ``mypy``."""
    rti: Controller = RtiController(VEH, REF, CFG)
    sqp: Controller = SqpController(VEH, REF, CFG, max_iterations=5)
    lbsc: Controller = LbscController(VEH, REF, CFG)
    return [rti, sqp, lbsc]


@pytest.mark.parametrize("index", [0, 1, 2])
def test_each_controller_is_a_controller_and_runs_the_protocol_loop(index: int) -> None:
    ctrl = typed_controllers()[index]
    assert isinstance(ctrl, Controller)
    x = np.zeros(8)
    setup_s = ctrl.initialize(x, 0.0)
    assert isinstance(setup_s, float) and 0.0 <= setup_s < 60.0
    for k in range(3):
        res = ctrl.feedback(x, 0.1 * k)
        assert res.status in (Status.SOLVED, Status.LBSC), res.status
        assert res.fallback is Fallback.NONE and res.u0.shape == (4,)
        assert np.all(np.isfinite(res.u0)) and np.any(res.u0 != 0.0)
        assert math.isclose(res.t_s, 0.1 * k)
        ctrl.prepare(0.1 * (k + 1))
    ctrl.note_sent(np.zeros(4), 0.3, holding=True)
    ctrl.reset()


def test_feedback_is_the_whole_step_where_nothing_is_prepared() -> None:
    """SQP and LBSC: prepare is a no-op, feedback gives what step gives."""
    for make in (
        lambda: SqpController(VEH, REF, CFG, max_iterations=5),
        lambda: LbscController(VEH, REF, CFG),
    ):
        a, b = make(), make()
        x = np.array([0.3, -0.2, 0.1, 0.05, 0.0, 0.0, 0.0, 0.0])
        a.initialize(x, 0.0)
        for k in range(4):
            a.prepare(0.1 * k)
            ra, rb = a.feedback(x, 0.1 * k), b.step(x, 0.1 * k)
            np.testing.assert_array_equal(ra.u0, rb.u0)


@pytest.mark.parametrize("index", [0, 1, 2])
def test_initialize_rejects_an_implausible_first_state(index: int) -> None:
    ctrl = typed_controllers()[index]
    with pytest.raises(MeasurementError, match="initialize: state x = nan"):
        ctrl.initialize(np.array([math.nan] + [0.0] * 7), 0.0)
