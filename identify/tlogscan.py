"""Scan a MAVLink telemetry log (``.tlog``): the messages identification reads, per sender.

One pass with pymavlink (a corrupt frame is counted, not fatal) into :class:`TlogRaw`: each
message kept as a tuple whose first three fields are the tlog stamp (the recorder's wall clock,
s), the sender's system and component; :func:`pick_vehicle` then tells which sender is the
vehicle. :mod:`identify.tlog` builds the recording from it.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bridge import dialect as dl
from bridge.mavlink_io import mavutil_v2
from identify.recording import LogError

#: commands that change who flies the vehicle: a setpoint stops being in force at them
MODE_COMMANDS = {
    17: "NAV_LOITER_UNLIM",
    20: "NAV_RETURN_TO_LAUNCH",
    21: "NAV_LAND",
    22: "NAV_TAKEOFF",
    176: "DO_SET_MODE",
    192: "DO_REPOSITION",
    300: "MISSION_START",
    400: "COMPONENT_ARM_DISARM",
}


@dataclass
class TlogRaw:
    """The messages of a tlog identification reads (rows: stamp s, system, component, ...)."""

    counts: Counter[str] = field(default_factory=Counter)
    heartbeats: list[tuple[float, int, int, int, int, int, int]] = field(default_factory=list)
    lpn: list[tuple[float, int, int, float, float, float, float]] = field(default_factory=list)
    att: list[tuple[float, int, int, float, float, float]] = field(default_factory=list)
    odo: list[tuple[Any, ...]] = field(default_factory=list)
    setpoints: list[tuple[Any, ...]] = field(default_factory=list)
    reports: list[tuple[Any, ...]] = field(default_factory=list)
    mode_cmds: list[tuple[float, int, str]] = field(default_factory=list)
    bad: int = 0


def scan_tlog(path: Path) -> TlogRaw:
    """One bounded pass over the tlog ``path``: the messages of :class:`TlogRaw`."""
    mavutil = mavutil_v2()
    raw = TlogRaw()
    try:
        conn = mavutil.mavlogfile(str(path), robust_parsing=True)
    except OSError as exc:
        raise LogError(f"{path}: cannot open it ({exc.strerror or exc})") from None
    try:
        for _ in range(50_000_000):
            try:
                msg = conn.recv_msg()
            except Exception:  # a corrupt frame must not end the read
                raw.bad += 1
                continue
            if msg is None:
                break
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                raw.bad += 1
                continue
            raw.counts[mtype] += 1
            w = float(getattr(msg, "_timestamp", math.nan))
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if mtype == "HEARTBEAT":
                raw.heartbeats.append(
                    (w, src, comp, msg.type, msg.autopilot, msg.base_mode, msg.custom_mode)
                )
            elif mtype == "LOCAL_POSITION_NED":
                raw.lpn.append((w, src, comp, msg.time_boot_ms * 1e-3, msg.vx, msg.vy, msg.vz))
            elif mtype == "ATTITUDE":
                raw.att.append((w, src, comp, msg.time_boot_ms * 1e-3, msg.yaw, msg.yawspeed))
            elif mtype == "ODOMETRY":
                raw.odo.append(
                    (
                        w,
                        src,
                        comp,
                        msg.time_usec * 1e-6,
                        int(msg.frame_id),
                        int(msg.child_frame_id),
                        tuple(msg.q),
                        msg.vx,
                        msg.vy,
                        msg.vz,
                        msg.yawspeed,
                    )
                )
            elif mtype in ("SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED"):
                tsys = getattr(msg, "target_system", None)
                tcomp = getattr(msg, "target_component", None)
                row = (
                    w,
                    src,
                    comp,
                    tsys,
                    tcomp,
                    int(msg.coordinate_frame),
                    int(msg.type_mask),
                    msg.vx,
                    msg.vy,
                    msg.vz,
                    msg.yaw_rate,
                )
                (raw.setpoints if mtype.startswith("SET_") else raw.reports).append(row)
            elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
                c = int(msg.command)
                if c in MODE_COMMANDS:
                    raw.mode_cmds.append((w, int(msg.target_system), MODE_COMMANDS[c]))
            elif mtype == "SET_MODE":
                raw.mode_cmds.append((w, int(msg.target_system), "SET_MODE"))
    finally:
        conn.close()
    return raw


def holdings(raw: TlogRaw) -> str:
    """The message types the log holds, most frequent first (for the refusals)."""
    if not raw.counts:
        return "nothing"
    top = raw.counts.most_common(8)
    more = len(raw.counts) - len(top)
    return ", ".join(f"{k} x{v}" for k, v in top) + (f" and {more} other type(s)" if more else "")


def pick_vehicle(
    raw: TlogRaw, target_system: int | None, source: str
) -> tuple[int, int | None, Any]:
    """(system, component or None, HEARTBEAT autopilot field or None) of the vehicle."""
    tel = Counter((r[1], r[2]) for r in (*raw.lpn, *raw.att, *raw.odo))
    if target_system is not None:
        tel = Counter({k: v for k, v in tel.items() if k[0] == target_system})
    if not tel:
        extra = f" from system {target_system}" if target_system is not None else ""
        raise LogError(
            f"{source}: no vehicle telemetry{extra} (LOCAL_POSITION_NED + ATTITUDE, or ODOMETRY); "
            f"the log holds {holdings(raw)}"
        )
    vehicles: dict[tuple[int, int], int] = {}
    for _, s, c, mtype, ap, _, _ in raw.heartbeats:
        if dl.is_vehicle_heartbeat(mtype, ap) and (s, c) in tel:
            vehicles[(s, c)] = ap
    systems = sorted({k[0] for k in (vehicles or tel)})
    if len(systems) > 1:
        raise LogError(
            f"{source}: telemetry from several vehicles (systems {', '.join(map(str, systems))}); "
            "choose one with --target-system"
        )
    if vehicles:
        (s, c), ap = max(vehicles.items(), key=lambda kv: tel[kv[0]])
        return s, c, ap
    (s, c), _ = tel.most_common(1)[0]
    return s, c, None


__all__ = ["MODE_COMMANDS", "TlogRaw", "holdings", "pick_vehicle", "scan_tlog"]
