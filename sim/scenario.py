"""Scenario files: strict TOML describing one closed-loop simulation.

Layout (every table optional except ``[scenario]`` and ``[path]``; an unknown key
anywhere is an error naming the key and the allowed ones)::

    [scenario]
    name = "circle"            # default: the file's stem
    description = "..."
    duration_s = 40.0          # > 0
    dt_s = 0.1                 # sample period, > 0

    [path]                     # any rti_nmpc.paths kind: circle, sine, line, helix,
    kind = "circle"            # lemniscate, waypoints; the kind's own parameters
    radius_m = 0.5

    [timing]
    v_t = 0.15708              # theta = v_t (t - t0_s)
    t0_s = 0.0

    [initial]                  # either the full state ...
    state = [0, 0, 0, 0, 0, 0, 0, 0]
    # ... or position_m = [x, y, z] and yaw_rad = 0.0 (at rest)

    [plant]
    vehicle = "m100"           # built-in name, a vehicle TOML path, or an inline table
    gain_error = 1.3           # or per axis [Ku, Kv, Kw, Kr] factors
    noise = 0.0                # std per state: a number or 8 numbers
    seed = 0                   # noise seed
    delay_s = 0.0              # dead time, s (one or 4 numbers; default: the vehicle's delay_s)
    substeps = 10              # RK4 steps per sample

    [[plant.gusts]]            # any number of (F1) windows
    axis = "y"
    t_start_s = 5.0
    duration_s = 3.0
    v_max_m_s = 0.2

    [[obstacles]]              # used by the controller's cost and by the metrics
    center_m = [1.0, -0.6]
    radius_m = 0.25

    [controller]
    kind = "nmpc"              # nmpc (RTI) | sqp (iterated to convergence) | lbsc
    vehicle = "m100"           # the controller's model (nominal)
    horizon = 7                # ... and any other rti_nmpc.NmpcConfig field
    profile = "paper"          # weights: paper (SPEC 4) | autopilot (R = 10 I, dead time)
    dead_time = "auto"         # auto (the vehicle's delay_s) | off | seconds
    sqp_max_iterations = 50    # sqp only
    sqp_tol = 1e-9             # sqp only
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from rti_nmpc import (
    WEIGHT_PROFILES,
    ConfigError,
    FileFormatError,
    NmpcConfig,
    Obstacle,
    Reference,
    Vehicle,
    load_vehicle,
    weight_profile,
)
from rti_nmpc.errors import RtiNmpcError
from rti_nmpc.paths import PATH_KINDS, path_from_mapping
from rti_nmpc.paths import Path as GeoPath
from rti_nmpc.tomlfile import check_keys, expect_table, load_toml, loads_toml

from .plant import Gust, PlantConfig

SCENARIO_DIR = Path(__file__).parent / "scenarios"
CONTROLLER_KINDS = ("nmpc", "sqp", "lbsc")

_TOP_KEYS = ("scenario", "path", "timing", "initial", "plant", "obstacles", "controller")
_SCENARIO_KEYS = ("name", "description", "duration_s", "dt_s")
_TIMING_KEYS = ("v_t", "t0_s")
_INITIAL_KEYS = ("state", "position_m", "yaw_rad")
_PLANT_KEYS = ("vehicle", "gain_error", "noise", "seed", "delay_s", "substeps", "gusts")
_GUST_KEYS = ("axis", "t_start_s", "duration_s", "v_max_m_s")
_OBSTACLE_KEYS = ("center_m", "radius_m")
_CTRL_EXTRA = ("kind", "vehicle", "sqp_max_iterations", "sqp_tol", "profile")
_CTRL_FORBIDDEN = {
    "dt_s": "set the sample period as [scenario] dt_s",
    "obstacles": "give obstacles as [[obstacles]] tables",
}


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``sim/scenarios``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


#: the most controller samples one run may have (``duration_s / dt_s``): about 1 GB of log
MAX_SAMPLES = 1_000_000


class ScenarioValueError(RtiNmpcError, ValueError):
    """A scenario value has the wrong TOML type; the message names ``[table] key``."""


def toml_type(value: Any) -> str:
    """The TOML name of a parsed value's type (for messages): table, array, string, ..."""
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, (list, tuple)):
        return "an array"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a float"
    return f"a {type(value).__name__} (date/time)"


