"""MAVLink link of the bridge (pymavlink): connection, heartbeat, filtering, streams, commands.

* The bridge announces itself as an onboard controller (HEARTBEAT type
  MAV_TYPE_ONBOARD_CONTROLLER, autopilot MAV_AUTOPILOT_INVALID, component
  MAV_COMP_ID_ONBOARD_COMPUTER) once per second (wall clock) while any wait or the control
  loop runs: every wait in this module goes through :meth:`Link.poll`, which also services
  the heartbeat and an optional idle hook (the PX4 setpoint stream).
* It locks onto the first *vehicle* heartbeat (an autopilot, not a GCS or companion) or on
  ``target_system`` if given; messages from any other system/component, undecodable bytes
  and (with signing on) unsigned or badly signed messages are dropped and counted.
* :class:`VehicleClock` maps the vehicle's ``time_boot_ms`` to the link's clock (offset and
  rate), so waits and staleness are measured in *vehicle* seconds and the bridge works
  against a SITL running faster than real time (or a lockstep test's virtual clock).
* Everything received and sent is written to a ``.tlog`` (8-byte big-endian microseconds
  + the raw MAVLink frame, the format of MAVProxy/QGroundControl telemetry logs;
  :mod:`bridge.tlogfile`).
* TCP links never reconnect on their own (pymavlink's ``autoreconnect`` would retry forever
  inside a read, hanging the bridge when the autopilot goes away): a closed connection sets
  :attr:`Link.down`, reads stop, a reconnect is tried at most once per ``reconnect_period_s``
  (each attempt bounded by ``connect_timeout_s``), and the caller decides when the link is lost
  (``--link-lost``).

Every wait is bounded (a timeout on the link's :class:`~bridge.clock.Clock`), never a bare
blocking read. The errors live in :mod:`bridge.link_errors`, the wire helpers (MAVLink 2,
signing keys, datagram-wise reading) in :mod:`bridge.wire`; both are re-exported here.
"""

from __future__ import annotations

import contextlib
import math
import socket
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from . import dialect as dl
from .clock import WALL_CLOCK, Clock
from .link_errors import (
    BridgeError,
    HeartbeatConflictError,
    LinkLostError,
    ModeChangedError,
    NoHeartbeatError,
    VehicleRefusedError,
)
from .tlogfile import Tlog
from .vehicle_clock import VehicleClock
from .vehicle_state import (
    LANDED_STATE_NAMES,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_LANDING,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_LANDED_STATE_TAKEOFF,
    MAV_LANDED_STATE_UNDEFINED,
    MSG_ID_EXTENDED_SYS_STATE,
    LinkStats,
    Stamped,
    VehicleState,
)
from .wire import _is_signed_frame, _Quiet, incoming_frames, load_signing_key, mavutil_v2

__all__ = [
    "LANDED_STATE_NAMES",
    "MAV_LANDED_STATE_IN_AIR",
    "MAV_LANDED_STATE_LANDING",
    "MAV_LANDED_STATE_ON_GROUND",
    "MAV_LANDED_STATE_TAKEOFF",
    "MAV_LANDED_STATE_UNDEFINED",
    "MSG_ID_EXTENDED_SYS_STATE",
    "BridgeError",
    "HeartbeatConflictError",
    "Link",
    "LinkLostError",
    "LinkStats",
    "ModeChangedError",
    "NoHeartbeatError",
    "Stamped",
    "Tlog",
    "VehicleClock",
    "VehicleRefusedError",
    "VehicleState",
    "incoming_frames",
    "load_signing_key",
    "mavutil_v2",
]


