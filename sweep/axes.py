"""The axes of a sweep file and their checks: ``[[grid]]`` (values, or range and steps),
``[[random]]`` (a distribution and its parameters) and ``[[controllers]]`` (a label and its
``[controller]`` keys). :mod:`sweep.spec` builds the :class:`~sweep.spec.Sweep` from them;
every problem is a :class:`SweepFileError` naming the file, the table and the key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from rti_nmpc.errors import FileFormatError, RtiNmpcError
from rti_nmpc.tomlfile import check_keys, expect_table
from sim.overrides import parse_key

__all__ = [
    "DISTRIBUTIONS",
    "ControllerSpec",
    "GridAxis",
    "Link",
    "RandomAxis",
    "SweepFileError",
    "check_key",
    "err",
    "number",
    "parse_controllers",
    "parse_grid",
    "parse_random",
    "whole",
]

_GRID_KEYS = ("key", "values", "range", "steps", "spacing")
_RANDOM_KEYS = ("key", "distribution", "low", "high", "mean", "std", "values", "size")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "integers", "choice")


class SweepFileError(FileFormatError):
    """A sweep file that cannot be used; the message names the file, the table and the key."""


@dataclass(frozen=True)
class Link:
    """A controller value taken from the run's value of another key (``{ same_as = KEY }``)."""

    key: str