def _where(where: str) -> str:
    """``plant.gusts[0].t_start_s`` -> ``[plant.gusts[0]] t_start_s``."""
    table, dot, key = where.rpartition(".")
    return f"[{table}] {key}" if dot and table else where


def check_samples(duration_s: float, dt_s: float, what: str) -> int:
    """The number of samples of a run, or a :class:`ScenarioValueError` over :data:`MAX_SAMPLES`.

    ``what`` names the cause in the message (``[scenario] duration_s`` or ``--duration``)."""
    ratio = duration_s / dt_s if dt_s > 0 else math.inf
    sep = " " if what.startswith("-") else " = "
    if not ratio <= MAX_SAMPLES:
        raise ScenarioValueError(
            f"{what}{sep}{duration_s:g} s with dt_s = {dt_s:g} s gives {ratio:.3g} samples; "
            f"at most {MAX_SAMPLES:,} samples per run (shorten the run or raise dt_s)"
        )
    return math.floor(ratio + 1e-9)


def _check_path_types(ptab: Mapping[str, Any]) -> None:
    """Each path parameter has the TOML type its kind expects (named ``[path] key``)."""
    cls = PATH_KINDS.get(str(ptab.get("kind")))
    if cls is None:
        return
    defaults = {f.name: f.default for f in fields(cls) if f.init}  # type: ignore[arg-type]
    for key, value in ptab.items():
        if key == "kind" or key not in defaults:
            continue
        d = defaults[key]
        if isinstance(d, tuple):
            if not isinstance(value, (list, tuple)):
                raise _expected(f"path.{key}", "an array", value)
            for i, item in enumerate(value):
                inner = d[0] if d else None
                if isinstance(inner, tuple):
                    _numlist(item, f"path.{key}[{i}]", len(inner))
                else:
                    _num(item, f"path.{key}[{i}]")
        elif isinstance(d, (int, float)) and not isinstance(d, bool):
            _num(value, f"path.{key}")


def _check_controller_types(ct: Mapping[str, Any]) -> None:
    """Each [controller] NmpcConfig key has the TOML type of its field (named by key)."""
    for f in fields(NmpcConfig):
        if f.name not in ct:
            continue
        value = ct[f.name]
        ftype = str(f.type)
        where = f"controller.{f.name}"
        if f.name == "osqp":
            if not isinstance(value, Mapping):
                raise _expected(where, "a table of OSQP settings", value)
        elif ftype.startswith("tuple"):
            if not isinstance(value, (list, tuple)):
                raise _expected(where, "an array of numbers", value)
            for i, item in enumerate(value):
                _num(item, f"{where}[{i}]")
        elif ftype == "bool":
            _bool(value, where)
        elif ftype in ("int", "float"):
            _num(value, where)
        elif (
            isinstance(f.default, str) and ftype != "DeadTimeSetting" and not isinstance(value, str)
        ):
            raise _expected(where, "a string", value)


def _expected(where: str, what: str, value: Any) -> ScenarioValueError:
    return ScenarioValueError(f"{_where(where)}: expected {what}, got {toml_type(value)}")


def _num(value: Any, where: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _expected(where, "a number", value)
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(_where(where), value, "must be finite")
    if positive and v <= 0:
        raise ConfigError(_where(where), value, "must be > 0")
    if nonneg and v < 0:
        raise ConfigError(_where(where), value, "must be >= 0")
    return v


def _int(value: Any, where: str, lo: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _expected(where, f"a whole number >= {lo}", value)
    if value < lo:
        raise ConfigError(_where(where), value, f"give a whole number >= {lo}")
    return int(value)


def _numlist(value: Any, where: str, n: int) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)):
        raise _expected(where, f"an array of {n} numbers", value)
    if len(value) != n:
        raise ConfigError(_where(where), value, f"give a list of {n} numbers")
    return tuple(_num(v, f"{where}[{i}]") for i, v in enumerate(value))


