"""Lockstep: the plant stub and a flight on one virtual clock, in one thread.

A loopback flight paced by the wall clock at a speed-up depends on how fast the machine is:
under load samples come late and the outcome changes. Here the flight's waits drive the
stub instead (:class:`LockstepClock`, given to ``Flight(..., clock=...)``):

* virtual time advances only inside the flight's waits (``sleep`` / ``wait_readable``);
  reading the clock, computing a control step or writing a log take no virtual time;
* before every physics tick of the stub, and before virtual time moves at all, every
  datagram the flight sent has been read by the stub, and (inside ``wait_readable``) every
  datagram the stub sent has been read by the flight: delivery is a handshake on datagram
  counts per UDP port (:class:`CountingSocket` on both ends), never a matter of timing;
* the stub advances one physics tick (``physics_dt_s``) at a time and emits what is due;
  a ``wait_readable`` returns as soon as the stub has sent the flight something (the flight
  reads it at that virtual instant), else when its timeout of virtual time has passed;
* hooks (:meth:`LockstepClock.each_tick`) run after every tick, in the flight's thread, so a
  test injects its faults at exact virtual times.

So the same flight gives the same log, whatever the CPU load. Every handshake wait is bounded
by a wall-clock guard (:attr:`LockstepClock.guard_s`, default 20 s without progress), and a
flight that reads the clock a million times without ever waiting (a busy loop, which would
freeze virtual time) is stopped: both raise :class:`LockstepError` naming what was waited for.
The vehicle clock estimate (:class:`bridge.vehicle_clock.VehicleClock`) sees rate 1.0.

Times are seconds of virtual time; :meth:`LockstepClock.monotonic` starts at ``epoch_s``.
"""

from __future__ import annotations

import contextlib
import select
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .mavlink_io import Link
    from .stub import PlantStub

#: monotonic() readings without any wait before the clock calls it a busy loop
BUSY_READS = 1_000_000
#: waits in a row that return at once for unread datagrams while the flight reads none of them
STARVED_WAITS = 2_000


class LockstepError(RuntimeError):
    """The lockstep handshake made no progress within the wall-clock guard, or the flight
    busy-waits on the virtual clock (which only its waits advance)."""


def _port(addr: Any) -> int:
    """The port of a socket address (``(host, port)``); -1 when there is none."""
    try:
        return int(addr[1])
    except (TypeError, IndexError, ValueError):
        return -1


class CountingSocket:
    """A UDP socket that counts the datagrams it sends to / receives from each port.

    Wraps the socket of a pymavlink ``mavudp`` connection (``conn.port``); everything else is
    passed through, so pymavlink does not see the difference.
    """

    def __init__(self, sock: Any) -> None:
        self._sock = sock
        #: datagrams sent, per destination port
        self.sent: Counter[int] = Counter()
        #: datagrams received, per source port
        self.received: Counter[int] = Counter()

    def sendto(self, data: bytes, *args: Any) -> int:
        """``socket.sendto(data, addr)`` or ``(data, flags, addr)``; counted when it succeeds."""
        n = int(self._sock.sendto(data, *args))
        self.sent[_port(args[-1])] += 1
        return n

    def recvfrom(self, bufsize: int, *args: Any) -> tuple[bytes, Any]:
        """``socket.recvfrom``; counted per source port."""
        data, addr = self._sock.recvfrom(bufsize, *args)
        self.received[_port(addr)] += 1
        return data, addr

    @property
    def local_port(self) -> int:
        """Our own port (-1 before the first send binds an unbound socket, or when closed)."""
        try:
            return _port(self._sock.getsockname())
        except OSError:
            return -1

    @property
    def closed(self) -> bool:
        return bool(getattr(self._sock, "_closed", False)) or self._sock.fileno() < 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


def counting(conn: Any) -> CountingSocket:
    """Wrap ``conn.port`` (a pymavlink UDP connection) in a :class:`CountingSocket` (once)."""
    port = conn.port
    if isinstance(port, CountingSocket):
        return port
    if not hasattr(port, "recvfrom"):
        raise LockstepError(
            f"lockstep needs a UDP connection (udpin:/udpout:), not {type(conn).__name__}"
        )
    wrapped = CountingSocket(port)
    conn.port = wrapped
    return wrapped


