"""The geofence of ``rti-nmpc fly`` and of the identification step test (pure: no MAVLink, no I/O).

A :class:`Fence` is a horizontal shape around the *start point* plus an altitude band:

* horizontally, a box (bounds on ``x - x_start`` and ``y - y_start`` along the scenario
  frame's axes, m) or a circle (``radius_m`` around the start point);
* vertically, ``min_alt_m <= altitude <= max_alt_m``, where the altitude is metres above the
  vehicle's local origin (home on ArduPilot and PX4), z up.

Points are given in the **scenario frame** (the controller frame, ENU, z up; see
:class:`bridge.frames.Anchor`): the fence stores where the start point is in that frame
(``center_m``) and how scenario z maps to altitude (``altitude = z + alt_offset_m``; a flight
with ``--origin start`` has ``alt_offset_m = anchor.offset_m[2]``, with ``--origin local``
it is 0). :meth:`Fence.placed` sets both. The anchor only rotates about z, so a box is
aligned with the scenario's axes (with ``--origin local`` these are east and north).

The ``--fence`` syntax (:func:`parse_fence_spec`): parts separated by spaces or ``;``, each
optional; what is not given is derived from the scenario (:func:`derive_fence`)::

    box:H             square box, half-width H m around the start point
    box:HX,HY         box of half-widths HX (scenario x) and HY (scenario y), m
    box:X0..X1,Y0..Y1 box from X0 to X1 and Y0 to Y1, m relative to the start point
    radius:R          circle of radius R m around the start point
    alt:MIN..MAX      altitude band, m above home (either side may be left out: derived)
    margin:M          margin of the derived shape around the reference path (default 1 m)

e.g. ``--fence "radius:5 alt:0.5..8"``, ``--fence box:3,3``, ``--fence margin:2``.

Margins (:meth:`Fence.margin`): each bound gives ``limit - value`` on its side, > 0 inside;
the point's margin is the smallest one (inside: the distance to the nearest face of the
fence; outside: minus the largest exceedance of one bound).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from bridge.fence_margin import FenceCheck, FenceMargin
from rti_nmpc.errors import ConfigError

__all__ = [
    "Fence",
    "FenceCheck",
    "FenceError",
    "FenceMargin",
    "FenceSpec",
    "derive_fence",
    "parse_fence_spec",
    "path_times",
]

Array = NDArray[np.float64]

SHAPES = ("box", "radius")
DEFAULT_MARGIN_M = 1.0
"""Default margin of a derived fence around the reference path, horizontally and upwards, m."""
DEFAULT_ALT_MARGIN_DOWN_M = 0.5
"""Default margin of a derived fence below the lowest point of the path / take-off, m."""
MIN_ALT_FLOOR_M = 0.3
"""A derived minimum altitude is never below this (m above home)."""
PATH_STEP_S = 0.02
"""Time step of the dense path check, s."""

FENCE_SYNTAX = (
    "parts separated by spaces or ';': box:H | box:HX,HY | box:X0..X1,Y0..Y1 | radius:R, "
    "alt:MIN..MAX (m above home; either side may be empty), margin:M; "
    'e.g. --fence "radius:5 alt:0.5..8"'
)


class FenceError(ConfigError):
    """A fence option is invalid; names the option, the value and the fix (a ValueError)."""


class ReferenceLike(Protocol):
    """Anything with ``sample(times) -> .state (M, 8)``, e.g. :class:`rti_nmpc.Reference`."""

    def sample(self, t_s: ArrayLike, psi_hint: float | None = None) -> Any: ...


def _finite(option: str, value: Any, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise FenceError(option, value, f"give {what}") from None
    if not math.isfinite(v):
        raise FenceError(option, value, f"give {what}")
    return v


@dataclass(frozen=True)
class Fence:
    """A validated geofence (see the module docstring for the frames).

    Attributes:
        shape: ``"box"`` or ``"radius"``.
        x_min_m, x_max_m, y_min_m, y_max_m: box bounds relative to the start point along the
            scenario axes, m (``x_min_m <= 0 <= x_max_m``; unused for a circle).
        radius_m: circle radius around the start point, m (``shape == "radius"``).
        min_alt_m, max_alt_m: altitude band, m above home (z up).
        center_m: the start point (x, y) in the scenario frame, m.
        alt_offset_m: ``altitude = scenario z + alt_offset_m``, m.
        option: the option the values came from (named in errors), e.g. ``"--fence"``.
    """

    shape: str = "box"
    x_min_m: float = -3.0
    x_max_m: float = 3.0
    y_min_m: float = -3.0
    y_max_m: float = 3.0
    radius_m: float = 0.0
    min_alt_m: float = 0.5
    max_alt_m: float = 8.0
    center_m: tuple[float, float] = (0.0, 0.0)
    alt_offset_m: float = 0.0
    option: str = field(default="--fence", compare=False)

    def __post_init__(self) -> None:
        o = self.option
        if self.shape not in SHAPES:
            raise FenceError(o, self.shape, "the shape is 'box' or 'radius'; " + FENCE_SYNTAX)
        for name in ("x_min_m", "x_max_m", "y_min_m", "y_max_m", "radius_m", "alt_offset_m"):
            object.__setattr__(self, name, _finite(o, getattr(self, name), "finite numbers (m)"))
        lo = _finite(o, self.min_alt_m, "a finite minimum altitude (m above home)")
        hi = _finite(o, self.max_alt_m, "a finite maximum altitude (m above home)")
        object.__setattr__(self, "min_alt_m", lo)
        object.__setattr__(self, "max_alt_m", hi)
        c = tuple(_finite(o, v, "a finite start point (m)") for v in self.center_m)
        if len(c) != 2:
            raise FenceError(o, self.center_m, "the start point is (x, y) in m")
        object.__setattr__(self, "center_m", (c[0], c[1]))
        if self.shape == "box":
            for lo_b, hi_b, ax in (
                (self.x_min_m, self.x_max_m, "x"),
                (self.y_min_m, self.y_max_m, "y"),
            ):
                if not (lo_b <= 0.0 <= hi_b and hi_b - lo_b > 0.0):
                    raise FenceError(
                        o,
                        f"box {ax} {lo_b:g}..{hi_b:g}",
                        f"the box must contain the start point: give {ax} bounds MIN..MAX with "
                        "MIN <= 0 <= MAX and MIN < MAX (or half-widths > 0: box:HX,HY)",
                    )
        elif not self.radius_m > 0.0:
            raise FenceError(o, f"radius:{self.radius_m:g}", "give a radius > 0 m (radius:R)")
        if not lo < hi:
            raise FenceError(
                o,
                f"alt:{lo:g}..{hi:g}",
                "give the altitude band as alt:MIN..MAX with MIN < MAX (m above home)",
            )
        if lo < 0.0:
            raise FenceError(
                o, f"alt:{lo:g}..{hi:g}", "the minimum altitude is m above home: give MIN >= 0"
            )

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def box(
        cls, half_x_m: float, half_y_m: float, min_alt_m: float, max_alt_m: float, **kw: Any
    ) -> Fence:
        """A box of half-widths ``half_x_m``, ``half_y_m`` around the start point."""
        hx = _finite(kw.get("option", "--fence"), half_x_m, "half-widths > 0 m")
        hy = _finite(kw.get("option", "--fence"), half_y_m, "half-widths > 0 m")
        return cls("box", -hx, hx, -hy, hy, 0.0, min_alt_m, max_alt_m, **kw)

    @classmethod
    def circle(cls, radius_m: float, min_alt_m: float, max_alt_m: float, **kw: Any) -> Fence:
        """A circle of ``radius_m`` around the start point."""
        return cls("radius", 0.0, 0.0, 0.0, 0.0, radius_m, min_alt_m, max_alt_m, **kw)

    def placed(self, center_m: ArrayLike, alt_offset_m: float) -> Fence:
        """The same fence around the start point ``center_m`` (x, y, scenario frame, m), with
        ``altitude = scenario z + alt_offset_m``."""
        c = np.asarray(center_m, dtype=float).reshape(-1)
        return replace(self, center_m=(float(c[0]), float(c[1])), alt_offset_m=float(alt_offset_m))

    # -- geometry -------------------------------------------------------------------------------
    def _bound_margins(self, pts: Array) -> tuple[list[str], Array, Array, Array]:
        """(bound names, limits (B,), values (M, B), margins (M, B)) for points (M, >=3)."""
        dx = pts[:, 0] - self.center_m[0]
        dy = pts[:, 1] - self.center_m[1]
        alt = pts[:, 2] + self.alt_offset_m
        if self.shape == "box":
            names = ["x max", "x min", "y max", "y min"]
            limits = [self.x_max_m, self.x_min_m, self.y_max_m, self.y_min_m]
            values = [dx, dx, dy, dy]
            margins = [self.x_max_m - dx, dx - self.x_min_m, self.y_max_m - dy, dy - self.y_min_m]
        else:
            r = np.hypot(dx, dy)
            names, limits, values, margins = ["radius"], [self.radius_m], [r], [self.radius_m - r]
        names += ["min altitude", "max altitude"]
        limits += [self.min_alt_m, self.max_alt_m]
        values += [alt, alt]
        margins += [alt - self.min_alt_m, self.max_alt_m - alt]
        return names, np.array(limits), np.stack(values, axis=1), np.stack(margins, axis=1)

    @staticmethod
    def _points(points: ArrayLike) -> Array:
        p = np.asarray(points, dtype=float)
        if p.ndim == 1:
            p = p.reshape(1, -1)
        if p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(
                f"fence points: expected (M, 3+) positions (x, y, z scenario frame), got shape "
                f"{np.shape(points)}"
            )
        return p

    def margins(self, point: ArrayLike) -> list[FenceMargin]:
        """Every bound's margin for one point (x, y, z[, ...]) in the scenario frame."""
        p = self._points(point)[:1]
        names, limits, values, margins = self._bound_margins(p)
        return [self._margin(p, names, limits, values, margins, 0, j) for j in range(len(names))]

    def _margin(
        self,
        p: Array,
        names: list[str],
        limits: Array,
        values: Array,
        margins: Array,
        i: int,
        j: int,
        t_s: Array | None = None,
        index: bool = False,
    ) -> FenceMargin:
        return FenceMargin(
            bound=names[j],
            limit_m=float(limits[j]),
            value_m=float(values[i, j]),
            margin_m=float(margins[i, j]),
            point_m=(float(p[i, 0]), float(p[i, 1]), float(p[i, 2])),
            altitude_m=float(p[i, 2] + self.alt_offset_m),
            t_s=None if t_s is None else float(t_s[i]),
            index=i if index else None,
        )

    def margin(self, point: ArrayLike) -> FenceMargin:
        """The point's smallest bound margin (> 0 inside: distance to the nearest face)."""
        return min(self.margins(point), key=lambda m: m.margin_m)

    def distance_m(self, point: ArrayLike) -> float:
        """Signed margin of one point, m: > 0 inside, < 0 outside (see :meth:`margin`)."""
        return self.margin(point).margin_m

    def contains(self, point: ArrayLike) -> bool:
        """True when the point (x, y, z scenario frame) is inside or on the fence."""
        return self.distance_m(point) >= 0.0

    def check_points(self, points: ArrayLike, t_s: ArrayLike | None = None) -> FenceCheck:
        """Check every row of ``points`` (M, 3+) (scenario frame); ``t_s`` (M,) their times."""
        p = self._points(points)
        if p.shape[0] == 0:
            return FenceCheck(None, None, 0)
        tt = None if t_s is None else np.asarray(t_s, dtype=float).reshape(-1)
        if tt is not None and tt.shape[0] != p.shape[0]:
            raise ValueError(f"fence check: {p.shape[0]} points but {tt.shape[0]} times")
        names, limits, values, margins = self._bound_margins(p)
        if not np.all(np.isfinite(margins)):
            bad = int(np.argmax(~np.all(np.isfinite(margins), axis=1)))
            raise ValueError(f"fence check: point {bad} is not finite: {p[bad, :3].tolist()}")
        j_row = np.argmin(margins, axis=1)
        m_row = margins[np.arange(p.shape[0]), j_row]
        iw = int(np.argmin(m_row))
        worst = self._margin(p, names, limits, values, margins, iw, int(j_row[iw]), tt, True)
        out = np.flatnonzero(m_row < 0.0)
        first = None
        if out.size:
            i0 = int(out[0])
            first = self._margin(p, names, limits, values, margins, i0, int(j_row[i0]), tt, True)
        return FenceCheck(worst, first, int(p.shape[0]))

    def check_prediction(
        self, x_pred: ArrayLike | None, t0_s: float | None = None, dt_s: float | None = None
    ) -> FenceCheck:
        """Check a controller's predicted trajectory ``x_pred`` (N+1, 8), scenario frame, z up
        (``StepResult.x_pred``; None: nothing to check, ok). With ``t0_s`` and ``dt_s`` the
        breach carries its time ``t0_s + i dt_s``."""
        if x_pred is None:
            return FenceCheck(None, None, 0)
        xp = self._points(x_pred)
        t = None
        if t0_s is not None and dt_s is not None:
            t = t0_s + dt_s * np.arange(xp.shape[0])
        return self.check_points(xp, t)

    def check_path(
        self, reference: ReferenceLike, t_end_s: float, *, step_s: float = PATH_STEP_S
    ) -> FenceCheck:
        """Check the reference path densely over [0, ``t_end_s``] (every ``step_s``)."""
        times = path_times(t_end_s, step_s)
        return self.check_points(reference.sample(times).state[:, :3], times)

    # -- reporting -----------------------------------------------------------------------------
    def describe(self) -> str:
        """One line, e.g. ``box x -1.50..+1.50 m, y -1.50..+1.50 m around the start point,
        altitude 0.50..6.00 m above home``."""
        if self.shape == "box":
            h = (
                f"box x {self.x_min_m:+.2f}..{self.x_max_m:+.2f} m, "
                f"y {self.y_min_m:+.2f}..{self.y_max_m:+.2f} m"
            )
        else:
            h = f"radius {self.radius_m:.2f} m"
        return f"{h} around the start point, altitude {self.min_alt_m:.2f}..{self.max_alt_m:.2f} m"

    def spec(self) -> str:
        """The ``--fence`` text that gives this fence (round trip with :func:`parse_fence_spec`)."""
        if self.shape == "box":
            h = f"box:{self.x_min_m:g}..{self.x_max_m:g},{self.y_min_m:g}..{self.y_max_m:g}"
        else:
            h = f"radius:{self.radius_m:g}"
        return f"{h} alt:{self.min_alt_m:g}..{self.max_alt_m:g}"

    @classmethod
    def from_dict(cls, d: dict[str, Any], option: str = "--fence") -> Fence:
        """The fence of :meth:`as_dict` (e.g. from a flight's JSON summary)."""
        x = d.get("x_m", (0.0, 0.0))
        y = d.get("y_m", (0.0, 0.0))
        c = d.get("center_m", (0.0, 0.0))
        return cls(
            str(d["shape"]),
            float(x[0]),
            float(x[1]),
            float(y[0]),
            float(y[1]),
            float(d.get("radius_m", 0.0)),
            float(d["min_alt_m"]),
            float(d["max_alt_m"]),
            (float(c[0]), float(c[1])),
            float(d.get("alt_offset_m", 0.0)),
            option=option,
        )

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "shape": self.shape,
            "min_alt_m": self.min_alt_m,
            "max_alt_m": self.max_alt_m,
            "center_m": list(self.center_m),
            "alt_offset_m": self.alt_offset_m,
            "spec": self.spec(),
        }
        if self.shape == "box":
            d.update(x_m=[self.x_min_m, self.x_max_m], y_m=[self.y_min_m, self.y_max_m])
        else:
            d["radius_m"] = self.radius_m
        return d


