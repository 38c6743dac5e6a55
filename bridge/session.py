"""A connected vehicle: the :class:`~bridge.mavlink_io.Link`, its dialect, and what the flight
sends on it.

:func:`connect` opens the link, waits for the vehicle's heartbeat and picks the dialect; the
:class:`Session` it returns is what every later piece of the flight receives (procedures,
control loop, ending), so none of them deals with a link that may not exist. Every time read
and every wait goes through the flight's :class:`~bridge.clock.Clock` (and the link's polls);
times named ``*_vehicle_s`` are on the vehicle's clock, converted with
:class:`~bridge.mavlink_io.VehicleClock`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from bridge import dialect as dl
from bridge import setpoint as sp
from bridge import telemetry as tm
from bridge.clock import Clock
from bridge.console import Console
from bridge.mavlink_io import (
    CONFLICT_WINDOW_S,
    BridgeError,
    HeartbeatConflictError,
    Link,
    LinkLostError,
    ModeChangedError,
    VehicleClock,
    VehicleRefusedError,
    load_signing_key,
)
from bridge.options import FlyOptions

Array = NDArray[np.float64]
#: zero-velocity setpoints while holding / waiting: one every 0.1 s of vehicle time
HOLD_PERIOD_VEHICLE_S = 0.1
RETRY_ON = (dl.MAV_RESULT_TEMPORARILY_REJECTED, dl.MAV_RESULT_FAILED)


class Session:
    """The vehicle the flight talks to (built by :func:`connect`)."""

    def __init__(
        self,
        link: Link,
        dialect: dl.Dialect,
        opts: FlyOptions,
        console: Console,
        stop: threading.Event,
        clock: Clock,
        t_boot: float,
    ) -> None:
        self.link = link
        self.dialect = dialect
        self.opts = opts
        self.console = console
        self.clock = clock
        self._stop = stop
        self.t_boot = t_boot  # clock s our own time_boot_ms counts from (the link's opening)
        self.commanding = False  # setpoints go out: the vehicle is ours to watch
        self.armed_by_us = False
        self.last_sp_wall = -1e9  # clock s of the last setpoint sent
        self.last_stream_request = -1e9  # clock s of the last stream request

    # -- time ----------------------------------------------------------------------------------
    @property
    def vclock(self) -> VehicleClock:
        return self.link.vclock

    def vnow(self) -> float:
        """The vehicle's time now (s), predicted from the newest telemetry."""
        return self.vclock.now(self.clock.monotonic())

    def wall(self, vehicle_s: float) -> float:
        """Clock budget for ``vehicle_s`` seconds of vehicle time (at least 0.2 s)."""
        return max(0.2, self.vclock.wall_duration(vehicle_s) if self.vclock.known else vehicle_s)

    def period(self, vehicle_s: float) -> float:
        """Clock seconds of a vehicle-time period (no floor; for pacing setpoints)."""
        return self.vclock.wall_duration(vehicle_s) if self.vclock.known else vehicle_s

    def poll_briefly(self, vehicle_s: float = 0.01) -> None:
        """Read what arrives within ``vehicle_s`` (at most 10 ms of the clock)."""
        self.link.poll(min(0.01, self.period(vehicle_s)))

    def check_stop(self) -> bool:
        """Raise KeyboardInterrupt once a stop was requested (else False: usable in lambdas)."""
        if self._stop.is_set():
            raise KeyboardInterrupt
        return False

    def wait(
        self,
        pred: Callable[[], bool],
        vehicle_s: float,
        what: str,
        exc: type[BridgeError] = BridgeError,
    ) -> None:
        """Wait until ``pred()`` (at most ``vehicle_s`` of vehicle time), else raise ``exc``
        naming ``what`` and the vehicle's last STATUSTEXTs."""
        if not self.link.wait_for(lambda: self.check_stop() or pred(), self.wall(vehicle_s)):
            texts = self.status_texts()
            raise exc(
                f"timed out after {vehicle_s:g} s (vehicle time) waiting for {what}"
                + (f"; vehicle said: {texts}" if texts else "")
            )
        self.check_stop()

    def status_texts(self) -> str:
        """The vehicle's last three STATUSTEXTs, '; '-joined."""
        return "; ".join(list(self.link.state.statustext)[-3:])

    # -- telemetry -----------------------------------------------------------------------------
    def local_state(self) -> tm.TelemetrySample | None:
        """The newest sample (local ENU state, vehicle time, arrival) or None."""
        return tm.local_state(self.link.state, self.opts.telemetry)

    def sample_time(self) -> float | None:
        """Vehicle time (s) of the newest complete sample, or None."""
        return tm.sample_time(self.link.state, self.opts.telemetry, self.opts.telemetry_hz)

    def altitude(self) -> float:
        """Altitude above the local origin (m; NaN without telemetry)."""
        x = self.local_state()
        return float("nan") if x is None else float(x.x_local[2])

    def request_streams_quick(self) -> None:
        """Re-request the telemetry without waiting for ACKs (while holding)."""
        self.dialect.procedures.request_streams_quick(self)

    # -- sending -------------------------------------------------------------------------------
    def send_command(self, cmd_flu: Array, psi_local: float) -> None:
        """Send the body FLU velocity / yaw-rate setpoint ``cmd_flu`` (m/s, rad/s), rotated
        with the local yaw ``psi_local`` (rad) into the ``--frame``."""
        link = self.link
        f = sp.velocity_setpoint(
            cmd_flu,
            psi_local,
            frame=sp.FRAME_NAMES[self.opts.frame],
            time_boot_ms=int((self.clock.monotonic() - self.t_boot) * 1000.0),
            target_system=link.tsys,
            target_component=link.tcomp,
        )
        link.mav.send(sp.encode(link.mav, f))
        self.last_sp_wall = self.clock.monotonic()

    def send_hold(self) -> None:
        """A zero-velocity setpoint."""
        self.send_command(np.zeros(4), 0.0)

    def hold_due(self) -> bool:
        """True when the next zero-velocity setpoint of a hold is due."""
        since = self.clock.monotonic() - self.last_sp_wall
        return since >= self.period(HOLD_PERIOD_VEHICLE_S) * 0.999

    def keepalive(self) -> None:
        """Idle hook while waiting (PX4): a zero-velocity setpoint every 0.1 vehicle s."""
        if self.commanding and self.hold_due():
            self.send_hold()

    def start_keepalive(self) -> None:
        """Commanding from now on, with zero-velocity setpoints whenever the flight waits."""
        self.commanding = True
        self.link.idle_hook = self.keepalive

    def stop_commanding(self) -> None:
        self.commanding = False
        self.link.idle_hook = None

    # -- commands ------------------------------------------------------------------------------
    def command_retry(
        self,
        cmd: dl.Command,
        what: str,
        budget_vehicle_s: float,
        retry_on: tuple[int, ...] = RETRY_ON,
    ) -> int:
        """Send ``cmd``; retry while the answer is in ``retry_on`` (for ``budget_vehicle_s``)."""
        deadline = self.clock.monotonic() + self.wall(budget_vehicle_s)
        while True:
            self.check_stop()
            r = self.link.command(cmd, timeout_s=self.opts.command_timeout_s, what=what)
            if (
                r == dl.MAV_RESULT_ACCEPTED
                or r not in retry_on
                or self.clock.monotonic() >= deadline
            ):
                return r
            self.link.wait_for(lambda: self.check_stop(), self.wall(1.0))

    def refused(self, what: str, result: int, hint: str = "") -> VehicleRefusedError:
        """The error for a command the vehicle refused (with its last STATUSTEXTs)."""
        texts = self.status_texts()
        return VehicleRefusedError(
            f"{what} refused by the vehicle ({dl.MAV_RESULT_NAMES.get(result, result)})"
            + (f": {texts}" if texts else "")
            + (f". {hint}" if hint else "")
        )

    def set_mode(self, mode: int, budget_vehicle_s: float) -> int:
        d = self.dialect
        return self.command_retry(
            d.set_mode_command(mode), f"set mode {d.mode_name(mode)}", budget_vehicle_s
        )

    def confirm(self, pred: Callable[[], bool], what: str) -> None:
        """Wait (``mode_confirm_s`` vehicle s) for the heartbeat to show ``what``."""
        self.wait(pred, self.opts.mode_confirm_s, what)

    def in_flight_mode(self) -> bool:
        st, d = self.link.state, self.dialect
        return st.custom_mode is not None and d.same_mode(st.custom_mode, d.flight_mode)

    def arm(self) -> None:
        """Arm (retrying while the vehicle says not yet, within ``ready_timeout_s``)."""
        r = self.command_retry(dl.arm_command(True), "arm", self.opts.ready_timeout_s)
        if r != dl.MAV_RESULT_ACCEPTED:
            raise self.refused(
                "arming", r, "check the pre-arm messages (GCS) and the arming checks"
            )
        self.armed_by_us = True
        self.confirm(lambda: self.link.state.armed, "the heartbeat to report the vehicle armed")
        self.console.say("armed")

    # -- watching the vehicle ------------------------------------------------------------------
    def rejected_note(self) -> str:
        """'; N telemetry message(s) rejected as implausible (...)' or ''."""
        text = self.link.implausible_text()
        return f"; {text}" if text else ""

    def watch_mode(self, phase: str) -> None:
        """Raise ModeChangedError if the vehicle left the flight mode or disarmed, LinkLostError
        without heartbeats for ``link_lost_s``, HeartbeatConflictError on two sources."""
        if not self.commanding:
            return
        st, d, link = self.link.state, self.dialect, self.link
        if st.custom_mode is None or st.heartbeat is None:
            return
        hb_age = self.clock.monotonic() - st.heartbeat.wall_s
        if hb_age > self.wall(self.opts.link_lost_s):
            raise LinkLostError(
                f"no vehicle HEARTBEAT for {hb_age:.1f} s (wall) during {phase}: link lost"
                + (f" ({link.down})" if link.down else "")
                + "; trying "
                + self.opts.on_exit
                + self.rejected_note()
            )
        if link.conflict is not None:
            raise self.conflict_error(phase)
        if not self.in_flight_mode() or not st.armed:
            now = d.mode_name(st.custom_mode) + ("" if st.armed else ", disarmed")
            self._confirm_mode_change(phase)
            self.stop_commanding()
            raise ModeChangedError(
                f"the vehicle left {d.mode_name(d.flight_mode)} during {phase} (now {now}): "
                "someone else (pilot, GCS or a failsafe) has control; the bridge "
                "stopped commanding"
            )

    def _confirm_mode_change(self, phase: str) -> None:
        """The heartbeat says the vehicle left the flight mode or disarmed: before giving up
        control, listen for up to ``mode_change_confirm_s`` (vehicle s) whether the vehicle's
        heartbeats agree. Meanwhile only zero-velocity setpoints are sent (an autopilot outside
        GUIDED/OFFBOARD ignores them; a vehicle still in it holds). A heartbeat returning to the
        flight mode is a conflict (two sources under one id): :class:`HeartbeatConflictError`.
        Returns when the change is confirmed."""
        link = self.link
        t_end = self.vnow() + self.opts.mode_change_confirm_s
        deadline = self.clock.monotonic() + self.wall(self.opts.mode_change_confirm_s)
        while self.vnow() < t_end and self.clock.monotonic() < deadline:
            if link.conflict is not None:
                raise self.conflict_error(phase)
            if self.hold_due():
                self.send_hold()
            self.poll_briefly()
        if link.conflict is not None:
            raise self.conflict_error(phase)

    def conflict_error(self, phase: str) -> HeartbeatConflictError:
        link, d = self.link, self.dialect
        states = " and ".join(
            f"{d.mode_name(m)} {'armed' if a else 'disarmed'}" for m, a in link.conflict_states
        )
        return HeartbeatConflictError(
            f"two sources claim to be system {link.target_system} (component "
            f"{link.target_component}): its heartbeats alternate between {states} within "
            f"{CONFLICT_WINDOW_S:g} s during {phase}; unsigned MAVLink cannot tell which is the "
            f"vehicle: holding zero velocity, then {self.opts.on_exit}; signing recommended "
            "(--signing-key, and the same key on the autopilot)"
        )


