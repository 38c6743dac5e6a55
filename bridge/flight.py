"""Fly a scenario's controller against a MAVLink vehicle (autopilot, SITL or the plant stub).

Sequence (every step bounded; times in *vehicle* seconds are converted with the vehicle
clock estimate, see :class:`bridge.mavlink_io.VehicleClock`):

1. connect, send our onboard-controller heartbeat, wait for the vehicle heartbeat, detect
   ArduPilot / PX4 from it;
2. request LOCAL_POSITION_NED + ATTITUDE (or ODOMETRY) at ``telemetry_hz`` with
   SET_MESSAGE_INTERVAL (ArduPilot: REQUEST_DATA_STREAM as fallback), wait for them;
3. wait until the vehicle can fly (ArduPilot: EKF_STATUS_REPORT absolute horizontal position);
4. ArduPilot: GUIDED, arm, NAV_TAKEOFF to the take-off altitude. PX4: stream zero-velocity
   setpoints, arm, OFFBOARD, climb with velocity setpoints;
5. the control loop at the scenario's sample period (0.1 s), on a drift-free schedule
   ``t_k = T0 + k dt`` of the vehicle's ``time_boot_ms``: feedback right after the telemetry
   of ``t_k`` arrives, the setpoint sent at once, the preparation for ``t_{k+1}`` after it;
6. the end (duration reached, Ctrl-C / SIGTERM / SIGHUP (:mod:`bridge.signals`, exit code
   128 + the signal number), or :meth:`Flight.request_stop`): hold (zero velocity)
   for ``hold_s``, then LAND or LOITER/Hold; after LAND, wait (``land_timeout_s``) for
   touchdown and disarm and report them (``FlightResult.landing``).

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

Geofence (:mod:`bridge.fence`, on unless ``no_fence``): before connecting, the whole reference
path (over the flight plus the horizon) must lie inside the fence, else
:class:`FenceRefusedError` (code 2, nothing armed); every control sample, the measured position
and then the controller's predicted trajectory are checked, and leaving the fence means a
zero-velocity setpoint at once, :class:`FenceBreachError` (code 7), the hold and the exit action.

The flight is logged like a simulation (``sim.log.SimLog``, states in the scenario frame,
see :class:`bridge.frames.Anchor`), so ``compute_metrics`` / plots / compare work on it; the
log is streamed to disk as the flight goes (:mod:`bridge.flightlog`).
"""

from __future__ import annotations

import json
import math
import sys
import threading
from array import array
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from bridge import dialect as dl
from bridge import fence as fz
from bridge import frames
from bridge import setpoint as sp
from bridge._simapi import (
    LogRecorder,
    Scenario,
    SimLog,
    compute_metrics,
    json_safe,
    load_scenario,
    make_controller,
)
from bridge.clock import WALL_CLOCK, Clock
from bridge.flightlog import StreamingRecorder
from bridge.mavlink_io import (
    CONFLICT_WINDOW_S,
    LANDED_STATE_NAMES,
    MAV_LANDED_STATE_ON_GROUND,
    MSG_ID_EXTENDED_SYS_STATE,
    BridgeError,
    HeartbeatConflictError,
    Link,
    LinkLostError,
    ModeChangedError,
    VehicleRefusedError,
    load_signing_key,
)
from bridge.signals import ENDING_SIGNALS, SignalGuard, ending_signals, exit_code_for, signal_name
from rti_nmpc import LbscController, RtiController, load_vehicle
from rti_nmpc.deadtime import resolve_delays

Array = NDArray[np.float64]
EXIT_OK = 0
EXIT_FENCE_REFUSED = 2
EXIT_FENCE = 7
EXIT_INTERRUPTED = 130
CLIMB_REPORT_EVERY_S = 2.0  # wall s between progress lines while taking off / climbing


class FenceRefusedError(BridgeError):
    """The reference path (or the vehicle before take-off) is outside the geofence: refused
    before arming."""

    exit_code = EXIT_FENCE_REFUSED


class FenceBreachError(BridgeError):
    """In flight, the measured position or the controller's predicted trajectory left the
    geofence: zero-velocity hold, then the exit action."""

    exit_code = EXIT_FENCE


@dataclass
class FlyOptions:
    """Options of ``rti-nmpc fly`` (see :func:`bridge.cli.add_fly_parser` for their help)."""

    connect: str
    scenario: str | Scenario = "circle"
    takeoff_alt_m: float | None = None
    duration_s: float | None = None
    json_path: str | None = None
    log_dir: str | None = None
    tlog_path: str | None = None
    frame: str = "local"
    on_exit: str = "land"
    origin: str = "start"
    controller: str | None = None
    horizon: int | None = None
    vehicle: str | None = None
    profile: str = "auto"  # weights: auto | autopilot | paper | scenario (see bridge.cli)
    dead_time: float | str | None = None  # None: the scenario's (default "auto")
    dialect: str | None = None
    telemetry: str = "position"
    telemetry_hz: float = 50.0
    stale_s: float = 0.25
    hold_s: float = 1.0
    heartbeat_timeout_s: float = 10.0
    stream_timeout_s: float = 5.0  # waiting for telemetry: re-request + say so this often (wall s)
    ready_timeout_s: float = 90.0
    takeoff_timeout_s: float = 40.0
    command_timeout_s: float = 1.0
    mode_confirm_s: float = 3.0
    #: after a heartbeat says the vehicle left the flight mode: listen this long (vehicle s)
    #: for heartbeats that contradict it (two sources under one id) before giving up control
    mode_change_confirm_s: float = 2.5
    signing_key: str | None = None
    source_system: int = 1
    source_component: int = dl.MAV_COMP_ID_ONBOARD_COMPUTER
    target_system: int | None = None
    min_alt_m: float = 0.5
    link_lost_s: float = 5.0
    land_timeout_s: float = 60.0  # after LAND: wait this long (vehicle s) for touchdown + disarm
    quiet: bool = False
    fence: str | None = None  # --fence SPEC (bridge.fence syntax); None: derived from the scenario
    no_fence: bool = False  # --no-fence


@dataclass
class FlightResult:
    """What a flight produced: exit code and message, the log, metrics and loop statistics."""

    exit_code: int
    message: str
    log: SimLog | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    loop: dict[str, Any] = field(default_factory=dict)
    link: dict[str, Any] = field(default_factory=dict)
    dialect: str | None = None
    files: dict[str, str] = field(default_factory=dict)
    output: str = ""  # filled by bridge.testing (the captured console output)
    fence: dict[str, Any] = field(default_factory=dict)  # the geofence and any breach
    landing: dict[str, Any] = field(default_factory=dict)  # the exit action: touchdown, disarm

    def summary(self) -> dict[str, Any]:
        return {
            "exit_code": self.exit_code,
            "message": self.message,
            "dialect": self.dialect,
            "loop": self.loop,
            "link": self.link,
            "files": self.files,
            "fence": self.fence,
            "landing": self.landing,
        }


def _percentiles_ms(x: list[float] | Array) -> dict[str, float | None]:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {
        "p50": float(np.percentile(a, 50) * 1e3),
        "p99": float(np.percentile(a, 99) * 1e3),
        "max": float(np.max(a) * 1e3),
    }


