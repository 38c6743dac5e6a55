"""The ``.tlog`` writer: every frame the link receives and sends, stamped on the link's clock."""

from __future__ import annotations

import contextlib
import struct
import time
from pathlib import Path

from .clock import WALL_CLOCK, Clock


class Tlog:
    """Writer of a ``.tlog``: ``>Q`` microseconds since the Unix epoch + the raw frame.

    Flushed to the operating system at least every ``flush_every_s`` (s of ``clock``, default
    1) and always in whole records, so a crash or a kill loses at most the last second and
    never leaves half a frame behind. The stamps are ``clock``'s time on the Unix epoch (the
    epoch at creation + ``clock.monotonic()`` elapsed), so a lockstep test's tlog is stamped
    on its virtual time like a real one on the wall clock (the identification places
    setpoints by these stamps).
    """

    def __init__(
        self, path: str | Path, flush_every_s: float = 1.0, clock: Clock = WALL_CLOCK
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("wb", buffering=0)  # our own buffer: whole records only
        self._buf = bytearray()
        self.frames = 0
        self.flush_every_s = flush_every_s
        self.clock = clock
        self._epoch_offset_s = time.time() - clock.monotonic()
        self._last_flush = clock.monotonic()

    def write(self, buf: bytes | bytearray) -> None:
        if self._fh.closed:
            return
        now = self.clock.monotonic()
        usec = int((self._epoch_offset_s + now) * 1e6) & ~3
        self._buf += struct.pack(">Q", usec) + bytes(buf)
        self.frames += 1
        if now - self._last_flush >= self.flush_every_s or len(self._buf) >= 1 << 16:
            self.flush()

    def flush(self) -> None:
        """Hand the buffered records to the operating system."""
        self._last_flush = self.clock.monotonic()
        if self._buf and not self._fh.closed:
            data, self._buf = bytes(self._buf), bytearray()
            self._fh.write(data)

    def close(self) -> None:
        if not self._fh.closed:
            with contextlib.suppress(OSError):
                self.flush()
            self._fh.close()
