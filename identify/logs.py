"""Read any flight log for identification: dispatch on the file, then resample.

:func:`read_any` reads a MAVLink telemetry log (``.tlog``, :mod:`identify.tlog`), our per-sample
``.npz`` / ``.csv`` log (:mod:`identify.simlog`), an ArduPilot DataFlash ``.bin``
(:mod:`identify.dataflash`) or a PX4 ULog ``.ulg`` (:mod:`identify.ulog`) into the one
:class:`identify.recording.Recording`; :func:`load_uniform` puts it on the uniform grid of the
fit (:func:`identify.recording.resample`). The readers' names are re-exported here.
"""

from __future__ import annotations

from pathlib import Path

from identify.dataflash import read_dataflash
from identify.fit import AXES, UniformData
from identify.recording import LogError, Recording, resample
from identify.simlog import read_csv, read_npz
from identify.tlog import read_tlog
from identify.ulog import read_ulog

UNSUPPORTED_SUFFIXES = {
    ".px4log": "a PX4 onboard log of the old (pre-ULog) format",
}
#: onboard logs, read by their own modules (identify.dataflash, identify.ulog; same
#: Recording), also when misnamed (told by their first bytes)
ONBOARD_SUFFIXES = (".bin", ".ulg")
ULOG_MAGIC = b"ULog\x01\x12\x35"


def read_any(
    path: str | Path,
    *,
    target_system: int | None = None,
    telemetry: str = "auto",
    setpoints: str = "auto",
) -> Recording:
    """Dispatch on the file: ``.npz``, ``.csv``, an onboard log (``.bin`` DataFlash:
    :mod:`identify.dataflash`; ``.ulg`` ULog: :mod:`identify.ulog`; also when
    misnamed, by their first bytes), otherwise a MAVLink telemetry log."""
    p = Path(path)
    if p.is_dir():
        raise LogError(f"{p}: is a directory, not a log file")
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix in UNSUPPORTED_SUFFIXES:
        raise LogError(
            f"{p}: {UNSUPPORTED_SUFFIXES[suffix]} is not supported; use the telemetry log "
            "(.tlog) of the flight (MAVProxy, QGroundControl, Mission Planner or 'rti-nmpc fly "
            "--tlog') or our .npz/.csv log"
        )
    if suffix == ".npz":
        return read_npz(p)
    if suffix == ".csv":
        return read_csv(p)
    with p.open("rb") as fh:
        head = fh.read(8)
    if suffix not in ONBOARD_SUFFIXES:  # a misnamed onboard log: read it for what it is
        if head[:2] == b"\xa3\x95":
            suffix = ".bin"
        elif head[:7] == ULOG_MAGIC:
            suffix = ".ulg"
    if suffix == ".bin":
        return read_dataflash(p, setpoints=setpoints)
    if suffix == ".ulg":
        return read_ulog(p, setpoints=setpoints)
    return read_tlog(p, target_system=target_system, telemetry=telemetry, setpoints=setpoints)


def load_uniform(
    path: str | Path,
    *,
    dt: float | None = None,
    window: tuple[float | None, float | None] | None = None,
    relative_window: bool = True,
    target_system: int | None = None,
    telemetry: str = "auto",
    setpoints: str = "auto",
) -> UniformData:
    """Read ``path`` (:func:`read_any`) and resample it (:func:`resample`).

    With ``relative_window`` the window's times count from the log's first measurement."""
    rec = read_any(path, target_system=target_system, telemetry=telemetry, setpoints=setpoints)
    win = window
    if window is not None and relative_window:
        firsts = [float(m[0].min()) for m in rec.meas if m[0].size]
        t_first = min(firsts) if firsts else 0.0
        win = (
            None if window[0] is None else t_first + window[0],
            None if window[1] is None else t_first + window[1],
        )
    return resample(rec, dt=dt, window=win)


__all__ = [
    "AXES",
    "LogError",
    "Recording",
    "load_uniform",
    "read_any",
    "read_csv",
    "read_npz",
    "read_tlog",
    "resample",
]