#: heartbeats that return to a (mode, armed) state left less than this long ago (vehicle s)
#: are a conflict: one vehicle changes mode, two sources under one id alternate
CONFLICT_WINDOW_S = 3.0
#: plausibility bounds of telemetry (local frame): beyond them a message is rejected, counted
#: (LinkStats.rx_implausible, Link.implausible) and named in the flight's messages
MAX_POSITION_M = 1.0e5
MAX_SPEED_M_S = 200.0
MAX_ANGLE_RAD = 7.0
MAX_RATE_RAD_S = 50.0
#: a telemetry time more than this far from the vehicle clock's prediction (vehicle s, at least;
#: see Link._time_plausible) is rejected unless this many consecutive messages confirm it
MAX_CLOCK_JUMP_S = 5.0
CLOCK_JUMP_CONFIRM = 25


def _hb_state_text(state: tuple[int, bool]) -> str:
    return f"custom mode {state[0]} {'armed' if state[1] else 'disarmed'}"


class Link:
    """A filtered, logged, optionally signed MAVLink connection to one vehicle.

    Args:
        url: pymavlink connection string (``udpin:127.0.0.1:14550``, ``udpout:...``,
            ``tcp:host:port``, a serial device ``/dev/ttyACM0`` with ``baud``).
        source_system, source_component: our ids (default 1 / 191, the companion-computer
            convention: the vehicle's system id, MAV_COMP_ID_ONBOARD_COMPUTER).
        target_system: the vehicle's system id; ``None`` locks onto the first vehicle heartbeat.
        signing_key: 32-byte MAVLink 2 signing key; when given, outgoing frames are signed
            and every unsigned or badly signed incoming frame is rejected.
        tlog: path of a ``.tlog`` to record all traffic to, or None.
        heartbeat_period_s: our heartbeat period (wall clock).
        reconnect_period_s: TCP only: after the peer closed the connection, try to connect
            again at most this often (wall s); each attempt waits at most ``connect_timeout_s``.
    """

    def __init__(
        self,
        url: str,
        *,
        source_system: int = 1,
        source_component: int = dl.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int | None = None,
        target_component: int | None = None,
        signing_key: bytes | None = None,
        tlog: str | Path | None = None,
        heartbeat_period_s: float = 1.0,
        baud: int = 115200,
        clock: Clock = WALL_CLOCK,
        reconnect_period_s: float = 1.0,
        connect_timeout_s: float = 0.2,
    ) -> None:
        mavutil = mavutil_v2()
        self.url = url
        try:
            with contextlib.redirect_stdout(_Quiet()):  # pymavlink prints its retries
                self.conn = mavutil.mavlink_connection(
                    url,
                    baud=baud,
                    source_system=source_system,
                    source_component=source_component,
                    autoreconnect=False,
                )
        except (OSError, ValueError) as exc:
            raise BridgeError(f"cannot open MAVLink connection {url!r}: {exc}") from None
        self.down: str | None = None  # why the connection is down (TCP closed), else None
        self.reconnects = 0
        self.reconnect_period_s = reconnect_period_s
        self.connect_timeout_s = connect_timeout_s
        self._last_reconnect = -1e9
        if isinstance(self.conn, mavutil.mavtcp):
            # replace pymavlink's print-and-reconnect handlers (see the module docstring)
            self.conn.handle_eof = lambda: self._mark_down("the vehicle closed the TCP connection")
            self.conn.handle_disconnect = lambda: self._mark_down("the TCP connection was reset")
        self.mav = self.conn.mav
        self.target_system = target_system
        self.target_component = target_component
        self.state = VehicleState()
        self.vclock = VehicleClock(clock=clock)
        self.stats = LinkStats()
        self.signing = signing_key is not None
        self.tlog = Tlog(tlog, clock=clock) if tlog else None
        self.heartbeat_period_s = heartbeat_period_s
        self.clock = clock
        self._clock = clock.monotonic
        self._last_hb = -1e9
        self.idle_hook: Callable[[], None] | None = None
        self.listeners: list[Callable[[Any], None]] = []
        #: why telemetry was rejected as implausible: reason -> count
        self.implausible: dict[str, int] = {}
        #: the first heartbeat conflict seen (text), or None (see HeartbeatConflictError)
        self.conflict: str | None = None
        #: the (custom_mode, armed) states the conflicting heartbeats alternate between
        self.conflict_states: tuple[tuple[int, bool], ...] = ()
        self._hb_states: deque[tuple[float, tuple[int, bool]]] = deque()
        self._clock_jumps = 0
        if signing_key is not None:
            if len(signing_key) != 32:
                raise BridgeError("signing key must be 32 bytes")
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        if self.tlog is not None:
            self.mav.set_send_callback(self._on_send)
        else:
            self.mav.set_send_callback(self._count_send)
        # a lockstep test clock (bridge.lockstep) counts this link's datagrams for its handshake
        register = getattr(clock, "register_link", None)
        if callable(register):
            register(self)

    # -- plumbing ------------------------------------------------------------------------------
    def _mark_down(self, why: str) -> None:
        if self.down is None:
            self.down = why

    def try_reconnect(self) -> bool:
        """TCP link down: one bounded connection attempt (rate-limited); True if it is up."""
        if self.down is None:
            return True
        now = self._clock()
        if now - self._last_reconnect < self.reconnect_period_s:
            return False
        self._last_reconnect = now
        conn = self.conn
        addr = getattr(conn, "destination_addr", None)
        if addr is None:
            return False
        try:
            sock = socket.create_connection(addr, timeout=self.connect_timeout_s)
        except OSError:
            return False
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with contextlib.suppress(OSError):
            conn.port.close()
        conn.port = sock
        conn.fd = sock.fileno()
        self.down = None
        self.reconnects += 1
        return True

    @property
    def local_port(self) -> int | None:
        """The local UDP/TCP port (e.g. of ``udpin:127.0.0.1:0``), if any."""
        sock = getattr(self.conn, "port", None)
        try:
            return int(sock.getsockname()[1]) if sock is not None else None
        except (OSError, AttributeError, TypeError):
            return None

    def _on_send(self, msg: Any, *_: Any) -> None:
        self.stats.tx += 1
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())

    def _count_send(self, msg: Any, *_: Any) -> None:
        self.stats.tx += 1

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()
        if self.tlog is not None:
            self.tlog.close()

    def _fd(self) -> int | None:
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    # -- receiving -----------------------------------------------------------------------------
    def _accept(self, msg: Any) -> bool:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason.lower():
                self.stats.rx_unsigned_rejected += 1
            else:
                self.stats.rx_bad += 1
            return False
        if self.signing and not getattr(msg, "_signed", False):
            self.stats.rx_unsigned_rejected += 1  # belt and braces: pymavlink already rejects
            return False
        if not self.signing and _is_signed_frame(msg):
            self.stats.rx_signed_no_key += 1  # accepted, but the vehicle will ignore us
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self.target_system is None:
            if mtype == "HEARTBEAT" and dl.is_vehicle_heartbeat(msg.type, msg.autopilot):
                self.target_system, self.target_component = src, comp
            else:
                self.stats.rx_before_lock += 1
                return False
        if src != self.target_system or (
            self.target_component is not None and comp != self.target_component
        ):
            self.stats.rx_other_system += 1
            return False
        if self.target_component is None:
            if mtype == "HEARTBEAT" and dl.is_vehicle_heartbeat(msg.type, msg.autopilot):
                self.target_component = comp
            elif mtype != "COMMAND_ACK":
                return False
        return True

    def implausible_text(self) -> str:
        """'N telemetry message(s) rejected as implausible (reason x n, ...)' or ''."""
        if not self.stats.rx_implausible:
            return ""
        top = sorted(self.implausible.items(), key=lambda kv: -kv[1])[:3]
        return (
            f"{self.stats.rx_implausible} telemetry message(s) rejected as implausible ("
            + "; ".join(f"{why} x{n}" for why, n in top)
            + "): a second source (spoofing, or a bridge/GCS misconfigured with the vehicle's "
            "system id) or a broken estimator; MAVLink 2 signing (--signing-key) keeps spoofers "
            "out"
        )

    def _reject(self, why: str) -> bool:
        self.stats.rx_implausible += 1
        self.implausible[why] = self.implausible.get(why, 0) + 1
        return False

    def _time_plausible(self, mtype: str, vehicle_s: float, now: float) -> bool:
        """A telemetry time close enough to the vehicle clock's prediction (or confirmed by
        :data:`CLOCK_JUMP_CONFIRM` consecutive messages: a real jump, e.g. a reboot)."""
        vc = self.vclock
        if not vc.known or vc.span_s() < vc.min_span_s:
            return True
        off = vehicle_s - vc.now(now)
        tol = max(MAX_CLOCK_JUMP_S, 2.0 * vc.rate * max(0.0, now - vc.last_wall_s))
        if abs(off) <= tol:
            self._clock_jumps = 0
            return True
        self._clock_jumps += 1
        if self._clock_jumps >= CLOCK_JUMP_CONFIRM:
            self._clock_jumps = 0
            return True
        return self._reject(f"{mtype} time {vehicle_s:.1f} s is {off:+.1f} s off the vehicle clock")

    def _plausible(self, msg: Any, mtype: str, now: float) -> bool:
        """Telemetry within physical bounds and on the vehicle's clock (else counted)."""

        def bad(values: Iterable[float], limit: float, what: str) -> str | None:
            """Why, ``what`` formatted with the first value not finite or beyond ``limit``."""
            for v in values:
                f = float(v)
                if not math.isfinite(f) or abs(f) > limit:
                    return f"{mtype} " + what.format(f)
            return None

        if mtype == "LOCAL_POSITION_NED" or mtype == "ODOMETRY":
            why = bad((msg.x, msg.y, msg.z), MAX_POSITION_M, "position {:g} m") or bad(
                (msg.vx, msg.vy, msg.vz), MAX_SPEED_M_S, "velocity {:g} m/s"
            )
            if why is None and mtype == "ODOMETRY":
                why = bad(tuple(msg.q) + (msg.yawspeed,), MAX_RATE_RAD_S, "attitude/rate {:g}")
            if why is not None:
                return self._reject(why)
            if mtype == "ODOMETRY":
                return self._time_plausible(mtype, msg.time_usec * 1e-6, now)
            return self._time_plausible(mtype, msg.time_boot_ms * 1e-3, now)
        if mtype == "ATTITUDE":
            why = bad((msg.roll, msg.pitch, msg.yaw), MAX_ANGLE_RAD, "angle {:g} rad") or bad(
                (msg.rollspeed, msg.pitchspeed, msg.yawspeed), MAX_RATE_RAD_S, "rate {:g} rad/s"
            )
            if why is not None:
                return self._reject(why)
            return self._time_plausible(mtype, msg.time_boot_ms * 1e-3, now)
        return True

    def forget_heartbeat_states(self) -> None:
        """Start the conflict watch afresh (e.g. once arming and the flight mode, which the
        bridge itself changed, are done: only changes from then on count)."""
        self._hb_states.clear()

    def _note_heartbeat(self, msg: Any, now: float) -> None:
        """Watch for two sources under the vehicle's id: a (mode, armed) state that comes back
        less than CONFLICT_WINDOW_S (vehicle s) after it was left."""
        state = (int(msg.custom_mode), bool(msg.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED))
        t = now  # wall clock (one time base for the whole history); the window in vehicle s
        window_wall_s = CONFLICT_WINDOW_S / (self.vclock.rate if self.vclock.known else 1.0)
        hist = self._hb_states
        while hist and hist[0][0] < t - window_wall_s:
            hist.popleft()
        if hist and hist[-1][1] != state and any(s == state for _, s in hist):
            self.stats.heartbeat_conflicts += 1
            if self.conflict is None:
                others = sorted({s for _, s in hist if s != state})
                self.conflict_states = (state, *others)
                self.conflict = (
                    f"heartbeats of system {msg.get_srcSystem()} component "
                    f"{msg.get_srcComponent()} alternate between {_hb_state_text(state)} and "
                    + " / ".join(_hb_state_text(s) for s in others)
                    + f" within {CONFLICT_WINDOW_S:g} s"
                )
        hist.append((t, state))

    def _update(self, msg: Any, now: float) -> None:
        st = self.state
        mtype = msg.get_type()
        if mtype in ("LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY") and not self._plausible(
            msg, mtype, now
        ):
            return
        if mtype == "HEARTBEAT":
            if dl.is_vehicle_heartbeat(msg.type, msg.autopilot):
                self._note_heartbeat(msg, now)
                st.heartbeat = Stamped(msg, now)
                st.heartbeats += 1
        elif mtype == "LOCAL_POSITION_NED":
            st.local_position = Stamped(msg, now)
            self.vclock.update(msg.time_boot_ms * 1e-3, now)
        elif mtype == "ATTITUDE":
            st.attitude = Stamped(msg, now)
            self.vclock.update(msg.time_boot_ms * 1e-3, now)
        elif mtype == "ODOMETRY":
            st.odometry = Stamped(msg, now)
            self.vclock.update(msg.time_usec * 1e-6, now)
        elif mtype == "EKF_STATUS_REPORT":
            st.ekf_flags = int(msg.flags)
        elif mtype == "SYS_STATUS":
            st.sys_status = Stamped(msg, now)
        elif mtype == "EXTENDED_SYS_STATE":
            st.landed_state = int(msg.landed_state)
        elif mtype == "COMMAND_ACK":
            st.acks[int(msg.command)] = Stamped(msg, now)
        elif mtype == "STATUSTEXT":
            text = (
                msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
            )
            st.statustext.append(text.rstrip("\x00"))

    def _incoming(self) -> Iterable[Any]:
        def bad() -> None:
            self.stats.rx_bad += 1

        if self.down is not None and not self.try_reconnect():
            return ()
        return incoming_frames(self.conn, bad)

    def _read_available(self, now: float) -> list[Any]:
        out: list[Any] = []
        for msg in self._incoming():
            if self.tlog is not None and msg.get_type() != "BAD_DATA":
                with contextlib.suppress(Exception):
                    self.tlog.write(msg.get_msgbuf())
            if not self._accept(msg):
                continue
            self.stats.rx_accepted += 1
            self._update(msg, now)
            for fn in self.listeners:
                fn(msg)
            out.append(msg)
        return out

    def service(self) -> None:
        """Send our heartbeat if it is due and run the idle hook."""
        now = self._clock()
        if now - self._last_hb >= self.heartbeat_period_s:
            self.send_heartbeat()
            self._last_hb = now
        if self.idle_hook is not None:
            self.idle_hook()

    def poll(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` (wall) for data; return the accepted messages (maybe none)."""
        self.service()
        fd = self._fd() if self.down is None else None  # a closed socket is always readable
        timeout_s = max(0.0, timeout_s)
        self.clock.wait_readable(fd, timeout_s)
        return self._read_available(self._clock())

    def wait_for(
        self, predicate: Callable[[], bool], timeout_s: float, *, slice_s: float = 0.02
    ) -> bool:
        """Poll until ``predicate()`` holds or ``timeout_s`` (wall) passes; True if it held."""
        deadline = self._clock() + timeout_s
        while True:
            if predicate():
                return True
            left = deadline - self._clock()
            if left <= 0:
                return bool(predicate())
            self.poll(min(slice_s, left))

    # -- sending -------------------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(
            dl.MAV_TYPE_ONBOARD_CONTROLLER, dl.MAV_AUTOPILOT_INVALID, 0, 0, dl.MAV_STATE_ACTIVE
        )

    @property
    def tsys(self) -> int:
        return self.target_system if self.target_system is not None else 1

    @property
    def tcomp(self) -> int:
        return self.target_component if self.target_component is not None else 1

    def wait_heartbeat(self, timeout_s: float) -> Any:
        """Wait for the vehicle's heartbeat; raise :class:`NoHeartbeatError` after ``timeout_s``."""
        if not self.wait_for(lambda: self.state.heartbeat is not None, timeout_s):
            seen = (
                f"; {self.stats.rx_other_system} message(s) from other systems and "
                f"{self.stats.rx_bad + self.stats.rx_unsigned_rejected} undecodable/unsigned "
                "frame(s) were ignored"
                if self.stats.rx_other_system
                or self.stats.rx_bad
                or self.stats.rx_unsigned_rejected
                else "; nothing was received"
            )
            raise NoHeartbeatError(
                f"no vehicle HEARTBEAT on {self.url} within {timeout_s:.1f} s{seen}. Check the "
                "connection string (udpin: listens, udpout: sends first), that the autopilot/stub "
                "is running, the system id, and the signing key if signing is on."
            )
        assert self.state.heartbeat is not None
        return self.state.heartbeat.msg

    def command(
        self, cmd: dl.Command, *, timeout_s: float = 1.0, retries: int = 3, what: str = ""
    ) -> int:
        """Send a COMMAND_LONG and wait (bounded) for its COMMAND_ACK; return MAV_RESULT.

        Re-sends with an increasing ``confirmation`` up to ``retries`` times. Raises
        :class:`BridgeError` when no ACK came at all.
        """
        first_sent = self._clock()

        def acked() -> bool:
            a = self.state.acks.get(cmd.command)
            return (
                a is not None
                and a.wall_s >= first_sent
                and int(a.msg.result) != dl.MAV_RESULT_IN_PROGRESS
            )

        for attempt in range(retries + 1):
            if self.down is not None and not self.try_reconnect():
                raise BridgeError(f"cannot send {what or cmd}: {self.down}")
            self.mav.command_long_send(self.tsys, self.tcomp, cmd.command, attempt, *cmd.params)
            if self.wait_for(acked, timeout_s):
                return int(self.state.acks[cmd.command].msg.result)
        raise BridgeError(
            f"no COMMAND_ACK for {what or cmd} after {retries + 1} attempts "
            f"({timeout_s:.1f} s each)" + self.signing_hint()
        )

    def signing_hint(self) -> str:
        """'; signed frames are arriving and the bridge has no key ...' when that is the case."""
        if self.signing or not self.stats.rx_signed_no_key:
            return ""
        return (
            f"; signed MAVLink 2 frames are arriving ({self.stats.rx_signed_no_key}) and the "
            "bridge has no signing key: the vehicle ignores unsigned commands; give its key "
            "with --signing-key FILE"
        )

    def request_message_interval(
        self, message_id: int, rate_hz: float, *, timeout_s: float = 0.5
    ) -> int | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL; returns MAV_RESULT or None when nothing answered."""
        try:
            return self.command(
                dl.message_interval_command(message_id, rate_hz),
                timeout_s=timeout_s,
                retries=1,
                what=f"SET_MESSAGE_INTERVAL({message_id})",
            )
        except BridgeError:
            return None

    def request_data_stream(self, stream_id: int, rate_hz: float) -> None:
        """Legacy REQUEST_DATA_STREAM (ArduPilot; deprecated in MAVLink but still honoured)."""
        self.mav.request_data_stream_send(
            self.tsys, self.tcomp, stream_id, max(1, round(rate_hz)), 1
        )

    def request_streams(
        self,
        streams: Iterable[tuple[int, float]],
        legacy: Iterable[tuple[int, float]] = (),
        *,
        use_legacy: bool = False,
    ) -> dict[int, int | None]:
        """Ask for each ``(message_id, rate_hz)``; if any is not ACCEPTED, also send the legacy
        REQUEST_DATA_STREAM groups ``legacy``. Returns the result per message id."""
        results = {mid: self.request_message_interval(mid, hz) for mid, hz in streams}
        if use_legacy or any(r != dl.MAV_RESULT_ACCEPTED for r in results.values()):
            for sid, hz in legacy:
                self.request_data_stream(sid, hz)
        return results