@dataclass(frozen=True)
class ControllerSpec:
    """A compared controller: a label and its ``[controller]`` keys."""

    name: str
    keys: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class GridAxis:
    """A grid axis: a scenario key and its values."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class RandomAxis:
    """A randomly drawn key: a distribution and its parameters (see the module docstring)."""

    key: str
    distribution: str
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple[Any, ...] = ()
    size: int | None = None

    def draw(self, rng: np.random.Generator) -> Any:
        """One value (a list of ``size`` values if ``size`` is set)."""
        n = 1 if self.size is None else self.size
        out: list[Any] = []
        for _ in range(n):
            d = self.distribution
            if d == "uniform":
                assert self.low is not None and self.high is not None
                v: Any = float(rng.uniform(self.low, self.high))
            elif d == "loguniform":
                assert self.low is not None and self.high is not None
                v = float(math.exp(rng.uniform(math.log(self.low), math.log(self.high))))
            elif d == "normal":
                assert self.mean is not None and self.std is not None
                v = float(rng.normal(self.mean, self.std))
                if self.low is not None:
                    v = max(v, self.low)
                if self.high is not None:
                    v = min(v, self.high)
            elif d == "integers":
                assert self.low is not None and self.high is not None
                v = int(rng.integers(int(self.low), int(self.high), endpoint=True))
            else:  # choice
                v = self.values[int(rng.integers(0, len(self.values)))]
            out.append(v)
        return out[0] if self.size is None else out

    def support(self) -> tuple[Any, ...]:
        """Values that span the distribution (used to check the key before the sweep)."""
        if self.distribution == "choice":
            return self.values
        if self.distribution == "normal":
            lo = self.low if self.low is not None else self.mean
            hi = self.high if self.high is not None else self.mean
            vals: tuple[Any, ...] = (self.mean, lo, hi)
        elif self.distribution == "integers":
            assert self.low is not None and self.high is not None
            vals = (int(self.low), int(self.high))
        else:
            vals = (self.low, self.high)
        return tuple([v] * self.size if self.size is not None else v for v in vals)


def err(source: str, msg: str) -> SweepFileError:
    return SweepFileError(source, msg)


def number(v: Any, where: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise err(source, f"{where} = {v!r}: give a finite number")
    return float(v)


def whole(v: Any, where: str, source: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise err(source, f"{where} = {v!r}: give a whole number >= {lo}")
    return int(v)


def check_key(key: Any, where: str, source: str) -> str:
    if not isinstance(key, str) or not key:
        raise err(source, f'{where} needs key = "table.name" (a scenario key)')
    try:
        parse_key(key)
    except RtiNmpcError as exc:
        raise err(source, f"{where}: {exc}") from None
    return key


def _round(v: float) -> float:
    return float(f"{v:.12g}")


def parse_grid(tab: Mapping[str, Any], i: int, source: str) -> GridAxis:
    where = f"[[grid]] #{i + 1}"
    check_keys(tab, _GRID_KEYS, f"grid #{i + 1}", source)
    key = check_key(tab.get("key"), where, source)
    where = f"[[grid]] key {key!r}"
    if "values" in tab and ("range" in tab or "steps" in tab):
        raise err(source, f"{where}: give values, or range and steps, not both")
    if "values" in tab:
        vals = tab["values"]
        if not isinstance(vals, list):
            raise err(source, f"{where}: values must be an array, e.g. values = [0.5, 1.0]")
        if not vals:
            raise err(source, f"{where}: values is empty; give at least one value")
        if "spacing" in tab:
            raise err(source, f"{where}: spacing goes with range and steps")
        return GridAxis(key, tuple(vals))
    if "range" not in tab or "steps" not in tab:
        raise err(source, f"{where}: give values = [...], or range = [low, high] and steps")
    rng = tab["range"]
    if not isinstance(rng, list) or len(rng) != 2:
        raise err(source, f"{where}: range must be [low, high]")
    lo = number(rng[0], f"{where} range[0]", source)
    hi = number(rng[1], f"{where} range[1]", source)
    if not lo < hi:
        raise err(
            source,
            f"{where}: range = [{lo:g}, {hi:g}] is empty; give low < high "
            "(or values = [x] for one value)",
        )
    steps = whole(tab["steps"], f"{where} steps", source, 2)
    spacing = tab.get("spacing", "linear")
    if spacing == "linear":
        pts = np.linspace(lo, hi, steps)
    elif spacing == "log":
        if lo <= 0:
            raise err(source, f'{where}: spacing = "log" needs low > 0')
        pts = np.geomspace(lo, hi, steps)
    else:
        raise err(source, f'{where}: spacing = {spacing!r}; use "linear" or "log"')
    return GridAxis(key, tuple(_round(float(v)) for v in pts))


def parse_random(tab: Mapping[str, Any], i: int, source: str) -> RandomAxis:
    check_keys(tab, _RANDOM_KEYS, f"random #{i + 1}", source)
    key = check_key(tab.get("key"), f"[[random]] #{i + 1}", source)
    where = f"[[random]] key {key!r}"
    dist = tab.get("distribution")
    if dist not in DISTRIBUTIONS:
        raise err(
            source, f"{where}: distribution = {dist!r}; use one of {', '.join(DISTRIBUTIONS)}"
        )
    need = {
        "uniform": ("low", "high"),
        "loguniform": ("low", "high"),
        "normal": ("mean", "std"),
        "integers": ("low", "high"),
        "choice": ("values",),
    }[dist]
    allowed = (
        set(need)
        | {"key", "distribution", "size"}
        | ({"low", "high"} if dist == "normal" else set())
    )
    for k in tab:
        if k not in allowed:
            raise err(
                source,
                f"{where}: {k!r} does not go with distribution = {dist!r} "
                f"(it takes {', '.join(need)})",
            )
    for k in need:
        if k not in tab:
            raise err(source, f"{where}: distribution = {dist!r} needs {k}")
    size = whole(tab["size"], f"{where} size", source, 1) if "size" in tab else None
    if dist == "choice":
        vals = tab["values"]
        if not isinstance(vals, list) or not vals:
            raise err(source, f"{where}: values must be a non-empty array")
        return RandomAxis(key, dist, values=tuple(vals), size=size)
    nums = {
        k: number(tab[k], f"{where} {k}", source)
        for k in ("low", "high", "mean", "std")
        if k in tab
    }
    lo, hi = nums.get("low"), nums.get("high")
    if lo is not None and hi is not None and not lo < hi:
        raise err(
            source, f"{where}: low = {lo:g}, high = {hi:g} is an empty range; give low < high"
        )
    if dist == "loguniform" and lo is not None and lo <= 0:
        raise err(source, f"{where}: loguniform needs low > 0")
    if dist == "normal" and not nums["std"] > 0:
        raise err(source, f"{where}: std must be > 0")
    if dist == "integers":
        for k in ("low", "high"):
            if not isinstance(tab[k], int) or isinstance(tab[k], bool):
                raise err(source, f"{where}: {k} must be a whole number for integers")
    return RandomAxis(
        key, dist, low=lo, high=hi, mean=nums.get("mean"), std=nums.get("std"), size=size
    )


def parse_controllers(raw: Any, source: str) -> tuple[ControllerSpec, ...]:
    if not isinstance(raw, list) or not raw:
        raise err(source, "controllers must be a non-empty array of tables [[controllers]]")
    out: list[ControllerSpec] = []
    for i, t in enumerate(raw):
        tab = expect_table(t, f"controllers #{i + 1}", source)
        name = tab.get("name")
        if not isinstance(name, str) or not name.strip():
            raise err(source, f'[[controllers]] #{i + 1} needs name = "a label"')
        if any(c.name == name for c in out):
            raise err(source, f"[[controllers]] name {name!r} is used twice; names must differ")
        keys: list[tuple[str, Any]] = []
        for k, v in tab.items():
            if k == "name":
                continue
            if isinstance(v, Mapping) and "same_as" in v:
                if set(v) != {"same_as"} or not isinstance(v["same_as"], str):
                    raise err(source, f'[[controllers]] {name!r}: {k} = {{ same_as = "KEY" }}')
                keys.append((k, Link(v["same_as"])))
            else:
                keys.append((k, v))
        out.append(ControllerSpec(name, tuple(keys)))
    return tuple(out)
