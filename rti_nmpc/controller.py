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

from typing import Protocol, runtime_checkable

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
