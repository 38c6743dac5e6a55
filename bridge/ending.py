"""The end of a flight: hold, then the exit action (LAND or LOITER/Hold), touchdown, disarm.

:func:`finish` never raises and is bounded: a hold of ``hold_s`` (vehicle s), the exit mode,
and after LAND a wait of at most ``land_timeout_s`` for touchdown and disarm. With the link
lost, one short attempt at the exit action and no hold (:func:`exit_action_once`). A vehicle we
armed that never left the ground is disarmed instead. The outcome is the flight's ``landing``
document (returned).
"""

from __future__ import annotations

import math
from typing import Any

from bridge import dialect as dl
from bridge.mavlink_io import LANDED_STATE_NAMES, MAV_LANDED_STATE_ON_GROUND, BridgeError
from bridge.session import Session

GROUND_ALT_M = 0.3  # below this (m above the local origin) a vehicle we armed is still down


def finish(s: Session, link_lost: bool = False) -> dict[str, Any]:
    """Hold for ``hold_s`` (vehicle), then the exit action (LAND: then wait for touchdown and
    disarm, bounded by ``land_timeout_s``). Never raises; bounded; returns ``landing``.

    ``link_lost``: the vehicle is not heard any more: no hold (nothing would confirm it, and
    ArduPilot/PX4 stop on their own setpoint timeout), one short attempt at the exit action,
    no landing wait.
    """
    alt = s.altitude()
    if not s.commanding or (math.isfinite(alt) and alt < GROUND_ALT_M and s.armed_by_us):
        s.stop_commanding()
        disarm_if_still_on_ground(s)
        return {}
    if link_lost:
        return exit_action_once(s)
    landing: dict[str, Any] = {}
    try:
        if hold(s):
            _exit_action(s, landing)
    except (BridgeError, OSError) as exc:
        landing.setdefault("action", s.opts.on_exit)
        landing.setdefault("accepted", False)
        landing["error"] = str(exc)
        s.console.warn(
            "exit", f"could not complete the exit action: {exc}; take over with the GCS/RC", 0.0
        )
    finally:
        s.stop_commanding()
    return landing


def hold(s: Session) -> bool:
    """Zero-velocity setpoints for ``hold_s`` (vehicle s; clock-bounded); False if the vehicle
    left the flight mode meanwhile (then there is no exit action to send)."""
    o, link = s.opts, s.link
    s.console.say(f"holding zero velocity for {o.hold_s:g} s")
    t_end = s.vnow() + o.hold_s
    deadline = s.clock.monotonic() + s.wall(o.hold_s) + 1.0
    while s.vnow() < t_end and s.clock.monotonic() < deadline:
        if s.hold_due():
            s.send_hold()
        s.poll_briefly()
        if not s.in_flight_mode() and link.conflict is None:
            s.console.say("vehicle left the flight mode during the hold")
            return False
    return True


def _exit_action(s: Session, landing: dict[str, Any]) -> None:
    """Send the exit mode; after an accepted LAND, wait for touchdown and disarm."""
    o, d = s.opts, s.dialect
    mode = d.exit_mode(o.on_exit)
    if mode is None:
        return
    r = s.link.command(
        d.set_mode_command(mode),
        timeout_s=o.command_timeout_s,
        what=f"set mode {d.mode_name(mode)}",
    )
    if r == dl.MAV_RESULT_ACCEPTED:
        s.console.say(f"{o.on_exit}: mode {d.mode_name(mode)}")
        landing.update(action=o.on_exit, accepted=True)
        if o.on_exit == "land" and o.land_timeout_s > 0:
            s.stop_commanding()
            wait_landed(s, mode, landing)
    else:
        landing.update(action=o.on_exit, accepted=False, result=int(r))
        s.console.warn(
            "exit",
            f"{d.mode_name(mode)} refused ({dl.MAV_RESULT_NAMES.get(r, r)}); "
            "take over with the GCS/RC",
            0.0,
        )


def exit_action_once(s: Session) -> dict[str, Any]:
    """Link lost: send the exit action once (short ACK wait, one retry). Never raises."""
    o, d = s.opts, s.dialect
    s.stop_commanding()
    mode = d.exit_mode(o.on_exit)
    landing: dict[str, Any] = {"action": o.on_exit, "accepted": False, "link_lost": True}
    if mode is None:
        return landing
    try:
        r = s.link.command(
            d.set_mode_command(mode),
            timeout_s=min(0.5, o.command_timeout_s),
            retries=1,
            what=f"set mode {d.mode_name(mode)}",
        )
        landing["accepted"] = r == dl.MAV_RESULT_ACCEPTED
        s.console.say(
            f"link lost: {o.on_exit} (mode {d.mode_name(mode)}) "
            + ("accepted" if r == dl.MAV_RESULT_ACCEPTED else "refused")
        )
    except (BridgeError, OSError) as exc:
        landing["error"] = str(exc)
        s.console.warn(
            "exit",
            f"link lost: the exit action ({o.on_exit}) got no answer ({exc}); the vehicle's "
            "own failsafe (setpoint timeout, GCS/RC loss) has to act: take over with the "
            "GCS/RC",
            0.0,
        )
    return landing


