"""The vehicle's boot clock seen from the bridge's clock (offset and rate)."""

from __future__ import annotations

from collections import deque

from .clock import WALL_CLOCK, Clock


class VehicleClock:
    """The vehicle's boot clock seen from the bridge's clock (``clock``: the wall clock in
    flight, a lockstep test's virtual clock).

    ``t_vehicle ~ t_last + rate (wall - wall_last)``, "wall" meaning ``clock``'s time, s.

    ``rate`` (vehicle seconds per second of ``clock``) is estimated over the last ``window_s``
    of it; until two samples span ``min_span_s`` it is ``default_rate``.
    """

    def __init__(
        self,
        window_s: float = 2.0,
        min_span_s: float = 0.2,
        default_rate: float = 1.0,
        clock: Clock = WALL_CLOCK,
    ) -> None:
        self.clock = clock
        self.window_s = window_s
        self.min_span_s = min_span_s
        self.default_rate = default_rate
        self._samples: deque[tuple[float, float]] = deque()
        self.last_vehicle_s: float | None = None
        self.last_wall_s = 0.0
        self.resets = 0

    def update(self, vehicle_s: float, wall_s: float) -> None:
        if self.last_vehicle_s is not None and vehicle_s < self.last_vehicle_s - 1.0:
            self._samples.clear()  # the vehicle rebooted (clock went back)
            self.resets += 1
            self.last_vehicle_s = None
        if self.last_vehicle_s is not None and vehicle_s < self.last_vehicle_s:
            return  # reordered / older sample: keep the newest
        self.last_vehicle_s = vehicle_s
        self.last_wall_s = wall_s
        self._samples.append((wall_s, vehicle_s))
        while len(self._samples) > 2 and self._samples[0][0] < wall_s - self.window_s:
            self._samples.popleft()

    @property
    def known(self) -> bool:
        return self.last_vehicle_s is not None

    def restart(self) -> None:
        """Forget the rate samples (e.g. after reading a backlog in one burst)."""
        self._samples.clear()

    def span_s(self) -> float:
        """Wall time covered by the samples the rate is estimated from."""
        return self._samples[-1][0] - self._samples[0][0] if len(self._samples) >= 2 else 0.0

    @property
    def rate(self) -> float:
        if len(self._samples) >= 2:
            (w0, v0), (w1, v1) = self._samples[0], self._samples[-1]
            if w1 - w0 >= self.min_span_s and v1 > v0:
                return min(max((v1 - v0) / (w1 - w0), 0.01), 1000.0)
        return self.default_rate

    def now(self, wall_s: float | None = None) -> float:
        """Predicted vehicle time now (s); 0 if the clock was never seen."""
        if self.last_vehicle_s is None:
            return 0.0
        w = self.clock.monotonic() if wall_s is None else wall_s
        return self.last_vehicle_s + self.rate * (w - self.last_wall_s)

    def wall_duration(self, vehicle_s: float) -> float:
        """Wall seconds that ``vehicle_s`` vehicle seconds are expected to take."""
        return vehicle_s / self.rate
