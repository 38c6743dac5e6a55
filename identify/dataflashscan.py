"""Scan an ArduPilot DataFlash log (``.bin``): the messages identification and the review read.

One bounded pass with pymavlink's own reader (:class:`pymavlink.DFReader.DFReader_binary`; no
parser of ours) into :class:`DataFlashRaw`, on the autopilot's clock (``TimeUS``, s since boot),
each column in SI units (the ``FMTU`` units tell cm/s from m/s). Which messages and why: the
:mod:`identify.dataflash` module docstring, which builds the recording from it.
"""

from __future__ import annotations

import contextlib
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from identify.recording import LogError, check_nonempty

#: GUIP.Type of ArduCopter's guided velocity submode (ModeGuided::SubMode::VelAccel)
GUIP_VELOCITY = 4
#: ArduCopter log events (AP_Logger LogEvent)
EV_ARMED, EV_DISARMED, EV_LAND_COMPLETE, EV_NOT_LANDED = 10, 11, 18, 28
#: MAVC commands after which a setpoint stops being in force
MODE_COMMANDS = {17, 20, 21, 22, 176, 192, 300, 400}
_WANTED = (
    "GUIP",
    "PSCN",
    "PSCE",
    "PSCD",
    "XKF1",
    "ATT",
    "RATE",
    "MODE",
    "ARM",
    "EV",
    "MAVC",
    "VER",
    "MSG",
    "PARM",
)
_PREFIX = {"": 1.0, "c": 1e-2, "m": 1e-3, "d": 1e-1, "k": 1e3, "µ": 1e-6}


@dataclass
class DataFlashRaw:
    """What the identification and the flight review take from a DataFlash log.

    Times are autopilot seconds since boot; velocities NED m/s; angles rad (NED heading);
    rates rad/s (body FRD)."""

    source: str
    counts: Counter[str] = field(default_factory=Counter)
    firmware: str | None = None
    guip: list[tuple[float, int, float, float, float]] = field(default_factory=list)
    psc: dict[str, list[tuple[float, float, float, float]]] = field(
        default_factory=lambda: {"N": [], "E": [], "D": []}
    )  # axis -> (t, desired velocity, velocity, position)
    xkf1: list[tuple[float, float, float, float, float, float, float, float]] = field(
        default_factory=list
    )  # (t, yaw, vn, ve, vd, pn, pe, pd), core 0
    att: list[tuple[float, float]] = field(default_factory=list)  # (t, yaw)
    rate: list[tuple[float, float, float]] = field(default_factory=list)  # (t, desired, actual)
    modes: list[tuple[float, int]] = field(default_factory=list)
    armed: list[tuple[float, bool]] = field(default_factory=list)
    airborne: list[tuple[float, bool]] = field(default_factory=list)
    cuts: list[tuple[float, int]] = field(default_factory=list)  # (t, MAVC command)
    params: dict[str, float] = field(default_factory=dict)
    first_s: float = math.nan
    last_s: float = math.nan


def _scale(fmt: Any, column: str, base: str) -> float:
    """The factor to SI of ``column`` (pymavlink's units string after FMTU, e.g. 'cm/s')."""
    units = getattr(fmt, "units", None)
    if not units or column not in fmt.colhash:
        return 1.0
    u = str(units[fmt.colhash[column]] or "")
    if not u.endswith(base):
        return 1.0
    pre = u[: -len(base)].strip()
    if pre in _PREFIX:
        return _PREFIX[pre]
    try:
        return float(pre)
    except ValueError:
        return 1.0


class _Scales:
    """The factor to SI of each message column, looked up once per type (FMTU units)."""

    def __init__(self) -> None:
        self._k: dict[str, float] = {}

    def __call__(self, m: Any, col: str, base: str) -> float:
        key = m.get_type() + "." + col
        if key not in self._k:
            self._k[key] = _scale(m.fmt, col, base)
        return self._k[key]