def _num_or_list(value: Any, where: str, n: int, *, positive: bool) -> float | tuple[float, ...]:
    if isinstance(value, (list, tuple)):
        vals = _numlist(value, where, n)
        for v in vals:
            if (positive and v <= 0) or v < 0:
                raise ConfigError(
                    _where(where), value, "every entry must be " + ("> 0" if positive else ">= 0")
                )
        return vals
    return _num(value, where, positive=positive, nonneg=not positive)


def _axis(value: Any, where: str) -> str:
    if value not in ("x", "y", "z"):
        raise ConfigError(_where(where), value, "use 'x', 'y' or 'z' (inertial axis, z up)")
    return str(value)


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise _expected(where, "true or false", value)
    return value


def _vehicle(spec: Any, where: str, base: Path | None, source: str) -> Vehicle:
    if isinstance(spec, Mapping):
        return Vehicle.from_mapping(spec, source, where)
    if not isinstance(spec, str) or not spec:
        raise ConfigError(
            _where(where), spec, "give a vehicle name (m100), a vehicle TOML path or a table"
        )
    if base is not None and (spec.endswith(".toml") or "/" in spec):
        cand = Path(spec) if Path(spec).is_absolute() else base / spec
        if cand.is_file():
            return Vehicle.from_toml(cand)
    try:
        return load_vehicle(spec)
    except FileFormatError as exc:
        raise ConfigError(
            _where(where), spec, f"not a built-in vehicle or readable file ({exc})"
        ) from None