def path_times(t_end_s: float, step_s: float = PATH_STEP_S) -> Array:
    """Times 0, step, ..., t_end (t_end included), s."""
    if not (math.isfinite(t_end_s) and t_end_s >= 0.0 and math.isfinite(step_s) and step_s > 0):
        raise ValueError(f"path times: t_end {t_end_s!r} >= 0 and step {step_s!r} > 0 needed")
    n = max(1, math.ceil(t_end_s / step_s - 1e-9))
    return np.linspace(0.0, float(t_end_s), n + 1)


# -- the --fence syntax ----------------------------------------------------------------------
@dataclass(frozen=True)
class FenceSpec:
    """A parsed ``--fence`` text; parts left out (None) are derived from the scenario.

    Attributes:
        shape: ``"box"``, ``"radius"`` or None (derived: a box).
        x_m, y_m: box bounds relative to the start point, m.
        radius_m: circle radius, m.
        min_alt_m, max_alt_m: altitude band, m above home.
        margin_m: margin of the derived parts, m.
        text: the text it was parsed from.
    """

    shape: str | None = None
    x_m: tuple[float, float] | None = None
    y_m: tuple[float, float] | None = None
    radius_m: float | None = None
    min_alt_m: float | None = None
    max_alt_m: float | None = None
    margin_m: float | None = None
    text: str = ""


