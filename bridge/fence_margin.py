"""What a geofence check reports (:mod:`bridge.fence`): one point's margin to one bound
(:class:`FenceMargin`) and the summary over many points (:class:`FenceCheck`). Pure data."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class FenceMargin:
    """How far one point is from one bound of the fence.

    Attributes:
        bound: ``"x max"``, ``"x min"``, ``"y max"``, ``"y min"`` (scenario axes, relative to
            the start point), ``"radius"``, ``"min altitude"`` or ``"max altitude"``.
        limit_m: the bound (offset from the start point, radius, or altitude above home), m.
        value_m: the point's value for that bound (same meaning), m.
        margin_m: > 0 inside (distance to the bound), < 0 outside (by how much it is exceeded).
        point_m: the point (x, y, z) in the scenario frame, m.
        altitude_m: the point's altitude above home, m.
        t_s: time of the point (flight/reference time), s, if known.
        index: row of the point in the checked array, if any.
    """

    bound: str
    limit_m: float
    value_m: float
    margin_m: float
    point_m: tuple[float, float, float]
    altitude_m: float
    t_s: float | None = None
    index: int | None = None

    @property
    def inside(self) -> bool:
        return self.margin_m >= 0.0

    def describe(self, frame: str = "scenario frame") -> str:
        """One line: which bound, by how much, where (``point_m`` in ``frame``) and when."""
        b = self.bound
        if b == "radius":
            what = f"{self.value_m:.2f} m from the start point"
            side = "beyond the fence radius" if not self.inside else "inside the fence radius"
        elif b.endswith("altitude"):
            what = f"altitude {self.value_m:.2f} m"
            lo = b.startswith("min")
            if self.inside:
                side = "above the fence's min altitude" if lo else "below the fence's max altitude"
            else:
                side = "below the fence's min altitude" if lo else "above the fence's max altitude"
        else:
            axis, hi = b[0], b.endswith("max")
            what = f"{axis} {self.value_m:+.2f} m from the start point"
            if self.inside:
                side = f"inside the fence's {b}"
            else:
                side = f"{'beyond' if hi else 'below'} the fence's {b}"
        lim = f"{self.limit_m:+.2f} m" if b[0] in "xy" else f"{self.limit_m:.2f} m"
        x, y, z = self.point_m
        when = f" at t = {self.t_s:.2f} s" if self.t_s is not None else ""
        return (
            f"{what} is {abs(self.margin_m):.2f} m {side} ({lim}){when}; {frame} "
            f"({x:+.2f}, {y:+.2f}, {z:+.2f}) m"
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "bound": self.bound,
            "limit_m": self.limit_m,
            "value_m": self.value_m,
            "margin_m": self.margin_m,
            "point_m": list(self.point_m),
            "altitude_m": self.altitude_m,
            "t_s": self.t_s,
            "index": self.index,
        }


@dataclass(frozen=True)
class FenceCheck:
    """The result of checking many points (a path, a predicted trajectory).

    Attributes:
        worst: the smallest margin over the points (None: no point was checked).
        first_breach: the earliest point outside the fence (None: all inside).
        points: how many points were checked.
    """

    worst: FenceMargin | None
    first_breach: FenceMargin | None
    points: int

    @property
    def ok(self) -> bool:
        return self.first_breach is None