@dataclass(frozen=True)
class Scenario:
    """A resolved, validated scenario (see the module docstring for the file layout).

    ``nmpc`` is the controller configuration with ``dt_s`` and the obstacles filled in;
    ``controller_kind`` selects RTI NMPC (``nmpc``), converged SQP (``sqp``) or LBSC.
    """

    name: str
    path: GeoPath
    v_t: float
    duration_s: float = 40.0
    dt_s: float = 0.1
    t0_s: float = 0.0
    x0: tuple[float, ...] = (0.0,) * 8
    plant: PlantConfig = field(default_factory=PlantConfig)
    obstacles: tuple[Obstacle, ...] = ()
    controller_kind: str = "nmpc"
    controller_vehicle: Vehicle = field(default_factory=Vehicle.m100)
    nmpc: NmpcConfig = field(default_factory=NmpcConfig)
    sqp_max_iterations: int = 50
    sqp_tol: float = 1e-9
    description: str = ""
    source: str = "<scenario>"

    def __post_init__(self) -> None:
        _num(self.duration_s, "scenario.duration_s", positive=True)
        _num(self.dt_s, "scenario.dt_s", positive=True)
        if self.duration_s < self.dt_s:
            raise ConfigError(
                "[scenario] duration_s",
                self.duration_s,
                f"must be at least one sample period dt_s = {self.dt_s}",
            )
        check_samples(self.duration_s, self.dt_s, "[scenario] duration_s")
        _num(self.v_t, "timing.v_t", positive=True)
        if self.controller_kind not in CONTROLLER_KINDS:
            raise ConfigError(
                "[controller] kind",
                self.controller_kind,
                f"use one of: {', '.join(CONTROLLER_KINDS)}",
            )
        if len(self.x0) != 8:
            raise ConfigError(
                "[initial] state", self.x0, "give 8 numbers [x, y, z, psi, u, v, w, r]"
            )
        if self.nmpc.dt_s != self.dt_s or self.nmpc.obstacles != self.obstacles:
            object.__setattr__(
                self, "nmpc", replace(self.nmpc, dt_s=self.dt_s, obstacles=self.obstacles)
            )

    # -- derived ------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Number of controller samples in the run."""
        return math.floor(self.duration_s / self.dt_s + 1e-9)

    def reference(self) -> Reference:
        """The time-parameterized reference of this scenario."""
        return Reference(self.path, self.v_t, self.t0_s)

    # -- overrides ----------------------------------------------------------------------------
    def with_overrides(
        self,
        *,
        controller: str | None = None,
        horizon: int | None = None,
        stability_constraint: bool | None = None,
        obstacle_cost: bool | None = None,
        v_t: float | None = None,
        duration_s: float | None = None,
        gain_error: float | None = None,
        seed: int | None = None,
        name: str | None = None,
        dead_time: float | str | None = None,
        plant_delay_s: float | tuple[float, ...] | None = None,
        profile: str | None = None,
    ) -> Scenario:
        """Copy with command-line style overrides applied (None: keep the file's value).

        ``dead_time`` is the controller's compensation (``"auto"``, ``"off"`` or seconds),
        ``plant_delay_s`` the plant's dead time (one number or four), ``profile`` a weight
        profile of :data:`rti_nmpc.WEIGHT_PROFILES` (replaces Q and R)."""
        sc = self
        ncfg: dict[str, Any] = {}
        if profile is not None:
            ncfg.update(weight_profile(profile, self.controller_vehicle))
        if dead_time is not None:
            ncfg["dead_time"] = dead_time
        if horizon is not None:
            ncfg["horizon"] = horizon
        if stability_constraint is not None:
            ncfg["stability_constraint"] = stability_constraint
        if obstacle_cost is not None:
            ncfg["obstacle_cost"] = obstacle_cost
        if ncfg:
            sc = replace(sc, nmpc=replace(sc.nmpc, **ncfg))
        pcfg: dict[str, Any] = {}
        if gain_error is not None:
            pcfg["gain_error"] = gain_error
        if seed is not None:
            pcfg["seed"] = seed
        if plant_delay_s is not None:
            pcfg["delay_s"] = plant_delay_s
        if pcfg:
            sc = replace(sc, plant=replace(sc.plant, **pcfg))
        top: dict[str, Any] = {}
        if controller is not None:
            top["controller_kind"] = controller
        if v_t is not None:
            top["v_t"] = v_t
        if duration_s is not None:
            top["duration_s"] = duration_s
        if name is not None:
            top["name"] = name
        return replace(sc, **top) if top else sc

    # -- serialization ------------------------------------------------------------------------
    def controller_mapping(self) -> dict[str, Any]:
        """The resolved controller settings (JSON-ready)."""
        veh = {
            "name": self.controller_vehicle.name,
            "gain": list(self.controller_vehicle.gain),
            "tau_s": list(self.controller_vehicle.tau_s),
            "input_scale": list(self.controller_vehicle.input_scale),
        }
        if self.controller_kind == "lbsc":
            return {
                "kind": "lbsc",
                "vehicle": veh,
                "alpha1": self.nmpc.alpha1,
                "alpha2": self.nmpc.alpha2,
                "u_max": self.nmpc.u_max,
            }
        cfg = _jsonable(asdict(self.nmpc))
        out: dict[str, Any] = {"kind": self.controller_kind, "vehicle": veh}
        out.update(cfg)
        if self.controller_kind == "sqp":
            out["sqp_max_iterations"] = self.sqp_max_iterations
            out["sqp_tol"] = self.sqp_tol
        return out

    def to_mapping(self) -> dict[str, Any]:
        """The resolved scenario (JSON-ready; controller settings in :meth:`controller_mapping`)."""
        return {
            "name": self.name,
            "description": self.description,
            "source": self.source,
            "duration_s": self.duration_s,
            "dt_s": self.dt_s,
            "path": _jsonable(self.path.to_mapping()),
            "timing": {"v_t": self.v_t, "t0_s": self.t0_s},
            "initial_state": list(self.x0),
            "plant": self.plant.to_mapping(),
            "obstacles": [
                {"center_m": list(o.center_m), "radius_m": o.radius_m} for o in self.obstacles
            ],
        }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return getattr(obj, "value", None) if hasattr(obj, "value") else str(obj)  # enums, others


# -- parsing ---------------------------------------------------------------------------------
def _section(
    data: Mapping[str, Any], key: str, allowed: tuple[str, ...], source: str, required: bool = False
) -> Mapping[str, Any]:
    if key not in data:
        if required:
            raise FileFormatError(source, f"missing [{key}] table")
        return {}
    tab = expect_table(data[key], key, source)
    check_keys(tab, allowed, key, source)
    return tab


