"""Fly a scenario's controller against a MAVLink vehicle (autopilot, SITL or the plant stub).

Sequence (every step bounded; times in *vehicle* seconds are converted with the vehicle
clock estimate, see :class:`bridge.mavlink_io.VehicleClock`):

1. connect, send our onboard-controller heartbeat, wait for the vehicle heartbeat, detect
   ArduPilot / PX4 from it (:func:`bridge.session.connect`: the :class:`~bridge.session.Session`
   every later step receives);
2. request LOCAL_POSITION_NED + ATTITUDE (or ODOMETRY) at ``telemetry_hz`` with
   SET_MESSAGE_INTERVAL (ArduPilot: REQUEST_DATA_STREAM as fallback), wait for them;
3. wait until the vehicle can fly (ArduPilot: EKF_STATUS_REPORT absolute horizontal position);
4. ArduPilot: GUIDED, arm, NAV_TAKEOFF to the take-off altitude. PX4: stream zero-velocity
   setpoints, arm, OFFBOARD, climb with velocity setpoints (steps 2-4: the dialect's
   :mod:`bridge.procedures`);
5. the control loop (:mod:`bridge.control_loop`) at the scenario's sample period (0.1 s), on a
   drift-free schedule ``t_k = T0 + k dt`` of the vehicle's ``time_boot_ms``;
6. the end (duration reached, Ctrl-C / SIGTERM / SIGHUP (:mod:`bridge.signals`, exit code
   128 + the signal number), or :meth:`Flight.request_stop`): hold (zero velocity)
   for ``hold_s``, then LAND or LOITER/Hold; after LAND, wait (``land_timeout_s``) for
   touchdown and disarm and report them (``FlightResult.landing``; :mod:`bridge.ending`).

Faults: telemetry older than ``stale_s`` -> zero-velocity hold every sample and a warning
(and the streams are re-requested) until it comes back; a controller exception or
non-finite command -> saturated LBSC fallback (the controllers already fall back to it on
solver failure and say so); the vehicle leaving the flight mode or disarming (pilot, GCS,
failsafe) -> stop commanding at once and exit with :class:`ModeChangedError` (code 3);
no telemetry for ``link_lost_s`` (or a TCP link closed by the vehicle and not back by then) ->
one short attempt at the exit action, no hold, exit 4 (:class:`LinkLostError`). Telemetry that
is not flowing yet at the start is waited for within ``ready_timeout_s``, saying what is missing.
Heartbeats of the vehicle's id that contradict each other (two sources, e.g. an unsigned
spoofer) -> hold, then the exit action, :class:`HeartbeatConflictError` (code 8); implausible
telemetry is dropped by the link, counted and named in the messages; samples skipped because
the loop ran late are warned about (rate-limited) and summed up at the end.

Geofence (:mod:`bridge.fence_guard`, on unless ``no_fence``): before connecting, the whole
reference path must lie inside the fence, else :class:`FenceRefusedError` (code 2, nothing
armed); every control sample, the measured position and then the controller's predicted
trajectory are checked, and leaving the fence means a zero-velocity setpoint at once,
:class:`FenceBreachError` (code 7), the hold and the exit action.

The flight is logged like a simulation (``sim.log.SimLog``, states in the scenario frame,
see :class:`bridge.frames.Anchor`), so ``compute_metrics`` / plots / compare work on it; the
log is streamed to disk as the flight goes (:mod:`bridge.flightlog`).
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from bridge import ending, frames
from bridge import flight_report as report
from bridge._simapi import LogRecorder, make_controller
from bridge.clock import Clock, current_clock
from bridge.console import Console
from bridge.control_loop import ControlLoop
from bridge.fence_guard import FenceBreachError, FenceGuard, FenceRefusedError
from bridge.flight_plan import check_reference_altitude, flight_scenario, takeoff_altitude
from bridge.flightlog import StreamingRecorder
from bridge.mavlink_io import BridgeError, Link, LinkLostError, ModeChangedError
from bridge.options import (
    EXIT_FENCE,
    EXIT_FENCE_REFUSED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    FlightResult,
    FlyOptions,
)
from bridge.session import Session, connect, open_link
from bridge.signals import ENDING_SIGNALS, SignalGuard, ending_signals, exit_code_for, signal_name
from rti_nmpc import LbscController
from rti_nmpc.controller import Controller
from rti_nmpc.result import Fallback, Status, StepResult

__all__ = [
    "EXIT_FENCE",
    "EXIT_FENCE_REFUSED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "FenceBreachError",
    "FenceRefusedError",
    "Flight",
    "FlightResult",
    "FlyOptions",
    "fly",
]

Array = NDArray[np.float64]


class Flight:
    """One flight of a scenario against a MAVLink endpoint: ``Flight(opts).run()``.

    Subclasses (``identify.excite.ExcitationFlight``) replace the hooks :meth:`build_controller`,
    :meth:`check_fence_before_arming`, :meth:`check_reference_altitude`,
    :meth:`prepare_vehicle` and :meth:`control_loop`."""

    def __init__(
        self, opts: FlyOptions, out: TextIO | None = None, clock: Clock | None = None
    ) -> None:
        """``clock``: what every read of time and every wait uses; default
        :func:`bridge.clock.current_clock` (the wall clock outside a lockstep test)."""
        self.opts = opts
        clock = clock if clock is not None else current_clock()
        self.console = Console(out if out is not None else sys.stderr, clock, opts.quiet)
        self._clock = clock
        self._stop = threading.Event()
        self.sc = flight_scenario(opts)
        # the geofence: parsed now (a bad --fence is a command-line error, exit 2), resolved
        # against the scenario before connecting, placed at the start of control
        self.fence = FenceGuard(opts, self.sc, self.console, self.takeoff_alt)
        self.anchor = frames.Anchor.identity()
        self.session: Session | None = None  # once connected
        self._link: Link | None = None  # once opened (closed at the end)
        self.controller: Controller | None = None  # built by build_controller
        self.lbsc: LbscController | None = None
        self.recorder: StreamingRecorder | None = None  # the flight log (new_recorder)
        self.landing: dict[str, Any] = {}  # the exit action's outcome (bridge.ending)
        self._guard = SignalGuard()
        #: per-sample bridge diagnostics (bridge.flight_report.new_samples)
        self.samples: dict[str, Any] = report.new_samples()

    @property
    def clock(self) -> Clock:
        """Every time this flight reads or waits on (the wall clock, or a lockstep test's)."""
        return self._clock

    @clock.setter
    def clock(self, clock: Clock) -> None:
        """Put the flight (before it runs) on another clock; the console's times restart."""
        self._clock = clock
        self.console.use_clock(clock)

    @property
    def link(self) -> Link | None:
        """The link once opened (None before), for observers; the flight's pieces receive the
        connected :class:`~bridge.session.Session` instead."""
        return self._link

    # -- console and stop -----------------------------------------------------------------------
    def say(self, text: str) -> None:
        self.console.say(text)

    def notice(self, text: str) -> None:
        """A message that is printed even with --quiet (recoveries after a warning)."""
        self.console.notice(text)

    def warn(self, key: str, text: str, every_s: float = 2.0) -> None:
        self.console.warn(key, text, every_s)

    def request_stop(self) -> None:
        """Ask the loop to end as if Ctrl-C was pressed (hold, then the exit action)."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def takeoff_alt(self) -> float:
        """The take-off altitude (m above home): ``--takeoff-alt``, else the scenario's start."""
        return takeoff_altitude(self.opts.takeoff_alt_m, float(self.sc.x0[2]), self.opts.min_alt_m)

    # -- hooks ----------------------------------------------------------------------------------
    def build_controller(self) -> None:
        """Build the controllers before connecting: the first solve sets the QP up (tens to
        hundreds of ms), which must not happen while the vehicle waits for setpoints."""
        sc = self.sc
        # on a lockstep clock computing takes no time: no wall-clock budget (deterministic)
        ctrl: Controller = make_controller(sc, realtime=self.clock.realtime)
        x0 = np.asarray(sc.x0, dtype=float)
        # exercise every code path of the loop once (lazy set-up, JIT loading), then forget
        ctrl.step(x0, 0.0)
        for k in (1, 2, 3):
            ctrl.prepare(k * sc.dt_s)
            ctrl.feedback(x0, k * sc.dt_s)
        ctrl.reset()
        self.controller = ctrl
        self.lbsc = LbscController(sc.controller_vehicle, sc.reference(), sc.nmpc)
        self.lbsc.step(x0, 0.0)
        self.lbsc.reset()

    def check_fence_before_arming(self) -> None:
        """Before connecting: the whole reference path must lie inside the fence (else exit 2)."""
        self.fence.check_before_arming()

    def check_reference_altitude(self, alt: float) -> None:
        """Refuse (before arming) a scenario whose reference would pass below ``min_alt_m``."""
        check_reference_altitude(self.sc, alt, self.opts.origin, self.opts.min_alt_m)

    def prepare_vehicle(self, s: Session) -> None:
        """Before control: the altitude and fence checks, then the dialect's arming and
        take-off (or nothing, when it already flies in the flight mode high enough)."""
        d = s.dialect
        alt = self.takeoff_alt()
        self.check_reference_altitude(alt)
        x = s.local_state()
        self.fence.check_start(None if x is None else x.x_local)
        st = s.link.state
        if st.armed and s.in_flight_mode() and x is not None and x.x_local[2] >= 0.8 * alt:
            self.say(
                f"already flying in {d.mode_name(st.custom_mode or 0)} at {x.x_local[2]:.2f} m: "
                "skipping arming and take-off"
            )
            d.procedures.resume(s)
            return
        d.procedures.take_off(s, alt)
        self.say(f"at {s.altitude():.2f} m")

    def control_loop(self, s: Session) -> tuple[LogRecorder, str]:
        """The controlled flight (:class:`bridge.control_loop.ControlLoop`)."""
        if self.controller is None or self.lbsc is None:
            raise BridgeError("the flight's controllers were not built (build_controller)")
        return ControlLoop(self, s, self.controller, self.lbsc).run()

    def controller_step(
        self, ctrl: Controller, lbsc: LbscController, x: Array, t: float, prepared: bool
    ) -> StepResult:
        """``ctrl``'s command for the scenario-frame state ``x`` at ``t`` (``feedback`` when
        prepared, else ``step``); a raised exception or a non-finite command flies the
        saturated LBSC instead (``Fallback.BRIDGE_LBSC``)."""
        try:
            res = ctrl.feedback(x, t) if prepared else ctrl.step(x, t)
            if np.all(np.isfinite(res.u0)) and res.u0.shape == (4,):
                return res
            self.warn("nonfinite", "controller returned a non-finite command: LBSC fallback")
        except Exception as exc:  # controllers should never raise; if one does, fly LBSC
            self.warn("ctrl-exc", f"controller raised {type(exc).__name__}: {exc}; LBSC fallback")
        return lbsc.step(x, t)._replace(
            status=Status.LBSC,
            fallback=Fallback.BRIDGE_LBSC,
            x_pred=None,
            u_pred=None,
            qp_iterations=0,
            sqp_iterations=0,
            disturbance=None,
        )

    # -- logging --------------------------------------------------------------------------------
    def new_recorder(self, meta: dict[str, Any]) -> StreamingRecorder:
        """The flight's log recorder, streaming to ``--log DIR`` (``<scenario>-flight.csv`` and
        a ``.journal``) as the flight goes, or to a temporary journal without ``--log``."""
        o = self.opts
        base = Path(o.log_dir) / f"{self.sc.name}-flight" if o.log_dir else None
        self.recorder = StreamingRecorder(
            meta,
            journal_path=None if base is None else base.with_suffix(".journal"),
            csv_path=None if base is None else base.with_suffix(".csv"),
            clock=self.clock,
        )
        return self.recorder

    def record(
        self, s: Session, t: float, vt: float, kind: str, age: float, latency: float
    ) -> None:
        """One sample's diagnostics: flight time ``t`` s, vehicle time ``vt`` s, ``kind``
        ("control" / "hold"), telemetry age s, telemetry-to-setpoint latency s."""
        smp = self.samples
        smp["t"].append(t)
        smp["vehicle_t"].append(vt)
        smp["kind"].append(kind)
        smp["telemetry_age_s"].append(age)
        smp["latency_s"].append(latency)
        smp["send_wall_s"].append(s.last_sp_wall)
        smp["clock_rate"].append(s.vclock.rate)

    def clock_rate(self) -> float:
        """The vehicle clock's rate (vehicle s per clock s; 1 before it is known)."""
        s = self.session
        return s.vclock.rate if s is not None and s.vclock.known else 1.0

    # -- entry point ----------------------------------------------------------------------------
    def run(self) -> FlightResult:
        """Fly; never raises for expected failures: they become the exit code and message.

        SIGINT (Ctrl-C), SIGTERM and SIGHUP (in the main thread) end the flight the same way:
        zero-velocity hold, the exit action, the logs written; exit code 128 + the signal
        number (130, 143, 129; see :mod:`bridge.signals`). Signals arriving while the flight
        is already ending are noted and ignored (the end is bounded by ``hold_s`` and
        ``land_timeout_s``).
        """
        with ending_signals(self._signal_while_ending) as guard:
            self._guard = guard
            return self._run_guarded(guard)

    def _signal_while_ending(self, signum: int) -> None:
        self.notice(
            f"{signal_name(signum)} received while ending: finishing the hold and the exit "
            f"action first (bounded by --hold {self.opts.hold_s:g} s and --land-timeout "
            f"{self.opts.land_timeout_s:g} s)"
        )

    def _fly(self) -> str:
        """The flight from the fence check to the end of control; returns why it ended."""
        self.check_fence_before_arming()
        self.build_controller()
        link = self._link = open_link(self.opts, self.clock, f"{self.sc.name}-flight.tlog")
        s = self.session = connect(link, self.opts, self.console, self._stop, self.clock)
        procedures = s.dialect.procedures
        procedures.request_streams(s)
        procedures.wait_telemetry(s)
        procedures.wait_ready(s)
        self.prepare_vehicle(s)
        # the bridge's own mode and arming changes are over: the conflict watch
        # (contradicting heartbeats) counts only what happens from now on
        link.forget_heartbeat_states()
        _, reason = self.control_loop(s)
        return reason

    def _finish(self, link_lost: bool = False) -> None:
        if self.session is not None:
            self.landing = ending.finish(self.session, link_lost)

    def _run_guarded(self, guard: SignalGuard) -> FlightResult:
        code, message = EXIT_OK, "flight complete"
        try:
            try:
                message = f"flight complete ({self._fly()})"
                guard.ending = True
                self._finish()
            except KeyboardInterrupt as exc:
                guard.ending = True
                code = int(getattr(exc, "exit_code", EXIT_INTERRUPTED))
                name = getattr(exc, "name", "SIGINT")
                message = (
                    f"interrupted ({name}{', Ctrl-C' if name == 'SIGINT' else ''}): "
                    f"held, then {self.opts.on_exit}"
                )
                self._finish()
            except ModeChangedError as exc:
                guard.ending = True
                code, message = exc.exit_code, str(exc)
            except BridgeError as exc:
                guard.ending = True
                code, message = exc.exit_code, str(exc)
                self._finish(link_lost=isinstance(exc, LinkLostError))
        finally:
            guard.ending = True
            result = report.build_result(self, code, message)
        if code == EXIT_OK:
            self.say(message)
        else:
            interrupted = code in {exit_code_for(s) for s in ENDING_SIGNALS}
            self.console.write(f"[fly] {message}\n" if interrupted else f"[fly] ERROR: {message}\n")
        return result


def fly(opts: FlyOptions, out: TextIO | None = None) -> FlightResult:
    """Run one flight (see :class:`Flight`)."""
    return Flight(opts, out).run()