def on_ground(s: Session) -> bool:
    """Touchdown: EXTENDED_SYS_STATE says on ground, or (without it) the altitude above the
    local origin is below 0.2 m and the vertical speed below 0.2 m/s."""
    st = s.link.state
    if st.landed_state is not None:
        return st.landed_state == MAV_LANDED_STATE_ON_GROUND
    x = s.local_state()
    return x is not None and float(x.x_local[2]) < 0.2 and abs(float(x.x_local[6])) < 0.2


def _left_land_mode(s: Session, land_mode: int, entered: bool) -> bool:
    """True once the vehicle, after entering ``land_mode``, shows another mode (one source)."""
    mode = s.link.state.custom_mode
    return (
        entered
        and mode is not None
        and not s.dialect.same_mode(mode, land_mode)
        and s.link.conflict is None  # a second source's heartbeats do not count here
    )


def wait_landed(s: Session, land_mode: int, rep: dict[str, Any]) -> None:
    """After LAND was accepted: wait (``land_timeout_s`` vehicle s) for touchdown and disarm;
    report both (console and ``rep``). Never raises."""
    link, d, o = s.link, s.dialect, s.opts
    rep.update(touchdown=False, disarmed=False, timed_out=False, timeout_s=o.land_timeout_s)
    s.console.say(f"landing: waiting up to {o.land_timeout_s:g} s for touchdown and disarm")
    t0 = s.vnow()
    deadline = s.clock.monotonic() + s.wall(o.land_timeout_s)
    entered = False  # the heartbeat may still show the old mode right after the ACK
    while True:
        link.poll(min(0.05, s.period(0.05)))
        el = s.vnow() - t0
        if not rep["touchdown"] and (on_ground(s) or not link.state.armed):
            rep.update(touchdown=True, touchdown_after_s=el)
            s.console.say(f"touchdown {el:.1f} s after LAND (altitude {s.altitude():.2f} m)")
        if not link.state.armed:
            rep.update(disarmed=True, disarmed_after_s=el)
            s.console.say(f"disarmed {el:.1f} s after LAND")
            break
        mode = link.state.custom_mode
        entered = entered or (mode is not None and d.same_mode(mode, land_mode))
        if mode is not None and _left_land_mode(s, land_mode, entered):
            rep["left_land_mode"] = d.mode_name(mode)
            s.console.warn(
                "land",
                f"the vehicle left {d.mode_name(land_mode)} while landing (now "
                f"{d.mode_name(mode)}): someone else has control; stopped waiting",
                0.0,
            )
            break
        if s.clock.monotonic() >= deadline:
            rep["timed_out"] = True
            ls = link.state.landed_state
            s.console.warn(
                "land",
                f"no {'disarm' if rep['touchdown'] else 'touchdown'} within --land-timeout "
                f"{o.land_timeout_s:g} s after LAND (altitude {s.altitude():.2f} m, "
                f"landed state {LANDED_STATE_NAMES.get(ls, ls) if ls is not None else '?'}"
                ", still armed): watch the vehicle and take over with the GCS/RC",
                0.0,
            )
            break
    alt = s.altitude()
    rep["final_altitude_m"] = alt if math.isfinite(alt) else None


def disarm_if_still_on_ground(s: Session) -> None:
    """We armed it, it never took off (error or Ctrl-C during set-up): disarm (bounded)."""
    link = s.link
    if not s.armed_by_us or not link.state.armed:
        return
    alt = s.altitude()
    if math.isfinite(alt) and alt < GROUND_ALT_M:
        try:
            r = link.command(
                dl.arm_command(False),
                timeout_s=s.opts.command_timeout_s,
                retries=1,
                what="disarm",
            )
            s.console.say(
                "disarmed (still on the ground)"
                if r == dl.MAV_RESULT_ACCEPTED
                else f"disarm refused ({dl.MAV_RESULT_NAMES.get(r, r)})"
            )
        except BridgeError as exc:
            s.console.warn("disarm", f"could not disarm: {exc}", 0.0)
