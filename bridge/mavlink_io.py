"""MAVLink link of the bridge (pymavlink): connection, heartbeat, filtering, streams, commands.

* The bridge announces itself as an onboard controller (HEARTBEAT type
  MAV_TYPE_ONBOARD_CONTROLLER, autopilot MAV_AUTOPILOT_INVALID, component
  MAV_COMP_ID_ONBOARD_COMPUTER) once per second (wall clock) while any wait or the control
  loop runs: every wait in this module goes through :meth:`Link.poll`, which also services
  the heartbeat and an optional idle hook (the PX4 setpoint stream).
* It locks onto the first *vehicle* heartbeat (an autopilot, not a GCS or companion) or on
  ``target_system`` if given; messages from any other system/component, undecodable bytes
  and (with signing on) unsigned or badly signed messages are dropped and counted.
* :class:`VehicleClock` maps the vehicle's ``time_boot_ms`` to the wall clock (offset and
  rate), so waits and staleness are measured in *vehicle* seconds and the bridge works
  against a SITL running faster than real time.
* Everything received and sent is written to a ``.tlog`` (8-byte big-endian microseconds
  + the raw MAVLink frame, the format of MAVProxy/QGroundControl telemetry logs).
* TCP links never reconnect on their own (pymavlink's ``autoreconnect`` would retry forever
  inside a read, hanging the bridge when the autopilot goes away): a closed connection sets
  :attr:`Link.down`, reads stop, a reconnect is tried at most once per ``reconnect_period_s``
  (each attempt bounded by ``connect_timeout_s``), and the caller decides when the link is lost
  (``--link-lost``).

Every wait is bounded (a wall-clock timeout), never a bare blocking read.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import socket
import struct
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import dialect as dl
from .clock import WALL_CLOCK, Clock


class BridgeError(RuntimeError):
    """A bounded wait ran out or the vehicle refused something; the message says what to do."""

    exit_code = 1


class NoHeartbeatError(BridgeError):
    exit_code = 4


class VehicleRefusedError(BridgeError):
    exit_code = 5


class LinkLostError(BridgeError):
    exit_code = 4


MSG_ID_EXTENDED_SYS_STATE = 245
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4
LANDED_STATE_NAMES = {0: "undefined", 1: "on ground", 2: "in air", 3: "taking off", 4: "landing"}


class ModeChangedError(BridgeError):
    """The vehicle left the flight mode (pilot/GCS or a failsafe): the bridge stopped commanding."""

    exit_code = 3


class HeartbeatConflictError(BridgeError):
    """Heartbeats from the vehicle's system/component contradict each other (mode or armed
    state flip back and forth): two sources claim to be the vehicle. Without signing the bridge
    cannot tell which is real: it answers with the safe action (hold, then the exit action)."""

    exit_code = 8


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


def mavutil_v2() -> Any:
    """pymavlink's ``mavutil`` with MAVLink 2 selected (needed for signing and message ids > 255).

    pymavlink picks the wire protocol from the ``MAVLINK20`` environment variable when the
    dialect module is loaded (and would switch on its own when it first sees a v2 frame,
    losing signing state); select it up front, once.
    """
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key file.

    Accepted contents: 32 raw bytes; 64 hexadecimal characters; or any other text, taken as
    a passphrase and hashed with SHA-256 (as MAVProxy's ``signing setup`` does).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise BridgeError(f"signing key {p}: cannot read it ({exc.strerror})") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if len(text) == 64:
        with contextlib.suppress(ValueError):
            return bytes.fromhex(text)
    if not text:
        raise BridgeError(f"signing key {p}: the file is empty")
    return hashlib.sha256(text.encode()).digest()


class _Quiet:
    """A write-only sink for pymavlink's console prints (``redirect_stdout``)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


