"""Geometric paths ``S(theta)`` with derivatives up to third order (SPEC section 2).

Every path maps the path parameter ``theta`` to an inertial position (m, z up) and
returns ``d^k S / d theta^k`` for k = 0..3, vectorized over ``theta``. Timing
(``theta = v_t t``) is applied by :class:`rti_nmpc.reference.Reference`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError, PathError

Array = NDArray[np.float64]


def _vec3(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(name, value, "give three numbers [x, y, z] in metres") from None
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ConfigError(name, value, "give three finite numbers [x, y, z] in metres")
    return (out[0], out[1], out[2])


def _finite(name: str, value: float, positive: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(name, value, "give a number") from None
    if not math.isfinite(v) or (positive and v <= 0.0):
        raise ConfigError(name, value, "must be a finite number" + (" > 0" if positive else ""))
    return v


class ReferencePath(ABC):
    """A path ``S(theta)`` in the inertial frame (m, z up)."""

    kind: ClassVar[str] = ""

    @abstractmethod
    def derivatives(self, theta: Array) -> Array:
        """``[S, S', S'', S''']`` at each ``theta``: shape ``(4, len(theta), 3)``."""

    def position(self, theta: float | Array) -> Array:
        """``S(theta)``, shape ``(..., 3)``."""
        th = np.atleast_1d(np.asarray(theta, dtype=float))
        out = self.derivatives(th)[0]
        return out[0] if np.ndim(theta) == 0 else out

    @abstractmethod
    def to_mapping(self) -> dict[str, Any]:
        """Parameters as a TOML-ready table (``kind`` included)."""


def _trig_block(theta: Array, omega: float) -> tuple[Array, Array]:
    """cos/sin derivative ladders: d^k cos(w th) and d^k sin(w th), shape (4, M)."""
    c, s = np.cos(omega * theta), np.sin(omega * theta)
    w = omega
    cos_d = np.stack([c, -w * s, -(w**2) * c, w**3 * s])
    sin_d = np.stack([s, w * c, -(w**2) * s, -(w**3) * c])
    return cos_d, sin_d


@dataclass(frozen=True)
class Circle(ReferencePath):
    """``x = cx + r cos th``, ``y = cy + r sin th``, ``z = cz + a_z cos th`` (tilted circle).

    The paper's circle (Appendix F.2) is ``r = 0.5``, centre ``(0, 0, 3)``, ``a_z = -2``.
    """

    radius_m: float = 0.5
    center_m: tuple[float, float, float] = (0.0, 0.0, 3.0)
    z_amplitude_m: float = -2.0
    kind: ClassVar[str] = "circle"

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius_m", _finite("radius_m", self.radius_m, positive=True))
        object.__setattr__(self, "center_m", _vec3("center_m", self.center_m))
        object.__setattr__(self, "z_amplitude_m", _finite("z_amplitude_m", self.z_amplitude_m))

    @classmethod
    def paper(cls) -> Circle:
        """The circle of Appendix F.2: x = 0.5 cos th, y = 0.5 sin th, z = 3 - 2 cos th."""
        return cls()

    def derivatives(self, theta: Array) -> Array:
        c, s = _trig_block(theta, 1.0)
        out = np.zeros((4, theta.size, 3))
        out[:, :, 0] = self.radius_m * c
        out[:, :, 1] = self.radius_m * s
        out[:, :, 2] = self.z_amplitude_m * c
        out[0] += np.asarray(self.center_m)
        return out

    def to_mapping(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "radius_m": self.radius_m,
            "center_m": list(self.center_m),
            "z_amplitude_m": self.z_amplitude_m,
        }


@dataclass(frozen=True)
class Sine(ReferencePath):
    """``x = x0 + th``, ``y = y0 + A sin(w th)``, ``z = z0`` (Appendix F.2: A = 1, w = 1)."""

    amplitude_m: float = 1.0
    wavenumber: float = 1.0
    origin_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    kind: ClassVar[str] = "sine"

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude_m", _finite("amplitude_m", self.amplitude_m))
        object.__setattr__(
            self, "wavenumber", _finite("wavenumber", self.wavenumber, positive=True)
        )
        object.__setattr__(self, "origin_m", _vec3("origin_m", self.origin_m))

    def derivatives(self, theta: Array) -> Array:
        _, s = _trig_block(theta, self.wavenumber)
        out = np.zeros((4, theta.size, 3))
        out[0, :, 0] = theta
        out[1, :, 0] = 1.0
        out[:, :, 1] = self.amplitude_m * s
        out[0] += np.asarray(self.origin_m)
        return out

    def to_mapping(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "amplitude_m": self.amplitude_m,
            "wavenumber": self.wavenumber,
            "origin_m": list(self.origin_m),
        }


@dataclass(frozen=True)
class Line(ReferencePath):
    """``S(th) = start + th * direction/|direction|`` (theta is arc length in m)."""

    start_m: tuple[float, float, float] = (0.0, -1.0, 1.0)
    direction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    kind: ClassVar[str] = "line"

    def __post_init__(self) -> None:
        object.__setattr__(self, "start_m", _vec3("start_m", self.start_m))
        d = _vec3("direction", self.direction)
        n = math.sqrt(sum(v * v for v in d))
        if n < 1e-12:
            raise ConfigError("direction", self.direction, "must be a non-zero vector")
        object.__setattr__(self, "direction", (d[0] / n, d[1] / n, d[2] / n))

    def derivatives(self, theta: Array) -> Array:
        out = np.zeros((4, theta.size, 3))
        d = np.asarray(self.direction)
        out[0] = np.asarray(self.start_m) + theta[:, None] * d
        out[1] = d
        return out

    def to_mapping(self) -> dict[str, Any]:
        return {"kind": self.kind, "start_m": list(self.start_m), "direction": list(self.direction)}


@dataclass(frozen=True)
class Helix(ReferencePath):
    """``x = cx + r cos th``, ``y = cy + r sin th``, ``z = cz + pitch th`` (pitch in m/rad)."""

    radius_m: float = 1.0
    pitch_m_per_rad: float = 0.1
    center_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    kind: ClassVar[str] = "helix"

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius_m", _finite("radius_m", self.radius_m, positive=True))
        object.__setattr__(
            self, "pitch_m_per_rad", _finite("pitch_m_per_rad", self.pitch_m_per_rad)
        )
        object.__setattr__(self, "center_m", _vec3("center_m", self.center_m))

    def derivatives(self, theta: Array) -> Array:
        c, s = _trig_block(theta, 1.0)
        out = np.zeros((4, theta.size, 3))
        out[:, :, 0] = self.radius_m * c
        out[:, :, 1] = self.radius_m * s
        out[0, :, 2] = self.pitch_m_per_rad * theta
        out[1, :, 2] = self.pitch_m_per_rad
        out[0] += np.asarray(self.center_m)
        return out

    def to_mapping(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "radius_m": self.radius_m,
            "pitch_m_per_rad": self.pitch_m_per_rad,
            "center_m": list(self.center_m),
        }


@dataclass(frozen=True)
class Lemniscate(ReferencePath):
    """Lemniscate of Gerono (figure eight): ``x = cx + a cos th``, ``y = cy + a/2 sin 2th``."""

    half_width_m: float = 1.0
    center_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    kind: ClassVar[str] = "lemniscate"

    def __post_init__(self) -> None:
        object.__setattr__(self, "half_width_m", _finite("half_width_m", self.half_width_m, True))
        object.__setattr__(self, "center_m", _vec3("center_m", self.center_m))

    def derivatives(self, theta: Array) -> Array:
        c, _ = _trig_block(theta, 1.0)
        _, s2 = _trig_block(theta, 2.0)
        out = np.zeros((4, theta.size, 3))
        out[:, :, 0] = self.half_width_m * c
        out[:, :, 1] = 0.5 * self.half_width_m * s2
        out[0] += np.asarray(self.center_m)
        return out

    def to_mapping(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "half_width_m": self.half_width_m,
            "center_m": list(self.center_m),
        }


@dataclass(frozen=True)
class Waypoints(ReferencePath):
    """Smooth interpolating spline through waypoints, parameterized by chord length (m).

    Quintic (degree ``min(5, n - 1)``) B-spline through the points, so derivatives up
    to third order are continuous with six or more points. Beyond the last waypoint the
    path holds the end point (zero derivatives): the vehicle hovers there.
    """

    points_m: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))
    kind: ClassVar[str] = "waypoints"
    _spline: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pts = tuple(_vec3(f"points_m[{i}]", p) for i, p in enumerate(self.points_m))
        if len(pts) < 2:
            raise PathError(f"points_m: got {len(pts)} waypoint(s); give at least two [x, y, z]")
        arr = np.asarray(pts)
        seg = np.linalg.norm(np.diff(arr, axis=0), axis=1)
        if np.any(seg < 1e-6):
            i = int(np.argmin(seg))
            raise PathError(f"points_m: waypoints {i} and {i + 1} coincide; remove the duplicate")
        from scipy.interpolate import make_interp_spline

        s = np.concatenate([[0.0], np.cumsum(seg)])
        k = min(5, len(pts) - 1)
        object.__setattr__(self, "points_m", pts)
        object.__setattr__(self, "_spline", make_interp_spline(s, arr, k=k))

    @property
    def length_m(self) -> float:
        """Chord length of the polyline (the path parameter's range)."""
        return float(self._spline.t[-1])

    def derivatives(self, theta: Array) -> Array:
        th = np.clip(theta, 0.0, self.length_m)
        inside = (theta >= 0.0) & (theta <= self.length_m)
        out = np.zeros((4, theta.size, 3))
        out[0] = self._spline(th)
        for k in (1, 2, 3):
            if k <= self._spline.k:
                out[k] = self._spline(th, nu=k) * inside[:, None]
        return out

    def to_mapping(self) -> dict[str, Any]:
        return {"kind": self.kind, "points_m": [list(p) for p in self.points_m]}


PATH_KINDS: dict[str, type[ReferencePath]] = {
    cls.kind: cls for cls in (Circle, Sine, Line, Helix, Lemniscate, Waypoints)
}


def path_from_mapping(table: Mapping[str, Any]) -> ReferencePath:
    """Build a path from ``{kind = "...", <parameters>}``; unknown kind/keys raise ConfigError."""
    kind = table.get("kind")
    if kind not in PATH_KINDS:
        raise ConfigError("path.kind", kind, f"use one of: {', '.join(sorted(PATH_KINDS))}")
    cls = PATH_KINDS[str(kind)]
    params = {k: v for k, v in table.items() if k != "kind"}
    allowed = [f.name for f in cls.__dataclass_fields__.values() if f.init]  # type: ignore[attr-defined]
    for key in params:
        if key not in allowed:
            raise ConfigError(
                f"path.{key}",
                params[key],
                f"unknown key for kind {kind!r}; allowed: {', '.join(allowed)}",
            )
    if "points_m" in params:
        params["points_m"] = tuple(tuple(p) for p in params["points_m"])
    for key in ("center_m", "origin_m", "start_m", "direction"):
        if key in params:
            params[key] = tuple(params[key])
    return cls(**params)
