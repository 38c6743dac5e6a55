"""Keep only some message types of an ArduPilot DataFlash log (a smaller copy for test data).

Every kept record is re-packed by pymavlink itself (``DFMessage.get_msgbuf``, as
``mavlogdump.py --format bin`` does), so the copy is a DataFlash log that pymavlink reads like
the original. The format records (FMT, FMTU, UNIT, MULT) are always kept.

    python tests/dataflash_trim.py IN.BIN OUT.bin          # the identification's messages

``tests/data/arducopter-sitl-identify.bin`` was made this way from the log the ArduCopter SITL
wrote during ``rti-nmpc identify --connect`` (see ``tests/identify/test_identify_onboard.py``).
"""

from __future__ import annotations

import sys
from collections.abc import Collection
from pathlib import Path

#: what identify.dataflash and identify.review read
IDENTIFY_TYPES = (
    "PARM",
    "MSG",
    "VER",
    "MODE",
    "ARM",
    "EV",
    "MAVC",
    "GUIP",
    "PSCN",
    "PSCE",
    "PSCD",
    "ATT",
    "RATE",
    "XKF1",
)
FORMAT_TYPES = ("FMT", "FMTU", "UNIT", "MULT")


def trim(
    src: str | Path,
    dst: str | Path,
    keep: Collection[str] = IDENTIFY_TYPES,
    *,
    ekf_core: int | None = 0,
    param_prefixes: tuple[str, ...] | None = ("LOG_", "GUID_", "EK3_LOG"),
) -> dict[str, int]:
    """Copy the records of the types in ``keep`` (and the format records) from ``src`` to
    ``dst``; XKF* records only of EKF core ``ekf_core`` (None: all); PARM records only of the
    parameters named with ``param_prefixes`` (None: all). Returns counts per type."""
    from pymavlink import DFReader

    reader = DFReader.DFReader_binary(str(src), zero_time_base=False)
    counts: dict[str, int] = {}
    wanted = set(keep) | set(FORMAT_TYPES)
    try:
        with open(dst, "wb") as out:
            for _ in range(100_000_000):
                m = reader.recv_msg()
                if m is None:
                    break
                mt = m.get_type()
                if mt not in wanted:
                    continue
                if ekf_core is not None and mt.startswith("XK") and getattr(m, "C", 0) != ekf_core:
                    continue
                if (
                    mt == "PARM"
                    and param_prefixes is not None
                    and not str(m.Name).startswith(param_prefixes)
                ):
                    continue
                out.write(m.get_msgbuf())
                counts[mt] = counts.get(mt, 0) + 1
    finally:
        reader.close()
    return counts


if __name__ == "__main__":  # pragma: no cover - a tool
    if len(sys.argv) != 3:
        print("usage: python tests/dataflash_trim.py IN.BIN OUT.bin", file=sys.stderr)
        sys.exit(2)
    n = trim(sys.argv[1], sys.argv[2])
    print(f"wrote {sys.argv[2]} ({Path(sys.argv[2]).stat().st_size} bytes): {n}")
