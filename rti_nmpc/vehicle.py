"""Vehicle parameters of the velocity-command model (SPEC section 1).

Each body axis (forward u, lateral v, vertical w, yaw rate r) is a first-order lag

    v_dot_i = -1/tau_i v_i + K_i/tau_i u_i      (S = diag(-1/tau), F = diag(K/tau))

driven by the normalized input ``u_i`` in [-u_max, u_max]. ``input_scale`` maps one unit
of normalized input to a physical setpoint at the MAVLink boundary (m/s for u, v, w and
rad/s for r).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import ConfigError, FileFormatError
from .tomlfile import check_keys, expect_table, load_toml

AXES = ("u", "v", "w", "r")
_VEHICLE_KEYS = (
    "name",
    "gain",
    "tau_s",
    "input_scale",
    "delay_s",
    "description",
    "disturbance_bandwidth_rad_s",
    "disturbance_lead_s",
)


def _four_positive(name: str, values: Sequence[float]) -> tuple[float, float, float, float]:
    try:
        arr = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ConfigError(name, values, "give four numbers, one per axis (u, v, w, r)") from None
    if len(arr) != 4:
        raise ConfigError(name, values, "give exactly four numbers, one per axis (u, v, w, r)")
    for axis, v in zip(AXES, arr, strict=True):
        if not math.isfinite(v) or v <= 0.0:
            raise ConfigError(f"{name}[{axis}]", v, "must be a finite number > 0")
    return (arr[0], arr[1], arr[2], arr[3])


def _four_delays(value: object) -> tuple[float, float, float, float]:
    """``delay_s`` as four seconds >= 0 (one number is broadcast to the four axes)."""
    if isinstance(value, bool):
        raise ConfigError("delay_s", value, "give seconds >= 0: one number or four (u, v, w, r)")
    if isinstance(value, (int, float)):
        vals = [float(value)] * 4
    else:
        try:
            vals = [float(v) for v in value]  # type: ignore[attr-defined]
        except (TypeError, ValueError):
            raise ConfigError(
                "delay_s", value, "give seconds >= 0: one number or four (u, v, w, r)"
            ) from None
        if len(vals) != 4:
            raise ConfigError("delay_s", value, "give one number or exactly four (u, v, w, r)")
    for axis, v in zip(AXES, vals, strict=True):
        if not math.isfinite(v) or v < 0.0 or v > 5.0:
            raise ConfigError(f"delay_s[{axis}]", v, "must be a finite number of seconds in [0, 5]")
    return (vals[0], vals[1], vals[2], vals[3])


def _optional_number(name: str, value: object, hi: float, zero_ok: bool = False) -> float | None:
    """``value`` as a float in ``(0, hi]`` (``[0, hi]`` with ``zero_ok``), or None."""
    if value is None:
        return None
    lo = "[0" if zero_ok else "(0"
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not (0.0 <= value <= hi and (zero_ok or value > 0.0))
    ):
        raise ConfigError(name, value, f"give a number in {lo}, {hi:g}] (or leave it out)")
    return float(value)


@dataclass(frozen=True)
class Vehicle:
    """First-order velocity-command model of a multirotor (SPEC section 1).

    Attributes:
        name: identifier (e.g. ``"m100"``).
        gain: steady-state gain K per axis (u, v, w, r), [m/s per unit] and [rad/s per unit].
        tau_s: time constant tau per axis, seconds.
        input_scale: physical setpoint per unit of normalized input, used only at the
            MAVLink boundary ([m/s, m/s, m/s, rad/s] per unit).
        delay_s: pure input delay (dead time) per axis (u, v, w, r), seconds: a setpoint sent
            at ``t`` starts to act at ``t + delay_s[i]``. A file may give one number for all
            axes; it is stored as four. The controllers compensate it (``NmpcConfig.dead_time``).
        description: free text (provenance of the numbers).
        disturbance_bandwidth_rad_s: optional, the disturbance estimator's bandwidth this
            vehicle's state estimate calls for (rad/s): a position estimate that wanders
            against the velocity (PX4 SIH) is followed better by a faster estimate, one that
            does not (ArduCopter SITL) only passes more noise. The ``autopilot`` profile takes
            it in place of its own (:func:`rti_nmpc.config.weight_profile`). None: no opinion.
        disturbance_lead_s: optional, likewise the estimate's lead along its rate, s
            (``NmpcConfig.disturbance_lead_s``).
    """

    name: str = "m100"
    gain: tuple[float, float, float, float] = (1.683, 1.420, 1.068, 1.025)
    tau_s: tuple[float, float, float, float] = (1.137, 0.901, 0.436, 0.303)
    input_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    delay_s: float | tuple[float, float, float, float] = 0.0
    description: str = field(default="", compare=False)
    disturbance_bandwidth_rad_s: float | None = None
    disturbance_lead_s: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "gain", _four_positive("gain", self.gain))
        object.__setattr__(self, "tau_s", _four_positive("tau_s", self.tau_s))
        object.__setattr__(self, "input_scale", _four_positive("input_scale", self.input_scale))
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError("name", self.name, "give a non-empty string")
        object.__setattr__(self, "delay_s", _four_delays(self.delay_s))
        object.__setattr__(
            self,
            "disturbance_bandwidth_rad_s",
            _optional_number("disturbance_bandwidth_rad_s", self.disturbance_bandwidth_rad_s, 15.0),
        )
        object.__setattr__(
            self,
            "disturbance_lead_s",
            _optional_number("disturbance_lead_s", self.disturbance_lead_s, 2.0, zero_ok=True),
        )

    @property
    def disturbance_settings(self) -> dict[str, float]:
        """The ``NmpcConfig`` disturbance settings this file gives (empty when none)."""
        out: dict[str, float] = {}
        if self.disturbance_bandwidth_rad_s is not None:
            out["disturbance_bandwidth_rad_s"] = self.disturbance_bandwidth_rad_s
        if self.disturbance_lead_s is not None:
            out["disturbance_lead_s"] = self.disturbance_lead_s
        return out

    @property
    def delays(self) -> tuple[float, float, float, float]:
        """Dead time per axis (u, v, w, r), s (``delay_s`` as a typed 4-tuple)."""
        d = self.delay_s
        assert isinstance(d, tuple)
        return d

    @property
    def max_delay_s(self) -> float:
        """The largest dead time over the axes, s."""
        return max(self.delays)

    # -- model matrices (diagonals) -------------------------------------------------------
    @property
    def s_diag(self) -> NDArray[np.float64]:
        """Diagonal of S = diag(-1/tau_i), 1/s."""
        return -1.0 / np.asarray(self.tau_s)

    @property
    def f_diag(self) -> NDArray[np.float64]:
        """Diagonal of F = diag(K_i/tau_i), (m/s or rad/s) per unit per second."""
        return np.asarray(self.gain) / np.asarray(self.tau_s)

    def with_gain_error(self, factor: float | Sequence[float]) -> Vehicle:
        """Copy with every gain multiplied by ``factor`` (scalar or per axis), e.g. 1.3."""
        f = np.broadcast_to(np.asarray(factor, dtype=float), (4,))
        g = tuple(float(k * e) for k, e in zip(self.gain, f, strict=True))
        return replace(self, gain=(g[0], g[1], g[2], g[3]))

    def with_delay(self, delay_s: float | Sequence[float]) -> Vehicle:
        """Copy with another dead time (one number or four, s)."""
        return replace(self, delay_s=_four_delays(delay_s))

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def m100(cls) -> Vehicle:
        """Default DJI M100 parameters (SPEC section 1, diagonal of a public identification)."""
        return cls(description="DJI M100, diagonal of a public velocity-command identification")

    @classmethod
    def from_mapping(
        cls, table: Mapping[str, Any], source: str = "<vehicle>", where: str = "vehicle"
    ) -> Vehicle:
        """Build from a ``[vehicle]`` table; unknown keys raise :class:`FileFormatError`.

        ``where``: the table's name in messages (``plant.vehicle`` for a scenario's inline
        table)."""
        check_keys(table, _VEHICLE_KEYS, where, source)
        kwargs: dict[str, Any] = dict(table)
        try:
            return cls(**kwargs)
        except ConfigError as exc:
            raise FileFormatError(source, f"[{where}] {exc}") from None
        except TypeError as exc:
            raise FileFormatError(source, f"[{where}] wrong type: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> Vehicle:
        """Load a vehicle file: a ``[vehicle]`` table (see ``rti_nmpc/vehicles/m100.toml``)."""
        data = load_toml(path)
        check_keys(data, ("vehicle",), "top level", str(path))
        if "vehicle" not in data:
            raise FileFormatError(str(path), "missing [vehicle] table")
        return cls.from_mapping(expect_table(data["vehicle"], "vehicle", str(path)), str(path))

    def to_toml(self) -> str:
        """Serialize as a vehicle file that :meth:`from_toml` reads back exactly."""

        def arr(v: Sequence[float]) -> str:
            return "[" + ", ".join(repr(float(x)) for x in v) + "]"

        lines = [
            "[vehicle]",
            f'name = "{self.name}"',
            f"gain = {arr(self.gain)}",
            f"tau_s = {arr(self.tau_s)}",
            f"input_scale = {arr(self.input_scale)}",
            "delay_s = "
            + (repr(self.delays[0]) if len(set(self.delays)) == 1 else arr(self.delays)),
        ]
        if self.description:
            desc = self.description.replace("\\", "\\\\").replace('"', '\\"')
            lines.append(f'description = "{desc}"')
        for key, value in self.disturbance_settings.items():
            lines.append(f"{key} = {value!r}")
        return "\n".join(lines) + "\n"


def load_vehicle(spec: str | Path) -> Vehicle:
    """Resolve ``spec``: a built-in name (``m100``) or a path to a vehicle TOML file."""
    s = str(spec)
    if s == "m100":
        return Vehicle.m100()
    builtin = Path(__file__).parent / "vehicles" / f"{s}.toml"
    if builtin.is_file():
        return Vehicle.from_toml(builtin)
    return Vehicle.from_toml(s)
