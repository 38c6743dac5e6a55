"""Per-autopilot procedures: request the streams, wait for telemetry and readiness, arm and
take off. Each :class:`~bridge.dialect.Dialect` owns one (``dialect.procedures``), so the
flight calls them without asking which autopilot it flies.

ArduPilot (:class:`ArduPilotProcedures`)
    streams by SET_MESSAGE_INTERVAL with the legacy REQUEST_DATA_STREAM groups as fallback;
    waits for EKF_STATUS_REPORT to show an absolute horizontal position; GUIDED, arm,
    MAV_CMD_NAV_TAKEOFF to the take-off altitude, wait for it.
PX4 (:class:`Px4Procedures`)
    streams by SET_MESSAGE_INTERVAL only; zero-velocity setpoints streamed for 1.2 s (OFFBOARD
    needs a stream > 2 Hz), arm, OFFBOARD, climb with velocity setpoints; the setpoint stream is
    kept alive whenever the flight waits.

Every wait is bounded (vehicle seconds converted by the session's vehicle clock).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from bridge import mavdefs as md
from bridge.link_errors import BridgeError, VehicleRefusedError
from bridge.telemetry import telemetry_names

if TYPE_CHECKING:
    from bridge.session import Session

CLIMB_REPORT_EVERY_S = 2.0  # clock s between progress lines while taking off / climbing
StreamList = list[tuple[int, float]]


class Procedures:
    """What both autopilots do alike; the subclasses add their own steps."""

    #: the legacy REQUEST_DATA_STREAM groups are understood (ArduPilot)
    legacy_streams = False
    #: wait for EKF_STATUS_REPORT before the flight mode (ArduPilot)
    needs_ekf_report = False

    # -- streams -------------------------------------------------------------------------------
    def streams(self, telemetry: str, hz: float) -> tuple[StreamList, StreamList]:
        """(message id, rate Hz) to request, and the legacy (stream group, rate Hz)."""
        if telemetry == "odometry":
            wanted: StreamList = [(md.MSG_ID_ODOMETRY, hz)]
            legacy: StreamList = []
        else:
            wanted = [(md.MSG_ID_LOCAL_POSITION_NED, hz), (md.MSG_ID_ATTITUDE, hz)]
            legacy = [(md.MAV_DATA_STREAM_POSITION, hz), (md.MAV_DATA_STREAM_EXTRA1, hz)]
        if self.needs_ekf_report:
            wanted.append((md.MSG_ID_EKF_STATUS_REPORT, 2.0))
            legacy.append((md.MAV_DATA_STREAM_EXTRA3, 2.0))
        wanted.append((md.MSG_ID_SYS_STATUS, 1.0))
        legacy.append((md.MAV_DATA_STREAM_EXTENDED_STATUS, 1.0))
        return wanted, legacy if self.legacy_streams else []

    def request_streams(self, s: Session) -> None:
        """Request the telemetry (waiting for each ACK) and, unacknowledged, EXTENDED_SYS_STATE."""
        link, o = s.link, s.opts
        wanted, legacy = self.streams(o.telemetry, o.telemetry_hz)
        res = link.request_streams(wanted, legacy)
        bad = {mid: r for mid, r in res.items() if r != md.MAV_RESULT_ACCEPTED}
        if bad:
            names = ", ".join(
                f"{mid}: {'no answer' if r is None else md.MAV_RESULT_NAMES.get(r, r)}"
                for mid, r in bad.items()
            )
            s.console.say(
                f"SET_MESSAGE_INTERVAL not accepted for {names}"
                + ("; sent REQUEST_DATA_STREAM instead" if self.legacy_streams else "")
            )
        # landed state for the end of the flight (touchdown); not waited for, optional
        c = md.message_interval_command(md.MSG_ID_EXTENDED_SYS_STATE, 2.0)
        link.mav.command_long_send(link.tsys, link.tcomp, c.command, 0, *c.params)
        s.last_stream_request = s.clock.monotonic()

    def request_streams_quick(self, s: Session) -> None:
        """Re-request the telemetry without waiting for ACKs (while holding)."""
        link, o = s.link, s.opts
        mids = (
            [md.MSG_ID_ODOMETRY]
            if o.telemetry == "odometry"
            else [md.MSG_ID_LOCAL_POSITION_NED, md.MSG_ID_ATTITUDE]
        )
        for mid in mids:
            c = md.message_interval_command(mid, o.telemetry_hz)
            link.mav.command_long_send(link.tsys, link.tcomp, c.command, 0, *c.params)
        if self.legacy_streams:
            link.request_data_stream(md.MAV_DATA_STREAM_POSITION, o.telemetry_hz)
            link.request_data_stream(md.MAV_DATA_STREAM_EXTRA1, o.telemetry_hz)
        s.last_stream_request = s.clock.monotonic()

    def wait_telemetry(self, s: Session) -> None:
        """Wait for the first complete sample within ``--ready-timeout`` (clock s: no vehicle
        clock without telemetry), then learn the vehicle clock's rate.

        Every ``stream_timeout_s``: re-request the streams (legacy groups too) and say what is
        still missing and why (ArduPilot sends no LOCAL_POSITION_NED until its EKF origin is
        set, ~20 s after boot)."""
        o, link, clock = s.opts, s.link, s.clock
        t0 = clock.monotonic()
        deadline = t0 + o.ready_timeout_s
        last_request = t0
        while not (s.check_stop() or s.sample_time() is not None):
            now = clock.monotonic()
            if now >= deadline:
                missing, why, refused = self.telemetry_missing(s)
                exc = VehicleRefusedError if refused else BridgeError
                raise exc(
                    f"no {missing} within --ready-timeout {o.ready_timeout_s:g} s after "
                    f"requesting it: {why}"
                )
            if now - last_request >= o.stream_timeout_s:
                s.request_streams_quick()
                last_request = now
                missing, why, _ = self.telemetry_missing(s)
                s.console.say(
                    f"still waiting for {missing} ({now - t0:.0f} s of --ready-timeout "
                    f"{o.ready_timeout_s:g} s): {why}"
                )
            link.poll(min(0.05, max(0.0, deadline - now)))
        # learn the clock rate before any vehicle-time wait; forget the backlog read in a burst
        vc = s.vclock
        link.poll(0.0)
        vc.restart()
        link.wait_for(lambda: s.check_stop() or vc.span_s() > 0.3, 1.5)
        s.console.say(f"telemetry flowing; vehicle clock runs x{vc.rate:.2f} real time")

    def no_position_hint(self) -> str:
        """Why ATTITUDE may arrive without a local position."""
        return "the vehicle has no local position estimate yet"

    def telemetry_missing(self, s: Session) -> tuple[str, str, bool]:
        """(missing messages, why they may be missing, vehicle-not-ready?) while waiting."""
        link, o = s.link, s.opts
        st = link.state
        if link.stats.rx_signed_no_key and not link.signing:
            return (
                telemetry_names(o.telemetry),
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
            ekf = (
                f"; EKF_STATUS_REPORT flags 0x{st.ekf_flags:04x}"
                if st.ekf_flags is not None
                else ""
            )
            why = "ATTITUDE arrives but no local position: " + self.no_position_hint() + ekf
            return text, why, True
        if missing == ["ATTITUDE"]:
            return text, "the vehicle sends local position but not ATTITUDE (stream rates)", False
        return (
            text,
            "nothing but heartbeats arrives: the vehicle does not stream them (check the "
            "stream-rate parameters SRx_ / MAV_x_MODE, or whether another link took them)",
            False,
        )

    # -- readiness, arming, take-off -----------------------------------------------------------
    def wait_ready(self, s: Session) -> None:
        """Wait until the vehicle can enter the flight mode (nothing to wait for by default)."""

    def resume(self, s: Session) -> None:
        """Already flying in the flight mode: take over without arming or taking off."""

    def take_off(self, s: Session, alt: float) -> None:
        """Enter the flight mode, arm and climb to ``alt`` m above the local origin."""
        raise NotImplementedError

    def wait_altitude(self, s: Session, alt: float, climb: bool) -> None:
        """Wait (``takeoff_timeout_s`` vehicle s) until the vehicle settles at ``alt`` m for
        0.5 vehicle s; ``climb``: send the vertical-velocity setpoints of the climb meanwhile."""
        o, clock = s.opts, s.clock
        tol = max(0.1, 0.05 * alt)
        t_start = clock.monotonic()
        deadline = t_start + s.wall(o.takeoff_timeout_s)
        settled_since: float | None = None
        next_report = t_start + CLIMB_REPORT_EVERY_S
        while True:
            s.check_stop()
            s.watch_mode("take-off")
            x = s.local_state()
            if x is not None and clock.monotonic() >= next_report:  # progress, rate-limited
                next_report = clock.monotonic() + CLIMB_REPORT_EVERY_S
                s.console.say(
                    f"{'climbing' if climb else 'taking off'}: {float(x[0][2]):.2f} m of {alt:g} m"
                    f", vertical speed {float(x[0][6]):+.2f} m/s, "
                    f"{clock.monotonic() - t_start:.0f} s (of at most "
                    f"{o.takeoff_timeout_s:g} s vehicle time)"
                )
            if x is not None and abs(float(x[0][2]) - alt) < tol and abs(float(x[0][6])) < 0.1:
                settled_since = x[1] if settled_since is None else settled_since
                if x[1] - settled_since >= 0.5:  # settled for 0.5 s of vehicle time
                    return
            else:
                settled_since = None
            if clock.monotonic() >= deadline:
                raise VehicleRefusedError(
                    f"take-off did not reach {alt:g} m within "
                    f"{o.takeoff_timeout_s:g} s (altitude {s.altitude():.2f} m)"
                )
            if climb and x is not None:
                w = max(-1.0, min(1.0, 1.2 * (alt - float(x[0][2]))))
                if s.hold_due():
                    s.send_command(np.array([0.0, 0.0, w, 0.0]), float(x[0][3]))
            s.poll_briefly()


class ArduPilotProcedures(Procedures):
    """ArduCopter: legacy streams as fallback, EKF wait, GUIDED, arm, NAV_TAKEOFF."""

    legacy_streams = True
    needs_ekf_report = True

    def no_position_hint(self) -> str:
        return (
            "ArduPilot sends LOCAL_POSITION_NED only once its EKF origin is set "
            "(GPS fix; about 20 s after boot)"
        )

    def wait_ready(self, s: Session) -> None:
        s.console.say(
            "waiting for the EKF to report an absolute horizontal position (EKF_STATUS_REPORT)"
        )
        st = s.link.state
        s.wait(
            lambda: st.ekf_flags is not None and md.ekf_can_fly(st.ekf_flags),
            s.opts.ready_timeout_s,
            "EKF_STATUS_REPORT with EKF_POS_HORIZ_ABS set and "
            "EKF_CONST_POS_MODE clear (GPS lock / EKF origin)",
            VehicleRefusedError,
        )

    def take_off(self, s: Session, alt: float) -> None:
        o = s.opts
        r = s.set_mode(s.dialect.flight_mode, o.ready_timeout_s)
        if r != md.MAV_RESULT_ACCEPTED:
            raise s.refused("GUIDED", r, "GUIDED needs a position estimate (GPS/EKF origin)")
        s.confirm(s.in_flight_mode, "the heartbeat to report GUIDED")
        s.console.say("GUIDED")
        s.arm()
        r = s.link.command(
            md.takeoff_command(alt), timeout_s=o.command_timeout_s, what="NAV_TAKEOFF"
        )
        if r != md.MAV_RESULT_ACCEPTED:
            raise s.refused("take-off", r)
        s.console.say(f"taking off to {alt:g} m")
        s.commanding = True
        self.wait_altitude(s, alt, climb=False)


class Px4Procedures(Procedures):
    """PX4: setpoint stream first, arm, OFFBOARD, climb by velocity setpoints."""

    #: vehicle s of zero-velocity setpoints before OFFBOARD (PX4 wants ~1 s of them)
    warm_up_s = 1.2

    def resume(self, s: Session) -> None:
        s.start_keepalive()

    def take_off(self, s: Session, alt: float) -> None:
        link = s.link
        s.start_keepalive()
        s.console.say("streaming zero-velocity setpoints before OFFBOARD")
        t_start = s.vnow()
        s.wait(lambda: s.vnow() - t_start >= self.warm_up_s, 5.0, "the setpoint stream warm-up")
        s.arm()
        r = s.set_mode(s.dialect.flight_mode, 2.0)
        if r != md.MAV_RESULT_ACCEPTED:
            raise s.refused(
                "OFFBOARD",
                r,
                "PX4 accepts OFFBOARD only while a setpoint stream "
                "(> 2 Hz) is arriving and a position estimate is valid",
            )
        s.confirm(s.in_flight_mode, "the heartbeat to report OFFBOARD")
        s.console.say(f"OFFBOARD; climbing to {alt:g} m with velocity setpoints")
        link.idle_hook = None  # the climb sends its own setpoints
        self.wait_altitude(s, alt, climb=True)
        link.idle_hook = s.keepalive


ARDUPILOT_PROCEDURES = ArduPilotProcedures()
PX4_PROCEDURES = Px4Procedures()