class Flight:
    """One flight of a scenario against a MAVLink endpoint: ``Flight(opts).run()``."""

    def __init__(
        self, opts: FlyOptions, out: TextIO | None = None, clock: Clock = WALL_CLOCK
    ) -> None:
        self.opts = opts
        #: every time this flight reads or waits on (the wall clock, or a lockstep test's)
        self.clock = clock
        self._t_created = clock.monotonic()
        self.out = out if out is not None else sys.stderr
        self._stop = threading.Event()
        self.link: Link | None = None
        self.dialect: dl.Dialect | None = None
        self.sc = self._scenario()
        if opts.no_fence and opts.fence:
            raise fz.FenceError(
                "--fence", opts.fence, "--fence and --no-fence contradict each other: give one"
            )
        # the geofence: parsed now (a bad --fence is a command-line error, exit 2), resolved
        # against the scenario before connecting (_plan_fence), placed at the start of control
        self.fence_spec: fz.FenceSpec | None = (
            None
            if opts.no_fence
            else fz.parse_fence_spec(opts.fence)
            if opts.fence
            else fz.FenceSpec()
        )
        self.fence: fz.Fence | None = None  # the planned fence (scenario frame)
        self.fence_flight: fz.Fence | None = None  # placed with the flight's actual anchor
        self.fence_report: dict[str, Any] = {"enabled": not opts.no_fence}
        self.anchor = frames.Anchor.identity()
        self.frame = sp.FRAME_NAMES[opts.frame]
        self._armed_by_us = False
        self._commanding = False
        self.landing: dict[str, Any] = {}  # the exit action's outcome (see _finish)
        self._last_sp_wall = -1e9
        self._warned: dict[str, float] = {}
        self._console_gone = False
        self._missed = 0  # control samples skipped because the loop ran late
        self._guard = SignalGuard()
        # per-sample bridge diagnostics: packed float64 arrays (8 bytes a value, not a Python
        # float object each: a long flight's memory stays small); "kind" holds interned strings
        self.samples: dict[str, Any] = {
            k: array("d")
            for k in ("t", "vehicle_t", "telemetry_age_s", "latency_s", "send_wall_s", "clock_rate")
        }
        self.samples["kind"] = []

    # -- helpers --------------------------------------------------------------------------------
    def _write(self, text: str) -> None:
        """Write to the console; a console that is gone (SIGHUP: the terminal or ssh session
        died, EIO/EPIPE) must not stop the hold and the landing: output is then dropped."""
        if self._console_gone:
            return
        try:
            self.out.write(text)
            self.out.flush()
        except (OSError, ValueError):
            self._console_gone = True

    def say(self, text: str) -> None:
        if not self.opts.quiet:
            self._write(f"[fly {self.clock.monotonic() - self._t_created:6.2f}s] {text}\n")

    def notice(self, text: str) -> None:
        """A message that is printed even with --quiet (recoveries after a warning)."""
        self._write(f"[fly] {text}\n")

    def warn(self, key: str, text: str, every_s: float = 2.0) -> None:
        now = self.clock.monotonic()
        if now - self._warned.get(key, -1e9) >= every_s:
            self._warned[key] = now
            self._write(f"[fly] WARNING: {text}\n")

    def request_stop(self) -> None:
        """Ask the loop to end as if Ctrl-C was pressed (hold, then the exit action)."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def _scenario(self) -> Scenario:
        o = self.opts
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

    @property
    def vclock(self) -> Any:
        assert self.link is not None
        return self.link.vclock

    def _wall(self, vehicle_s: float) -> float:
        """Wall-clock budget for ``vehicle_s`` seconds of vehicle time (at least 0.2 s)."""
        return max(0.2, self.vclock.wall_duration(vehicle_s) if self.vclock.known else vehicle_s)

    def _period(self, vehicle_s: float) -> float:
        """Wall seconds of a vehicle-time period (no floor; for pacing setpoints)."""
        return self.vclock.wall_duration(vehicle_s) if self.vclock.known else vehicle_s

    def _wait(
        self, pred: Any, vehicle_s: float, what: str, exc: type[BridgeError] = BridgeError
    ) -> None:
        assert self.link is not None
        if not self.link.wait_for(lambda: self._check_stop() or pred(), self._wall(vehicle_s)):
            texts = "; ".join(list(self.link.state.statustext)[-3:])
            raise exc(
                f"timed out after {vehicle_s:g} s (vehicle time) waiting for {what}"
                + (f"; vehicle said: {texts}" if texts else "")
            )
        self._check_stop()

    def _check_stop(self) -> bool:
        if self._stop.is_set():
            raise KeyboardInterrupt
        return False

    # -- state from telemetry -------------------------------------------------------------------
    def _local_state(self) -> tuple[Array, float, float] | None:
        """(state in the vehicle's local ENU frame, vehicle time s, wall arrival) or None."""
        st = self.link.state  # type: ignore[union-attr]
        if self.opts.telemetry == "odometry":
            od = st.odometry
            if od is None:
                return None
            m = od.msg
            x = frames.state_from_odometry(
                (m.x, m.y, m.z), tuple(m.q), (m.vx, m.vy, m.vz), m.yawspeed
            )
            return x, m.time_usec * 1e-6, od.wall_s
        lp, at = st.local_position, st.attitude
        if lp is None or at is None:
            return None
        tel = frames.NedTelemetry(
            (lp.msg.x, lp.msg.y, lp.msg.z),
            (lp.msg.vx, lp.msg.vy, lp.msg.vz),
            at.msg.yaw,
            at.msg.yawspeed,
        )
        return frames.state_from_ned(tel), lp.msg.time_boot_ms * 1e-3, max(lp.wall_s, at.wall_s)

    def _sample_time(self) -> float | None:
        """Vehicle time of the newest complete sample (the older of the needed messages)."""
        st = self.link.state  # type: ignore[union-attr]
        if self.opts.telemetry == "odometry":
            return None if st.odometry is None else st.odometry.msg.time_usec * 1e-6
        if st.local_position is None or st.attitude is None:
            return None
        t_pos = st.local_position.msg.time_boot_ms * 1e-3
        t_att = st.attitude.msg.time_boot_ms * 1e-3
        # position drives the sample; the attitude may lag by up to one telemetry period
        return min(t_pos, t_att + 1.0 / self.opts.telemetry_hz)

    # -- sending --------------------------------------------------------------------------------
    def _boot_ms(self) -> int:
        return int((self.clock.monotonic() - self._t_boot) * 1000.0)

    def _send_command(self, cmd_flu: Array, psi_local: float) -> None:
        link = self.link
        assert link is not None
        f = sp.velocity_setpoint(
            cmd_flu,
            psi_local,
            frame=self.frame,
            time_boot_ms=self._boot_ms(),
            target_system=link.tsys,
            target_component=link.tcomp,
        )
        link.mav.send(sp.encode(link.mav, f))
        self._last_sp_wall = self.clock.monotonic()

    def _send_hold(self) -> None:
        self._send_command(np.zeros(4), 0.0)

    def _keepalive(self) -> None:
        """Idle hook while waiting in PX4 set-up: a zero-velocity setpoint every 0.1 vehicle s."""
        if (
            self._commanding
            and self.clock.monotonic() - self._last_sp_wall >= self._period(0.1) * 0.999
        ):
            self._send_hold()

    # -- set-up phases --------------------------------------------------------------------------
    def _connect(self) -> None:
        o = self.opts
        key = load_signing_key(o.signing_key) if o.signing_key else None
        tlog = o.tlog_path
        if tlog is None and o.log_dir:
            tlog = str(Path(o.log_dir) / f"{self.sc.name}-flight.tlog")
        self.link = Link(
            o.connect,
            source_system=o.source_system,
            source_component=o.source_component,
            target_system=o.target_system,
            signing_key=key,
            tlog=tlog,
            clock=self.clock,
        )
        self._t_boot = self.clock.monotonic()
        self.say(
            f"connecting to {o.connect} as an onboard controller (sys {o.source_system}, comp "
            f"{o.source_component}){', MAVLink 2 signing on' if key else ''}"
        )
        hb = self.link.wait_heartbeat(o.heartbeat_timeout_s)
        d = dl.DIALECTS[o.dialect] if o.dialect else dl.detect(int(hb.autopilot))
        if d is None:
            raise BridgeError(
                f"vehicle heartbeat says autopilot {hb.autopilot}, neither ArduPilot (3) "
                "nor PX4 (12); pass --dialect ardupilot|px4 to choose the rules"
            )
        self.dialect = d
        self.say(
            f"vehicle sys {self.link.target_system} comp {self.link.target_component}: "
            f"{d.name}, mode {d.mode_name(int(hb.custom_mode))}, "
            f"{'armed' if hb.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED else 'disarmed'}"
        )

    def _request_streams(self) -> None:
        link, d, o = self.link, self.dialect, self.opts
        assert link is not None and d is not None
        hz = o.telemetry_hz
        if o.telemetry == "odometry":
            wanted = [(dl.MSG_ID_ODOMETRY, hz)]
            legacy: list[tuple[int, float]] = []
        else:
            wanted = [(dl.MSG_ID_LOCAL_POSITION_NED, hz), (dl.MSG_ID_ATTITUDE, hz)]
            legacy = [(dl.MAV_DATA_STREAM_POSITION, hz), (dl.MAV_DATA_STREAM_EXTRA1, hz)]
        if d.needs_ekf_report:
            wanted.append((dl.MSG_ID_EKF_STATUS_REPORT, 2.0))
            legacy.append((dl.MAV_DATA_STREAM_EXTRA3, 2.0))
        wanted.append((dl.MSG_ID_SYS_STATUS, 1.0))
        legacy.append((dl.MAV_DATA_STREAM_EXTENDED_STATUS, 1.0))
        is_ardu = d.autopilot is dl.Autopilot.ARDUPILOT
        res = link.request_streams(wanted, legacy if is_ardu else ())
        bad = {mid: r for mid, r in res.items() if r != dl.MAV_RESULT_ACCEPTED}
        if bad:
            names = ", ".join(
                f"{mid}: {'no answer' if r is None else dl.MAV_RESULT_NAMES.get(r, r)}"
                for mid, r in bad.items()
            )
            self.say(
                f"SET_MESSAGE_INTERVAL not accepted for {names}"
                + ("; sent REQUEST_DATA_STREAM instead" if is_ardu else "")
            )
        # landed state for the end of the flight (touchdown); not waited for, optional
        c = dl.message_interval_command(MSG_ID_EXTENDED_SYS_STATE, 2.0)
        link.mav.command_long_send(link.tsys, link.tcomp, c.command, 0, *c.params)
        self._last_stream_request = self.clock.monotonic()

    def _wait_telemetry(self) -> None:
        o = self.opts
        link = self.link
        assert link is not None
        # Keep waiting within --ready-timeout (wall s here: no vehicle clock without telemetry):
        # ArduPilot sends no LOCAL_POSITION_NED until its EKF origin is set (~20 s after boot).
        # Every stream_timeout_s: re-request the streams (legacy groups too) and say what is
        # still missing and why.
        t0 = self.clock.monotonic()
        deadline = t0 + o.ready_timeout_s
        last_request = t0
        while not (self._check_stop() or self._sample_time() is not None):
            now = self.clock.monotonic()
            if now >= deadline:
                missing, why, refused = self._telemetry_missing()
                exc = VehicleRefusedError if refused else BridgeError
                raise exc(
                    f"no {missing} within --ready-timeout {o.ready_timeout_s:g} s after "
                    f"requesting it: {why}"
                )
            if now - last_request >= o.stream_timeout_s:
                self._request_streams_quick()
                last_request = now
                missing, why, _ = self._telemetry_missing()
                self.say(
                    f"still waiting for {missing} ({now - t0:.0f} s of --ready-timeout "
                    f"{o.ready_timeout_s:g} s): {why}"
                )
            link.poll(min(0.05, max(0.0, deadline - now)))
        # learn the clock rate before any vehicle-time wait; forget the backlog read in a burst
        vc = self.vclock
        link.poll(0.0)
        vc.restart()
        link.wait_for(lambda: self._check_stop() or vc.span_s() > 0.3, 1.5)
        self.say(f"telemetry flowing; vehicle clock runs x{self.vclock.rate:.2f} real time")

    def _telemetry_missing(self) -> tuple[str, str, bool]:
        """(missing messages, why they may be missing, vehicle-not-ready?) while waiting."""
        link, d, o = self.link, self.dialect, self.opts
        assert link is not None
        st = link.state
        if link.stats.rx_signed_no_key and not link.signing:
            what = "ODOMETRY" if o.telemetry == "odometry" else "LOCAL_POSITION_NED and ATTITUDE"
            return (
                what,
                f"signed MAVLink 2 frames are arriving ({link.stats.rx_signed_no_key} so far) and "
                "the bridge has no signing key: the vehicle signs and ignores the bridge's "
                "unsigned requests; give the vehicle's key with --signing-key FILE",
                False,
            )
        if o.telemetry == "odometry":
            return "ODOMETRY", "the vehicle does not stream it (check MAV_x_MODE / ODOMETRY)", False
        missing = [
            n
            for n, m in (("LOCAL_POSITION_NED", st.local_position), ("ATTITUDE", st.attitude))
            if m is None
        ]
        text = " and ".join(missing)
        if st.local_position is None and st.attitude is not None:
            is_ardu = d is not None and d.autopilot is dl.Autopilot.ARDUPILOT
            ekf = (
                f"; EKF_STATUS_REPORT flags 0x{st.ekf_flags:04x}"
                if st.ekf_flags is not None
                else ""
            )
            why = (
                "ATTITUDE arrives but no local position: "
                + (
                    "ArduPilot sends LOCAL_POSITION_NED only once its EKF origin is set "
                    "(GPS fix; about 20 s after boot)"
                    if is_ardu
                    else "the vehicle has no local position estimate yet"
                )
                + ekf
            )
            return text, why, True
        if missing == ["ATTITUDE"]:
            return text, "the vehicle sends local position but not ATTITUDE (stream rates)", False
        return (
            text,
            "nothing but heartbeats arrives: the vehicle does not stream them (check the "
            "stream-rate parameters SRx_ / MAV_x_MODE, or whether another link took them)",
            False,
        )

    def _wait_ready(self) -> None:
        d = self.dialect
        assert d is not None and self.link is not None
        if d.needs_ekf_report:
            self.say(
                "waiting for the EKF to report an absolute horizontal position (EKF_STATUS_REPORT)"
            )
            st = self.link.state
            self._wait(
                lambda: st.ekf_flags is not None and dl.ekf_can_fly(st.ekf_flags),
                self.opts.ready_timeout_s,
                "EKF_STATUS_REPORT with EKF_POS_HORIZ_ABS set and "
                "EKF_CONST_POS_MODE clear (GPS lock / EKF origin)",
                VehicleRefusedError,
            )

    def _command_retry(
        self,
        cmd: dl.Command,
        what: str,
        budget_vehicle_s: float,
        retry_on: tuple[int, ...] = (dl.MAV_RESULT_TEMPORARILY_REJECTED, dl.MAV_RESULT_FAILED),
    ) -> int:
        """Send ``cmd``; retry while the answer is in ``retry_on`` (for ``budget_vehicle_s``)."""
        assert self.link is not None
        deadline = self.clock.monotonic() + self._wall(budget_vehicle_s)
        while True:
            self._check_stop()
            r = self.link.command(cmd, timeout_s=self.opts.command_timeout_s, what=what)
            if (
                r == dl.MAV_RESULT_ACCEPTED
                or r not in retry_on
                or self.clock.monotonic() >= deadline
            ):
                return r
            self.link.wait_for(lambda: self._check_stop(), self._wall(1.0))

    def _refused(self, what: str, result: int, hint: str = "") -> VehicleRefusedError:
        texts = "; ".join(list(self.link.state.statustext)[-3:]) if self.link else ""
        return VehicleRefusedError(
            f"{what} refused by the vehicle ({dl.MAV_RESULT_NAMES.get(result, result)})"
            + (f": {texts}" if texts else "")
            + (f". {hint}" if hint else "")
        )

    def _set_mode(self, mode: int, budget_vehicle_s: float) -> int:
        assert self.dialect is not None
        return self._command_retry(
            self.dialect.set_mode_command(mode),
            f"set mode {self.dialect.mode_name(mode)}",
            budget_vehicle_s,
        )

    def _confirm(self, pred: Any, what: str) -> None:
        self._wait(pred, self.opts.mode_confirm_s, what)

    def _in_flight_mode(self) -> bool:
        st, d = self.link.state, self.dialect  # type: ignore[union-attr]
        return st.custom_mode is not None and d.same_mode(st.custom_mode, d.flight_mode)  # type: ignore[union-attr]

    def _arm(self) -> None:
        link = self.link
        assert link is not None
        r = self._command_retry(dl.arm_command(True), "arm", self.opts.ready_timeout_s)
        if r != dl.MAV_RESULT_ACCEPTED:
            raise self._refused(
                "arming", r, "check the pre-arm messages (GCS) and the arming checks"
            )
        self._armed_by_us = True
        self._confirm(lambda: link.state.armed, "the heartbeat to report the vehicle armed")
        self.say("armed")

    def _takeoff_alt(self) -> float:
        o = self.opts
        z0 = float(self.sc.x0[2])
        alt = float(o.takeoff_alt_m) if o.takeoff_alt_m is not None else max(1.0, z0)
        if not (math.isfinite(alt) and alt >= o.min_alt_m):
            raise BridgeError(f"--takeoff-alt {alt!r}: give an altitude >= {o.min_alt_m} m")
        return alt

    def _altitude(self) -> float:
        x = self._local_state()
        return math.nan if x is None else float(x[0][2])

    def _wait_altitude(self, alt: float, climb: bool) -> None:
        """Wait for the altitude (PX4: climbing with velocity setpoints)."""
        assert self.link is not None
        tol = max(0.1, 0.05 * alt)
        t_start = self.clock.monotonic()
        deadline = t_start + self._wall(self.opts.takeoff_timeout_s)
        settled_since: float | None = None
        next_report = t_start + CLIMB_REPORT_EVERY_S
        while True:
            self._check_stop()
            self._watch_mode("take-off")
            x = self._local_state()
            if x is not None and self.clock.monotonic() >= next_report:  # progress, rate-limited
                next_report = self.clock.monotonic() + CLIMB_REPORT_EVERY_S
                self.say(
                    f"{'climbing' if climb else 'taking off'}: {float(x[0][2]):.2f} m of {alt:g} m"
                    f", vertical speed {float(x[0][6]):+.2f} m/s, "
                    f"{self.clock.monotonic() - t_start:.0f} s (of at most "
                    f"{self.opts.takeoff_timeout_s:g} s vehicle time)"
                )
            if x is not None and abs(float(x[0][2]) - alt) < tol and abs(float(x[0][6])) < 0.1:
                settled_since = x[1] if settled_since is None else settled_since
                if x[1] - settled_since >= 0.5:  # settled for 0.5 s of vehicle time
                    return
            else:
                settled_since = None
            if self.clock.monotonic() >= deadline:
                raise VehicleRefusedError(
                    f"take-off did not reach {alt:g} m within "
                    f"{self.opts.takeoff_timeout_s:g} s (altitude {self._altitude():.2f} m)"
                )
            if climb and x is not None:
                err = alt - float(x[0][2])
                w = max(-1.0, min(1.0, 1.2 * err))
                if self.clock.monotonic() - self._last_sp_wall >= self._period(0.1) * 0.999:
                    self._send_command(np.array([0.0, 0.0, w, 0.0]), float(x[0][3]))
            self.link.poll(min(0.01, self._period(0.01)))

    def _prepare_vehicle(self) -> None:
        d, link, o = self.dialect, self.link, self.opts
        assert d is not None and link is not None
        alt = self._takeoff_alt()
        self._check_reference_altitude(alt)
        self._check_fence_start()
        st = link.state
        x = self._local_state()
        if st.armed and self._in_flight_mode() and x is not None and x[0][2] >= 0.8 * alt:
            self.say(
                f"already flying in {d.mode_name(st.custom_mode or 0)} at {x[0][2]:.2f} m: "
                "skipping arming and take-off"
            )
            if d.stream_before_mode:
                self._commanding = True
                link.idle_hook = self._keepalive
            return
        if d.autopilot is dl.Autopilot.ARDUPILOT:
            r = self._set_mode(d.flight_mode, o.ready_timeout_s)
            if r != dl.MAV_RESULT_ACCEPTED:
                raise self._refused(
                    "GUIDED", r, "GUIDED needs a position estimate (GPS/EKF origin)"
                )
            self._confirm(self._in_flight_mode, "the heartbeat to report GUIDED")
            self.say("GUIDED")
            self._arm()
            r = link.command(
                dl.takeoff_command(alt), timeout_s=o.command_timeout_s, what="NAV_TAKEOFF"
            )
            if r != dl.MAV_RESULT_ACCEPTED:
                raise self._refused("take-off", r)
            self.say(f"taking off to {alt:g} m")
            self._commanding = True
            self._wait_altitude(alt, climb=False)
        else:
            # PX4: the setpoint stream must exist before OFFBOARD (> 2 Hz; PX4 wants ~1 s of it)
            self._commanding = True
            link.idle_hook = self._keepalive
            self.say("streaming zero-velocity setpoints before OFFBOARD")
            t_start = self.vclock.now()
            self._wait(
                lambda: self.vclock.now() - t_start >= 1.2, 5.0, "the setpoint stream warm-up"
            )
            self._arm()
            r = self._set_mode(d.flight_mode, 2.0)
            if r != dl.MAV_RESULT_ACCEPTED:
                raise self._refused(
                    "OFFBOARD",
                    r,
                    "PX4 accepts OFFBOARD only while a setpoint stream "
                    "(> 2 Hz) is arriving and a position estimate is valid",
                )
            self._confirm(self._in_flight_mode, "the heartbeat to report OFFBOARD")
            self.say(f"OFFBOARD; climbing to {alt:g} m with velocity setpoints")
            link.idle_hook = None  # the climb sends its own setpoints
            self._wait_altitude(alt, climb=True)
            link.idle_hook = self._keepalive
        self.say(f"at {self._altitude():.2f} m")

    def _watch_mode(self, phase: str) -> None:
        """Raise ModeChangedError if the vehicle left the flight mode or disarmed."""
        if not self._commanding:
            return
        st, d = self.link.state, self.dialect  # type: ignore[union-attr]
        assert d is not None
        if st.custom_mode is None or st.heartbeat is None:
            return
        hb_age = self.clock.monotonic() - st.heartbeat.wall_s
        if hb_age > self._wall(self.opts.link_lost_s):
            raise LinkLostError(
                f"no vehicle HEARTBEAT for {hb_age:.1f} s (wall) during {phase}: link lost"
                + (f" ({self.link.down})" if self.link.down else "")  # type: ignore[union-attr]
                + "; trying "
                + self.opts.on_exit
                + self._rejected_note()
            )
        if self.link.conflict is not None:  # type: ignore[union-attr]
            raise self._conflict_error(phase)
        if not self._in_flight_mode() or not st.armed:
            now = d.mode_name(st.custom_mode) + ("" if st.armed else ", disarmed")
            self._confirm_mode_change(phase)
            self._commanding = False
            self.link.idle_hook = None  # type: ignore[union-attr]
            raise ModeChangedError(
                f"the vehicle left {d.mode_name(d.flight_mode)} during {phase} (now {now}): "
                "someone else (pilot, GCS or a failsafe) has control; the bridge "
                "stopped commanding"
            )

    def _rejected_note(self) -> str:
        """'; N telemetry message(s) rejected as implausible (...)' or ''."""
        text = self.link.implausible_text() if self.link is not None else ""
        return f"; {text}" if text else ""

    def _confirm_mode_change(self, phase: str) -> None:
        """The heartbeat says the vehicle left the flight mode or disarmed: before giving up
        control, listen for up to ``mode_change_confirm_s`` (vehicle s) whether the vehicle's
        heartbeats agree. Meanwhile only zero-velocity setpoints are sent (an autopilot outside
        GUIDED/OFFBOARD ignores them; a vehicle still in it holds). A heartbeat returning to the
        flight mode is a conflict (two sources under one id): :class:`HeartbeatConflictError`.
        Returns when the change is confirmed."""
        link = self.link
        assert link is not None
        t_end = self.vclock.now() + self.opts.mode_change_confirm_s
        deadline = self.clock.monotonic() + self._wall(self.opts.mode_change_confirm_s)
        while self.vclock.now() < t_end and self.clock.monotonic() < deadline:
            if link.conflict is not None:
                raise self._conflict_error(phase)
            if self.clock.monotonic() - self._last_sp_wall >= self._period(0.1) * 0.999:
                self._send_hold()
            link.poll(min(0.01, self._period(0.01)))
        if link.conflict is not None:
            raise self._conflict_error(phase)

    def _conflict_error(self, phase: str) -> HeartbeatConflictError:
        link, d = self.link, self.dialect
        assert link is not None and d is not None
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

    # -- control loop ---------------------------------------------------------------------------
    def _controller_step(
        self, ctrl: Any, lbsc: LbscController, x: Array, t: float, prepared: bool
    ) -> Any:
        try:
            res = (
                ctrl.feedback(x, t)
                if (prepared and isinstance(ctrl, RtiController))
                else ctrl.step(x, t)
            )
            if np.all(np.isfinite(res.u0)) and res.u0.shape == (4,):
                return res
            self.warn("nonfinite", "controller returned a non-finite command: LBSC fallback")
        except Exception as exc:  # controllers should never raise; if one does, fly LBSC
            self.warn("ctrl-exc", f"controller raised {type(exc).__name__}: {exc}; LBSC fallback")
        res = lbsc.step(x, t)
        return SimpleNamespace(
            u0=res.u0,
            status=SimpleNamespace(value="lbsc"),
            fallback=SimpleNamespace(value="bridge_lbsc"),
            stability=res.stability,
            timing=res.timing,
            qp_iterations=0,
            sqp_iterations=0,
        )

    def _control_loop(self) -> tuple[LogRecorder, str]:
        o, sc, link = self.opts, self.sc, self.link
        assert link is not None
        dt = sc.dt_s
        n_steps = sc.n_steps
        ctrl, lbsc = self._ctrl, self._lbsc
        ref = sc.reference()
        scale = sc.controller_vehicle.input_scale
        tol = 0.5 / o.telemetry_hz
        t_seen = self._sample_time() or 0.0
        self._wait(lambda: (self._sample_time() or 0.0) > t_seen, 1.0, "fresh telemetry")
        first = self._local_state()
        assert first is not None
        x_local0, T0, _ = first
        x0 = np.asarray(sc.x0, dtype=float)
        self.anchor = (
            frames.Anchor.from_poses(x0, x_local0)
            if o.origin == "start"
            else frames.Anchor.identity()
        )
        self._place_fence(x0)
        meta = {
            "name": f"{sc.name}-flight",
            "scenario_name": sc.name,
            "dt_s": dt,
            "u_max": sc.nmpc.u_max,
            "input_scale": [float(v) for v in scale],
            "alpha1": sc.nmpc.alpha1,
            "alpha2": sc.nmpc.alpha2,
            "obstacles": [
                {"center_m": list(ob.center_m), "radius_m": ob.radius_m} for ob in sc.obstacles
            ],
            "scenario": sc.to_mapping(),
            "controller": sc.controller_mapping(),
            "source": "mavlink",
            "connect": o.connect,
            "dialect": self.dialect.name if self.dialect else None,
            "frame": o.frame,
            "origin": o.origin,
            "anchor": {"offset_m": list(self.anchor.offset_m), "yaw_rad": self.anchor.yaw_rad},
        }
        rec = self._new_recorder(meta)
        link.idle_hook = None  # the loop sends every setpoint itself (no keep-alive in between)
        ox, oy, oz = self.anchor.offset_m
        self.say(
            f"flying {sc.name} ({sc.controller_kind}, N={sc.nmpc.horizon}) "
            f"for {n_steps * dt:g} s; scenario origin at local ENU ({ox:+.2f}, {oy:+.2f}, "
            f"{oz:+.2f}) m, rotated {math.degrees(self.anchor.yaw_rad):+.1f} deg"
        )
        psi_prev = float(x0[3])
        psi_ref_hint = float(x0[3])
        prepared = False
        last_x_s = x0.copy()
        k = 0
        stale = False
        while k < n_steps:
            self._check_stop()
            t_k = T0 + k * dt
            got = False
            while True:
                self._watch_mode("the flight")
                ts = self._sample_time()
                if ts is not None and ts >= t_k - tol:
                    got = True
                    break
                if self.vclock.now() > t_k + o.stale_s:
                    link.poll(0.0)  # drain what arrived meanwhile before calling it stale
                    self._watch_mode("the flight")  # a mode change may have come with it
                    ts = self._sample_time()
                    got = ts is not None and ts >= t_k - tol
                    break
                link.poll(min(0.01, self._period(0.01)))
                self._check_stop()
            t_ctrl = k * dt
            if not got:
                # stale telemetry: bounded zero-velocity hold, warn, re-request the streams
                stale = True
                self._send_hold()
                self._note_sent(np.zeros(4), t_ctrl, "hold")
                age = self.vclock.now() - (self._sample_time() or T0)
                if age > o.link_lost_s:  # no telemetry for link_lost_s (vehicle s)
                    raise LinkLostError(
                        f"no telemetry for {age:.1f} s (> --link-lost {o.link_lost_s:g} s): "
                        "link lost"
                        + (f" ({link.down})" if link.down else "")
                        + "; trying "
                        + o.on_exit
                        + self._rejected_note()
                    )
                self.warn(
                    "stale",
                    f"telemetry is {age:.2f} s old (> {o.stale_s:g} s): holding zero velocity"
                    + self._rejected_note(),
                )
                if self.clock.monotonic() - self._last_stream_request > self._period(1.0):
                    self._request_streams_quick()
                r_k = ref.sample(np.array([t_ctrl]), psi_hint=psi_ref_hint).state[0]
                hold = SimpleNamespace(
                    status=SimpleNamespace(value="telemetry_stale"),
                    # a hold on stale telemetry is not a controller fallback: counted in
                    # loop["hold_samples"], not in the metrics' fallback_steps
                    fallback=SimpleNamespace(value="none"),
                    stability=None,
                    timing=None,
                )
                rec.add(t_ctrl, last_x_s, r_k, np.zeros(4), hold)
                self._record(t_ctrl, self.vclock.now(), "hold", age, math.nan)
                k += 1
                prepared = False
                continue
            sample = self._local_state()
            assert sample is not None
            x_local, t_meas, wall_in = sample
            kk = math.floor((t_meas - T0 + tol) / dt)
            if kk > k:  # late: jump to the newest grid sample (counted as missed)
                self._note_missed(kk - k, t_ctrl)
                k = kk
                t_ctrl = k * dt
                prepared = False
                if k >= n_steps:
                    break
            if stale:
                self.notice(f"telemetry back at t = {t_ctrl:.1f} s: resuming control")
                stale = False
            x_s = self.anchor.to_scenario(x_local)
            x_s[3] = psi_prev + frames.wrap_pi(float(x_s[3]) - psi_prev)
            psi_prev = float(x_s[3])
            self._check_fence_measured(x_s, x_local, t_ctrl)
            res = self._controller_step(ctrl, lbsc, x_s, t_ctrl, prepared)
            self._check_fence_prediction(res, x_local, t_ctrl)
            u0 = np.clip(np.asarray(res.u0, dtype=float), -sc.nmpc.u_max, sc.nmpc.u_max)
            self._send_command(sp.scaled_command(u0, scale), self._acting_yaw(res, x_s, x_local))
            from_lbsc = getattr(res.fallback, "value", "") == "bridge_lbsc"
            self._note_sent(u0, t_ctrl, "lbsc" if from_lbsc else "ctrl")
            send_wall = self._last_sp_wall
            last_x_s = x_s
            r_k = ref.sample(np.array([t_ctrl]), psi_hint=psi_ref_hint).state[0]
            psi_ref_hint = float(r_k[3])
            rec.add(t_ctrl, x_s, r_k, u0, res)
            self._record(t_ctrl, t_meas, "control", self.vclock.now() - t_meas, send_wall - wall_in)
            k += 1
            if k < n_steps and isinstance(ctrl, RtiController):
                ctrl.prepare(k * dt)  # preparation between samples
                prepared = True
        return rec, "duration reached"

    def _host_note(self) -> str:
        """Why samples are missed: the host is too slow (for a vehicle clock faster than real
        time: for that speed-up)."""
        rate = self.vclock.rate if self.link is not None and self.vclock.known else 1.0
        if rate > 1.5:
            return (
                f"the host cannot keep up with the vehicle clock at x{rate:.3g} real time "
                f"(a {self.sc.dt_s:g} s sample is {1e3 * self.sc.dt_s / rate:.0f} ms of wall "
                "time): lower the simulator's speed-up or the load on this machine"
            )
        return (
            "the host cannot keep up with the control period (CPU load, or a controller too "
            "slow for it): the tracking suffers"
        )

    def _note_missed(self, n: int, t_ctrl: float) -> None:
        """Samples skipped because the loop ran late: counted, warned about (rate-limited)."""
        self._missed += int(n)
        self.warn(
            "missed",
            f"missed {self._missed} control sample(s) so far (the latest {n} at t = "
            f"{t_ctrl:.1f} s): {self._host_note()}",
            every_s=5.0,
        )

    def _acting_yaw(self, res: Any, x_s: Array, x_local: Array) -> float:
        """Local yaw (rad) to rotate the body command into LOCAL_NED with: the yaw the model
        predicts for the middle of the sample over which the command acts (after the dead
        time), since the autopilot keeps a LOCAL_NED velocity fixed while the vehicle turns,
        where the model's command is body-fixed (on ArduCopter SITL's lemniscate this took the
        tail RMSE from 0.025 to 0.015 m). Without a dead time (or a prediction): the measured
        yaw."""
        x_pred = getattr(res, "x_pred", None)
        if x_pred is None or not self._ctrl_shift_s:
            return float(x_local[3])
        # the yaw at the middle of the sample over which the command acts
        psi_act = float(x_pred[0, 3]) + 0.5 * self.sc.dt_s * float(x_pred[0, 7])
        return float(x_local[3]) + psi_act - float(x_s[3])

    def _note_sent(self, u0: Array, t: float, source: str) -> None:
        """Keep the controllers' dead-time histories true to what was sent at ``t``
        (``source``: "ctrl", "lbsc" (the bridge's fallback) or "hold"): each controller hears
        every command it did not produce itself. A hold also resets their disturbance
        estimates (``holding``: the prediction error there is not the model's)."""
        holding = source == "hold"
        if source != "ctrl":
            self._ctrl.note_sent(u0, t, holding=holding)
        if source != "lbsc":
            self._lbsc.note_sent(u0, t, holding=holding)

    def _request_streams_quick(self) -> None:
        """Re-request the telemetry without waiting for ACKs (while holding)."""
        link, o = self.link, self.opts
        assert link is not None and self.dialect is not None
        mids = (
            [dl.MSG_ID_ODOMETRY]
            if o.telemetry == "odometry"
            else [dl.MSG_ID_LOCAL_POSITION_NED, dl.MSG_ID_ATTITUDE]
        )
        for mid in mids:
            c = dl.message_interval_command(mid, o.telemetry_hz)
            link.mav.command_long_send(link.tsys, link.tcomp, c.command, 0, *c.params)
        if self.dialect.autopilot is dl.Autopilot.ARDUPILOT:
            link.request_data_stream(dl.MAV_DATA_STREAM_POSITION, o.telemetry_hz)
            link.request_data_stream(dl.MAV_DATA_STREAM_EXTRA1, o.telemetry_hz)
        self._last_stream_request = self.clock.monotonic()

    def _record(self, t: float, vt: float, kind: str, age: float, latency: float) -> None:
        s = self.samples
        s["t"].append(t)
        s["vehicle_t"].append(vt)
        s["kind"].append(kind)
        s["telemetry_age_s"].append(age)
        s["latency_s"].append(latency)
        s["send_wall_s"].append(self._last_sp_wall)
        s["clock_rate"].append(self.vclock.rate)

    # -- geofence (bridge.fence) -----------------------------------------------------------------
    def _fence_t_end(self) -> float:
        """Last reference time the flight uses: duration + horizon (+ the model's dead time), s."""
        sc = self.sc
        delay = float(getattr(sc.controller_vehicle, "max_delay_s", 0.0) or 0.0)
        return (sc.n_steps + sc.nmpc.horizon) * sc.dt_s + delay

    def _plan_fence(self) -> fz.Fence | None:
        """The flight's fence (None with --no-fence): the --fence parts, the rest derived from
        the reference path, placed as the flight will place it (``--origin start``: altitude =
        scenario z + take-off altitude - the scenario's start z; ``--origin local``: z)."""
        if self.fence_spec is None:
            return None
        sc = self.sc
        alt = self._takeoff_alt()
        off = alt - float(sc.x0[2]) if self.opts.origin == "start" else 0.0
        return fz.derive_fence(
            sc.reference(), self._fence_t_end(), sc.x0, off, alt, self.fence_spec
        )

    def _check_fence_before_arming(self) -> None:
        """Before connecting: the whole reference path must lie inside the fence (else exit 2)."""
        fence = self.fence = self._plan_fence()
        if fence is None:
            self.say("geofence off (--no-fence)")
            return
        chk = fence.check_path(self.sc.reference(), self._fence_t_end())
        margin = chk.worst.margin_m if chk.worst is not None else None
        self.fence_report.update(fence=fence.as_dict(), path_margin_m=margin)
        if chk.first_breach is not None:
            self.fence_report["refused"] = chk.first_breach.as_dict()
            default = self._plan_default_fence()
            hint = (
                f"the default fence of this scenario is --fence '{default.spec()}'; "
                if default is not None
                and default.check_path(self.sc.reference(), self._fence_t_end()).ok
                else ""
            )
            first, worst = chk.first_breach, chk.worst
            assert worst is not None
            raise FenceRefusedError(
                f"geofence: the scenario's reference path leaves the fence ({fence.describe()}) "
                f"at t = {first.t_s:.2f} s ({first.bound}); farthest out: {worst.describe()}. "
                f"Refused before arming (nothing armed). Widen --fence ({hint}see "
                "'rti-nmpc fly --help'), change --takeoff-alt, or pass --no-fence"
            )
        self.say(
            f"geofence: {fence.describe()}; the reference path stays {margin:.2f} m inside"
            if margin is not None
            else f"geofence: {fence.describe()}"
        )

    def _plan_default_fence(self) -> fz.Fence | None:
        try:
            sc, alt = self.sc, self._takeoff_alt()
            off = alt - float(sc.x0[2]) if self.opts.origin == "start" else 0.0
            return fz.derive_fence(sc.reference(), self._fence_t_end(), sc.x0, off, alt)
        except (ValueError, BridgeError):
            return None

    def _check_fence_start(self) -> None:
        """``--origin local``, before arming: the vehicle must be inside the fence horizontally
        (with ``--origin start`` the fence is centred on it by construction)."""
        fence, x = self.fence, self._local_state()
        if fence is None or self.opts.origin != "local" or x is None:
            return
        mid_z = 0.5 * (fence.min_alt_m + fence.max_alt_m) - fence.alt_offset_m  # altitude aside
        m = fence.margin(np.array([float(x[0][0]), float(x[0][1]), mid_z]))
        if not m.inside:
            self.fence_report["refused"] = m.as_dict()
            raise FenceRefusedError(
                f"geofence: the vehicle is outside the fence before take-off ({fence.describe()}, "
                f"--origin local): {m.describe()}. Refused before arming (nothing armed); move it "
                "inside, widen --fence, or use --origin start"
            )

    def _place_fence(self, x0: Array) -> None:
        """At the start of control: the fence placed with the flight's actual anchor."""
        if self.fence is None:
            return
        f = self.fence_flight = self.fence.placed(x0[:2], self.anchor.offset_m[2])
        self.fence_report["fence"] = f.as_dict()
        chk = f.check_path(self.sc.reference(), self._fence_t_end())
        if chk.first_breach is not None:
            self.warn(
                "fence-path",
                "geofence: at the altitude control starts at, the reference path leaves the "
                f"fence: {chk.first_breach.describe()}; the flight will hold and "
                f"{self.opts.on_exit} there",
                0.0,
            )

    def _fence_breach(
        self, what: str, b: fz.FenceMargin, x_local: Array, t_s: float
    ) -> FenceBreachError:
        """Hold zero velocity now, record the breach, and the error that ends the flight."""
        self._send_hold()
        loc = [float(v) for v in x_local[:3]]
        # t_s: the flight time of the sample; the breach's own t_s is the (predicted) point's
        self.fence_report["breach"] = {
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
        self.notice(f"FENCE: {err}")  # at once (the hold and the exit action follow)
        return err

    def _check_fence_measured(self, x_s: Array, x_local: Array, t_s: float) -> None:
        f = self.fence_flight
        if f is None:
            return
        chk = f.check_points(x_s[None, :3], [t_s])
        if chk.first_breach is not None:
            raise self._fence_breach("the measured position", chk.first_breach, x_local, t_s)

    def _check_fence_prediction(self, res: Any, x_local: Array, t_s: float) -> None:
        f = self.fence_flight
        x_pred = getattr(res, "x_pred", None)
        if f is None or x_pred is None:
            return
        # x_pred[0] is at StepResult.t_s: the measurement's time plus the model's dead time
        t0 = getattr(res, "t_s", None)
        t0 = float(t0) if isinstance(t0, (int, float)) and math.isfinite(t0) else t_s
        chk = f.check_prediction(x_pred, t0, self.sc.dt_s)
        b = chk.first_breach
        if b is not None:
            ahead = (b.t_s if b.t_s is not None else t_s) - t_s
            raise self._fence_breach(
                f"the controller's predicted trajectory (sample {b.index} of "
                f"{len(x_pred) - 1}, {ahead:.2f} s ahead)",
                b,
                x_local,
                t_s,
            )

    def _check_reference_altitude(self, alt: float) -> None:
        """Refuse (before arming) a scenario whose reference would pass below ``min_alt_m``."""
        sc = self.sc
        times = np.arange(0.0, sc.n_steps * sc.dt_s + 1e-9, 0.5)
        z_ref = sc.reference().sample(times).state[:, 2]
        offset = alt - float(sc.x0[2]) if self.opts.origin == "start" else 0.0
        z_min = float(z_ref.min()) + offset
        if z_min < self.opts.min_alt_m:
            raise BridgeError(
                f"the scenario's reference goes down to {z_min:.2f} m above the local origin "
                f"(< {self.opts.min_alt_m} m); raise --takeoff-alt"
                + (" or use --origin start" if self.opts.origin != "start" else "")
            )

    # -- the end --------------------------------------------------------------------------------
    def _finish(self, link_lost: bool = False) -> None:
        """Hold for ``hold_s`` (vehicle), then the exit action (LAND: then wait for touchdown
        and disarm, bounded by ``land_timeout_s``). Never raises; bounded.

        ``link_lost``: the vehicle is not heard any more: no hold (nothing would confirm it, and
        ArduPilot/PX4 stop on their own setpoint timeout), one short attempt at the exit
        action, no landing wait.
        """
        link, d, o = self.link, self.dialect, self.opts
        if link is None or d is None:
            return
        alt = self._altitude()
        if not self._commanding or (math.isfinite(alt) and alt < 0.3 and self._armed_by_us):
            self._commanding = False
            link.idle_hook = None
            self._disarm_if_still_on_ground()
            return
        if link_lost:
            self._exit_action_once()
            return
        try:
            self.say(f"holding zero velocity for {o.hold_s:g} s")
            t_end = self.vclock.now() + o.hold_s
            deadline = self.clock.monotonic() + self._wall(o.hold_s) + 1.0
            while self.vclock.now() < t_end and self.clock.monotonic() < deadline:
                if self.clock.monotonic() - self._last_sp_wall >= self._period(0.1) * 0.999:
                    self._send_hold()
                link.poll(min(0.01, self._period(0.01)))
                if not self._in_flight_mode() and link.conflict is None:
                    self.say("vehicle left the flight mode during the hold")
                    return
            mode = d.exit_mode(o.on_exit)
            if mode is None:
                return
            r = link.command(
                d.set_mode_command(mode),
                timeout_s=o.command_timeout_s,
                what=f"set mode {d.mode_name(mode)}",
            )
            if r == dl.MAV_RESULT_ACCEPTED:
                self.say(f"{o.on_exit}: mode {d.mode_name(mode)}")
                self.landing = {"action": o.on_exit, "accepted": True}
                if o.on_exit == "land" and o.land_timeout_s > 0:
                    self._commanding = False
                    link.idle_hook = None
                    self._wait_landed(mode)
            else:
                self.landing = {"action": o.on_exit, "accepted": False, "result": int(r)}
                self.warn(
                    "exit",
                    f"{d.mode_name(mode)} refused ({dl.MAV_RESULT_NAMES.get(r, r)}); "
                    "take over with the GCS/RC",
                    0.0,
                )
        except (BridgeError, OSError) as exc:
            self.landing.setdefault("action", o.on_exit)
            self.landing.setdefault("accepted", False)
            self.landing["error"] = str(exc)
            self.warn(
                "exit", f"could not complete the exit action: {exc}; take over with the GCS/RC", 0.0
            )
        finally:
            self._commanding = False
            link.idle_hook = None

    def _exit_action_once(self) -> None:
        """Link lost: send the exit action once (short ACK wait, one retry). Never raises."""
        link, d, o = self.link, self.dialect, self.opts
        assert link is not None and d is not None
        self._commanding = False
        link.idle_hook = None
        mode = d.exit_mode(o.on_exit)
        self.landing = {"action": o.on_exit, "accepted": False, "link_lost": True}
        if mode is None:
            return
        try:
            r = link.command(
                d.set_mode_command(mode),
                timeout_s=min(0.5, o.command_timeout_s),
                retries=1,
                what=f"set mode {d.mode_name(mode)}",
            )
            self.landing["accepted"] = r == dl.MAV_RESULT_ACCEPTED
            self.say(
                f"link lost: {o.on_exit} (mode {d.mode_name(mode)}) "
                + ("accepted" if r == dl.MAV_RESULT_ACCEPTED else "refused")
            )
        except (BridgeError, OSError) as exc:
            self.landing["error"] = str(exc)
            self.warn(
                "exit",
                f"link lost: the exit action ({o.on_exit}) got no answer ({exc}); the vehicle's "
                "own failsafe (setpoint timeout, GCS/RC loss) has to act: take over with the "
                "GCS/RC",
                0.0,
            )

    def _on_ground(self) -> bool:
        """Touchdown: EXTENDED_SYS_STATE says on ground, or (without it) the altitude above the
        local origin is below 0.2 m and the vertical speed below 0.2 m/s."""
        st = self.link.state  # type: ignore[union-attr]
        if st.landed_state is not None:
            return st.landed_state == MAV_LANDED_STATE_ON_GROUND
        x = self._local_state()
        return x is not None and float(x[0][2]) < 0.2 and abs(float(x[0][6])) < 0.2

    def _wait_landed(self, land_mode: int) -> None:
        """After LAND was accepted: wait (``land_timeout_s`` vehicle s) for touchdown and
        disarm; report both (console and ``self.landing``). Never raises."""
        link, d, o = self.link, self.dialect, self.opts
        assert link is not None and d is not None
        rep = self.landing
        rep.update(touchdown=False, disarmed=False, timed_out=False, timeout_s=o.land_timeout_s)
        self.say(f"landing: waiting up to {o.land_timeout_s:g} s for touchdown and disarm")
        t0 = self.vclock.now()
        deadline = self.clock.monotonic() + self._wall(o.land_timeout_s)
        entered = False  # the heartbeat may still show the old mode right after the ACK
        while True:
            link.poll(min(0.05, self._period(0.05)))
            el = self.vclock.now() - t0
            if not rep["touchdown"] and (self._on_ground() or not link.state.armed):
                rep.update(touchdown=True, touchdown_after_s=el)
                self.say(f"touchdown {el:.1f} s after LAND (altitude {self._altitude():.2f} m)")
            if not link.state.armed:
                rep.update(disarmed=True, disarmed_after_s=el)
                self.say(f"disarmed {el:.1f} s after LAND")
                break
            mode = link.state.custom_mode
            entered = entered or (mode is not None and d.same_mode(mode, land_mode))
            if (
                entered
                and mode is not None
                and not d.same_mode(mode, land_mode)
                and link.conflict is None  # a second source's heartbeats do not count here
            ):
                rep["left_land_mode"] = d.mode_name(mode)
                self.warn(
                    "land",
                    f"the vehicle left {d.mode_name(land_mode)} while landing (now "
                    f"{d.mode_name(mode)}): someone else has control; stopped waiting",
                    0.0,
                )
                break
            if self.clock.monotonic() >= deadline:
                rep["timed_out"] = True
                ls = link.state.landed_state
                self.warn(
                    "land",
                    f"no {'disarm' if rep['touchdown'] else 'touchdown'} within --land-timeout "
                    f"{o.land_timeout_s:g} s after LAND (altitude {self._altitude():.2f} m, "
                    f"landed state {LANDED_STATE_NAMES.get(ls, ls) if ls is not None else '?'}"
                    ", still armed): watch the vehicle and take over with the GCS/RC",
                    0.0,
                )
                break
        alt = self._altitude()
        rep["final_altitude_m"] = alt if math.isfinite(alt) else None

    def _disarm_if_still_on_ground(self) -> None:
        """We armed it, it never took off (error or Ctrl-C during set-up): disarm (bounded)."""
        link = self.link
        if link is None or not self._armed_by_us or not link.state.armed:
            return
        alt = self._altitude()
        if math.isfinite(alt) and alt < 0.3:
            try:
                r = link.command(
                    dl.arm_command(False),
                    timeout_s=self.opts.command_timeout_s,
                    retries=1,
                    what="disarm",
                )
                self.say(
                    "disarmed (still on the ground)"
                    if r == dl.MAV_RESULT_ACCEPTED
                    else f"disarm refused ({dl.MAV_RESULT_NAMES.get(r, r)})"
                )
            except BridgeError as exc:
                self.warn("disarm", f"could not disarm: {exc}", 0.0)

    # -- statistics / output --------------------------------------------------------------------
    def _loop_stats(self) -> dict[str, Any]:
        s = self.samples
        kinds = np.array(s["kind"], dtype=str)
        ctl = kinds == "control"
        sends = np.asarray(s["send_wall_s"], dtype=float)[ctl]
        rates = np.asarray(s["clock_rate"], dtype=float)[ctl]
        tk = np.asarray(s["t"], dtype=float)[ctl]
        dt = self.sc.dt_s
        jit: list[float] = []
        periods: list[float] = []
        for i in range(1, sends.size):
            steps = round((tk[i] - tk[i - 1]) / dt)
            if steps != 1:
                continue
            per = (sends[i] - sends[i - 1]) * rates[i]
            periods.append(per)
            jit.append(abs(per - dt))
        lat = np.asarray(s["latency_s"], dtype=float)[ctl]
        tv = np.asarray(s["vehicle_t"], dtype=float)[ctl]
        t_all = np.asarray(s["t"], dtype=float)  # control and hold samples: gaps are missed
        missed = int(
            sum(max(0, round((t_all[i] - t_all[i - 1]) / dt) - 1) for i in range(1, t_all.size))
        )
        return {
            "samples": len(kinds),
            "control_samples": int(ctl.sum()),
            "hold_samples": int((kinds == "hold").sum()),
            "missed_samples": missed,
            "period_ms": _percentiles_ms(periods),
            "period_jitter_ms": _percentiles_ms(jit),
            "telemetry_to_setpoint_ms": _percentiles_ms(lat),
            "vehicle_time_span_s": float(tv[-1] - tv[0]) if tv.size else None,
            "clock_rate": float(np.median(rates)) if rates.size else None,
        }

    def _new_recorder(self, meta: dict[str, Any]) -> StreamingRecorder:
        """The flight's log recorder, streaming to ``--log DIR`` (``<scenario>-flight.csv`` and
        a ``.journal``) as the flight goes, or to a temporary journal without ``--log``."""
        base = Path(self.opts.log_dir) / f"{self.sc.name}-flight" if self.opts.log_dir else None
        rec = StreamingRecorder(
            meta,
            journal_path=None if base is None else base.with_suffix(".journal"),
            csv_path=None if base is None else base.with_suffix(".csv"),
        )
        self._rec_partial = rec
        return rec

    def _write_outputs(self, result: FlightResult) -> None:
        o = self.opts
        rec = getattr(self, "_rec_partial", None)
        if result.log is not None and o.log_dir:
            d = Path(o.log_dir)
            d.mkdir(parents=True, exist_ok=True)
            base = d / f"{self.sc.name}-flight"
            result.files["npz"] = str(result.log.save(base.with_suffix(".npz")))
            result.files["csv"] = str(result.log.save_csv(base.with_suffix(".csv")))
            arrays: dict[str, Any] = {k: np.asarray(v) for k, v in self.samples.items()}
            np.savez_compressed(d / f"{self.sc.name}-flight-bridge.npz", **arrays)
            result.files["bridge_npz"] = str(d / f"{self.sc.name}-flight-bridge.npz")
        if isinstance(rec, StreamingRecorder):
            rec.discard_journal()  # the log is complete in memory (result.log) and on disk
        if self.link is not None and self.link.tlog is not None:
            result.files["tlog"] = str(self.link.tlog.path)
        if o.json_path:
            doc = {
                "scenario": self.sc.to_mapping(),
                "controller": self.sc.controller_mapping(),
                "metrics": result.metrics,
                "files": sorted(result.files.values()),
                "flight": result.summary(),
            }
            p = Path(o.json_path)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(json_safe(doc), indent=2) + "\n")
            result.files["json"] = str(p)

    def _build_controller(self) -> None:
        """Build the controllers before connecting: the first solve sets the QP up (tens to
        hundreds of ms), which must not happen while the vehicle waits for setpoints."""
        sc = self.sc
        self._ctrl = make_controller(sc, realtime=True)
        x0 = np.asarray(sc.x0, dtype=float)
        if hasattr(self._ctrl, "reset"):
            # exercise every code path of the loop once (lazy set-up, JIT loading), then forget
            self._ctrl.step(x0, 0.0)
            for k in (1, 2, 3):
                if isinstance(self._ctrl, RtiController):
                    self._ctrl.prepare(k * sc.dt_s)
                    self._ctrl.feedback(x0, k * sc.dt_s)
                else:
                    self._ctrl.step(x0, k * sc.dt_s)
            self._ctrl.reset()
        self._ctrl_shift_s = max(resolve_delays(sc.nmpc.dead_time, sc.controller_vehicle))
        self._lbsc = LbscController(sc.controller_vehicle, sc.reference(), sc.nmpc)
        self._lbsc.step(np.asarray(sc.x0, dtype=float), 0.0)
        self._lbsc.reset()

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

    def _run_guarded(self, guard: SignalGuard) -> FlightResult:
        rec: LogRecorder | None = None
        code, message = EXIT_OK, "flight complete"
        try:
            try:
                self._check_fence_before_arming()
                self._build_controller()
                self._connect()
                self._request_streams()
                self._wait_telemetry()
                self._wait_ready()
                self._prepare_vehicle()
                assert self.link is not None
                # the bridge's own mode and arming changes are over: the conflict watch
                # (contradicting heartbeats) counts only what happens from now on
                self.link.forget_heartbeat_states()
                rec, reason = self._control_loop()
                message = f"flight complete ({reason})"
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
            if rec is None:
                rec = getattr(self, "_rec_partial", None)
            log = rec.finish() if rec is not None and len(rec) else None
            result = FlightResult(
                code, message, log, dialect=self.dialect.name if self.dialect else None
            )
            if log is not None:
                result.metrics = compute_metrics(log)
            result.loop = self._loop_stats()
            missed = int(result.loop.get("missed_samples") or 0)
            if missed:
                total = missed + int(result.loop.get("samples") or 0)
                result.loop["missed_note"] = self._host_note()
                self._write(
                    f"[fly] WARNING: missed {missed} of {total} control samples "
                    f"({100.0 * missed / max(1, total):.0f} %): {self._host_note()}\n"
                )
            result.fence = self.fence_report
            result.landing = self.landing
            if self.link is not None:
                link_doc: dict[str, Any] = dict(self.link.stats.as_dict())
                link_doc["implausible"] = dict(self.link.implausible)
                if self.link.conflict is not None:
                    link_doc["conflict"] = self.link.conflict
                result.link = link_doc
                if self.link.stats.rx_implausible:
                    self.notice(self.link.implausible_text())
            self._write_outputs(result)
            if self.link is not None:
                self.link.close()
        if code == EXIT_OK:
            self.say(message)
        else:
            interrupted = code in {exit_code_for(s) for s in ENDING_SIGNALS}
            self._write(f"[fly] {message}\n" if interrupted else f"[fly] ERROR: {message}\n")
        return result


def fly(opts: FlyOptions, out: TextIO | None = None) -> FlightResult:
    """Run one flight (see :class:`Flight`)."""
    return Flight(opts, out).run()
