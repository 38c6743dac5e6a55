"""The one contract every controller of the loop implements (simulator, bridge, sweep).

A controller turns a measured state ``x = [x, y, z, psi, u, v, w, r]`` (inertial position m,
z up; yaw rad; body-frame velocities m/s; yaw rate rad/s) taken at ``t`` s into a
:class:`~rti_nmpc.result.StepResult` whose ``u0`` (body-frame velocity commands m/s and yaw
rate rad/s, SPEC section 1) is sent at ``t``. The sample is split as in acados' RTI:

* :meth:`Controller.initialize` once before the loop (first guess, solver set-up);
* :meth:`Controller.prepare` between samples (linearize and refill the QP for ``t``);
* :meth:`Controller.feedback` at the sample (solve with the measurement, return ``u0``);
* :meth:`Controller.step` = ``feedback`` then ``prepare`` for the next sample, for callers that
  do not separate the phases.

Controllers with nothing to prepare (LBSC) implement ``prepare`` as a no-op and ``feedback``
as the whole step. Failures are reported as :class:`~rti_nmpc.result.Status` /
:class:`~rti_nmpc.result.Fallback` in the result, never raised, once the controller is built.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

from rti_nmpc.measurement import require_initial_state
from rti_nmpc.result import Array, StepResult


@runtime_checkable
class Controller(Protocol):
    """Typed contract of :class:`~rti_nmpc.rti.RtiController`,
    :class:`~rti_nmpc.sqp.SqpController` and :class:`~rti_nmpc.lbsc.LbscController`."""

    def initialize(self, x: Array, t: float) -> float:
        """One-time set-up at the first measurement ``x`` (at ``t`` s); returns its wall time s."""
        ...

    def prepare(self, t: float) -> None:
        """Preparation phase for the sample at ``t`` s (no-op where nothing is prepared)."""
        ...

    def feedback(self, x: Array, t: float) -> StepResult:
        """Feedback phase: the command for the measurement ``x`` taken at ``t`` s."""
        ...

    def step(self, x: Array, t: float) -> StepResult:
        """One whole sample: feedback at ``t``, then prepare the next one."""
        ...

    def note_sent(self, u: Array, t: float, holding: bool = False) -> None:
        """The command ``u`` actually sent at ``t`` s (a fallback or a hold, not ours)."""
        ...

    def reset(self) -> None:
        """Forget the warm start, the dead-time buffer and the disturbance estimate."""
        ...


class _WholeStepper(Protocol):
    """What :class:`WholeStep` needs of the class it is mixed into."""

    _x_bounds: Array

    def step(self, x: Array, t: float) -> StepResult: ...

    def reset(self) -> None: ...


class WholeStep:
    """The phases of a controller with nothing to prepare ahead of the measurement (SQP to
    convergence, LBSC): ``initialize`` checks the first measurement against ``_x_bounds``
    (:class:`~rti_nmpc.errors.MeasurementError` if it is rejected) and forgets the history
    (``reset``), returning its wall time s; ``prepare`` is a no-op; ``feedback`` is ``step``.
    A mixin: put it after the controller's own base classes."""

    def initialize(self: _WholeStepper, x: Array, t: float) -> float:
        """Check the first measurement ``x`` (8,) at ``t`` s and reset; returns the wall time s."""
        t0 = time.perf_counter()
        require_initial_state(x, t, self._x_bounds)
        self.reset()
        return time.perf_counter() - t0

    def prepare(self, t: float) -> None:
        """Nothing to prepare: the whole step runs in :meth:`feedback`."""

    def feedback(self: _WholeStepper, x: Array, t: float) -> StepResult:
        """The whole step (``step``): there is no preparation phase."""
        return self.step(x, t)
