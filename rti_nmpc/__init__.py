"""rti-nmpc: real-time-iteration Lyapunov NMPC for quadrotor trajectory tracking.

Controller core (pure numpy/scipy/osqp). Every controller implements the same contract, the
:class:`~rti_nmpc.controller.Controller` protocol (``initialize`` / ``prepare`` /
``feedback`` / ``step`` / ``note_sent`` / ``reset``): ``step(x, t) -> StepResult`` with
``x`` the state ``[x, y, z, psi, u, v, w, r]`` (inertial position m, z up; yaw rad; body
velocities m/s; yaw rate rad/s) measured at ``t`` s, and the returned command sent at ``t``
(the vehicle's dead time is compensated inside).
"""

from .config import WEIGHT_PROFILES, NmpcConfig, OsqpSettings, weight_profile
from .controller import Controller
from .deadtime import DeadTime
from .errors import ConfigError, FileFormatError, PathError, RtiNmpcError
from .lbsc import LbscController
from .obstacle import Obstacle, ObstacleCost
from .reference import Reference, ReferenceSamples, wrap_angle
from .result import Fallback, StabilityInfo, Status, StepResult, Timing
from .rti import RtiController
from .sqp import SqpController
from .vehicle import Vehicle, load_vehicle

__all__ = [
    "WEIGHT_PROFILES",
    "ConfigError",
    "Controller",
    "DeadTime",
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
    "weight_profile",
    "wrap_angle",
]


def _package_version() -> str:
    """The installed distribution's version (pyproject.toml's, the one source); a source tree
    that is not installed says so instead of guessing a number."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rti-nmpc")
    except PackageNotFoundError:
        return "0+unknown (not installed: pip install -e .)"


#: the version of rti-nmpc (from the package metadata; every command and log uses this one)
__version__: str = _package_version()