_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(rf"^\s*({_NUM})?\s*\.\.\s*({_NUM})?\s*$")


def _num(option: str, text: str, part: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FenceError(option, part, f"{what}; {FENCE_SYNTAX}") from None
    if not math.isfinite(v):
        raise FenceError(option, part, f"{what}; {FENCE_SYNTAX}")
    return v


def _range(
    option: str, text: str, part: str, allow_open: bool
) -> tuple[float | None, float | None]:
    m = _RANGE.match(text)
    if m is None:
        raise FenceError(option, part, f"give a range MIN..MAX; {FENCE_SYNTAX}")
    lo = None if m.group(1) is None else float(m.group(1))
    hi = None if m.group(2) is None else float(m.group(2))
    if not allow_open and (lo is None or hi is None):
        raise FenceError(option, part, f"give both ends of the range MIN..MAX; {FENCE_SYNTAX}")
    return lo, hi


def _parse_box(option: str, val: str, part: str) -> dict[str, Any]:
    """``box:H``, ``box:HX,HY`` or ``box:X0..X1,Y0..Y1`` (m)."""
    axes = val.split(",")
    if len(axes) == 1:
        axes = axes * 2
    if len(axes) != 2:
        raise FenceError(option, part, "give box:H, box:HX,HY or box:X0..X1,Y0..Y1")
    bounds = []
    for a in axes:
        if ".." in a:
            lo, hi = _range(option, a, part, allow_open=False)
            assert lo is not None and hi is not None  # allow_open=False gives both ends
            bounds.append((lo, hi))
        else:
            h = _num(option, a, part, "give half-widths > 0 m")
            if not h > 0:
                raise FenceError(option, part, "give half-widths > 0 m (box:HX,HY)")
            bounds.append((-h, h))
    return {"shape": "box", "x_m": bounds[0], "y_m": bounds[1]}


def _parse_radius(option: str, val: str, part: str) -> dict[str, Any]:
    r = _num(option, val, part, "give a radius > 0 m")
    if not r > 0:
        raise FenceError(option, part, "give a radius > 0 m (radius:R)")
    return {"shape": "radius", "radius_m": r}


def _parse_alt(option: str, val: str, part: str) -> dict[str, Any]:
    lo, hi = _range(option, val, part, allow_open=True)
    if lo is None and hi is None:
        raise FenceError(option, part, "give at least one end: alt:MIN..MAX")
    return {"min_alt_m": lo, "max_alt_m": hi}


def _parse_margin(option: str, val: str, part: str) -> dict[str, Any]:
    m = _num(option, val, part, "give a margin >= 0 m")
    if not m >= 0:
        raise FenceError(option, part, "give a margin >= 0 m (margin:M)")
    return {"margin_m": m}


_PART_PARSERS = {
    "box": _parse_box,
    "radius": _parse_radius,
    "alt": _parse_alt,
    "margin": _parse_margin,
}


def parse_fence_spec(text: str, option: str = "--fence") -> FenceSpec:
    """Parse the ``--fence`` syntax (module docstring). Raises :class:`FenceError`."""
    parts = [p for p in re.split(r"[;\s]+", text.strip()) if p]
    if not parts:
        raise FenceError(option, text, f"give at least one part; {FENCE_SYNTAX}")
    kw: dict[str, Any] = {}
    seen: set[str] = set()
    for part in parts:
        key, sep, val = part.partition(":")
        key = key.lower()
        if not sep or not val:
            raise FenceError(option, part, f"each part is KEY:VALUE; {FENCE_SYNTAX}")
        group = "shape" if key in SHAPES else key
        if group in seen:
            raise FenceError(option, text, f"{group} is given twice; give it once")
        seen.add(group)
        parse = _PART_PARSERS.get(key)
        if parse is None:
            raise FenceError(option, part, f"unknown part {key!r}; {FENCE_SYNTAX}")
        kw.update(parse(option, val, part))
    return FenceSpec(text=text, **kw)


# -- defaults from the scenario --------------------------------------------------------------
def derive_fence(
    reference: ReferenceLike,
    t_end_s: float,
    start_m: ArrayLike,
    alt_offset_m: float,
    takeoff_alt_m: float | None = None,
    spec: FenceSpec | None = None,
    *,
    step_s: float = PATH_STEP_S,
    option: str = "--fence",
) -> Fence:
    """The fence of a flight: ``spec``'s parts, the rest derived from the reference path.

    Derived (margin ``M``, default :data:`DEFAULT_MARGIN_M`): a box around the start point
    spanning the path's bounding box over [0, ``t_end_s``] plus ``M`` on every side; altitudes
    from ``min(path, take-off) - 0.5 m`` (never below :data:`MIN_ALT_FLOOR_M`) to
    ``max(path, take-off) + M``. With ``shape`` radius and no radius: the path's farthest
    horizontal distance from the start point plus ``M``.

    Args:
        reference: the scenario's reference (``sc.reference()``), scenario frame.
        t_end_s: last reference time the flight uses (duration + the controller's horizon), s.
        start_m: the start point (x, y[, z]) in the scenario frame (``sc.x0``), m.
        alt_offset_m: ``altitude = scenario z + alt_offset_m`` for this flight, m.
        takeoff_alt_m: the altitude control starts at (m above home); None: the start point's.
    """
    sp = spec if spec is not None else FenceSpec()
    s = np.asarray(start_m, dtype=float).reshape(-1)
    times = path_times(t_end_s, step_s)
    pts = reference.sample(times).state[:, :3]
    dx = pts[:, 0] - s[0]
    dy = pts[:, 1] - s[1]
    alt = pts[:, 2] + alt_offset_m
    if takeoff_alt_m is None:
        takeoff_alt_m = float(s[2]) + alt_offset_m if s.size >= 3 else float(alt[0])
    m = DEFAULT_MARGIN_M if sp.margin_m is None else sp.margin_m
    lo_path = min(float(alt.min()), float(takeoff_alt_m))
    hi_path = max(float(alt.max()), float(takeoff_alt_m))
    min_alt = sp.min_alt_m
    if min_alt is None:
        min_alt = max(MIN_ALT_FLOOR_M, lo_path - min(m, DEFAULT_ALT_MARGIN_DOWN_M))
    max_alt = sp.max_alt_m
    if max_alt is None:
        max_alt = max(hi_path + m, min_alt + m, min_alt + 0.1)
    if sp.shape == "radius":
        r = sp.radius_m if sp.radius_m is not None else float(np.hypot(dx, dy).max()) + m
        fence = Fence.circle(r, min_alt, max_alt, option=option)
    else:
        xb = sp.x_m or (min(0.0, float(dx.min())) - m, max(0.0, float(dx.max())) + m)
        yb = sp.y_m or (min(0.0, float(dy.min())) - m, max(0.0, float(dy.max())) + m)
        if xb[1] - xb[0] <= 0:
            xb = (xb[0] - 0.1, xb[1] + 0.1)
        if yb[1] - yb[0] <= 0:
            yb = (yb[0] - 0.1, yb[1] + 0.1)
        fence = Fence("box", xb[0], xb[1], yb[0], yb[1], 0.0, min_alt, max_alt, option=option)
    return fence.placed(s[:2], alt_offset_m)
