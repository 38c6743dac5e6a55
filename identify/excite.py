"""The guided excitation flight of ``rti-nmpc identify --connect``: steps per axis, bounded.

The flight reuses the bridge (:class:`bridge.flight.Flight`): connect, heartbeat, streams,
readiness, GUIDED/OFFBOARD, arming and take-off, the hold and LAND/LOITER at the end, and the
same fault handling. Only the control loop differs: instead of the controller it flies an
open-loop schedule of velocity / yaw-rate setpoints (physical units, body frame FLU), on the
vehicle's clock at the bridge's 10 Hz::

    settle (zero) | per axis: +A for T, zero for H, -A for T, zero for H | settle (zero)

Each axis thus sees four steps of size A (0 -> +A -> 0 -> -A -> 0), up and down from rest,
and the vehicle comes back to where it started (the +A and -A pulses cancel). A pulse of
+A for T moves the vehicle by about ``K_phys A T`` (``K_phys``: its velocity per unit of
setpoint, ~1 for an autopilot's velocity loop), so for u, v and w the step time is shortened
to keep that within 60 % of the box.

Safety (checked every sample, exactly where the bridge checks its own faults):

* the position leaves the box (``box_m`` around the point where the excitation started, on
  every axis) -> zero-velocity hold, the exit action (land/loiter), exit code 6;
* telemetry older than ``--stale`` (vehicle s, widened to at least :data:`STALE_MIN_WALL_S`
  of wall time on a vehicle clock faster than real time) -> zero-velocity hold, exit action,
  exit code 6;
* the vehicle leaves GUIDED/OFFBOARD or disarms (pilot, GCS, failsafe) -> stop commanding
  (exit code 3, :class:`bridge.mavlink_io.ModeChangedError`), or heartbeats that contradict
  each other -> hold, exit action, exit code 8, as ``fly``;
* Ctrl-C, SIGTERM, SIGHUP -> hold, exit action, exit code 130 / 143 / 129.

Everything sent and received goes to a ``.tlog``, which the identification then reads with
the same code as ``identify --log`` (:mod:`identify.logs`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from bridge import fence as fz
from bridge.clock import Clock
from bridge.control_loop import wait_for_sample, wait_fresh_sample
from bridge.flight import Flight, FlyOptions
from bridge.mavlink_io import BridgeError
from bridge.session import Session
from bridge.telemetry import TelemetrySample
from identify.fit import AXES, UNITS
from rti_nmpc import Vehicle
from sim.log import LogRecorder
from sim.scenario import Scenario, load_scenario
from sim.simulation import log_meta

Array = NDArray[np.float64]

EXIT_ABORTED = 6
MIN_STEP_S = 1.0
BOX_FRACTION = 0.6


#: the least wall time (s) the stale-telemetry limit of the step test stands for: at a
#: speed-up of x10 the default 0.25 s of vehicle time is only 25 ms of wall time, which one
#: scheduling hiccup of the host exceeds (the issue saw 0.28 s against 0.25 s at x10)
STALE_MIN_WALL_S = 0.05


def stale_limit_s(stale_s: float, clock_rate: float) -> float:
    """The step test's stale limit in vehicle seconds: ``stale_s``, widened so that it is at
    least :data:`STALE_MIN_WALL_S` of wall time on a vehicle clock running ``clock_rate`` times
    real time (x1: 0.25 s; x10: 0.5 s of vehicle time)."""
    return max(float(stale_s), STALE_MIN_WALL_S * max(1.0, float(clock_rate)))


class ExcitationAbortedError(BridgeError):
    """The excitation left its box or lost telemetry: held zero velocity, then the exit action."""

    exit_code = EXIT_ABORTED


@dataclass(frozen=True)
class Phase:
    """One constant setpoint of the schedule: ``value`` on ``axis`` (-1: all zero) over [t0, t1)."""

    t0_s: float
    t1_s: float
    axis: int
    value: float
    label: str


@dataclass(frozen=True)
class ExcitationPlan:
    """The schedule (see the module docstring); build it with :func:`plan_excitation`.

    Attributes:
        axes: axes excited, in order.
        amplitude: step size per axis (u, v, w, r), physical (m/s, rad/s).
        step_s: step time per axis (u, v, w, r), s (already shortened to fit the box).
        hold_s: zero-setpoint time after each step, s.
        settle_s: zero-setpoint time at the start and at the end, s.
        box_m: half-size of the box around the start point, m (every axis).
    """

    axes: tuple[str, ...]
    amplitude: tuple[float, float, float, float]
    step_s: tuple[float, float, float, float]
    hold_s: float
    settle_s: float
    box_m: float

    def phases(self) -> list[Phase]:
        out = [Phase(0.0, self.settle_s, -1, 0.0, "settle")]
        t = self.settle_s
        for name in self.axes:
            i = AXES.index(name)
            a, step = self.amplitude[i], self.step_s[i]
            for sign in (1.0, -1.0):
                out.append(Phase(t, t + step, i, sign * a, f"{name} {sign * a:+g}"))
                t += step
                out.append(Phase(t, t + self.hold_s, -1, 0.0, f"{name} hold"))
                t += self.hold_s
        out.append(Phase(t, t + self.settle_s, -1, 0.0, "settle"))
        return out

    @property
    def duration_s(self) -> float:
        return self.phases()[-1].t1_s

    def command_at(self, t_s: float) -> tuple[Array, str]:
        """Physical body FLU setpoint (u, v, w, r) and the phase label at schedule time t."""
        cmd = np.zeros(4)
        for ph in self.phases():
            if ph.t0_s - 1e-9 <= t_s < ph.t1_s - 1e-9:
                if ph.axis >= 0:
                    cmd[ph.axis] = ph.value
                return cmd, ph.label
        return cmd, "end"

    def describe(self) -> str:
        parts = []
        for name in self.axes:
            i = AXES.index(name)
            parts.append(f"{name} +/-{self.amplitude[i]:g} {UNITS[i]} x {self.step_s[i]:.2g} s")
        return (
            ", ".join(parts)
            + f"; holds {self.hold_s:g} s; {self.duration_s:.1f} s in all; box +/-{self.box_m:g} m"
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "axes": list(self.axes),
            "amplitude": list(self.amplitude),
            "step_s": list(self.step_s),
            "hold_s": self.hold_s,
            "settle_s": self.settle_s,
            "box_m": self.box_m,
            "duration_s": self.duration_s,
        }


def plan_excitation(
    axes: tuple[str, ...],
    amplitude: tuple[float, float, float, float],
    *,
    step_s: float = 3.0,
    hold_s: float = 2.0,
    settle_s: float = 1.0,
    box_m: float = 3.0,
    speed_per_setpoint: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
) -> tuple[ExcitationPlan, list[str]]:
    """The schedule and notes (steps shortened to fit the box). ValueError if impossible.

    ``speed_per_setpoint``: expected velocity per unit of physical setpoint (the base vehicle's
    ``gain / input_scale``); values below 1 are taken as 1 (an autopilot tracks its setpoint)."""
    if not axes:
        raise ValueError("no axis to excite")
    for name in axes:
        if name not in AXES:
            raise ValueError(f"axis {name!r}: use u, v, w, r")
    for v, what in ((step_s, "--step"), (hold_s, "--hold"), (box_m, "--box")):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{what} {v!r}: give a number > 0")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise ValueError(f"settle {settle_s!r}: give a number >= 0")
    notes = []
    steps = [step_s] * 4
    for name in axes:
        i = AXES.index(name)
        a = amplitude[i]
        if not (math.isfinite(a) and a > 0):
            raise ValueError(f"--amplitude for {name}: {a!r}, give a number > 0")
        if i < 3:
            travel = a * max(1.0, float(speed_per_setpoint[i]))
            fit = BOX_FRACTION * box_m / travel
            if fit < step_s:
                if fit < MIN_STEP_S:
                    raise ValueError(
                        f"the box (+/-{box_m:g} m) is too small for {name} steps of "
                        f"+/-{a:g} m/s: they would last {fit:.2f} s (< {MIN_STEP_S:g} s); lower "
                        "--amplitude or widen --box"
                    )
                steps[i] = fit
                notes.append(
                    f"{name} steps shortened to {fit:.2f} s to stay within "
                    f"{BOX_FRACTION:.0%} of the box"
                )
    amp = tuple(float(x) for x in amplitude)
    return (
        ExcitationPlan(
            tuple(axes),
            (amp[0], amp[1], amp[2], amp[3]),
            (steps[0], steps[1], steps[2], steps[3]),
            float(hold_s),
            float(settle_s),
            float(box_m),
        ),
        notes,
    )


# Defaults of ``identify --connect`` per autopilot: (box half-size m, least altitude m). PX4's
# estimated position wanders under zero-velocity setpoints while its velocity stays near zero:
# on SIH 3.6-5.2 m (horizontally and vertically) over the 42 s test, so +/-3 m and +/-5 m boxes
# aborted there (shared/px4-sitl/README.md says about 5 m); ArduCopter's stays within centimetres.
DIALECT_DEFAULTS: dict[str, tuple[float, float]] = {"ardupilot": (3.0, 4.0), "px4": (8.0, 9.0)}
ALTITUDE_MARGIN_M = 1.0  # default altitude: at least box + this (the box stays above the ground)


@dataclass(frozen=True)
class DialectPlan:
    """The excitation for one autopilot: plan, take-off altitude (m), notes, why (one line)."""

    plan: ExcitationPlan
    altitude_m: float
    notes: tuple[str, ...] = ()
    why: str = ""


def dialect_defaults(
    dialect: str, box_m: float | None, altitude_m: float | None
) -> tuple[float, float]:
    """(box m, altitude m) for ``dialect``: the given values, else :data:`DIALECT_DEFAULTS`
    (the default altitude is raised to ``box + ALTITUDE_MARGIN_M`` for a larger box)."""
    box_d, alt_d = DIALECT_DEFAULTS[dialect]
    box = float(box_m) if box_m is not None else box_d
    alt = float(altitude_m) if altitude_m is not None else max(alt_d, box + ALTITUDE_MARGIN_M)
    return box, alt


def excitation_fence(start_local_m: Array, box_m: float) -> fz.Fence:
    """The excitation's box as a :class:`bridge.fence.Fence`: +/-``box_m`` on every axis around
    the point the excitation starts at (local ENU, m; the altitude band is clipped at 0 m)."""
    p0 = np.asarray(start_local_m, dtype=float)
    z0 = float(p0[2])
    fence = fz.Fence.box(box_m, box_m, max(0.0, z0 - box_m), z0 + box_m, option="--box")
    return fence.placed(p0[:2], 0.0)


def excitation_scenario(plan: ExcitationPlan, vehicle: Vehicle, altitude_m: float) -> Scenario:
    """A scenario object for the bridge's flight machinery (name, dt, duration, vehicle)."""
    base = load_scenario("circle")
    x0 = (0.0, 0.0, float(altitude_m), 0.0, 0.0, 0.0, 0.0, 0.0)
    return replace(
        base,
        name="identify",
        description="excitation flight for identification",
        duration_s=max(plan.duration_s, base.dt_s),
        x0=x0,
        obstacles=(),
        controller_vehicle=vehicle,
        source="<identify>",
    )


