"""Scenario keys set by name: ``--key plant.gain_error=1.5`` (``rti-nmpc sim``, sweeps).

A *key* is the dotted path of a scenario TOML key, as written in the file, with an optional
index per part::

    scenario.duration_s            # [scenario] duration_s
    plant.gain_error               # a number or the 4 per-axis factors [Ku, Kv, Kw, Kr]
    plant.gain_error[1]            # one axis (a single number in the file is spread over 4)
    plant.delay_s[3]               # likewise (the key must be in the file or set before)
    plant.gusts[0].v_max_m_s       # one [[plant.gusts]] table's key
    plant.gusts[*].t_start_s       # every gust's
    initial.position_m[2]          # z of the start (default [0, 0, 0])
    controller.horizon             # any [controller] key (NmpcConfig field, kind, profile, ...)
    controller.q_diag[0]

Keys are applied to the file's parsed TOML *before* it is validated, in the order given, so a
value goes through the same strict loader (:func:`sim.scenario.scenario_from_mapping`) as a
value written in the file: an unknown key or a wrong type is the loader's own error. A missing
table is created (``controller.horizon`` on a file without ``[controller]``).

A value is TOML (``1.5``, ``[1.3, 1.3, 1.0, 1.0]``, ``true``, ``"off"``); text that is not a
TOML value is taken as a string (``controller.kind=lbsc``).
"""

from __future__ import annotations

import copy
import math
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rti_nmpc.errors import RtiNmpcError
from rti_nmpc.tomlfile import load_toml

from .scenario import SCENARIO_DIR, Scenario, resolve_scenario_path, scenario_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

#: keys holding one number or a fixed-length list: an index into a single number spreads it
#: over the list first; a missing key starts from its default (None: no default, it must be set)
PER_AXIS: dict[str, tuple[int, float | None]] = {
    "plant.gain_error": (4, 1.0),
    "plant.noise": (8, 0.0),
    "plant.delay_s": (4, None),
    "initial.position_m": (3, 0.0),
}

_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_-]*)((?:\[(?:\d+|\*)\])*)$")
_INDEX = re.compile(r"\[(\d+|\*)\]")


class KeyPathError(RtiNmpcError, ValueError):
    """A key that cannot be set (bad syntax, index out of range, not a table); the message
    starts with ``key KEY:``."""

    def __init__(self, key: object, fix: str) -> None:
        self.key = key
        super().__init__(f"key {key}: {fix}")


def parse_key(key: str) -> list[tuple[str, list[int | None]]]:
    """``plant.gusts[0].v_max_m_s`` -> ``[("plant", []), ("gusts", [0]), ("v_max_m_s", [])]``
    (``None`` stands for ``[*]``)."""
    if not isinstance(key, str) or not key:
        raise KeyPathError(repr(key), "give a dotted scenario key such as plant.gain_error")
    parts: list[tuple[str, list[int | None]]] = []
    for raw in key.split("."):
        m = _PART.match(raw)
        if m is None:
            raise KeyPathError(
                key,
                "give dotted TOML names with optional [index] or [*], "
                "e.g. plant.gain_error[0] or plant.gusts[*].v_max_m_s",
            )
        idx: list[int | None] = [
            None if g == "*" else int(g) for g in _INDEX.findall(m.group(2) or "")
        ]
        parts.append((m.group(1), idx))
    return parts


def parse_value(text: str) -> Any:
    """A TOML value (``1.5``, ``[1, 2]``, ``true``, ``"x"``), else the text as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"plant.gain_error=1.5"`` -> ``("plant.gain_error", 1.5)`` (the key is checked)."""
    key, eq, value = text.partition("=")
    key = key.strip()
    if not eq or not key:
        raise KeyPathError(repr(text), "write KEY=VALUE, e.g. --key plant.gain_error=1.5")
    parse_key(key)
    return key, parse_value(value.strip())


