"""The clock the bridge's loops read and wait on: the wall clock in flight, a shared
virtual clock in lockstep tests.

Every wait of the bridge (a sleep, waiting for a datagram) goes through a :class:`Clock`, so
a test can drive the flight and the plant stub on one clock that advances only when both
are waiting (lockstep), which makes a loopback flight's outcome independent of CPU load.
Times are seconds on the clock's own monotonic time line (not the vehicle's boot clock).
"""

from __future__ import annotations

import contextlib
import select
import time
from collections.abc import Iterator
from contextvars import ContextVar
from typing import Protocol


class Clock(Protocol):
    """What the bridge needs of a clock: read it, sleep on it, wait for a socket on it.

    ``realtime``: computing takes time on this clock (the wall clock), so budgets in wall
    seconds (OSQP's ``time_limit_s``) make sense; False for a virtual clock on which only
    waits take time (lockstep), where such budgets would only tie the outcome to CPU load.
    """

    realtime: bool

    def monotonic(self) -> float:
        """Now, s (monotonic; only differences are meaningful)."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` s of this clock's time (returns at once for ``seconds <= 0``)."""
        ...

    def wait_readable(self, fd: int | None, timeout_s: float) -> None:
        """Wait until ``fd`` has data or ``timeout_s`` s of this clock's time have passed
        (``fd=None``: a connection without a descriptor, poll it in short sleeps)."""
        ...


class WallClock:
    """The real clock: ``time.monotonic`` / ``time.sleep`` / ``select``."""

    realtime = True

    def monotonic(self) -> float:
        """Now, s (``time.monotonic``)."""
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        """``time.sleep``; no-op for ``seconds <= 0``."""
        if seconds > 0:
            time.sleep(seconds)

    def wait_readable(self, fd: int | None, timeout_s: float) -> None:
        """``select`` on ``fd`` for at most ``timeout_s`` s (short sleeps without a descriptor)."""
        if timeout_s <= 0:
            return
        if fd is None:
            time.sleep(min(timeout_s, 0.005))
            return
        try:
            select.select([fd], [], [], timeout_s)
        except (OSError, ValueError):  # descriptor closed under us: do not spin
            time.sleep(min(timeout_s, 0.01))


#: the process's wall clock (stateless; shared).
WALL_CLOCK = WallClock()


_CURRENT: ContextVar[Clock] = ContextVar("bridge_clock", default=WALL_CLOCK)


def current_clock() -> Clock:
    """The clock a flight built without one runs on: the wall clock, unless inside
    :func:`using_clock` (in this thread / context)."""
    return _CURRENT.get()


@contextlib.contextmanager
def using_clock(clock: Clock) -> Iterator[Clock]:
    """Every flight built inside the block without a clock of its own runs on ``clock`` (a
    command line run in-process, e.g. ``rti-nmpc fly`` in a lockstep test). A context
    variable: other threads and contexts keep the wall clock."""
    token = _CURRENT.set(clock)
    try:
        yield clock
    finally:
        _CURRENT.reset(token)
