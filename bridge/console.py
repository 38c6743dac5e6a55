"""The flight's console: progress lines, notices and rate-limited warnings.

A console that is gone (SIGHUP: the terminal or ssh session died, EIO/EPIPE) must not stop the
hold and the landing: output is then dropped. Times are read from the flight's clock.
"""

from __future__ import annotations

from typing import TextIO

from bridge.clock import Clock


class Console:
    """``say`` (progress, silenced by ``quiet``), ``notice`` (always), ``warn`` (rate-limited)."""

    def __init__(self, out: TextIO, clock: Clock, quiet: bool = False) -> None:
        self.out = out
        self.clock = clock
        self.quiet = quiet
        self._t_created = clock.monotonic()
        self._warned: dict[str, float] = {}
        self._gone = False

    def use_clock(self, clock: Clock) -> None:
        """Read times from ``clock`` from now on (progress stamps restart at 0)."""
        self.clock = clock
        self._t_created = clock.monotonic()
        self._warned.clear()

    def write(self, text: str) -> None:
        """Write ``text`` as is; dropped once the console is gone."""
        if self._gone:
            return
        try:
            self.out.write(text)
            self.out.flush()
        except (OSError, ValueError):
            self._gone = True

    def say(self, text: str) -> None:
        """A progress line, stamped with the seconds (of the flight's clock) since the start."""
        if not self.quiet:
            self.write(f"[fly {self.clock.monotonic() - self._t_created:6.2f}s] {text}\n")

    def notice(self, text: str) -> None:
        """A message that is printed even with --quiet (recoveries after a warning)."""
        self.write(f"[fly] {text}\n")

    def warn(self, key: str, text: str, every_s: float = 2.0) -> None:
        """A warning, at most once every ``every_s`` seconds (of the clock) per ``key``."""
        now = self.clock.monotonic()
        if now - self._warned.get(key, -1e9) >= every_s:
            self._warned[key] = now
            self.write(f"[fly] WARNING: {text}\n")
