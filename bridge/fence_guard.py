"""The flight's geofence checks (:mod:`bridge.fence` does the geometry).

Before connecting, the whole reference path (over the flight plus the horizon) must lie inside
the fence, else :class:`FenceRefusedError` (exit 2, nothing armed); with ``--origin local`` the
vehicle itself must be inside before arming. At the start of control the fence is placed with
the flight's actual anchor; then every sample the measured position and the controller's
predicted trajectory are checked: leaving the fence means a zero-velocity setpoint at once and
:class:`FenceBreachError` (exit 7; the flight then holds and does its exit action).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge import fence as fz
from bridge._simapi import Scenario
from bridge.console import Console
from bridge.mavlink_io import BridgeError
from bridge.options import EXIT_FENCE, EXIT_FENCE_REFUSED, FlyOptions
from rti_nmpc.result import StepResult

Array = NDArray[np.float64]


class FenceRefusedError(BridgeError):
    """The reference path (or the vehicle before take-off) is outside the geofence: refused
    before arming."""

    exit_code = EXIT_FENCE_REFUSED


class FenceBreachError(BridgeError):
    """In flight, the measured position or the controller's predicted trajectory left the
    geofence: zero-velocity hold, then the exit action."""

    exit_code = EXIT_FENCE


def fence_spec_of(opts: FlyOptions) -> fz.FenceSpec | None:
    """The ``--fence`` / ``--no-fence`` of ``opts`` (None: off); FenceError if both are given
    or the spec is bad (a command-line error, exit 2)."""
    if opts.no_fence and opts.fence:
        raise fz.FenceError(
            "--fence", opts.fence, "--fence and --no-fence contradict each other: give one"
        )
    if opts.no_fence:
        return None
    return fz.parse_fence_spec(opts.fence) if opts.fence else fz.FenceSpec()


class FenceGuard:
    """The fence of one flight: planned (scenario frame), placed (flight anchor), checked.

    ``report`` is the flight's ``fence`` document (the fence, the path's margin, a refusal or
    a breach); ``planned`` / ``placed`` the fence before and after the anchor is known."""

    def __init__(
        self,
        opts: FlyOptions,
        sc: Scenario,
        console: Console,
        takeoff_alt: Callable[[], float],
    ) -> None:
        self.opts = opts
        self.sc = sc
        self.console = console
        self._takeoff_alt = takeoff_alt
        # parsed now (a bad --fence is a command-line error), resolved before connecting
        self.spec = fence_spec_of(opts)
        self.planned: fz.Fence | None = None
        self.placed: fz.Fence | None = None
        self.report: dict[str, Any] = {"enabled": not opts.no_fence}

    def t_end(self) -> float:
        """Last reference time the flight uses: duration + horizon (+ the model's dead time), s."""
        sc = self.sc
        delay = float(getattr(sc.controller_vehicle, "max_delay_s", 0.0) or 0.0)
        return (sc.n_steps + sc.nmpc.horizon) * sc.dt_s + delay

    def _derive(self, spec: fz.FenceSpec | None) -> fz.Fence:
        """The fence of ``spec`` (None: the default one), placed as the flight will place it
        (``--origin start``: altitude = scenario z + take-off altitude - the start z;
        ``--origin local``: z)."""
        sc, alt = self.sc, self._takeoff_alt()
        off = alt - float(sc.x0[2]) if self.opts.origin == "start" else 0.0
        if spec is None:
            return fz.derive_fence(sc.reference(), self.t_end(), sc.x0, off, alt)
        return fz.derive_fence(sc.reference(), self.t_end(), sc.x0, off, alt, spec)

    def _default_fence(self) -> fz.Fence | None:
        try:
            return self._derive(None)
        except (ValueError, BridgeError):
            return None

    def check_before_arming(self) -> None:
        """Before connecting: the whole reference path must lie inside the fence (else exit 2)."""
        if self.spec is None:
            self.console.say("geofence off (--no-fence)")
            return
        fence = self.planned = self._derive(self.spec)
        chk = fence.check_path(self.sc.reference(), self.t_end())
        margin = chk.worst.margin_m if chk.worst is not None else None
        self.report.update(fence=fence.as_dict(), path_margin_m=margin)
        if chk.first_breach is not None:
            self.report["refused"] = chk.first_breach.as_dict()
            default = self._default_fence()
            hint = (
                f"the default fence of this scenario is --fence '{default.spec()}'; "
                if default is not None and default.check_path(self.sc.reference(), self.t_end()).ok
                else ""
            )
            first, worst = chk.first_breach, chk.worst
            assert worst is not None  # a breach has a worst point
            raise FenceRefusedError(
                f"geofence: the scenario's reference path leaves the fence ({fence.describe()}) "
                f"at t = {first.t_s:.2f} s ({first.bound}); farthest out: {worst.describe()}. "
                f"Refused before arming (nothing armed). Widen --fence ({hint}see "
                "'rti-nmpc fly --help'), change --takeoff-alt, or pass --no-fence"
            )
        self.console.say(
            f"geofence: {fence.describe()}; the reference path stays {margin:.2f} m inside"
            if margin is not None
            else f"geofence: {fence.describe()}"
        )

    def check_start(self, x_local: Array | None) -> None:
        """``--origin local``, before arming: the vehicle (local ENU ``x_local``) must be inside
        the fence horizontally (with ``--origin start`` it is centred on it by construction)."""
        fence = self.planned
        if fence is None or self.opts.origin != "local" or x_local is None:
            return
        mid_z = 0.5 * (fence.min_alt_m + fence.max_alt_m) - fence.alt_offset_m  # altitude aside
        m = fence.margin(np.array([float(x_local[0]), float(x_local[1]), mid_z]))
        if not m.inside:
            self.report["refused"] = m.as_dict()
            raise FenceRefusedError(
                f"geofence: the vehicle is outside the fence before take-off ({fence.describe()}, "
                f"--origin local): {m.describe()}. Refused before arming (nothing armed); move it "
                "inside, widen --fence, or use --origin start"
            )

    def place(self, x0: Array, alt_offset_m: float) -> None:
        """At the start of control: the fence placed at the scenario's start ``x0`` with the
        anchor's altitude offset (m)."""
        if self.planned is None:
            return
        f = self.placed = self.planned.placed(x0[:2], alt_offset_m)
        self.report["fence"] = f.as_dict()
        chk = f.check_path(self.sc.reference(), self.t_end())
        if chk.first_breach is not None:
            self.console.warn(
                "fence-path",
                "geofence: at the altitude control starts at, the reference path leaves the "
                f"fence: {chk.first_breach.describe()}; the flight will hold and "
                f"{self.opts.on_exit} there",
                0.0,
            )

    def breach(
        self, what: str, b: fz.FenceMargin, x_local: Array, t_s: float, hold: Callable[[], None]
    ) -> FenceBreachError:
        """Hold zero velocity now (``hold``), record the breach, return the error that ends
        the flight."""
        hold()
        loc = [float(v) for v in x_local[:3]]
        # t_s: the flight time of the sample; the breach's own t_s is the (predicted) point's
        self.report["breach"] = {
            "kind": what,
            **b.as_dict(),
            "point_t_s": b.t_s,
            "t_s": t_s,
            "local_enu_m": loc,
        }
        err = FenceBreachError(
            f"geofence: {what} left the fence at t = {t_s:.2f} s: {b.describe()}; vehicle at "
            f"local ENU ({loc[0]:+.2f}, {loc[1]:+.2f}, {loc[2]:+.2f}) m; holding zero velocity, "
            f"then {self.opts.on_exit}"
        )
        self.console.notice(f"FENCE: {err}")  # at once (the hold and the exit action follow)
        return err

    def check_measured(
        self, x_s: Array, x_local: Array, t_s: float, hold: Callable[[], None]
    ) -> None:
        """The measured position (scenario frame ``x_s``) at flight time ``t_s``."""
        f = self.placed
        if f is None:
            return
        chk = f.check_points(x_s[None, :3], [t_s])
        if chk.first_breach is not None:
            raise self.breach("the measured position", chk.first_breach, x_local, t_s, hold)

    def check_prediction(
        self, res: StepResult, x_local: Array, t_s: float, hold: Callable[[], None]
    ) -> None:
        """The controller's predicted trajectory ``res.x_pred`` (its first point at
        ``res.t_s``: the measurement's time plus the model's dead time)."""
        f, x_pred = self.placed, res.x_pred
        if f is None or x_pred is None:
            return
        t0 = float(res.t_s) if math.isfinite(res.t_s) else t_s
        chk = f.check_prediction(x_pred, t0, self.sc.dt_s)
        b = chk.first_breach
        if b is not None:
            ahead = (b.t_s if b.t_s is not None else t_s) - t_s
            raise self.breach(
                f"the controller's predicted trajectory (sample {b.index} of "
                f"{len(x_pred) - 1}, {ahead:.2f} s ahead)",
                b,
                x_local,
                t_s,
                hold,
            )