def _parse(data: Mapping[str, Any], source: str, base: Path | None, default_name: str) -> Scenario:
    check_keys(data, _TOP_KEYS, "top level", source)
    sc = _section(data, "scenario", _SCENARIO_KEYS, source, required=True)
    name = sc.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError("[scenario] name", name, "give a non-empty string")
    desc = sc.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError("[scenario] description", desc, "give a string")
    duration = _num(sc.get("duration_s", 40.0), "scenario.duration_s", positive=True)
    dt = _num(sc.get("dt_s", 0.1), "scenario.dt_s", positive=True)
    check_samples(duration, dt, "[scenario] duration_s")

    # path: kind and its parameters (rti_nmpc validates the keys per kind)
    ptab = expect_table(data.get("path"), "path", source) if "path" in data else None
    if ptab is None:
        raise FileFormatError(
            source, f"missing [path] table (kind = one of {', '.join(sorted(PATH_KINDS))})"
        )
    if "kind" not in ptab:
        raise FileFormatError(source, f"[path] needs kind = one of {', '.join(sorted(PATH_KINDS))}")
    if not isinstance(ptab["kind"], str):
        raise _expected("path.kind", f"one of {', '.join(sorted(PATH_KINDS))}", ptab["kind"])
    _check_path_types(ptab)
    try:
        path = path_from_mapping(ptab)
    except ConfigError as exc:
        msg = str(exc)
        raise FileFormatError(source, f"[path] {msg.removeprefix('path.')}") from None
    except (TypeError, ValueError) as exc:
        raise FileFormatError(source, f"[path] {exc}") from None

    tm = _section(data, "timing", _TIMING_KEYS, source)
    v_t = _num(tm.get("v_t", 0.2), "timing.v_t", positive=True)
    t0 = _num(tm.get("t0_s", 0.0), "timing.t0_s")

    ini = _section(data, "initial", _INITIAL_KEYS, source)
    if "state" in ini and ("position_m" in ini or "yaw_rad" in ini):
        raise FileFormatError(source, "[initial] give either state or position_m/yaw_rad, not both")
    if "state" in ini:
        x0 = _numlist(ini["state"], "initial.state", 8)
    else:
        pos = _numlist(ini.get("position_m", [0.0, 0.0, 0.0]), "initial.position_m", 3)
        yaw = _num(ini.get("yaw_rad", 0.0), "initial.yaw_rad")
        x0 = (*pos, yaw, 0.0, 0.0, 0.0, 0.0)

    pl = _section(data, "plant", _PLANT_KEYS, source)
    gusts: list[Gust] = []
    graw = pl.get("gusts", [])
    if not isinstance(graw, list):
        raise FileFormatError(source, "[plant] gusts must be an array of tables [[plant.gusts]]")
    for i, g in enumerate(graw):
        gt = expect_table(g, f"plant.gusts[{i}]", source)
        check_keys(gt, _GUST_KEYS, f"plant.gusts[{i}]", source)
        gusts.append(
            Gust(
                axis=_axis(gt.get("axis", "y"), f"plant.gusts[{i}].axis"),
                t_start_s=_num(gt.get("t_start_s", 0.0), f"plant.gusts[{i}].t_start_s"),
                duration_s=_num(
                    gt.get("duration_s", 3.0), f"plant.gusts[{i}].duration_s", positive=True
                ),
                v_max_m_s=_num(gt.get("v_max_m_s", 0.2), f"plant.gusts[{i}].v_max_m_s"),
            )
        )
    plant = PlantConfig(
        vehicle=_vehicle(pl.get("vehicle", "m100"), "plant.vehicle", base, source),
        gain_error=_num_or_list(pl.get("gain_error", 1.0), "plant.gain_error", 4, positive=True),
        gusts=tuple(gusts),
        noise_std=_num_or_list(pl.get("noise", 0.0), "plant.noise", 8, positive=False),
        seed=_int(pl.get("seed", 0), "plant.seed"),
        delay_s=(
            _num_or_list(pl["delay_s"], "plant.delay_s", 4, positive=False)
            if "delay_s" in pl
            else None
        ),
        substeps=_int(pl.get("substeps", 10), "plant.substeps", lo=1),
    )

    obs: list[Obstacle] = []
    oraw = data.get("obstacles", [])
    if not isinstance(oraw, list):
        raise FileFormatError(source, "obstacles must be an array of tables [[obstacles]]")
    for i, o in enumerate(oraw):
        ot = expect_table(o, f"obstacles[{i}]", source)
        check_keys(ot, _OBSTACLE_KEYS, f"obstacles[{i}]", source)
        if "center_m" not in ot:
            raise FileFormatError(source, f"[obstacles[{i}]] needs center_m = [x, y]")
        center = _numlist(ot["center_m"], f"obstacles[{i}].center_m", 2)
        radius = _num(ot.get("radius_m", 0.25), f"obstacles[{i}].radius_m")
        if radius <= 0:
            raise ConfigError(
                f"[obstacles[{i}]] radius_m", radius, "the safety radius r_s must be > 0 m"
            )
        obs.append(Obstacle((center[0], center[1]), radius))

    allowed_ctrl = tuple(
        sorted({f.name for f in fields(NmpcConfig)} - set(_CTRL_FORBIDDEN) | set(_CTRL_EXTRA))
    )
    if "controller" in data:
        expect_table(data["controller"], "controller", source)
    ct = dict(data.get("controller", {})) if "controller" in data else {}
    if "controller" in data:
        for key, why in _CTRL_FORBIDDEN.items():
            if key in ct:
                raise FileFormatError(
                    source, f"[controller] key {key!r} is not allowed here: {why}"
                )
        check_keys(ct, allowed_ctrl, "controller", source)
    _check_controller_types(ct)
    kind = ct.pop("kind", "nmpc")
    if not isinstance(kind, str) or kind not in CONTROLLER_KINDS:
        raise ConfigError("[controller] kind", kind, f"use one of: {', '.join(CONTROLLER_KINDS)}")
    cveh = _vehicle(ct.pop("vehicle", "m100"), "controller.vehicle", base, source)
    sqp_iter = _int(ct.pop("sqp_max_iterations", 50), "controller.sqp_max_iterations", lo=1)
    sqp_tol = _num(ct.pop("sqp_tol", 1e-9), "controller.sqp_tol", positive=True)
    profile = ct.pop("profile", "paper")
    if not isinstance(profile, str) or profile not in WEIGHT_PROFILES:
        raise ConfigError(
            "[controller] profile", profile, f"use one of: {', '.join(WEIGHT_PROFILES)}"
        )
    ct = {**weight_profile(profile, cveh), **ct}  # explicit weights override the profile's
    for key in ("stability_constraint", "obstacle_cost"):
        if key in ct:
            _bool(ct[key], f"controller.{key}")
    for key in ("horizon", "model_substeps"):
        if key in ct:
            _int(ct[key], f"controller.{key}", lo=1)
    for f in fields(NmpcConfig):  # numbers must be numbers (the error names the key)
        if f.name in ct and isinstance(f.default, float) and not isinstance(f.default, bool):
            _num(ct[f.name], f"controller.{f.name}")
    if isinstance(ct.get("osqp"), Mapping):
        ct["osqp"] = dict(ct["osqp"])
    try:
        nmpc = NmpcConfig.from_mapping({**ct, "dt_s": dt, "obstacles": tuple(obs)})
    except ConfigError as exc:
        raise FileFormatError(source, f"[controller] {exc}") from None
    except TypeError as exc:
        raise FileFormatError(source, f"[controller] wrong type: {exc}") from None

    return Scenario(
        name=name,
        path=path,
        v_t=v_t,
        duration_s=duration,
        dt_s=dt,
        t0_s=t0,
        x0=x0,
        plant=plant,
        obstacles=tuple(obs),
        controller_kind=str(kind),
        controller_vehicle=cveh,
        nmpc=nmpc,
        sqp_max_iterations=sqp_iter,
        sqp_tol=sqp_tol,
        description=desc,
        source=source,
    )


