"""What a flight flies, decided before connecting: the scenario with the command line's
overrides (controller, horizon, duration, vehicle model, dead time, weights profile), the
take-off altitude, and the check that the reference stays above ``--min-alt``."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from bridge._simapi import Scenario, load_scenario
from bridge.link_errors import BridgeError
from bridge.options import FlyOptions
from rti_nmpc import load_vehicle
from rti_nmpc.deadtime import resolve_delays


def flight_scenario(o: FlyOptions) -> Scenario:
    """The scenario of ``o`` with its overrides; ``--profile auto``: the autopilot weights
    when the controller compensates a dead time, else the scenario's."""
    sc = o.scenario if isinstance(o.scenario, Scenario) else load_scenario(o.scenario)
    sc = sc.with_overrides(controller=o.controller, horizon=o.horizon, duration_s=o.duration_s)
    if o.vehicle is not None:
        sc = replace(sc, controller_vehicle=load_vehicle(o.vehicle))
    sc = sc.with_overrides(dead_time=o.dead_time)
    profile: str | None = o.profile
    if profile == "auto":
        compensated = max(resolve_delays(sc.nmpc.dead_time, sc.controller_vehicle)) > 0
        profile = "autopilot" if compensated else None
    elif profile == "scenario":
        profile = None
    return sc.with_overrides(profile=profile)


def takeoff_altitude(requested_m: float | None, start_z_m: float, min_alt_m: float) -> float:
    """The take-off altitude (m above home): ``requested_m``, else the scenario's start
    altitude (at least 1 m); BridgeError below ``min_alt_m`` or not finite."""
    alt = float(requested_m) if requested_m is not None else max(1.0, start_z_m)
    if not (math.isfinite(alt) and alt >= min_alt_m):
        raise BridgeError(f"--takeoff-alt {alt!r}: give an altitude >= {min_alt_m} m")
    return alt


def check_reference_altitude(sc: Scenario, alt: float, origin: str, min_alt_m: float) -> None:
    """Refuse (before arming) a scenario whose reference would pass below ``min_alt_m`` (m
    above the local origin) when flown from the take-off altitude ``alt`` (m) with ``origin``."""
    times = np.arange(0.0, sc.n_steps * sc.dt_s + 1e-9, 0.5)
    z_ref = sc.reference().sample(times).state[:, 2]
    offset = alt - float(sc.x0[2]) if origin == "start" else 0.0
    z_min = float(z_ref.min()) + offset
    if z_min < min_alt_m:
        raise BridgeError(
            f"the scenario's reference goes down to {z_min:.2f} m above the local origin "
            f"(< {min_alt_m} m); raise --takeoff-alt"
            + (" or use --origin start" if origin != "start" else "")
        )
