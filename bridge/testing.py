"""In-process harness: the plant stub and a flight against it, over loopback.

Used by the tests (``tests/bridge/test_bridge_*.py``) and handy for experiments::

    from bridge.testing import fly_against_stub
    result, stub = fly_against_stub("px4", "circle", duration_s=10)
    print(result.metrics["rmse_pos_m"], result.loop["period_jitter_ms"])

Two ways to run the stub:

* ``lockstep=True`` (the default): stub and flight share a virtual clock
  (:class:`bridge.lockstep.LockstepClock`) in one thread; virtual time advances only while
  the flight waits, so CPU load cannot change the outcome (the same flight gives the same
  log). Faults are injected at exact virtual times by ``each_tick(stub, flight)`` hooks.
* ``lockstep=False``: the stub in its own thread, paced by the wall clock at ``speedup``
  (what a SITL does; the tests of that path carry ``@pytest.mark.live``).

Everything is bounded: a watchdog asks the flight to stop (as Ctrl-C would) after
``timeout_s`` of wall time, the lockstep handshake raises after 20 s (wall) without
progress, and the stub thread is joined with a timeout.
"""

from __future__ import annotations

import contextlib
import io
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

from ._simapi import Scenario, load_scenario
from .clock import WALL_CLOCK, Clock, using_clock
from .flight import Flight, FlightResult, FlyOptions
from .lockstep import LockstepClock
from .stub import PlantStub, StubConfig

#: a fault-injection hook: called with (stub, flight) after every physics tick (lockstep)
TickHook = Callable[[PlantStub, Flight], None]

LOOPBACK = "127.0.0.1"


@contextlib.contextmanager
def fast_thread_switching(interval_s: float = 0.0005) -> Iterator[None]:
    """Shorter GIL switch interval while two real-time loops share one interpreter."""
    old = sys.getswitchinterval()
    sys.setswitchinterval(interval_s)
    try:
        yield
    finally:
        sys.setswitchinterval(old)


