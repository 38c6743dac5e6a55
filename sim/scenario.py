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
    weight_profile,
)
from rti_nmpc.errors import RtiNmpcError
from rti_nmpc.paths import PATH_KINDS, ReferencePath, path_from_mapping
from rti_nmpc.tomlfile import check_keys, expect_table, load_toml, loads_toml

from .plant import Gust, PlantConfig
from .scenario_values import MAX_SAMPLES as MAX_SAMPLES  # re-exported: the public names
from .scenario_values import ScenarioValueError as ScenarioValueError
from .scenario_values import (
    axis_name,
    check_controller_types,
    check_controller_values,
    check_path_types,
    check_samples,
    expected,
    number,
    number_or_list,
    numbers,
    section,
    vehicle_from,
    whole,
)
from .scenario_values import toml_type as toml_type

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


@dataclass(frozen=True)
class Scenario:
    """A resolved, validated scenario (see the module docstring for the file layout).

    ``nmpc`` is the controller configuration with ``dt_s`` and the obstacles filled in;
    ``controller_kind`` selects RTI NMPC (``nmpc``), converged SQP (``sqp``) or LBSC.
    """

    name: str
    path: ReferencePath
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
        number(self.duration_s, "scenario.duration_s", positive=True)
        number(self.dt_s, "scenario.dt_s", positive=True)
        if self.duration_s < self.dt_s:
            raise ConfigError(
                "[scenario] duration_s",
                self.duration_s,
                f"must be at least one sample period dt_s = {self.dt_s}",
            )
        check_samples(self.duration_s, self.dt_s, "[scenario] duration_s")
        number(self.v_t, "timing.v_t", positive=True)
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
def _parse_header(
    data: Mapping[str, Any], source: str, default_name: str
) -> tuple[str, str, float, float]:
    """``[scenario]``: (name, description, duration_s, dt_s), the sample count checked."""
    sc = section(data, "scenario", _SCENARIO_KEYS, source, required=True)
    name = sc.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError("[scenario] name", name, "give a non-empty string")
    desc = sc.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError("[scenario] description", desc, "give a string")
    duration = number(sc.get("duration_s", 40.0), "scenario.duration_s", positive=True)
    dt = number(sc.get("dt_s", 0.1), "scenario.dt_s", positive=True)
    check_samples(duration, dt, "[scenario] duration_s")
    return name, desc, duration, dt


def _parse_path(data: Mapping[str, Any], source: str) -> ReferencePath:
    """``[path]``: kind and its parameters (rti_nmpc validates the keys per kind)."""
    kinds = ", ".join(sorted(PATH_KINDS))
    ptab = expect_table(data.get("path"), "path", source) if "path" in data else None
    if ptab is None:
        raise FileFormatError(source, f"missing [path] table (kind = one of {kinds})")
    if "kind" not in ptab:
        raise FileFormatError(source, f"[path] needs kind = one of {kinds}")
    if not isinstance(ptab["kind"], str):
        raise expected("path.kind", f"one of {kinds}", ptab["kind"])
    check_path_types(ptab)
    try:
        return path_from_mapping(ptab)
    except ConfigError as exc:
        msg = str(exc)
        raise FileFormatError(source, f"[path] {msg.removeprefix('path.')}") from None
    except (TypeError, ValueError) as exc:
        raise FileFormatError(source, f"[path] {exc}") from None


def _parse_initial(data: Mapping[str, Any], source: str) -> tuple[float, ...]:
    """``[initial]``: the state x0 (``state``, or ``position_m`` and ``yaw_rad`` at rest)."""
    ini = section(data, "initial", _INITIAL_KEYS, source)
    if "state" in ini and ("position_m" in ini or "yaw_rad" in ini):
        raise FileFormatError(source, "[initial] give either state or position_m/yaw_rad, not both")
    if "state" in ini:
        return numbers(ini["state"], "initial.state", 8)
    pos = numbers(ini.get("position_m", [0.0, 0.0, 0.0]), "initial.position_m", 3)
    yaw = number(ini.get("yaw_rad", 0.0), "initial.yaw_rad")
    return (*pos, yaw, 0.0, 0.0, 0.0, 0.0)


def _parse_gust(g: Any, i: int, source: str) -> Gust:
    where = f"plant.gusts[{i}]"
    gt = expect_table(g, where, source)
    check_keys(gt, _GUST_KEYS, where, source)
    return Gust(
        axis=axis_name(gt.get("axis", "y"), f"{where}.axis"),
        t_start_s=number(gt.get("t_start_s", 0.0), f"{where}.t_start_s"),
        duration_s=number(gt.get("duration_s", 3.0), f"{where}.duration_s", positive=True),
        v_max_m_s=number(gt.get("v_max_m_s", 0.2), f"{where}.v_max_m_s"),
    )


def _parse_plant(data: Mapping[str, Any], source: str, base: Path | None) -> PlantConfig:
    """``[plant]`` with its ``[[plant.gusts]]``."""
    pl = section(data, "plant", _PLANT_KEYS, source)
    graw = pl.get("gusts", [])
    if not isinstance(graw, list):
        raise FileFormatError(source, "[plant] gusts must be an array of tables [[plant.gusts]]")
    gusts = tuple(_parse_gust(g, i, source) for i, g in enumerate(graw))
    return PlantConfig(
        vehicle=vehicle_from(pl.get("vehicle", "m100"), "plant.vehicle", base, source),
        gain_error=number_or_list(pl.get("gain_error", 1.0), "plant.gain_error", 4, positive=True),
        gusts=gusts,
        noise_std=number_or_list(pl.get("noise", 0.0), "plant.noise", 8, positive=False),
        seed=whole(pl.get("seed", 0), "plant.seed"),
        delay_s=(
            number_or_list(pl["delay_s"], "plant.delay_s", 4, positive=False)
            if "delay_s" in pl
            else None
        ),
        substeps=whole(pl.get("substeps", 10), "plant.substeps", lo=1),
    )