class LockstepClock:
    """The virtual clock a flight and an in-process :class:`~bridge.stub.PlantStub` share.

    Args:
        stub: the stub (not started: this clock steps it; see the module docstring).
        guard_s: wall seconds a handshake may wait without progress before
            :class:`LockstepError`.
        epoch_s: what :meth:`monotonic` reads at virtual time 0.
    """

    #: computing takes no virtual time (see :attr:`bridge.clock.Clock.realtime`)
    realtime = False

    def __init__(self, stub: PlantStub, *, guard_s: float = 20.0, epoch_s: float = 1000.0) -> None:
        if stub.running:
            raise LockstepError(
                "the stub runs its own thread: give LockstepClock a stub not started"
            )
        self.stub = stub
        self.guard_s = float(guard_s)
        self.epoch_s = float(epoch_s)
        #: virtual time, s since the stub booted
        self.t_s = 0.0
        self._stub_sock = counting(stub.conn)
        self._links: list[tuple[Any, CountingSocket]] = []
        self._hooks: list[Callable[[], None]] = []
        self._reads = 0
        #: physics ticks stepped, handshake waits that needed the wall clock (diagnostics)
        self.ticks = 0
        self.delivery_waits = 0
        self._starved = 0
        self._flight_rx_seen = -1

    # -- wiring ---------------------------------------------------------------------------------
    def register_link(self, link: Link) -> None:
        """Called by :class:`~bridge.mavlink_io.Link` for each link built on this clock."""
        self._links.append((link, counting(link.conn)))

    def each_tick(self, hook: Callable[[], None]) -> None:
        """Run ``hook()`` after every physics tick (in the flight's thread)."""
        self._hooks.append(hook)

    # -- the Clock protocol ---------------------------------------------------------------------
    def monotonic(self) -> float:
        """Virtual now, s (``epoch_s`` at the stub's boot)."""
        self._reads += 1
        if self._reads > BUSY_READS:
            self._reads = 0
            raise LockstepError(
                f"the clock was read {BUSY_READS} times at virtual t={self.t_s:.3f} s without a "
                "wait: a loop that spins on the clock never lets virtual time advance; wait on "
                "the clock (sleep / wait_readable) inside the loop"
            )
        return self.epoch_s + self.t_s

    def sleep(self, seconds: float) -> None:
        """Advance ``seconds`` of virtual time, stepping the stub (datagrams queue meanwhile)."""
        self._advance(seconds, None)

    def wait_readable(self, fd: int | None, timeout_s: float) -> None:
        """Return when the stub has sent the link waiting on ``fd`` something (at that virtual
        instant) or ``timeout_s`` virtual seconds have passed; datagrams of the stub that link
        has not read yet end the wait at once, without advancing time."""
        self._advance(timeout_s, fd)

    # -- the handshake --------------------------------------------------------------------------
    def _live_links(self) -> list[CountingSocket]:
        return [s for _, s in self._links if not s.closed]

    def _waiting_links(self, fd: int | None) -> list[CountingSocket]:
        """The live link(s) on descriptor ``fd`` (the one that reads after the wait)."""
        return [s for s in self._live_links() if fd is not None and s.fileno() == fd]

    def _to_stub_pending(self) -> int:
        """Datagrams the flight's links sent the stub that the stub has not read yet."""
        stub_port = self._stub_sock.local_port
        got = self._stub_sock.received
        return sum(max(0, s.sent[stub_port] - got[s.local_port]) for s in self._live_links())

    def _to_flight_pending(self, socks: list[CountingSocket]) -> int:
        """Datagrams the stub sent to the links ``socks`` that they have not read yet."""
        stub_port = self._stub_sock.local_port
        sent = self._stub_sock.sent
        return sum(max(0, sent[s.local_port] - s.received[stub_port]) for s in socks)

    def _deliver_to_stub(self) -> None:
        """The stub reads everything the flight sent (wall wait bounded by the guard)."""
        if self.stub.closed:
            return
        self.stub.receive()
        left = self._to_stub_pending()
        if not left:
            return
        self.delivery_waits += 1
        fd = self._stub_sock.fileno()
        last_progress = time.monotonic()
        while left and not self.stub.closed:
            with contextlib.suppress(OSError, ValueError):
                select.select([fd], [], [], 0.01)
            self.stub.receive()
            now_left = self._to_stub_pending()
            if now_left < left:
                last_progress = time.monotonic()
            elif time.monotonic() - last_progress > self.guard_s:
                raise LockstepError(
                    f"lockstep: {now_left} datagram(s) the flight sent the stub by virtual "
                    f"t={self.t_s:.3f} s did not arrive within {self.guard_s:g} s (wall)"
                )
            left = now_left

    def _flight_has_unread(self, fd: int | None) -> bool:
        """The stub sent the link waiting on ``fd`` datagrams it has not read: wait (wall,
        bounded) until they are queued on its socket, then let it read them."""
        socks = self._waiting_links(fd)
        if fd is None or self.stub.closed or not self._to_flight_pending(socks):
            return False
        deadline = time.monotonic() + self.guard_s
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError, ValueError):
                ready, _, _ = select.select([fd], [], [], 0.01)
                if ready:
                    return True
            if not self._to_flight_pending(socks):
                return False
        raise LockstepError(
            f"lockstep: {self._to_flight_pending(socks)} datagram(s) the stub sent by virtual "
            f"t={self.t_s:.3f} s did not reach the flight within {self.guard_s:g} s (wall)"
        )

    def _note_early_return(self, fd: int | None) -> None:
        """A wait returned at once for unread data: fine while the flight reads it, an error
        when it does not (virtual time would stand still for ever)."""
        rx = sum(sum(s.received.values()) for s in self._waiting_links(fd))
        self._starved = self._starved + 1 if rx == self._flight_rx_seen else 0
        self._flight_rx_seen = rx
        if self._starved > STARVED_WAITS:
            raise LockstepError(
                f"lockstep: the flight waited {STARVED_WAITS} times at virtual t={self.t_s:.3f} s "
                "with datagrams of the stub unread on its link and read none: it must read its "
                "link (Link.poll) after each wait"
            )

    def _advance(self, seconds: float, fd: int | None) -> None:
        """Advance ``seconds`` of virtual time, one stub tick at a time; ``fd``: the waiting
        link's descriptor, whose unread datagrams end the wait (None: a sleep)."""
        self._reads = 0
        self._deliver_to_stub()
        if self._flight_has_unread(fd):
            self._note_early_return(fd)
            return
        self._starved = 0
        target = self.t_s + max(0.0, float(seconds))
        stub = self.stub
        while not stub.closed and stub.next_tick_s <= target + 1e-12:
            self.t_s = max(self.t_s, stub.next_tick_s)
            self._deliver_to_stub()
            stub.step()
            self.ticks += 1
            for hook in self._hooks:
                hook()
            if self._flight_has_unread(fd):
                return
        self.t_s = target
