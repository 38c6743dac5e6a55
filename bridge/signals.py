"""Signals that end a flight: SIGINT (Ctrl-C), SIGTERM and SIGHUP all do what Ctrl-C does.

``fly``, ``identify --connect`` and ``plant`` run inside :func:`ending_signals`: the first of
these signals raises :class:`SignalInterrupt` (a ``KeyboardInterrupt``, so every handler of
Ctrl-C sees it) in the main thread; the flight then holds zero velocity, runs its exit action
(LAND/LOITER) and writes its logs. Signals that arrive while the flight is already ending
(``guard.ending`` set) are noted and ignored, so a second SIGTERM (or Ctrl-C) cannot cut the
hold or the landing short; the end is bounded by ``--hold`` and ``--land-timeout``.

Exit codes follow the shell's convention ``128 + signal number``: SIGINT 130, SIGTERM 143,
SIGHUP 129 (:func:`exit_code_for`).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

#: the signals that end a flight (SIGHUP only where the platform has it)
ENDING_SIGNALS: tuple[int, ...] = tuple(
    int(getattr(signal, name)) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


def signal_name(signum: int) -> str:
    """``SIGTERM`` etc. (``signal <n>`` for an unknown number)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_code_for(signum: int) -> int:
    """The exit code of a flight ended by ``signum``: 128 + the signal number (SIGINT 130)."""
    return 128 + int(signum)


class SignalInterrupt(KeyboardInterrupt):
    """The flight was asked to end by a signal (SIGINT, SIGTERM, SIGHUP)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = int(signum)
        self.name = signal_name(signum)
        self.exit_code = exit_code_for(signum)


@dataclass
class SignalGuard:
    """State shared with the handlers: set ``ending`` once the flight's end has begun."""

    ending: bool = False
    received: list[int] = field(default_factory=list)
    #: called (in the main thread, from the handler) for a signal that arrives while ending
    on_ignored: Callable[[int], None] | None = None

    @property
    def first(self) -> int | None:
        """The first signal received, if any."""
        return self.received[0] if self.received else None


@contextlib.contextmanager
def ending_signals(on_ignored: Callable[[int], None] | None = None) -> Iterator[SignalGuard]:
    """Install handlers for SIGINT/SIGTERM/SIGHUP for the duration of the block.

    The first signal raises :class:`SignalInterrupt` (unless ``guard.ending`` is already set);
    later ones, and any that arrive once ``guard.ending`` is set, call ``on_ignored(signum)``
    and are otherwise ignored. Outside the main thread (signals are delivered only there)
    nothing is installed and the guard only carries the ``ending`` flag. The previous handlers
    are restored on exit.
    """
    guard = SignalGuard(on_ignored=on_ignored)
    if threading.current_thread() is not threading.main_thread():
        yield guard
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        guard.received.append(int(signum))
        if guard.ending or len(guard.received) > 1:
            if guard.on_ignored is not None:
                with contextlib.suppress(Exception):
                    guard.on_ignored(int(signum))
            return
        raise SignalInterrupt(signum)

    previous: dict[int, Any] = {}
    try:
        for s in ENDING_SIGNALS:
            try:
                previous[s] = signal.signal(s, handler)
            except (OSError, ValueError):  # pragma: no cover - not settable here
                continue
        yield guard
    finally:
        for s, h in previous.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(s, h if h is not None else signal.SIG_DFL)