class Tlog:
    """Writer of a ``.tlog``: ``>Q`` microseconds since the Unix epoch + the raw frame.

    Flushed to the operating system at least every ``flush_every_s`` (wall s, default 1) and
    always in whole records, so a crash or a kill loses at most the last second and never
    leaves half a frame behind.
    """

    def __init__(self, path: str | Path, flush_every_s: float = 1.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("wb", buffering=0)  # our own buffer: whole records only
        self._buf = bytearray()
        self.frames = 0
        self.flush_every_s = flush_every_s
        self._last_flush = time.monotonic()

    def write(self, buf: bytes | bytearray) -> None:
        if self._fh.closed:
            return
        usec = int(time.time() * 1e6) & ~3
        self._buf += struct.pack(">Q", usec) + bytes(buf)
        self.frames += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every_s or len(self._buf) >= 1 << 16:
            self.flush()

    def flush(self) -> None:
        """Hand the buffered records to the operating system."""
        self._last_flush = time.monotonic()
        if self._buf and not self._fh.closed:
            data, self._buf = bytes(self._buf), bytearray()
            self._fh.write(data)

    def close(self) -> None:
        if not self._fh.closed:
            with contextlib.suppress(OSError):
                self.flush()
            self._fh.close()


class VehicleClock:
    """The vehicle's boot clock seen from the wall clock.

    ``t_vehicle ~ t_last + rate (wall - wall_last)``.

    ``rate`` (vehicle seconds per wall second) is estimated over the last ``window_s`` of wall
    time; until two samples span ``min_span_s`` it is ``default_rate``.
    """

    def __init__(
        self, window_s: float = 2.0, min_span_s: float = 0.2, default_rate: float = 1.0
    ) -> None:
        self.window_s = window_s
        self.min_span_s = min_span_s
        self.default_rate = default_rate
        self._samples: deque[tuple[float, float]] = deque()
        self.last_vehicle_s: float | None = None
        self.last_wall_s = 0.0
        self.resets = 0

    def update(self, vehicle_s: float, wall_s: float) -> None:
        if self.last_vehicle_s is not None and vehicle_s < self.last_vehicle_s - 1.0:
            self._samples.clear()  # the vehicle rebooted (clock went back)
            self.resets += 1
            self.last_vehicle_s = None
        if self.last_vehicle_s is not None and vehicle_s < self.last_vehicle_s:
            return  # reordered / older sample: keep the newest
        self.last_vehicle_s = vehicle_s
        self.last_wall_s = wall_s
        self._samples.append((wall_s, vehicle_s))
        while len(self._samples) > 2 and self._samples[0][0] < wall_s - self.window_s:
            self._samples.popleft()

    @property
    def known(self) -> bool:
        return self.last_vehicle_s is not None

    def restart(self) -> None:
        """Forget the rate samples (e.g. after reading a backlog in one burst)."""
        self._samples.clear()

    def span_s(self) -> float:
        """Wall time covered by the samples the rate is estimated from."""
        return self._samples[-1][0] - self._samples[0][0] if len(self._samples) >= 2 else 0.0

    @property
    def rate(self) -> float:
        if len(self._samples) >= 2:
            (w0, v0), (w1, v1) = self._samples[0], self._samples[-1]
            if w1 - w0 >= self.min_span_s and v1 > v0:
                return min(max((v1 - v0) / (w1 - w0), 0.01), 1000.0)
        return self.default_rate

    def now(self, wall_s: float | None = None) -> float:
        """Predicted vehicle time now (s); 0 if the clock was never seen."""
        if self.last_vehicle_s is None:
            return 0.0
        w = time.monotonic() if wall_s is None else wall_s
        return self.last_vehicle_s + self.rate * (w - self.last_wall_s)

    def wall_duration(self, vehicle_s: float) -> float:
        """Wall seconds that ``vehicle_s`` vehicle seconds are expected to take."""
        return vehicle_s / self.rate


@dataclass
class Stamped:
    """The newest message of one type and when (wall, monotonic) it arrived."""

    msg: Any
    wall_s: float


@dataclass
class LinkStats:
    rx_accepted: int = 0
    rx_bad: int = 0
    rx_other_system: int = 0
    rx_before_lock: int = 0
    rx_unsigned_rejected: int = 0
    rx_implausible: int = 0  # telemetry rejected as implausible (Link.implausible says why)
    rx_signed_no_key: int = 0  # signed frames received while the bridge has no signing key
    heartbeat_conflicts: int = 0  # heartbeats returning to a state left < CONFLICT_WINDOW_S ago
    tx: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class VehicleState:
    """Everything the bridge has heard from the vehicle (newest of each kind)."""

    heartbeat: Stamped | None = None
    local_position: Stamped | None = None
    attitude: Stamped | None = None
    odometry: Stamped | None = None
    ekf_flags: int | None = None
    sys_status: Stamped | None = None
    landed_state: int | None = None  # EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)
    acks: dict[int, Stamped] = field(default_factory=dict)
    statustext: deque[str] = field(default_factory=lambda: deque(maxlen=20))
    heartbeats: int = 0

    @property
    def custom_mode(self) -> int | None:
        return None if self.heartbeat is None else int(self.heartbeat.msg.custom_mode)

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and bool(
            self.heartbeat.msg.base_mode & dl.MAV_MODE_FLAG_SAFETY_ARMED
        )


def _hb_state_text(state: tuple[int, bool]) -> str:
    return f"custom mode {state[0]} {'armed' if state[1] else 'disarmed'}"


def _is_signed_frame(msg: Any) -> bool:
    """A MAVLink 2 frame with the signed flag (incompat_flags bit 0)."""
    try:
        buf = msg.get_msgbuf()
        return len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)
    except Exception:
        return False


def incoming_frames(conn: Any, on_bad: Callable[[], None]) -> Iterable[Any]:
    """Decoded frames waiting on a pymavlink connection (bounded per call).

    UDP is read datagram by datagram: a MAVLink frame never spans datagrams, so bytes left
    over at a datagram's end (a truncated frame) are dropped instead of being glued to the
    next datagram's frames (pymavlink's stream parser would otherwise eat good frames), and
    a datagram without any frame does not end the read (pymavlink's ``recv_msg`` returns
    None then, which would leave the rest queued). Undecodable input calls ``on_bad``.
    """
    mavutil = mavutil_v2()
    if isinstance(conn, mavutil.mavudp):
        mav = conn.mav
        for _ in range(5_000):  # bounded: one call never spins forever on a flood
            try:
                data = conn.recv()
            except OSError:
                return
            if not data:
                return
            try:
                m = mav.parse_char(data)
                while m is not None:
                    conn.post_message(m)
                    yield m
                    m = mav.parse_char(b"")
            except Exception:  # malformed bytes must never take a link down
                on_bad()
            if mav.buf_len() > 0:
                on_bad()
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = int(getattr(mavutil.mavlink, "HEADER_LEN_V1", 6)) + 2
                mav.have_prefix_error = False
        return
    for _ in range(10_000):
        try:
            msg = conn.recv_msg()
        except Exception:
            on_bad()
            continue
        if msg is None:
            return
        yield msg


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
        self.vclock = VehicleClock()
        self.stats = LinkStats()
        self.signing = signing_key is not None
        self.tlog = Tlog(tlog) if tlog else None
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
