"""A SITL-like plant stub: the simulator's plant behind a MAVLink interface.

**This is a test double of an autopilot, not an autopilot.** It imitates, for everything
the bridge uses, how ArduCopter (GUIDED) or PX4 (OFFBOARD) answer a velocity-setpoint client
(see ``shared/notes/ardupilot.md`` and the dialect notes in :mod:`bridge.dialect`), and flies
the SPEC section 1 model (``sim.plant.Plant``: gain error, gusts, noise, response delay):

* HEARTBEAT (1 Hz of simulated time) with base mode, custom mode and the armed flag;
  SYS_STATUS; LOCAL_POSITION_NED and ATTITUDE (and ODOMETRY on request) whose
  ``time_boot_ms`` is the simulated clock; EKF_STATUS_REPORT (ArduPilot dialect);
* COMMAND_LONG: arm/disarm, NAV_TAKEOFF, NAV_LAND, DO_SET_MODE, SET_MESSAGE_INTERVAL, each
  answered with COMMAND_ACK; the SET_MODE message; REQUEST_DATA_STREAM (ArduPilot);
* SET_POSITION_TARGET_LOCAL_NED velocity (+ yaw-rate) setpoints, honouring ``type_mask`` and
  the frame (LOCAL_NED, BODY_NED, BODY_OFFSET_NED; ArduPilot stops the vehicle on other frames,
  PX4 ignores them); setpoints with position or acceleration only are ignored (not modelled).

Dialect rules:

``ardupilot``
    streams are off until requested (SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM); GUIDED and
    arming are refused until the simulated EKF is ready (``ready_after_s``; EKF_STATUS_REPORT
    then shows EKF_POS_HORIZ_ABS and clears EKF_CONST_POS_MODE); velocity setpoints act only in
    GUIDED, armed, after a completed NAV_TAKEOFF; ``guided_timeout_s`` (GUID_TIMEOUT, 3 s)
    without a setpoint stops the vehicle.
``px4``
    LOCAL_POSITION_NED and ATTITUDE stream by default; OFFBOARD is refused unless setpoints
    have been streaming for ``offboard_stream_min_s`` without a gap longer than
    ``offboard_loss_s``; in OFFBOARD a gap longer than ``offboard_loss_s`` triggers the
    offboard-loss failsafe (switch to AUTO.LOITER, i.e. Hold). Arming in OFFBOARD is allowed.

Simplifications (documented, deliberate): no attitude dynamics (the plant is the
velocity-level model), the vehicle is level, LOITER/BRAKE/Hold command zero velocity,
takeoff and landing are a vertical velocity ramp at ``takeoff_speed_m_s`` /
``land_speed_m_s``, the ground is z = 0.

Time: the stub advances its clock in ``physics_dt_s`` ticks, paced against the wall clock
at ``speedup`` (1 = real time), drift-free. Like ArduPilot SITL it never waits for the
client. In-process use: :class:`PlantStub` with :meth:`PlantStub.start` /
:meth:`PlantStub.stop` (a thread); command line: ``rti-nmpc plant`` (:mod:`bridge.plant_cli`).
The settings are :mod:`bridge.stub_config`, the command answers :mod:`bridge.stub_commands`,
the heartbeat and telemetry :mod:`bridge.stub_telemetry`.
Lockstep (the tests): no thread; :class:`bridge.lockstep.LockstepClock` calls
:meth:`PlantStub.receive` and :meth:`PlantStub.step` from the flight's waits, one tick at a
time on a virtual clock shared with the flight (``speedup`` is then unused).
"""

from __future__ import annotations

import contextlib
import math
import select
import sys
import threading
import time
from collections import deque
from dataclasses import replace
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from . import dialect as dl
from . import frames, stub_commands, stub_telemetry
from . import setpoint as sp
from ._simapi import Plant
from .mavlink_io import incoming_frames, mavutil_v2
from .stub_config import ReceivedSetpoint, StubConfig, gust_from_text

__all__ = ["PlantStub", "ReceivedSetpoint", "StubConfig", "gust_from_text"]

Array = NDArray[np.float64]

_ZERO4 = np.zeros(4)
_ZERO4.flags.writeable = False
_STREAM_MSGS = {
    dl.MAV_DATA_STREAM_EXTENDED_STATUS: (dl.MSG_ID_SYS_STATUS,),
    dl.MAV_DATA_STREAM_POSITION: (dl.MSG_ID_LOCAL_POSITION_NED,),
    dl.MAV_DATA_STREAM_EXTRA1: (dl.MSG_ID_ATTITUDE,),
    dl.MAV_DATA_STREAM_EXTRA3: (dl.MSG_ID_EKF_STATUS_REPORT,),
}