def _wrap_errors(source: str, fn: Any, *args: Any) -> Scenario:
    try:
        result: Scenario = fn(*args)
        return result
    except FileFormatError:
        raise
    except (RtiNmpcError, ValueError, TypeError) as exc:
        raise FileFormatError(source, str(exc)) from None


def scenario_from_mapping(
    data: Mapping[str, Any],
    source: str = "<scenario>",
    base_dir: str | Path | None = None,
    default_name: str = "scenario",
) -> Scenario:
    """Build a :class:`Scenario` from parsed TOML; every problem raises :class:`FileFormatError`."""
    base = Path(base_dir) if base_dir is not None else None
    return _wrap_errors(source, _parse, data, source, base, default_name)


def loads_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse scenario TOML text."""
    return scenario_from_mapping(loads_toml(text, source), source)


def resolve_scenario_path(spec: str | Path) -> Path:
    """A built-in name (``circle``) or a path to a TOML file -> the file's path."""
    s = str(spec)
    looks_like_path = s.endswith(".toml") or "/" in s or "\\" in s
    if not looks_like_path:
        builtin = SCENARIO_DIR / f"{s}.toml"
        if builtin.is_file():
            return builtin
    p = Path(s)
    if p.is_file():
        return p
    if p.is_dir():
        raise FileFormatError(s, "is a directory; give a scenario TOML file or a built-in name")
    if p.exists():
        raise FileFormatError(s, "not a regular file; give a scenario TOML file")
    raise FileFormatError(
        s,
        "no such scenario file or built-in scenario; built-ins: " + ", ".join(builtin_scenarios()),
    )