class ExcitationFlight(Flight):
    """The bridge's :class:`~bridge.flight.Flight` with the excitation instead of the controller.

    After :meth:`run`, :attr:`t0_vehicle_s` is the vehicle time the schedule started at and
    ``result.files["tlog"]`` the recording (when ``opts.tlog_path`` or ``opts.log_dir`` is set).
    """

    def __init__(
        self,
        opts: FlyOptions,
        plan: ExcitationPlan,
        vehicle: Vehicle,
        out: TextIO | None = None,
        by_dialect: Mapping[str, DialectPlan] | None = None,
        clock: Clock | None = None,
    ) -> None:
        """``by_dialect``: plans chosen once the autopilot is known (keyed by dialect name,
        ``"ardupilot"`` / ``"px4"``): its plan and altitude replace ``plan`` and
        ``opts.takeoff_alt_m`` before arming (see :func:`dialect_defaults`)."""
        self.plan = plan
        self.by_dialect = dict(by_dialect) if by_dialect else None
        self.t0_vehicle_s: float | None = None
        alt = opts.takeoff_alt_m if opts.takeoff_alt_m is not None else 3.0
        sc = excitation_scenario(plan, vehicle, alt)
        super().__init__(replace(opts, scenario=sc, vehicle=None, duration_s=None), out, clock)

    def prepare_vehicle(self, s: Session) -> None:
        """Pick the plan of the detected autopilot (``by_dialect``), then arm and take off.

        The plan (and its box) is final only from here on: whatever derives from
        ``self.plan.box_m`` (the box check) must read it after this point."""
        d = s.dialect
        if self.by_dialect is not None and d.name in self.by_dialect:
            choice = self.by_dialect[d.name]
            self.plan = choice.plan
            self.opts = replace(self.opts, takeoff_alt_m=choice.altitude_m)
            alt = choice.altitude_m
            self.sc = excitation_scenario(choice.plan, self.sc.controller_vehicle, alt)
            self.say(
                f"{d.name}: box +/-{choice.plan.box_m:g} m, altitude {choice.altitude_m:g} m"
                + (f" ({choice.why})" if choice.why else "")
            )
            for n in choice.notes:
                self.say(n)
        super().prepare_vehicle(s)

    def build_controller(self) -> None:
        """No controller: the schedule is open loop."""

    def check_fence_before_arming(self) -> None:
        """No reference path: the fence is the box around the point the excitation starts at
        (:func:`excitation_fence`, placed then); its floor is checked before arming by
        :meth:`check_reference_altitude`."""

    def check_reference_altitude(self, alt: float) -> None:
        floor = alt - self.plan.box_m
        if floor < self.opts.min_alt_m:
            raise BridgeError(
                f"the box reaches down to {floor:.2f} m above home (altitude {alt:g} m - box "
                f"{self.plan.box_m:g} m) < {self.opts.min_alt_m:g} m: raise --altitude or "
                "shrink --box"
            )

    def control_loop(self, s: Session) -> tuple[LogRecorder, str]:
        """Fly the schedule on the vehicle's clock; abort on stale telemetry or leaving the box."""
        o, sc, plan = self.opts, self.sc, self.plan
        dt = sc.dt_s
        n_steps = math.ceil(plan.duration_s / dt - 1e-9)
        tol = 0.5 / o.telemetry_hz
        first = wait_fresh_sample(s)
        t0 = self.t0_vehicle_s = first.t_meas
        box = _Box.around(first.x_local, plan.box_m)
        self.fence.placed = box.fence
        self.fence.report.update(enabled=True, fence=box.fence.as_dict())
        rec = self.new_recorder(self._log_meta(s, t0))
        s.link.idle_hook = None  # the loop sends every setpoint itself
        p0 = box.p0
        self.say(
            f"excitation from local ENU ({p0[0]:+.2f}, {p0[1]:+.2f}, {p0[2]:+.2f}) m: "
            + plan.describe()
        )
        k = 0
        label_prev = ""
        while k < n_steps:
            s.check_stop()
            stale_s = stale_limit_s(o.stale_s, s.vclock.rate)
            if not wait_for_sample(
                s, t0 + k * dt, tol, stale_s, "the excitation", watch_drain=False
            ):
                raise self._stale_abort(s, k * dt, t0, stale_s)
            sample = s.local_state()
            if sample is None:  # cannot happen: wait_for_sample saw the messages
                continue
            k = max(k, math.floor((sample.t_meas - t0 + tol) / dt))  # late: newest grid sample
            if k >= n_steps:  # (the schedule is on the vehicle's clock)
                break
            self._check_box(s, box, sample.x_local, k * dt)
            label_prev = self._send_step(s, rec, box, sample, k * dt, label_prev)
            k += 1
        return rec, "excitation complete"

    def _log_meta(self, s: Session, t0_vehicle_s: float) -> dict[str, Any]:
        sc, o = self.sc, self.opts
        return log_meta(
            sc,
            "identify-flight",
            source="mavlink",
            input_scale=[float(v) for v in sc.controller_vehicle.input_scale],
            connect=o.connect,
            dialect=s.dialect.name,
            frame=o.frame,
            origin="local",
            excitation=self.plan.as_dict(),
            t0_vehicle_s=t0_vehicle_s,
        )

    def _stale_abort(
        self, s: Session, t_s: float, t0_vehicle_s: float, stale_s: float
    ) -> ExcitationAbortedError:
        """Stale telemetry: hold zero velocity now; the error that aborts the excitation."""
        o = self.opts
        s.send_hold()
        age = s.vnow() - (s.sample_time() or t0_vehicle_s)
        rate = s.vclock.rate
        return ExcitationAbortedError(
            f"telemetry is {age:.2f} s old (> --stale {o.stale_s:g} s"
            + (f", {stale_s:.2f} s at x{rate:.3g}" if stale_s > o.stale_s else "")
            + f") at t = {t_s:.1f} s of the excitation: aborted; holding zero "
            "velocity, then " + o.on_exit + s.rejected_note()
        )

    def _check_box(self, s: Session, box: _Box, x_local: Array, t_s: float) -> None:
        """Leaving the box: hold zero velocity now and abort (ExcitationAbortedError)."""
        breach = box.fence.check_points(x_local[None, :3], [t_s]).first_breach
        if breach is None:
            return
        s.send_hold()
        self.fence.report["breach"] = {"kind": "the measured position", **breach.as_dict()}
        axis = breach.bound[0] if breach.bound[0] in "xy" else "z"
        off = breach.value_m if axis != "z" else breach.value_m - float(box.p0[2])
        raise ExcitationAbortedError(
            f"the vehicle left the +/-{self.plan.box_m:g} m box ({axis} {off:+.2f} m from the "
            f"start, local ENU) at t = {t_s:.1f} s of the excitation: "
            f"{breach.describe('local ENU')}; aborted; holding zero velocity, then "
            f"{self.opts.on_exit}"
        )

    def _send_step(
        self,
        s: Session,
        rec: LogRecorder,
        box: _Box,
        sample: TelemetrySample,
        t_s: float,
        label_prev: str,
    ) -> str:
        """Send the schedule's setpoint for ``t_s``, log it; returns the phase label."""
        cmd, label = self.plan.command_at(t_s)
        if label != label_prev:
            self.say(f"t = {t_s:5.1f} s: {label}")
        x_local = sample.x_local
        s.send_command(cmd, float(x_local[3]))
        scale = np.asarray(self.sc.controller_vehicle.input_scale, dtype=float)
        rec.add(t_s, x_local, box.reference, cmd / scale, None, measured=x_local)
        age = s.vnow() - sample.t_meas
        self.record(s, t_s, sample.t_meas, "control", age, s.last_sp_wall - sample.wall_in)
        return label


@dataclass(frozen=True)
class _Box:
    """The excitation's box around its start: start point p0 (local ENU, m), the fence, and
    the logged reference (the start pose at rest)."""

    p0: Array
    fence: fz.Fence
    reference: Array

    @classmethod
    def around(cls, x_local: Array, box_m: float) -> _Box:
        p0 = np.asarray(x_local[:3], dtype=float).copy()
        ref = np.concatenate([p0, [float(x_local[3])], np.zeros(4)])
        return cls(p0, excitation_fence(p0, box_m), ref)