def make_stub(
    dialect: str = "ardupilot",
    scenario: str | Scenario | None = "circle",
    *,
    speedup: float = 10.0,
    url: str | None = None,
    **overrides: Any,
) -> PlantStub:
    """A stub listening on ``udpin:127.0.0.1:<free port>`` (see ``stub.local_port``), not
    started: give it to :class:`~bridge.lockstep.LockstepClock`, or call ``start()``."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    plant = sc.plant if sc is not None else StubConfig().plant
    cfg = replace(StubConfig(dialect=dialect, plant=plant, speedup=speedup), **overrides)
    return PlantStub(url or f"udpin:{LOOPBACK}:0", cfg, out=io.StringIO())


def start_stub(
    dialect: str = "ardupilot",
    scenario: str | Scenario | None = "circle",
    *,
    speedup: float = 10.0,
    url: str | None = None,
    **overrides: Any,
) -> PlantStub:
    """A started stub (its own thread, wall clock at ``speedup``): :func:`make_stub` + start."""
    return make_stub(dialect, scenario, speedup=speedup, url=url, **overrides).start()


@contextlib.contextmanager
def flights_on(clock: Clock) -> Iterator[Clock]:
    """Every :class:`~bridge.flight.Flight` (or subclass) built inside the block that is not
    given a clock runs on ``clock``: a command line run in-process (``rti-nmpc fly`` /
    ``identify --connect``) flies in lockstep with a stub on a
    :class:`~bridge.lockstep.LockstepClock` (:func:`bridge.clock.using_clock`; a flight on a
    lockstep clock builds its controller without a wall-clock budget)."""
    with using_clock(clock):
        yield clock


def run_flight(
    flight: Flight,
    stub: PlantStub,
    *,
    each_tick: TickHook | None = None,
    during: Callable[[PlantStub, Flight], None] | None = None,
    timeout_s: float = 60.0,
) -> FlightResult:
    """Run ``flight`` against ``stub`` (bounded by a ``timeout_s`` wall watchdog that asks
    it to stop); the stub is stopped afterwards.

    With a :class:`~bridge.lockstep.LockstepClock` as ``flight.clock`` the stub must not be
    started (the clock steps it) and ``each_tick(stub, flight)`` runs after every tick;
    ``during(stub, flight)`` runs in a helper thread (wall clock: for the thread-paced stub),
    must return by itself at the latest once ``flight.stop_requested`` is set (it is when the
    flight ends) and is joined with a 5 s timeout.
    """
    clock = flight.clock
    if isinstance(clock, LockstepClock):
        # (the flight builds its controller without a wall-clock budget: clock.realtime)
        if each_tick is not None:
            clock.each_tick(lambda: each_tick(stub, flight))
    elif each_tick is not None:
        raise ValueError("each_tick needs a lockstep flight (lockstep=True)")
    try:
        watchdog = threading.Timer(timeout_s, flight.request_stop)
        watchdog.daemon = True
        watchdog.start()
        helper = None
        if during is not None:
            helper = threading.Thread(target=during, args=(stub, flight), daemon=True)
            helper.start()
        try:
            return flight.run()
        finally:
            watchdog.cancel()
            flight.request_stop()  # tells ``during`` helpers that the flight is over
            if helper is not None:
                helper.join(5.0)
    finally:
        stub.stop()


def fly_against_stub(
    dialect: str = "ardupilot",
    scenario: str | Scenario = "circle",
    *,
    duration_s: float = 10.0,
    speedup: float = 10.0,
    lockstep: bool = True,
    stub_pushes: bool = False,
    stub_overrides: dict[str, Any] | None = None,
    fly_overrides: dict[str, Any] | None = None,
    each_tick: TickHook | None = None,
    during: Callable[[PlantStub, Flight], None] | None = None,
    timeout_s: float = 60.0,
    out: Any = None,
) -> tuple[FlightResult, PlantStub]:
    """Fly ``scenario`` against a fresh stub of ``dialect`` and return (result, stopped stub).

    ``lockstep`` (default): one virtual clock for both (``speedup`` unused), faults by
    ``each_tick(stub, flight)`` after every physics tick; else the stub runs its own thread
    at ``speedup`` and ``during(stub, flight)`` runs in a helper thread (see
    :func:`run_flight`). The stub listens (udpin) and the bridge connects with udpout, both
    on 127.0.0.1; ``stub_pushes``: the other way round, the stub sends to the bridge's udpin
    port (like ArduPilot SITL's ``udpclient`` output).
    """
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    # two real-time loops in one interpreter need short GIL slices; lockstep is one thread
    with contextlib.nullcontext() if lockstep else fast_thread_switching():
        port = free_udp_port() if stub_pushes else 0
        url = f"udpout:{LOOPBACK}:{port}" if stub_pushes else None
        stub = make_stub(dialect, sc, speedup=speedup, url=url, **(stub_overrides or {}))
        try:
            clock: Clock = LockstepClock(stub) if lockstep else WALL_CLOCK
            if not lockstep:
                stub.start()
            opts = FlyOptions(
                connect=f"udpin:{LOOPBACK}:{port}"
                if stub_pushes
                else f"udpout:{LOOPBACK}:{stub.local_port}",
                scenario=sc,
                duration_s=duration_s,
                heartbeat_timeout_s=5.0,
                quiet=out is None,
            )
            if fly_overrides:
                opts = replace(opts, **fly_overrides)
            buf = out if out is not None else io.StringIO()
            flight = Flight(opts, out=buf, clock=clock)
        except BaseException:
            stub.stop()
            raise
        result = run_flight(flight, stub, each_tick=each_tick, during=during, timeout_s=timeout_s)
        if isinstance(buf, io.StringIO):
            result.output = buf.getvalue()
    return result, stub


def once(
    when: Callable[[PlantStub, Flight], bool], action: Callable[[PlantStub, Flight], None]
) -> TickHook:
    """A tick hook that runs ``action(stub, flight)`` the first tick ``when(stub, flight)``
    holds (then never again)."""
    done = False

    def hook(stub: PlantStub, flight: Flight) -> None:
        nonlocal done
        if not done and when(stub, flight):
            done = True
            action(stub, flight)

    return hook


def control_s(flight: Flight) -> float:
    """Seconds the flight's control loop has run (its samples, 0.1 s each)."""
    return len(flight.samples["t"]) * 0.1


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (bound, read, released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def wait_until(pred: Callable[[], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
    """Poll ``pred`` until it holds or ``timeout_s`` (wall) passes."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())