class PlantStub:
    """The autopilot test double (see the module docstring).

    Args:
        url: where to talk MAVLink: ``udpin:127.0.0.1:PORT`` (wait for the client) or
            ``udpout:127.0.0.1:PORT`` (push to a client listening there, like SITL's
            ``udpclient``). Loopback addresses are what the tests use.
        config: stub settings.
        out: stream for the one-line status (default stderr).
    """

    def __init__(
        self, url: str, config: StubConfig | None = None, out: TextIO | None = None
    ) -> None:
        self.config = cfg = config if config is not None else StubConfig()
        self.dialect = dl.DIALECTS[cfg.dialect]
        self.is_px4 = self.dialect.autopilot is dl.Autopilot.PX4
        mavutil = mavutil_v2()
        self.url = url
        self.conn = mavutil.mavlink_connection(
            url, source_system=cfg.system_id, source_component=cfg.component_id
        )
        self.mav = self.conn.mav
        if cfg.signing_key is not None:
            self.conn.setup_signing(
                cfg.signing_key, sign_outgoing=True, allow_unsigned_callback=None
            )
        self.out = out if out is not None else sys.stderr
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        # simulated vehicle
        self.t = 0.0
        self._ticks = 0
        x0 = np.asarray(cfg.x0, dtype=float)
        self._plant_cfg = cfg.plant
        # substeps count per 0.1 s of plant time; each physics tick integrates its share
        self.plant = Plant(cfg.plant, x0, 0.1, 0.0)
        self.armed = False
        self.airborne = False
        self.mode = dl.PX4_POSCTL if self.is_px4 else dl.COPTER_MODES["STABILIZE"]
        self.takeoff_target: float | None = None
        self.cmd_flu = np.zeros(4)  # the velocity demand the "autopilot" passes to the plant
        self._scale = np.asarray(cfg.plant.vehicle.input_scale, dtype=float)
        self._applied = np.zeros(4)
        self.last_setpoint_t = -math.inf
        self.stream_start_t: float | None = None
        self.control_start_t: float | None = None
        self.setpoints: deque[ReceivedSetpoint] = deque(maxlen=200_000)
        self.statustexts: list[str] = []
        self.events: list[tuple[float, str]] = []
        self.telemetry_paused_until = -math.inf
        # streams: message id -> (interval s, next due time)
        self.streams: dict[int, list[float]] = {}
        if self.is_px4:
            for mid in (dl.MSG_ID_LOCAL_POSITION_NED, dl.MSG_ID_ATTITUDE):
                self.streams[mid] = [1.0 / cfg.default_stream_hz, 0.0]
            self.streams[dl.MSG_ID_SYS_STATUS] = [1.0, 0.0]
        self._next_hb = 0.0
        self._wall0 = 0.0
        self._last_status = 0.0
        self.rx_messages = 0
        self.rx_rejected = 0

    # -- public helpers (thread-safe) -------------------------------------------------------------
    @property
    def local_port(self) -> int | None:
        sock = getattr(self.conn, "port", None)
        try:
            return int(sock.getsockname()[1]) if sock is not None else None
        except (OSError, AttributeError, TypeError):
            return None

    @property
    def ekf_ready(self) -> bool:
        return self.t >= self.config.ready_after_s

    @property
    def state(self) -> Array:
        with self._lock:
            return self.plant.state

    @property
    def mode_name(self) -> str:
        return self.dialect.mode_name(self.mode)

    def set_mode_external(self, mode: str | int) -> None:
        """Change the mode as a pilot or GCS would (fault injection)."""
        with self._lock:
            m = self._mode_from_name(mode) if isinstance(mode, str) else int(mode)
            self._event(f"mode changed externally to {self.dialect.mode_name(m)}")
            self._enter_mode(m)

    def pause_telemetry(self, duration_s: float) -> None:
        """Stop LOCAL_POSITION_NED / ATTITUDE / ODOMETRY for ``duration_s`` simulated seconds."""
        with self._lock:
            self.telemetry_paused_until = self.t + float(duration_s)
            self._event(f"telemetry paused for {duration_s:g} s")

    def _mode_from_name(self, name: str) -> int:
        n = name.upper()
        if self.is_px4:
            table = {
                "OFFBOARD": dl.PX4_OFFBOARD,
                "HOLD": dl.PX4_HOLD,
                "LOITER": dl.PX4_HOLD,
                "AUTO.LOITER": dl.PX4_HOLD,
                "LAND": dl.PX4_LAND,
                "AUTO.LAND": dl.PX4_LAND,
                "POSCTL": dl.PX4_POSCTL,
                "POSITION": dl.PX4_POSCTL,
            }
            if n not in table:
                raise ValueError(f"PX4 stub mode {name!r}: use one of {', '.join(table)}")
            return table[n]
        if n not in dl.COPTER_MODES:
            raise ValueError(f"ArduCopter mode {name!r}: use one of {', '.join(dl.COPTER_MODES)}")
        return dl.COPTER_MODES[n]

    def _event(self, text: str) -> None:
        self.events.append((self.t, text))

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self) -> PlantStub:
        """Run in a background thread (returns self)."""
        if self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._run_safe, name="plant-stub", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (bounded join) and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        with contextlib.suppress(Exception):
            self.conn.close()

    def __enter__(self) -> PlantStub:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def run(self, duration_wall_s: float | None = None) -> None:
        """Run in the calling thread until :meth:`stop` (or ``duration_wall_s``)."""
        end = None if duration_wall_s is None else time.monotonic() + duration_wall_s
        self._loop(end)

    # -- lockstep (bridge.lockstep.LockstepClock steps the stub instead of the thread) ---------
    @property
    def running(self) -> bool:
        """The stub's own thread runs (paced by the wall clock at ``speedup``)."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def closed(self) -> bool:
        """:meth:`stop` was called (the socket is closed: the vehicle is gone)."""
        return self._stop.is_set()

    @property
    def next_tick_s(self) -> float:
        """Simulated time at the end of the next physics tick, s."""
        return (self._ticks + 1) * self.config.physics_dt_s

    def receive(self) -> None:
        """Handle every datagram waiting on the socket now (at the stub's time :attr:`t`)."""
        if not self.closed:
            self._receive()

    def step(self) -> None:
        """One physics tick: integrate ``physics_dt_s``, then send what is due."""
        if not self.closed:
            with self._lock:
                self._tick()

    def _run_safe(self) -> None:
        try:
            self._loop(None)
        except BaseException as exc:
            self.error = exc

    def _loop(self, end_wall: float | None) -> None:
        cfg = self.config
        tick_wall = cfg.physics_dt_s / cfg.speedup
        self._wall0 = time.monotonic()
        fd = getattr(self.conn, "fd", None)
        while not self._stop.is_set():
            now = time.monotonic()
            if end_wall is not None and now >= end_wall:
                break
            due = self._wall0 + self._ticks * tick_wall
            if now >= due:
                if now - due > 1.0:  # far behind (machine stalled): re-anchor, do not spin
                    self._wall0 = now - self._ticks * tick_wall
                with self._lock:
                    self._tick()
                continue
            timeout = min(due - now, 0.05)
            if isinstance(fd, int) and fd >= 0:
                with contextlib.suppress(OSError, ValueError):
                    select.select([fd], [], [], timeout)
            else:
                time.sleep(timeout)
            self._receive()
            if cfg.status_period_s > 0 and now - self._last_status >= cfg.status_period_s:
                self._last_status = now
                self._print_status()

    # -- receiving --------------------------------------------------------------------------------
    def _bad(self) -> None:
        self.rx_rejected += 1

    def _receive(self) -> None:
        for msg in incoming_frames(self.conn, self._bad):
            if msg.get_type() == "BAD_DATA":
                self.rx_rejected += 1
                continue
            self.rx_messages += 1
            with self._lock:
                self._handle(msg)

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.config.system_id):
            return
        if mtype == "COMMAND_LONG":
            self._command(msg)
        elif mtype == "SET_MODE":
            if msg.base_mode & dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self._try_mode(int(msg.custom_mode))
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg)
        elif mtype == "REQUEST_DATA_STREAM" and not self.is_px4:
            ids = (
                _STREAM_MSGS.get(msg.req_stream_id, ())
                if msg.req_stream_id != 0
                else tuple(m for v in _STREAM_MSGS.values() for m in v)
            )
            for mid in ids:
                self._set_stream(mid, float(msg.req_message_rate) if msg.start_stop else 0.0)

    def _ack(self, msg: Any, result: int, text: str | None = None) -> None:
        if text:
            self._statustext(text)
        self.mav.command_ack_send(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _statustext(self, text: str, severity: int = 4) -> None:
        self.statustexts.append(text)
        with contextlib.suppress(Exception):
            self.mav.statustext_send(severity, text.encode()[:50])

    def _set_stream(self, mid: int, rate_hz: float) -> None:
        if rate_hz <= 0:
            self.streams.pop(mid, None)
        else:
            self.streams[mid] = [1.0 / rate_hz, self.t]

    def _command(self, msg: Any) -> None:
        stub_commands.command(self, msg)

    def _try_mode(self, mode: int) -> tuple[int, str | None]:
        return stub_commands.try_mode(self, mode)

    def _enter_mode(self, mode: int) -> None:
        if mode != self.mode:
            self._event(
                f"mode {self.dialect.mode_name(self.mode)} -> {self.dialect.mode_name(mode)}"
            )
            if mode != dl.PX4_TAKEOFF or not self.is_px4:
                self.takeoff_target = None  # a mode change aborts a takeoff in progress
        self.mode = mode
        if not self._in_flight_mode():
            self.cmd_flu = np.zeros(4)

    def _in_flight_mode(self) -> bool:
        return self.dialect.same_mode(self.mode, self.dialect.flight_mode)

    def _stream_alive(self, min_age_s: float) -> bool:
        return (
            self.stream_start_t is not None
            and self.t - self.last_setpoint_t <= self.config.offboard_loss_s
            and self.t - self.stream_start_t >= min_age_s
        )

    def _setpoint(self, msg: Any) -> None:
        psi = float(self.plant.state[3])
        accepted = (
            (sp.MAV_FRAME_LOCAL_NED, sp.MAV_FRAME_BODY_NED)
            if self.is_px4
            else (sp.MAV_FRAME_LOCAL_NED, sp.MAV_FRAME_BODY_NED, sp.MAV_FRAME_BODY_OFFSET_NED)
        )
        dec = sp.decode_velocity(
            int(msg.coordinate_frame),
            int(msg.type_mask),
            msg.vx,
            msg.vy,
            msg.vz,
            msg.yaw_rate,
            psi,
            accepted,
        )
        obey = False
        if dec.cmd_flu is not None or (not dec.frame_ok and not self.is_px4):
            # the setpoint stream counts as "proof of life" for PX4 only when usable
            if dec.cmd_flu is not None:
                if (
                    self.t - self.last_setpoint_t > self.config.offboard_loss_s
                    or self.stream_start_t is None
                ):
                    self.stream_start_t = self.t
                self.last_setpoint_t = self.t
            obey = (
                self._in_flight_mode()
                and self.armed
                and (self.is_px4 or self.takeoff_target is None)
                and (self.airborne or self.is_px4)
            )
            if obey:
                cmd = (
                    dec.cmd_flu if dec.cmd_flu is not None else np.zeros(4)
                )  # ArduPilot: bad frame stops
                self.cmd_flu = cmd
                self._apply(cmd)
                if self.control_start_t is None and abs(cmd[0]) + abs(cmd[1]) + abs(cmd[3]) > 1e-9:
                    self._begin_control()  # climbs and zero-velocity holds do not count
        self.setpoints.append(
            ReceivedSetpoint(
                self.t,
                msg.get_srcSystem(),
                int(msg.coordinate_frame),
                int(msg.type_mask),
                msg.vx,
                msg.vy,
                msg.vz,
                msg.yaw_rate,
                obey,
            )
        )

    def _begin_control(self) -> None:
        """First obeyed setpoint: gusts (if timed from control) start counting now."""
        self.control_start_t = self.t
        if self.config.gusts_from_control and self._plant_cfg.gusts:
            shifted = tuple(
                replace(g, t_start_s=g.t_start_s + self.t) for g in self._plant_cfg.gusts
            )
            x = self.plant.state
            u = self.plant.applied_input
            self.plant = Plant(replace(self._plant_cfg, gusts=shifted), x, 0.1, self.t)
            self.plant.command(u, self.t)
            self._event("control started (gust clock zero)")

    # -- simulation -------------------------------------------------------------------------------
    def _apply(self, cmd_flu: Array) -> None:
        """Pass a body FLU velocity demand to the plant (divided by the vehicle's input scale)."""
        u = np.asarray(cmd_flu, dtype=float) / self._scale
        self.plant.command(u, self.t)
        self._applied = u

    def _autopilot_demand(self) -> Array | None:
        """The demand of the current mode, or None to keep the setpoint demand."""
        cfg = self.config
        if not self.armed:
            return _ZERO4
        if self.takeoff_target is not None:
            x = self.plant.state
            err = self.takeoff_target - float(x[2])
            # complete within the bridge's own tolerance (max(0.1 m, 5 %)): with the gentle
            # gain below the last 0.1 -> 0.02 m took ~2 s, and the setpoints the bridge sent
            # meanwhile were ignored (not obeyed before the take-off completes)
            if abs(err) < max(0.05, 0.025 * self.takeoff_target) and abs(float(x[6])) < 0.1:
                self._event(f"takeoff complete at {float(x[2]):.2f} m")
                self.takeoff_target = None
                if self.is_px4:
                    self._enter_mode(dl.PX4_HOLD)
                return np.zeros(4)
            # gain 0.8 /s: well damped also behind a vehicle dead time of 0.3-0.5 s
            w = max(-cfg.takeoff_speed_m_s, min(cfg.takeoff_speed_m_s, 0.8 * err))
            return np.array([0.0, 0.0, w, 0.0])
        if self.dialect.same_mode(self.mode, self.dialect.land_mode):
            return np.array([0.0, 0.0, -cfg.land_speed_m_s, 0.0])
        if self._in_flight_mode():
            if self.is_px4:
                if self.t - self.last_setpoint_t > cfg.offboard_loss_s:
                    self._statustext("Failsafe: offboard control lost, switching to Hold", 3)
                    self._enter_mode(dl.PX4_HOLD)
                    return np.zeros(4)
                return None
            if self.t - self.last_setpoint_t > cfg.guided_timeout_s and np.any(self.cmd_flu):
                self._event("GUIDED velocity timeout: stopping")
                self.cmd_flu = np.zeros(4)
                return np.zeros(4)
            return None
        return _ZERO4  # LOITER / BRAKE / Hold / anything else: stay

    def _tick(self) -> None:
        cfg = self.config
        demand = self._autopilot_demand()
        if demand is not None and not np.array_equal(demand / self._scale, self._applied):
            self._apply(demand)
        t_next = (self._ticks + 1) * cfg.physics_dt_s
        self.plant.advance(t_next)
        self._ticks += 1
        self.t = t_next
        x = self.plant.state
        z, w = float(x[2]), float(x[6])
        if z <= 0.0 and (w <= 0.0 or not self.armed):
            if self.airborne and (self.takeoff_target is None):
                self.airborne = False
                self._event("landed")
                if self.dialect.same_mode(self.mode, self.dialect.land_mode) and self.armed:
                    self.armed = False
                    self._event("disarmed (landed)")
            if z != 0.0 or np.any(x[4:]):
                grounded = x.copy()
                grounded[2] = 0.0
                grounded[4:] = 0.0
                u = self.plant.applied_input
                self.plant = Plant(self.plant.config, grounded, 0.1, self.t)
                self.plant.command(u, self.t)
        elif z > 0.05 and self.armed:
            self.airborne = True
        self._send_due()

    def _send_due(self) -> None:
        t = self.t
        if t + 1e-9 >= self._next_hb:
            self._next_hb += 1.0
            self._heartbeat()
        paused = t < self.telemetry_paused_until
        for mid, st in sorted(self.streams.items()):  # ATTITUDE (30) before LOCAL_POSITION_NED (32)
            interval, due = st
            if t + 1e-9 < due:
                continue
            st[1] = due + interval if due + interval > t else t + interval
            if paused and mid in (
                dl.MSG_ID_LOCAL_POSITION_NED,
                dl.MSG_ID_ATTITUDE,
                dl.MSG_ID_ODOMETRY,
            ):
                continue
            self._send_stream(mid)

    def _heartbeat(self) -> None:
        stub_telemetry.send_heartbeat(self)

    def _send_stream(self, mid: int) -> None:
        stub_telemetry.send_stream(self, mid)

    # -- status line ------------------------------------------------------------------------------
    def status_line(self) -> str:
        with self._lock:
            x = self.plant.state
            n, e, d = frames.enu_to_ned(float(x[0]), float(x[1]), float(x[2]))
            sp_age = self.t - self.last_setpoint_t
            sp_txt = f"{sp_age:4.1f}s ago" if math.isfinite(sp_age) else "none"
            return (
                f"[plant {self.config.dialect} x{self.config.speedup:g}] t={self.t:7.2f}s "
                f"{self.mode_name:<10} {'ARMED' if self.armed else 'disarmed'} "
                f"NED=({n:+6.2f},{e:+6.2f},{d:+6.2f}) setpoint {sp_txt} rx={self.rx_messages} "
                f"rejected={self.rx_rejected}"
            )

    def _print_status(self) -> None:
        line = self.status_line()
        tty = bool(getattr(self.out, "isatty", lambda: False)())
        with contextlib.suppress(Exception):
            self.out.write(("\r" + line + " " * 4) if tty else (line + "\n"))
            self.out.flush()
