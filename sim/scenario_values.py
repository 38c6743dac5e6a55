"""Checks of a scenario file's values: each names the key as ``[table] key`` and says what
to give (:mod:`sim.scenario` builds the :class:`~sim.scenario.Scenario` with them).

Wrong TOML types raise :class:`ScenarioValueError`, values out of range
:class:`~rti_nmpc.errors.ConfigError`; the loader turns both into one-line
:class:`~rti_nmpc.errors.FileFormatError` messages naming the file.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields
from pathlib import Path
from typing import Any

from rti_nmpc import ConfigError, FileFormatError, NmpcConfig, Vehicle, load_vehicle
from rti_nmpc.errors import RtiNmpcError
from rti_nmpc.paths import PATH_KINDS
from rti_nmpc.tomlfile import check_keys, expect_table

__all__ = [
    "MAX_SAMPLES",
    "ScenarioValueError",
    "axis_name",
    "boolean",
    "check_controller_types",
    "check_controller_values",
    "check_path_types",
    "check_samples",
    "expected",
    "number",
    "number_or_list",
    "numbers",
    "section",
    "toml_type",
    "vehicle_from",
    "where_label",
    "whole",
]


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


def where_label(where: str) -> str:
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


def check_path_types(ptab: Mapping[str, Any]) -> None:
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
                raise expected(f"path.{key}", "an array", value)
            for i, item in enumerate(value):
                inner = d[0] if d else None
                if isinstance(inner, tuple):
                    numbers(item, f"path.{key}[{i}]", len(inner))
                else:
                    number(item, f"path.{key}[{i}]")
        elif isinstance(d, (int, float)) and not isinstance(d, bool):
            number(value, f"path.{key}")


def check_controller_types(ct: Mapping[str, Any]) -> None:
    """Each [controller] NmpcConfig key has the TOML type of its field (named by key)."""
    for f in fields(NmpcConfig):
        if f.name not in ct:
            continue
        value = ct[f.name]
        ftype = str(f.type)
        where = f"controller.{f.name}"
        if f.name == "osqp":
            if not isinstance(value, Mapping):
                raise expected(where, "a table of OSQP settings", value)
        elif ftype.startswith("tuple"):
            if not isinstance(value, (list, tuple)):
                raise expected(where, "an array of numbers", value)
            for i, item in enumerate(value):
                number(item, f"{where}[{i}]")
        elif ftype == "bool":
            boolean(value, where)
        elif ftype in ("int", "float"):
            number(value, where)
        elif (
            isinstance(f.default, str) and ftype != "DeadTimeSetting" and not isinstance(value, str)
        ):
            raise expected(where, "a string", value)


def expected(where: str, what: str, value: Any) -> ScenarioValueError:
    return ScenarioValueError(f"{where_label(where)}: expected {what}, got {toml_type(value)}")


def number(value: Any, where: str, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise expected(where, "a number", value)
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(where_label(where), value, "must be finite")
    if positive and v <= 0:
        raise ConfigError(where_label(where), value, "must be > 0")
    if nonneg and v < 0:
        raise ConfigError(where_label(where), value, "must be >= 0")
    return v


def whole(value: Any, where: str, lo: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise expected(where, f"a whole number >= {lo}", value)
    if value < lo:
        raise ConfigError(where_label(where), value, f"give a whole number >= {lo}")
    return int(value)


def numbers(value: Any, where: str, n: int) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)):
        raise expected(where, f"an array of {n} numbers", value)
    if len(value) != n:
        raise ConfigError(where_label(where), value, f"give a list of {n} numbers")
    return tuple(number(v, f"{where}[{i}]") for i, v in enumerate(value))


def number_or_list(value: Any, where: str, n: int, *, positive: bool) -> float | tuple[float, ...]:
    if isinstance(value, (list, tuple)):
        vals = numbers(value, where, n)
        for v in vals:
            if (positive and v <= 0) or v < 0:
                raise ConfigError(
                    where_label(where),
                    value,
                    "every entry must be " + ("> 0" if positive else ">= 0"),
                )
        return vals
    return number(value, where, positive=positive, nonneg=not positive)


def axis_name(value: Any, where: str) -> str:
    if value not in ("x", "y", "z"):
        raise ConfigError(where_label(where), value, "use 'x', 'y' or 'z' (inertial axis, z up)")
    return str(value)


def boolean(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise expected(where, "true or false", value)
    return value


def vehicle_from(spec: Any, where: str, base: Path | None, source: str) -> Vehicle:
    if isinstance(spec, Mapping):
        return Vehicle.from_mapping(spec, source, where)
    if not isinstance(spec, str) or not spec:
        raise ConfigError(
            where_label(where), spec, "give a vehicle name (m100), a vehicle TOML path or a table"
        )
    if base is not None and (spec.endswith(".toml") or "/" in spec):
        cand = Path(spec) if Path(spec).is_absolute() else base / spec
        if cand.is_file():
            return Vehicle.from_toml(cand)
    try:
        return load_vehicle(spec)
    except FileFormatError as exc:
        raise ConfigError(
            where_label(where), spec, f"not a built-in vehicle or readable file ({exc})"
        ) from None


def section(
    data: Mapping[str, Any], key: str, allowed: tuple[str, ...], source: str, required: bool = False
) -> Mapping[str, Any]:
    """The table ``[key]`` of ``data`` with its keys checked (``{}`` when absent, unless
    ``required``)."""
    if key not in data:
        if required:
            raise FileFormatError(source, f"missing [{key}] table")
        return {}
    tab = expect_table(data[key], key, source)
    check_keys(tab, allowed, key, source)
    return tab


def check_controller_values(ct: Mapping[str, Any]) -> None:
    """Booleans, whole numbers and numbers of ``[controller]`` (the error names the key)."""
    for key in ("stability_constraint", "obstacle_cost"):
        if key in ct:
            boolean(ct[key], f"controller.{key}")
    for key in ("horizon", "model_substeps"):
        if key in ct:
            whole(ct[key], f"controller.{key}", lo=1)
    for f in fields(NmpcConfig):
        if f.name in ct and isinstance(f.default, float) and not isinstance(f.default, bool):
            number(ct[f.name], f"controller.{f.name}")