_NAME_LINE = re.compile(r'^(\s*name\s*=\s*)"[^"\n]*"(.*)$', re.MULTILINE)


def scenario_text(builtin: str, new_name: str | None = None) -> str:
    """The TOML text of the built-in scenario ``builtin`` (comments kept), renamed.

    With ``new_name`` the ``[scenario] name`` becomes ``new_name`` (so a run's outputs take
    the new name, not the built-in's) and a header says where the file came from; the file
    loads back as the same scenario under the new name. Raises :class:`FileFormatError` for
    an unknown built-in."""
    path = SCENARIO_DIR / f"{builtin}.toml"
    if "/" in builtin or "\\" in builtin or not path.is_file():
        raise FileFormatError(
            builtin, "not a built-in scenario; built-ins: " + ", ".join(builtin_scenarios())
        )
    text = path.read_text()
    if new_name is None:
        return text
    if not new_name or any(c in new_name for c in '"\\\n'):
        raise ConfigError("[scenario] name", new_name, "give a name without quotes or newlines")
    head, sep, rest = text.partition("[scenario]\n")
    if not sep:  # pragma: no cover - every built-in has a [scenario] table
        raise FileFormatError(builtin, "no [scenario] table")
    end = rest.find("\n[")  # the [scenario] table ends at the next table header
    section, tail = (rest, "") if end < 0 else (rest[: end + 1], rest[end + 1 :])
    section, n = _NAME_LINE.subn(
        lambda m: f'{m.group(1)}"{new_name}"{m.group(2)}', section, count=1
    )
    if n == 0:
        section = f'name = "{new_name}"\n' + section
    body = section + tail
    header = (
        f'# Scenario "{new_name}", started from the built-in "{builtin}" '
        f"(rti-nmpc scenarios --new {builtin} ...).\n"
        "# Edit freely: the layout of every table is in sim/scenario.py (module docstring) and\n"
        "# in the README (Running one scenario); an unknown key is an error naming the allowed\n"
        f"# ones. Run it with: rti-nmpc sim <this file>   (outputs are named {new_name}*)\n#\n"
    )
    return header + head + sep + body


def load_scenario(spec: str | Path) -> Scenario:
    """Load a scenario by built-in name or path (strict; raises :class:`FileFormatError`)."""
    p = resolve_scenario_path(spec)
    source = p.name if p.parent == SCENARIO_DIR else str(p)
    data = load_toml(p)
    return scenario_from_mapping(data, source, p.parent, p.stem)
