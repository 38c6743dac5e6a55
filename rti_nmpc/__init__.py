"""rti-nmpc: real-time-iteration Lyapunov NMPC for quadrotor trajectory tracking.

Controller core (pure numpy/scipy/osqp). Every controller has the same contract:
``step(x, t) -> StepResult`` with ``x`` the state ``[x, y, z, psi, u, v, w, r]``
(inertial position m, z up; yaw rad; body velocities m/s; yaw rate rad/s) and ``t`` s.
"""

from .config import NmpcConfig, OsqpSettings
from .errors import ConfigError, FileFormatError, PathError, RtiNmpcError
from .lbsc import LbscController
from .obstacle import Obstacle, ObstacleCost
from .reference import Reference, ReferenceSamples, wrap_angle
from .result import Fallback, StabilityInfo, Status, StepResult, Timing
from .rti import RtiController
from .sqp import SqpController
from .vehicle import Vehicle, load_vehicle

__all__ = [
    "ConfigError",
    "Fallback",
    "FileFormatError",
    "LbscController",
    "NmpcConfig",
    "Obstacle",
    "ObstacleCost",
    "OsqpSettings",
    "PathError",
    "Reference",
    "ReferenceSamples",
    "RtiController",
    "RtiNmpcError",
    "SqpController",
    "StabilityInfo",
    "Status",
    "StepResult",
    "Timing",
    "Vehicle",
    "load_vehicle",
    "wrap_angle",
]
__version__ = "0.1.0"