def _on_guip(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    k = sc(m, "vX", "m/s")
    raw.guip.append((ts, int(m.Type), float(m.vX) * k, float(m.vY) * k, -float(m.vZ) * k))


def _on_psc(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    ax = m.get_type()[-1]
    k = sc(m, "V" + ax, "m/s")
    kp = sc(m, "P" + ax, "m")
    raw.psc[ax].append(
        (
            ts,
            float(getattr(m, "DV" + ax)) * k,
            float(getattr(m, "V" + ax)) * k,
            float(getattr(m, "P" + ax)) * kp,
        )
    )


def _on_xkf1(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    if int(getattr(m, "C", 0)) != 0:
        return
    raw.xkf1.append(
        (
            ts,
            math.radians(float(m.Yaw)),
            float(m.VN),
            float(m.VE),
            float(m.VD),
            float(m.PN),
            float(m.PE),
            float(m.PD),
        )
    )


def _on_att(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    raw.att.append((ts, math.radians(float(m.Yaw))))


def _on_rate(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    raw.rate.append((ts, math.radians(float(m.YDes)), math.radians(float(m.Y))))


def _on_mode(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    raw.modes.append((ts, int(getattr(m, "ModeNum", getattr(m, "Mode", -1)))))


def _on_arm(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    raw.armed.append((ts, bool(m.ArmState)))


def _on_ev(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    ev = int(m.Id)
    if ev in (EV_ARMED, EV_DISARMED):
        raw.armed.append((ts, ev == EV_ARMED))
    elif ev in (EV_NOT_LANDED, EV_LAND_COMPLETE):
        raw.airborne.append((ts, ev == EV_NOT_LANDED))


def _on_mavc(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    if int(m.Cmd) in MODE_COMMANDS:
        raw.cuts.append((ts, int(m.Cmd)))


def _on_ver(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    raw.firmware = str(getattr(m, "FWS", "") or "") or raw.firmware


def _on_msg(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    text = str(getattr(m, "Message", ""))
    if raw.firmware is None and text.startswith(
        ("ArduCopter", "ArduPlane", "ArduRover", "ArduSub")
    ):
        raw.firmware = text


def _on_parm(raw: DataFlashRaw, m: Any, ts: float, sc: _Scales) -> None:
    raw.params[str(m.Name)] = float(m.Value)


#: what :func:`scan` keeps of each message type it reads
_HANDLERS: dict[str, Callable[[DataFlashRaw, Any, float, _Scales], None]] = {
    "GUIP": _on_guip,
    "PSCN": _on_psc,
    "PSCE": _on_psc,
    "PSCD": _on_psc,
    "XKF1": _on_xkf1,
    "ATT": _on_att,
    "RATE": _on_rate,
    "MODE": _on_mode,
    "ARM": _on_arm,
    "EV": _on_ev,
    "MAVC": _on_mavc,
    "VER": _on_ver,
    "MSG": _on_msg,
    "PARM": _on_parm,
}


def _open_reader(p: Path) -> Any:
    """pymavlink's DataFlash reader of ``p``, refusing an empty file or one that is not a
    DataFlash log (one :class:`LogError` whatever the reader raises)."""
    from pymavlink import DFReader

    check_nonempty(p, "a DataFlash log")
    with p.open("rb") as fh:
        head = fh.read(3)
    if head[:2] != b"\xa3\x95":
        raise LogError(
            f"{p}: not an ArduPilot DataFlash log (it does not start with a DataFlash "
            "message header A3 95)"
        )
    try:
        return DFReader.DFReader_binary(str(p), zero_time_base=False)
    except (OSError, ValueError, IndexError, KeyError, TypeError) as exc:
        raise LogError(f"{p}: pymavlink cannot read it as a DataFlash log: {exc}") from None
    except Exception as exc:  # a damaged log may raise anything in the reader
        raise LogError(f"{p}: pymavlink cannot read it as a DataFlash log: {exc!r}") from None


def _read_messages(reader: Any, raw: DataFlashRaw) -> None:
    """Count the message types, then keep what :data:`_HANDLERS` wants of each message
    (bounded; a corrupt record ends the usable part)."""
    for tid, n in enumerate(getattr(reader, "counts", []) or []):
        fmt = reader.formats.get(tid)
        if n and fmt is not None:
            raw.counts[fmt.name] += int(n)
    sc = _Scales()
    for _ in range(100_000_000):
        try:
            m = reader.recv_match(type=set(_WANTED), strict=True)
        except Exception:  # a corrupt record ends the usable part
            raw.counts["(undecodable)"] += 1
            break
        if m is None:
            break
        t = getattr(m, "TimeUS", None)
        ts = float(t) * 1e-6 if t is not None else math.nan
        if math.isfinite(ts):
            raw.first_s = ts if not math.isfinite(raw.first_s) else min(raw.first_s, ts)
            raw.last_s = ts if not math.isfinite(raw.last_s) else max(raw.last_s, ts)
        handler = _HANDLERS.get(m.get_type())
        if handler is not None:
            handler(raw, m, ts, sc)


def scan(path: str | Path) -> DataFlashRaw:
    """Read the messages the identification and the review need (bounded by the file)."""
    p = Path(path)
    raw = DataFlashRaw(source=str(p))
    reader = _open_reader(p)
    try:
        _read_messages(reader, raw)
    finally:
        with contextlib.suppress(Exception):  # closing a damaged reader must not mask the result
            reader.close()
    if not raw.counts or sum(v for k, v in raw.counts.items() if k != "FMT") == 0:
        raise LogError(f"{p}: no DataFlash message could be read (damaged or truncated log)")
    return raw


def holdings(raw: DataFlashRaw) -> str:
    """The message types the log holds, most frequent first (for the refusals)."""
    top = [(k, v) for k, v in raw.counts.most_common() if k not in ("FMT", "FMTU", "UNIT", "MULT")]
    more = len(top) - 8
    return ", ".join(f"{k} x{v}" for k, v in top[:8]) + (
        f" and {more} other type(s)" if more > 0 else ""
    )


__all__ = ["DataFlashRaw", "holdings", "scan"]
