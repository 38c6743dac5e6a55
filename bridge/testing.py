"""In-process harness: the plant stub in a thread and a flight against it, over loopback.

Used by the tests (``tests/bridge/test_bridge_*.py``) and handy for experiments::

    from bridge.testing import fly_against_stub
    result, stub = fly_against_stub("px4", "circle", duration_s=10, speedup=10)
    print(result.metrics["rmse_pos_m"], result.loop["period_jitter_ms"])

Everything is bounded: a watchdog asks the flight to stop (as Ctrl-C would) after
``timeout_s`` of wall time, and the stub thread is joined with a timeout.
"""

from __future__ import annotations

import contextlib
import io
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

from ._simapi import Scenario, load_scenario
from .flight import Flight, FlightResult, FlyOptions
from .stub import PlantStub, StubConfig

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


def start_stub(
    dialect: str = "ardupilot",
    scenario: str | Scenario | None = "circle",
    *,
    speedup: float = 10.0,
    url: str | None = None,
    **overrides: Any,
) -> PlantStub:
    """A started stub listening on ``udpin:127.0.0.1:<free port>`` (see ``stub.local_port``)."""
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    plant = sc.plant if sc is not None else StubConfig().plant
    cfg = replace(StubConfig(dialect=dialect, plant=plant, speedup=speedup), **overrides)
    stub = PlantStub(url or f"udpin:{LOOPBACK}:0", cfg, out=io.StringIO())
    return stub.start()


def fly_against_stub(
    dialect: str = "ardupilot",
    scenario: str | Scenario = "circle",
    *,
    duration_s: float = 10.0,
    speedup: float = 10.0,
    stub_overrides: dict[str, Any] | None = None,
    fly_overrides: dict[str, Any] | None = None,
    during: Callable[[PlantStub, Flight], None] | None = None,
    timeout_s: float = 60.0,
    out: Any = None,
) -> tuple[FlightResult, PlantStub]:
    """Fly ``scenario`` against a fresh stub of ``dialect`` and return (result, stopped stub).

    ``during(stub, flight)`` runs in a helper thread while the flight runs (fault injection);
    it must return by itself, at the latest once ``flight.stop_requested`` is set (which
    happens when the flight ends); it is joined with a 5 s timeout. The stub listens (udpin) and
    the bridge connects
    with udpout, both on 127.0.0.1.
    """
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    with fast_thread_switching():
        stub = start_stub(dialect, sc, speedup=speedup, **(stub_overrides or {}))
        try:
            port = stub.local_port
            opts = FlyOptions(
                connect=f"udpout:{LOOPBACK}:{port}",
                scenario=sc,
                duration_s=duration_s,
                heartbeat_timeout_s=5.0,
                quiet=out is None,
            )
            if fly_overrides:
                opts = replace(opts, **fly_overrides)
            buf = out if out is not None else io.StringIO()
            flight = Flight(opts, out=buf)
            watchdog = threading.Timer(timeout_s, flight.request_stop)
            watchdog.daemon = True
            watchdog.start()
            helper = None
            if during is not None:
                helper = threading.Thread(target=during, args=(stub, flight), daemon=True)
                helper.start()
            try:
                result = flight.run()
            finally:
                watchdog.cancel()
                flight.request_stop()  # tells ``during`` helpers that the flight is over
                if helper is not None:
                    helper.join(5.0)
            if isinstance(buf, io.StringIO):
                result.output = buf.getvalue()
        finally:
            stub.stop()
    return result, stub


def wait_until(pred: Callable[[], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
    """Poll ``pred`` until it holds or ``timeout_s`` (wall) passes."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll_s)
    return bool(pred())
