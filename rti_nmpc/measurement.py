# mypy: disable-error-code="no-untyped-def"
"""What a controller step accepts as a measurement, and what it does with the rest.

Every controller (:class:`~rti_nmpc.rti.RtiController`, :class:`~rti_nmpc.sqp.SqpController`,
:class:`~rti_nmpc.lbsc.LbscController`) checks the measurement ``(x, t)`` first:

* ``x`` must be 8 numbers ``[x, y, z, psi, u, v, w, r]`` (m, rad, m/s, rad/s), each finite and
  inside the plausibility bounds of :class:`~rti_nmpc.config.NmpcConfig`
  (``measurement_max_position_m`` = 1e4 m on ``|x|, |y|, |z|``, ``measurement_max_yaw_rad`` =
  1e6 rad, ``measurement_max_velocity_m_s`` = 100 m/s on ``|u|, |v|, |w|``,
  ``measurement_max_yaw_rate_rad_s`` = 100 rad/s on ``|r|``: far beyond any multirotor, well
  inside what the QP can be solved at);
* ``t`` must be a finite number of seconds with ``|t| <= MAX_ABS_TIME_S``.

Anything else (NaN, inf, 1e20, a wrong shape, a string) is *rejected*: the step returns
``Status.INVALID_MEASUREMENT`` / ``Fallback.INVALID_MEASUREMENT`` with the documented bounded
command ``u0 = 0`` (zero velocity: hold) and never raises. A rejected measurement touches
nothing: not the guess or the solver's warm start, not the disturbance estimate (it is neither
updated nor reset), not the dead-time history (the zero command returned is recorded as sent
when ``t`` is valid, since that is what the caller sends). The next valid measurement is then
solved, with these guards against a guess or a solver state left unusable by earlier steps
(RTI and SQP, :mod:`rti_nmpc.shooting`):

* the first valid measurement after a rejected one is solved from a cold start (the kept guess
  planned commands that the hold replaced: warm-starting from it, shifted over the rejected
  samples, capped at 400 ADMM iterations where the cold start took 24, dead time 0.3 s);
* a measurement farther than :data:`JUMP_TOLERANCE` from the guess's stage 0 (the state the
  previous solution predicted for this sample) is solved from a cold start: the guess rolled
  out from the measurement under the saturated LBSC law, zero duals, OSQP's rho reset;
* a warm-started QP that fails other than by its iteration or time cap (infeasible,
  non-convex, numerical error, a non-finite solution) is solved once more from a cold start in
  the same step; only if that fails too is the fallback (saturated ``h(x)``) applied. After any
  fallback the next step starts cold.

:func:`measurement_problem` names what is wrong (for a caller's log line).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import MeasurementError
from .rti_kernels import far_from, within_bounds  # noqa: F401 (re-exported; compiled with the phases)

Array = NDArray[np.float64]

#: largest accepted ``|t|``, s (about 317 years: a Unix time is fine; beyond this the sample
#: grid of the reference cache is below the float spacing of ``t``)
MAX_ABS_TIME_S = 1e10

STATE_NAMES = ("x", "y", "z", "psi", "u", "v", "w", "r")


#: how far a measurement may be from the guess's stage 0 (the state the previous solution
#: predicted for this sample) before the solve starts cold instead of from that guess:
#: ``[x, y, z, psi, u, v, w, r]`` in m, rad, m/s, rad/s (a jump this large in one sample is a
#: reset of the vehicle's estimate, a hostile value or a restart, not flight)
JUMP_TOLERANCE = (2.0, 2.0, 2.0, 1.0, 2.0, 2.0, 2.0, 2.0)


def as_state(x: Any) -> Array | None:
    """``x`` as a float array of shape (8,), or None when it cannot be one (a wrong shape,
    a string, None, ...). No copy when ``x`` already is one."""
    try:
        xa = np.asarray(x, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    return xa if xa.shape == (8,) else None


def time_ok(t: Any) -> bool:
    """True when ``t`` is a finite number of seconds within ``MAX_ABS_TIME_S``."""
    try:
        return abs(float(t)) <= MAX_ABS_TIME_S  # False for NaN and inf
    except (TypeError, ValueError, OverflowError):
        return False


def measurement_problem(x: Any, t: Any, bounds: Array) -> str | None:
    """What is wrong with the measurement ``x`` at ``t`` against ``bounds`` (8,)
    (``NmpcConfig.measurement_bounds``), or None when it is accepted."""
    if not time_ok(t):
        return f"time t = {t!r} is not a finite number of seconds within {MAX_ABS_TIME_S:g}"
    xa = as_state(x)
    if xa is None:
        try:
            shape: object = np.shape(np.asarray(x, dtype=object))
        except (TypeError, ValueError):
            shape = "unknown"
        return f"state must be 8 numbers [x, y, z, psi, u, v, w, r], got shape {shape}"
    for name, v, b in zip(STATE_NAMES, xa.tolist(), bounds.tolist(), strict=True):
        if not math.isfinite(v):
            return f"state {name} = {v} is not finite"
        if abs(v) > b:
            return f"state {name} = {v:.6g} is outside the plausibility bound +-{b:g}"
    return None


def require_initial_state(x: Any, t: Any, bounds: Array) -> None:
    """Raise :class:`~rti_nmpc.errors.MeasurementError` when the first measurement ``x`` at
    ``t`` s (what ``Controller.initialize`` receives) is not accepted against ``bounds`` (8,)."""
    problem = measurement_problem(x, t, bounds)
    if problem is not None:
        raise MeasurementError(
            f"initialize: {problem} (bounds: NmpcConfig.measurement_max_*, rti_nmpc.measurement)"
        )
