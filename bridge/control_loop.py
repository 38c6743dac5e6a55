"""The flight's control loop, in small steps: wait for the sample, hold on stale telemetry,
control.

The loop runs at the scenario's sample period (0.1 s) on a drift-free schedule
``t_k = T0 + k dt`` of the vehicle's ``time_boot_ms``: feedback right after the telemetry of
``t_k`` arrives, the setpoint sent at once, the preparation for ``t_{k+1}`` after it
(:class:`~rti_nmpc.controller.Controller`: ``feedback`` when prepared, else ``step``, then
``prepare``). Telemetry older than ``stale_s`` -> a zero-velocity hold every sample (logged as
:attr:`~rti_nmpc.result.Status.TELEMETRY_STALE`, counted in ``loop["hold_samples"]``, not as a
controller fallback), a warning and re-requested streams, until it comes back or ``link_lost_s``
passes (:class:`~bridge.mavlink_io.LinkLostError`). Samples skipped because the loop ran late
are counted and warned about (rate-limited).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from bridge import frames
from bridge import setpoint as sp
from bridge._simapi import LogRecorder, log_meta
from bridge.mavlink_io import BridgeError, LinkLostError
from bridge.session import Session
from bridge.telemetry import TelemetrySample
from rti_nmpc import LbscController
from rti_nmpc.controller import Controller
from rti_nmpc.deadtime import resolve_delays
from rti_nmpc.result import Fallback, StabilityInfo, Status, StepResult, Timing

if TYPE_CHECKING:
    from bridge.flight import Flight

Array = NDArray[np.float64]
_NAN = float("nan")
_NO_TIMING = Timing(_NAN, _NAN, _NAN)
_NO_STABILITY = StabilityInfo(False, False, False, False, False, _NAN, _NAN, _NAN)


def hold_result(t_s: float) -> StepResult:
    """The logged result of a stale-telemetry hold at ``t_s``: zero command, no controller step
    (:attr:`Status.TELEMETRY_STALE`, ``Fallback.NONE``: a hold is not a controller fallback)."""
    return StepResult(
        u0=np.zeros(4),
        status=Status.TELEMETRY_STALE,
        fallback=Fallback.NONE,
        x_pred=None,
        u_pred=None,
        qp_iterations=0,
        sqp_iterations=0,
        timing=_NO_TIMING,
        stability=_NO_STABILITY,
        t_s=t_s,
    )


def host_note(rate: float, dt_s: float) -> str:
    """Why samples are missed: the host is too slow (for a vehicle clock running ``rate`` times
    real time: for that speed-up)."""
    if rate > 1.5:
        return (
            f"the host cannot keep up with the vehicle clock at x{rate:.3g} real time "
            f"(a {dt_s:g} s sample is {1e3 * dt_s / rate:.0f} ms of wall "
            "time): lower the simulator's speed-up or the load on this machine"
        )
    return (
        "the host cannot keep up with the control period (CPU load, or a controller too "
        "slow for it): the tracking suffers"
    )


def wait_fresh_sample(s: Session) -> TelemetrySample:
    """Wait (1 vehicle s) for a sample newer than the newest one now and return it."""
    t_seen = s.sample_time() or 0.0
    s.wait(lambda: (s.sample_time() or 0.0) > t_seen, 1.0, "fresh telemetry")
    first = s.local_state()
    if first is None:  # the wait saw a complete sample: the messages are there
        raise BridgeError("telemetry vanished right after it arrived")
    return first


def wait_for_sample(
    s: Session, t_k: float, tol_s: float, stale_s: float, phase: str, *, watch_drain: bool = True
) -> bool:
    """Wait for the sample of vehicle time ``t_k`` (``tol_s`` early is fine), watching the
    flight mode; False once it is ``stale_s`` late (after reading what arrived meanwhile;
    ``watch_drain``: and watching the mode once more, a mode change may have come with it)."""
    while True:
        s.watch_mode(phase)
        ts = s.sample_time()
        if ts is not None and ts >= t_k - tol_s:
            return True
        if s.vnow() > t_k + stale_s:
            s.link.poll(0.0)  # drain what arrived meanwhile before calling it stale
            if watch_drain:
                s.watch_mode(phase)
            ts = s.sample_time()
            return ts is not None and ts >= t_k - tol_s
        s.poll_briefly()
        s.check_stop()


@dataclass
class _Progress:
    """Where the loop is: sample index, whether the controller is prepared for it, the
    stale-telemetry state and the yaw unwrapping (rad)."""

    k: int
    t0_vehicle_s: float
    psi_prev: float
    psi_ref_hint: float
    last_x_s: Array
    prepared: bool = False
    stale: bool = False


class ControlLoop:
    """One run of the controller ``ctrl`` (``lbsc``: the bridge's fallback) on session ``s``
    for ``flight`` (its hooks: :meth:`~bridge.flight.Flight.controller_step`, ``record``,
    ``new_recorder``, the fence)."""

    def __init__(self, flight: Flight, s: Session, ctrl: Controller, lbsc: LbscController) -> None:
        self.flight, self.s, self.ctrl, self.lbsc = flight, s, ctrl, lbsc
        sc = self.sc = flight.sc
        self.dt = sc.dt_s
        self.n_steps = sc.n_steps
        self.ref = sc.reference()
        self.scale = sc.controller_vehicle.input_scale
        self.tol = 0.5 / s.opts.telemetry_hz
        self.shift_s = max(resolve_delays(sc.nmpc.dead_time, sc.controller_vehicle))
        self.missed = 0  # control samples skipped because the loop ran late
        self.rec: LogRecorder | None = None

    def run(self) -> tuple[LogRecorder, str]:
        """Fly the scenario's duration; returns the log recorder and why it ended."""
        s, o = self.s, self.s.opts
        p, rec = self._start()
        while p.k < self.n_steps:
            s.check_stop()
            t_k = p.t0_vehicle_s + p.k * self.dt
            if not wait_for_sample(s, t_k, self.tol, o.stale_s, "the flight"):
                self._hold(p, rec)
            elif not self._control(p, rec):
                break
        return rec, "duration reached"

    def _start(self) -> tuple[_Progress, LogRecorder]:
        """The first fresh sample: the anchor (scenario frame), the fence placed, the log."""
        s, o, sc, flight = self.s, self.s.opts, self.sc, self.flight
        first = wait_fresh_sample(s)
        x0 = np.asarray(sc.x0, dtype=float)
        anchor = flight.anchor = (
            frames.Anchor.from_poses(x0, first.x_local)
            if o.origin == "start"
            else frames.Anchor.identity()
        )
        flight.fence.place(x0, anchor.offset_m[2])
        meta = log_meta(
            sc,
            f"{sc.name}-flight",
            source="mavlink",
            input_scale=[float(v) for v in self.scale],
            connect=o.connect,
            dialect=s.dialect.name,
            frame=o.frame,
            origin=o.origin,
            anchor={"offset_m": list(anchor.offset_m), "yaw_rad": anchor.yaw_rad},
        )
        rec = flight.new_recorder(meta)
        s.link.idle_hook = None  # the loop sends every setpoint itself (no keep-alive between)
        ox, oy, oz = anchor.offset_m
        flight.say(
            f"flying {sc.name} ({sc.controller_kind}, N={sc.nmpc.horizon}) "
            f"for {self.n_steps * self.dt:g} s; scenario origin at local ENU ({ox:+.2f}, "
            f"{oy:+.2f}, {oz:+.2f}) m, rotated {math.degrees(anchor.yaw_rad):+.1f} deg"
        )
        psi0 = float(x0[3])
        return _Progress(0, first.t_meas, psi0, psi0, x0.copy()), rec

    def _reference(self, p: _Progress, t_ctrl: float) -> Array:
        r_k: Array = self.ref.sample(np.array([t_ctrl]), psi_hint=p.psi_ref_hint).state[0]
        return r_k

    def _hold(self, p: _Progress, rec: LogRecorder) -> None:
        """Stale telemetry: bounded zero-velocity hold, warn, re-request the streams."""
        s, o = self.s, self.s.opts
        t_ctrl = p.k * self.dt
        p.stale = True
        s.send_hold()
        self.note_sent(np.zeros(4), t_ctrl, "hold")
        age = s.vnow() - (s.sample_time() or p.t0_vehicle_s)
        if age > o.link_lost_s:  # no telemetry for link_lost_s (vehicle s)
            raise LinkLostError(
                f"no telemetry for {age:.1f} s (> --link-lost {o.link_lost_s:g} s): link lost"
                + (f" ({s.link.down})" if s.link.down else "")
                + "; trying "
                + o.on_exit
                + s.rejected_note()
            )
        self.flight.warn(
            "stale",
            f"telemetry is {age:.2f} s old (> {o.stale_s:g} s): holding zero velocity"
            + s.rejected_note(),
        )
        if s.clock.monotonic() - s.last_stream_request > s.period(1.0):
            s.request_streams_quick()
        rec.add(t_ctrl, p.last_x_s, self._reference(p, t_ctrl), np.zeros(4), hold_result(t_ctrl))
        self.flight.record(s, t_ctrl, s.vnow(), "hold", age, math.nan)
        p.k += 1
        p.prepared = False

    def _catch_up(self, p: _Progress, t_meas: float) -> bool:
        """Late: jump to the newest grid sample (counted as missed); False past the end."""
        kk = math.floor((t_meas - p.t0_vehicle_s + self.tol) / self.dt)
        if kk > p.k:
            self.note_missed(kk - p.k, p.k * self.dt)
            p.k = kk
            p.prepared = False
        return p.k < self.n_steps

    def _scenario_state(self, p: _Progress, x_local: Array) -> Array:
        """The measured state in the scenario frame, its yaw unwrapped along the flight."""
        x_s = self.flight.anchor.to_scenario(x_local)
        x_s[3] = p.psi_prev + frames.wrap_pi(float(x_s[3]) - p.psi_prev)
        p.psi_prev = float(x_s[3])
        return x_s

    def _control(self, p: _Progress, rec: LogRecorder) -> bool:
        """One controlled sample; False when catching up went past the end."""
        s, flight, fence = self.s, self.flight, self.flight.fence
        sample = s.local_state()
        if sample is None:  # cannot happen: wait_for_sample saw the messages
            return True
        if not self._catch_up(p, sample.t_meas):
            return False
        t_ctrl = p.k * self.dt
        if p.stale:
            flight.notice(f"telemetry back at t = {t_ctrl:.1f} s: resuming control")
            p.stale = False
        x_s = self._scenario_state(p, sample.x_local)
        fence.check_measured(x_s, sample.x_local, t_ctrl, s.send_hold)
        res = flight.controller_step(self.ctrl, self.lbsc, x_s, t_ctrl, p.prepared)
        fence.check_prediction(res, sample.x_local, t_ctrl, s.send_hold)
        u_max = self.sc.nmpc.u_max
        u0 = np.clip(np.asarray(res.u0, dtype=float), -u_max, u_max)
        s.send_command(sp.scaled_command(u0, self.scale), self.acting_yaw(res, x_s, sample))
        self.note_sent(u0, t_ctrl, "lbsc" if res.fallback is Fallback.BRIDGE_LBSC else "ctrl")
        send_wall = s.last_sp_wall
        p.last_x_s = x_s
        r_k = self._reference(p, t_ctrl)
        p.psi_ref_hint = float(r_k[3])
        rec.add(t_ctrl, x_s, r_k, u0, res)
        latency = send_wall - sample.wall_in
        flight.record(s, t_ctrl, sample.t_meas, "control", s.vnow() - sample.t_meas, latency)
        p.k += 1
        if p.k < self.n_steps:
            p.prepared = self._prepare(p.k * self.dt)
        return True

    def _prepare(self, t_next: float) -> bool:
        """The preparation for the next sample (between samples); False if it raised."""
        try:
            self.ctrl.prepare(t_next)
        except Exception as exc:  # controllers should never raise; the next step re-prepares
            self.flight.warn("ctrl-exc", f"controller raised {type(exc).__name__}: {exc}")
            return False
        return True

    def acting_yaw(self, res: StepResult, x_s: Array, sample: TelemetrySample) -> float:
        """Local yaw (rad) to rotate the body command into LOCAL_NED with: the yaw the model
        predicts for the middle of the sample over which the command acts (after the dead
        time), since the autopilot keeps a LOCAL_NED velocity fixed while the vehicle turns,
        where the model's command is body-fixed (on ArduCopter SITL's lemniscate this took the
        tail RMSE from 0.025 to 0.015 m). Without a dead time (or a prediction): the measured
        yaw."""
        x_local, x_pred = sample.x_local, res.x_pred
        if x_pred is None or not self.shift_s:
            return float(x_local[3])
        psi_act = float(x_pred[0, 3]) + 0.5 * self.dt * float(x_pred[0, 7])
        return float(x_local[3]) + psi_act - float(x_s[3])

    def note_sent(self, u0: Array, t: float, source: str) -> None:
        """Keep the controllers' dead-time histories true to what was sent at ``t``
        (``source``: "ctrl", "lbsc" (the bridge's fallback) or "hold"): each controller hears
        every command it did not produce itself. A hold also resets their disturbance
        estimates (``holding``: the prediction error there is not the model's)."""
        holding = source == "hold"
        if source != "ctrl":
            self.ctrl.note_sent(u0, t, holding=holding)
        if source != "lbsc":
            self.lbsc.note_sent(u0, t, holding=holding)

    def note_missed(self, n: int, t_ctrl: float) -> None:
        """Samples skipped because the loop ran late: counted, warned about (rate-limited)."""
        self.missed += int(n)
        rate = self.s.vclock.rate if self.s.vclock.known else 1.0
        self.flight.warn(
            "missed",
            f"missed {self.missed} control sample(s) so far (the latest {n} at t = "
            f"{t_ctrl:.1f} s): {host_note(rate, self.dt)}",
            every_s=5.0,
        )