def _set_in(
    node: Any, parts: Sequence[tuple[str, list[int | None]]], value: Any, key: str, done: str
) -> None:
    """Set ``value`` at ``parts`` below the table ``node`` (``done``: the path walked so far)."""
    name, idx = parts[0]
    here = f"{done}.{name}" if done else name
    if not isinstance(node, dict):
        raise KeyPathError(key, f"{done or 'the top level'} is not a table")
    last = len(parts) == 1
    if not idx:
        if last:
            node[name] = copy.deepcopy(value)
            return
        child = node.setdefault(name, {})
        _set_in(child, parts[1:], value, key, here)
        return
    # indexed: node[name] must be a list (or a number spread over a per-axis list)
    cur = node.get(name)
    axis = PER_AXIS.get(here)
    if axis is not None and not isinstance(cur, list):
        n, default = axis
        if cur is None:
            if default is None:
                raise KeyPathError(
                    key,
                    f"{here} is not in the scenario file: set all of it first (e.g. {here}=0.1)",
                )
            cur = default
        if isinstance(cur, bool) or not isinstance(cur, (int, float)):
            raise KeyPathError(key, f"{here} must be a number or a list to index it")
        cur = [cur] * n
        node[name] = cur
    if not isinstance(cur, list):
        what = "missing" if cur is None else f"not an array (it is {type(cur).__name__})"
        raise KeyPathError(key, f"{here} is {what}: an index needs an array in the file")
    _set_list(cur, idx, parts[1:], value, key, here)


def _set_list(
    lst: list[Any],
    idx: Sequence[int | None],
    rest: Sequence[tuple[str, list[int | None]]],
    value: Any,
    key: str,
    here: str,
) -> None:
    i = idx[0]
    targets = range(len(lst)) if i is None else [i]
    if i is not None and i >= len(lst):
        raise KeyPathError(key, f"{here} has {len(lst)} entries (index 0..{len(lst) - 1})")
    for j in targets:
        where = f"{here}[{j}]"
        if len(idx) > 1:
            if not isinstance(lst[j], list):
                raise KeyPathError(key, f"{where} is not an array")
            _set_list(lst[j], idx[1:], rest, value, key, where)
        elif rest:
            _set_in(lst[j], rest, value, key, where)
        else:
            lst[j] = copy.deepcopy(value)


def set_key(data: dict[str, Any], key: str, value: Any) -> None:
    """Set ``key`` (see the module docstring) in the parsed scenario TOML ``data``, in place."""
    _set_in(data, parse_key(key), value, key, "")


def apply_keys(
    data: Mapping[str, Any], keys: Mapping[str, Any] | Iterable[tuple[str, Any]]
) -> dict[str, Any]:
    """A deep copy of ``data`` with every ``(key, value)`` set, in order."""
    out: dict[str, Any] = copy.deepcopy(dict(data))
    items = keys.items() if isinstance(keys, Mapping) else keys
    for k, v in items:
        set_key(out, k, v)
    return out


def scenario_with_keys(
    data: Mapping[str, Any],
    keys: Mapping[str, Any] | Iterable[tuple[str, Any]],
    source: str,
    base_dir: str | Path | None,
    default_name: str,
) -> Scenario:
    """The scenario of the parsed file ``data`` with ``keys`` set, through the strict loader."""
    return scenario_from_mapping(apply_keys(data, keys), source, base_dir, default_name)


def scenario_source(spec: str | Path) -> tuple[dict[str, Any], str, Path, str]:
    """Read a scenario (built-in name or path): ``(data, source, base_dir, default_name)`` as
    :func:`sim.scenario.load_scenario` passes them to the loader."""
    p = resolve_scenario_path(spec)
    source = p.name if p.parent == SCENARIO_DIR else str(p)
    return load_toml(p), source, p.parent, p.stem


def load_scenario_with_keys(
    spec: str | Path, keys: Mapping[str, Any] | Iterable[tuple[str, Any]]
) -> Scenario:
    """:func:`sim.scenario.load_scenario` with ``keys`` set in the file before validation."""
    data, source, base, stem = scenario_source(spec)
    return scenario_with_keys(data, keys, source, base, stem)


# -- writing keys back (the command that reproduces a run) --------------------------------------
_BARE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.+-]*$")


def toml_value(value: Any) -> str:
    """``value`` as TOML text that :func:`parse_value` reads back equal (floats exactly)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise KeyPathError(repr(value), "give a number, string, boolean, array or table")


def assignment_text(key: str, value: Any) -> str:
    """``KEY=VALUE`` for ``--key``; a plain word stays unquoted (``controller.kind=lbsc``)."""
    if isinstance(value, str) and _BARE.match(value) and parse_value(value) == value:
        return f"{key}={value}"
    return f"{key}={toml_value(value)}"