def open_link(opts: FlyOptions, clock: Clock, tlog_default: str | None) -> Link:
    """The link of ``opts`` (signing key loaded, the .tlog opened), not yet heard from."""
    key = load_signing_key(opts.signing_key) if opts.signing_key else None
    tlog = opts.tlog_path
    if tlog is None and opts.log_dir and tlog_default:
        tlog = str(Path(opts.log_dir) / tlog_default)
    return Link(
        opts.connect,
        source_system=opts.source_system,
        source_component=opts.source_component,
        target_system=opts.target_system,
        signing_key=key,
        tlog=tlog,
        clock=clock,
    )


def connect(
    link: Link, opts: FlyOptions, console: Console, stop: threading.Event, clock: Clock
) -> Session:
    """Wait for the vehicle's heartbeat on ``link`` (just opened), pick its dialect
    (``--dialect`` or the heartbeat's autopilot field) and return the session."""
    t_boot = clock.monotonic()
    console.say(
        f"connecting to {opts.connect} as an onboard controller (sys {opts.source_system}, comp "
        f"{opts.source_component}){', MAVLink 2 signing on' if link.signing else ''}"
    )
    hb = link.wait_heartbeat(opts.heartbeat_timeout_s)
    d = dl.DIALECTS[opts.dialect] if opts.dialect else dl.detect(int(hb.autopilot))
    if d is None:
        raise BridgeError(
            f"vehicle heartbeat says autopilot {hb.autopilot}, neither ArduPilot (3) "
            "nor PX4 (12); pass --dialect ardupilot|px4 to choose the rules"
        )
    console.say(
        f"vehicle sys {link.target_system} comp {link.target_component}: "
        f"{d.name}, mode {d.mode_name(int(hb.custom_mode))}, "
        f"{'armed' if hb.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED else 'disarmed'}"
    )
    return Session(link, d, opts, console, stop, clock, t_boot)