def _parse_obstacles(data: Mapping[str, Any], source: str) -> tuple[Obstacle, ...]:
    """``[[obstacles]]``: center_m [x, y] and the safety radius r_s (radius_m, > 0 m)."""
    oraw = data.get("obstacles", [])
    if not isinstance(oraw, list):
        raise FileFormatError(source, "obstacles must be an array of tables [[obstacles]]")
    obs: list[Obstacle] = []
    for i, o in enumerate(oraw):
        ot = expect_table(o, f"obstacles[{i}]", source)
        check_keys(ot, _OBSTACLE_KEYS, f"obstacles[{i}]", source)
        if "center_m" not in ot:
            raise FileFormatError(source, f"[obstacles[{i}]] needs center_m = [x, y]")
        center = numbers(ot["center_m"], f"obstacles[{i}].center_m", 2)
        radius = number(ot.get("radius_m", 0.25), f"obstacles[{i}].radius_m")
        if radius <= 0:
            raise ConfigError(
                f"[obstacles[{i}]] radius_m", radius, "the safety radius r_s must be > 0 m"
            )
        obs.append(Obstacle((center[0], center[1]), radius))
    return tuple(obs)


def _controller_table(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``[controller]`` as a dict, its keys checked (NmpcConfig fields and our extras)."""
    if "controller" not in data:
        return {}
    allowed_ctrl = tuple(
        sorted({f.name for f in fields(NmpcConfig)} - set(_CTRL_FORBIDDEN) | set(_CTRL_EXTRA))
    )
    expect_table(data["controller"], "controller", source)
    ct = dict(data["controller"])
    for key, why in _CTRL_FORBIDDEN.items():
        if key in ct:
            raise FileFormatError(source, f"[controller] key {key!r} is not allowed here: {why}")
    check_keys(ct, allowed_ctrl, "controller", source)
    return ct


@dataclass(frozen=True)
class _ControllerPart:
    """What ``[controller]`` gives the :class:`Scenario`."""

    kind: str
    vehicle: Vehicle
    nmpc: NmpcConfig
    sqp_max_iterations: int
    sqp_tol: float


def _parse_controller(
    data: Mapping[str, Any],
    source: str,
    base: Path | None,
    dt_s: float,
    obstacles: tuple[Obstacle, ...],
) -> _ControllerPart:
    """``[controller]``: kind, vehicle, SQP settings, weight profile and the NmpcConfig."""
    ct = _controller_table(data, source)
    check_controller_types(ct)
    kind = ct.pop("kind", "nmpc")
    if not isinstance(kind, str) or kind not in CONTROLLER_KINDS:
        raise ConfigError("[controller] kind", kind, f"use one of: {', '.join(CONTROLLER_KINDS)}")
    cveh = vehicle_from(ct.pop("vehicle", "m100"), "controller.vehicle", base, source)
    sqp_iter = whole(ct.pop("sqp_max_iterations", 50), "controller.sqp_max_iterations", lo=1)
    sqp_tol = number(ct.pop("sqp_tol", 1e-9), "controller.sqp_tol", positive=True)
    profile = ct.pop("profile", "paper")
    if not isinstance(profile, str) or profile not in WEIGHT_PROFILES:
        raise ConfigError(
            "[controller] profile", profile, f"use one of: {', '.join(WEIGHT_PROFILES)}"
        )
    ct = {**weight_profile(profile, cveh), **ct}  # explicit weights override the profile's
    check_controller_values(ct)
    if isinstance(ct.get("osqp"), Mapping):
        ct["osqp"] = dict(ct["osqp"])
    try:
        nmpc = NmpcConfig.from_mapping({**ct, "dt_s": dt_s, "obstacles": obstacles})
    except ConfigError as exc:
        raise FileFormatError(source, f"[controller] {exc}") from None
    except TypeError as exc:
        raise FileFormatError(source, f"[controller] wrong type: {exc}") from None
    return _ControllerPart(str(kind), cveh, nmpc, sqp_iter, sqp_tol)


def _parse(data: Mapping[str, Any], source: str, base: Path | None, default_name: str) -> Scenario:
    """The :class:`Scenario` of a parsed file, table by table (in the order of the file)."""
    check_keys(data, _TOP_KEYS, "top level", source)
    name, desc, duration, dt = _parse_header(data, source, default_name)
    path = _parse_path(data, source)
    tm = section(data, "timing", _TIMING_KEYS, source)
    v_t = number(tm.get("v_t", 0.2), "timing.v_t", positive=True)
    t0 = number(tm.get("t0_s", 0.0), "timing.t0_s")
    x0 = _parse_initial(data, source)
    plant = _parse_plant(data, source, base)
    obs = _parse_obstacles(data, source)
    ctrl = _parse_controller(data, source, base, dt, obs)
    return Scenario(
        name=name,
        path=path,
        v_t=v_t,
        duration_s=duration,
        dt_s=dt,
        t0_s=t0,
        x0=x0,
        plant=plant,
        obstacles=obs,
        controller_kind=ctrl.kind,
        controller_vehicle=ctrl.vehicle,
        nmpc=ctrl.nmpc,
        sqp_max_iterations=ctrl.sqp_max_iterations,
        sqp_tol=ctrl.sqp_tol,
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
