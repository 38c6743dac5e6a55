"""Sweep files: strict TOML naming a base scenario, the controllers and the swept keys.

Layout (an unknown key anywhere is an error naming the key and the allowed ones)::

    [sweep]
    name = "gain-delay"            # default: the file's stem
    description = "..."
    scenario = "circle"            # built-in name or a scenario TOML path (relative to this
                                   # file), or a list of them: every run on each
    seed = 0                       # the sweep's seed (>= 0)
    runs = 1                       # runs per grid point (each its own random draws and noise
                                   # seed), >= 1
    heatmap = ["plant.gain_error", "plant.delay_s"]   # the heat maps' axes (default: the
                                   # first two swept keys)
    worst = 5                      # worst runs listed per controller in the summary

    [set]                          # scenario keys set on every run (sim.overrides syntax)
    "scenario.duration_s" = 20.0   # quoted dotted keys, or nested tables ([set.plant] ...)

    [[controllers]]                # the controllers compared (default: the scenario's own)
    name = "NMPC"                  # a label, unique
    kind = "nmpc"                  # ... and any [controller] key of the scenario file
    [[controllers]]
    name = "NMPC, dead time compensated"
    dead_time = { same_as = "plant.delay_s" }   # the run's value of another key
    profile = "autopilot"

    [[grid]]                       # every combination of the grid axes
    key = "plant.gain_error"       # any scenario key (see sim.overrides)
    values = [0.5, 1.0, 2.0]       # ... or:
    # range = [0.5, 2.0]           # low < high
    # steps = 7                    # >= 2 points, ends included
    # spacing = "linear"           # or "log"

    [[random]]                     # one draw per run from the run's own generator
    key = "plant.gusts[*].v_max_m_s"
    distribution = "uniform"       # uniform / loguniform (low, high), normal (mean, std; low,
    low = 0.1                      # high clip), integers (low, high, both included),
    high = 0.4                     # choice (values)
    # size = 4                     # a list of 4 draws (e.g. plant.gain_error per axis)

Runs are numbered ``0 .. n_runs - 1``: scenario (outermost), then the grid (the last axis
fastest), then the replicate. Run ``i`` takes its random draws from
``numpy.random.default_rng(SeedSequence([seed, i, 0]))`` and its plant seed (noise) from
``SeedSequence([seed, i, 1])``, so a row does not depend on how many workers there are or
in which order they finish. Every controller of a run sees the same draws.

The keys of a row, in the order they are set on the scenario file: ``plant.seed``, ``[set]``,
the ``--key`` options, the grid, the random draws, then ``controller.<key>`` of the row's
controller (:meth:`Sweep.row_keys`); ``rti-nmpc sim BASE --key ...`` with the same keys runs
the same closed loop (:meth:`Sweep.command`).
"""

from __future__ import annotations

import hashlib
import json
import math
import shlex
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rti_nmpc.errors import FileFormatError, RtiNmpcError
from rti_nmpc.tomlfile import check_keys, expect_table, load_toml, loads_toml
from sim.overrides import (
    assignment_text,
    parse_key,
    scenario_source,
    scenario_with_keys,
)
from sim.scenario import SCENARIO_DIR

STUDY_DIR = Path(__file__).parent / "studies"

_TOP_KEYS = ("sweep", "set", "controllers", "grid", "random")
_SWEEP_KEYS = ("name", "description", "scenario", "seed", "runs", "heatmap", "worst")
_GRID_KEYS = ("key", "values", "range", "steps", "spacing")
_RANDOM_KEYS = ("key", "distribution", "low", "high", "mean", "std", "values", "size")
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "integers", "choice")
MAX_ROWS = 10_000_000
SEED_KEY = "plant.seed"


class SweepFileError(FileFormatError):
    """A sweep file that cannot be used; the message names the file, the table and the key."""


def builtin_studies() -> list[str]:
    """Names of the sweep files shipped in ``sweep/studies``."""
    return sorted(p.stem for p in STUDY_DIR.glob("*.toml"))


def resolve_sweep_path(spec: str | Path) -> Path:
    """A built-in study name (``robustness``) or a path to a sweep TOML file -> its path."""
    s = str(spec)
    if not (s.endswith(".toml") or "/" in s or "\\" in s):
        p = STUDY_DIR / f"{s}.toml"
        if p.is_file():
            return p
    p = Path(s)
    if p.is_file():
        return p
    raise SweepFileError(
        s,
        "no such sweep file or built-in study; built-ins: " + ", ".join(builtin_studies()),
    )


@dataclass(frozen=True)
class Link:
    """A controller value taken from the run's value of another key (``{ same_as = KEY }``)."""

    key: str


@dataclass(frozen=True)
class BaseScenario:
    """A base scenario as the workers need it: the parsed file and how the loader names it.

    ``command_spec`` is what ``rti-nmpc sim`` takes (the built-in name or an absolute path);
    vehicle files named by path are read here and inlined, so workers on other machines need
    only the package."""

    command_spec: str
    label: str
    data: dict[str, Any]
    source: str
    base_dir: str
    stem: str

    def scenario(self, keys: Sequence[tuple[str, Any]]) -> Any:
        """The :class:`sim.scenario.Scenario` with ``keys`` set (the strict loader)."""
        return scenario_with_keys(self.data, keys, self.source, self.base_dir, self.stem)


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


@dataclass(frozen=True)
class RunPoint:
    """Where run ``run`` sits in the sweep and what it sets."""

    run: int
    scenario: int
    replicate: int
    plant_seed: int
    values: tuple[tuple[str, Any], ...]  # (key, value) of every swept key, grid then random


@dataclass(frozen=True)
class Sweep:
    """A validated sweep (see the module docstring)."""

    name: str
    source: str
    scenarios: tuple[BaseScenario, ...]
    controllers: tuple[ControllerSpec, ...]
    grid: tuple[GridAxis, ...] = ()
    random: tuple[RandomAxis, ...] = ()
    set_keys: tuple[tuple[str, Any], ...] = ()
    seed: int = 0
    runs: int = 1
    heatmap: tuple[str, ...] = ()
    worst: int = 5
    description: str = ""
    extra_keys: tuple[tuple[str, Any], ...] = field(default=())

    # -- size and numbering -------------------------------------------------------------------
    @property
    def grid_points(self) -> int:
        """Number of grid points (1 without a grid)."""
        return math.prod(len(a.values) for a in self.grid)

    @property
    def n_runs(self) -> int:
        """Number of runs (scenarios x grid points x runs)."""
        return len(self.scenarios) * self.grid_points * self.runs

    @property
    def n_rows(self) -> int:
        """Number of result rows (runs x controllers)."""
        return self.n_runs * len(self.controllers)

    @property
    def swept_keys(self) -> tuple[str, ...]:
        """The grid keys then the random keys (one result column each)."""
        return tuple(a.key for a in self.grid) + tuple(a.key for a in self.random)

    def grid_values(self, key: str) -> tuple[Any, ...] | None:
        """The values of a grid axis (None for a random or unknown key)."""
        for a in self.grid:
            if a.key == key:
                return a.values
        return None

    def point(self, run: int) -> RunPoint:
        """The scenario, grid values, replicate, random draws and plant seed of run ``run``."""
        if not 0 <= run < self.n_runs:
            raise IndexError(f"run {run} is not in 0..{self.n_runs - 1}")
        rest, replicate = divmod(run, self.runs)
        scenario, g = divmod(rest, self.grid_points)
        vals: list[tuple[str, Any]] = []
        idx: list[int] = []
        for a in reversed(self.grid):
            g, i = divmod(g, len(a.values))
            idx.append(i)
        for a, i in zip(self.grid, reversed(idx), strict=True):
            vals.append((a.key, a.values[i]))
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, run, 0]))
        for r in self.random:
            vals.append((r.key, r.draw(rng)))
        plant_seed = int(
            np.random.SeedSequence([self.seed, run, 1]).generate_state(1, np.uint32)[0] >> 1
        )
        return RunPoint(run, scenario, replicate, plant_seed, tuple(vals))

    def row_keys(self, run: int, controller: int) -> list[tuple[str, Any]]:
        """Every key set on the base scenario for row (``run``, ``controller``), in order."""
        p = self.point(run)
        return self.keys_for(p, self.controllers[controller])

    def keys_for(self, p: RunPoint, ctrl: ControllerSpec) -> list[tuple[str, Any]]:
        """The keys of run point ``p`` with controller ``ctrl`` (``same_as`` resolved)."""
        keys: list[tuple[str, Any]] = [(SEED_KEY, p.plant_seed)]
        keys += list(self.set_keys) + list(self.extra_keys) + list(p.values)
        for k, v in ctrl.keys:
            if isinstance(v, Link):
                found = [val for key, val in keys if key == v.key]
                if not found:
                    raise SweepFileError(
                        self.source,
                        f"[[controllers]] {ctrl.name!r}: same_as = {v.key!r} is not a key this "
                        "sweep sets ([set], [[grid]] or [[random]])",
                    )
                v = found[-1]
            keys.append((f"controller.{k}", v))
        return keys

    def command(self, run: int, controller: int) -> str:
        """The ``rti-nmpc sim`` command that runs row (``run``, ``controller``) alone."""
        base = self.scenarios[self.point(run).scenario].command_spec
        parts = ["rti-nmpc", "sim", shlex.quote(base)]
        for k, v in self.row_keys(run, controller):
            parts += ["--key", shlex.quote(assignment_text(k, v))]
        return " ".join(parts)

    def fingerprint(self) -> str:
        """A digest of everything that decides the rows (not how they are computed)."""
        doc = {
            "scenarios": [(b.command_spec, b.data) for b in self.scenarios],
            "controllers": [
                (c.name, [(k, _link_doc(v)) for k, v in c.keys]) for c in self.controllers
            ],
            "grid": [(a.key, list(a.values)) for a in self.grid],
            "random": [repr(r) for r in self.random],
            "set": list(self.set_keys) + list(self.extra_keys),
            "seed": self.seed,
            "runs": self.runs,
        }
        text = json.dumps(doc, sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()[:20]

    def param_types(self) -> dict[str, str]:
        """The column type of each swept key: bool, int, float or str (JSON text)."""
        out: dict[str, str] = {}
        for a in self.grid:
            out[a.key] = _column_type(a.values)
        for r in self.random:
            if r.size is not None:
                out[r.key] = "str"
            elif r.distribution == "choice":
                out[r.key] = _column_type(r.values)
            elif r.distribution == "integers":
                out[r.key] = "int"
            else:
                out[r.key] = "float"
        return out

    def iter_points(self, start: int = 0) -> Iterator[RunPoint]:
        """The runs in order."""
        for run in range(start, self.n_runs):
            yield self.point(run)


def _link_doc(v: Any) -> Any:
    return {"same_as": v.key} if isinstance(v, Link) else v


def _column_type(values: Sequence[Any]) -> str:
    if all(isinstance(v, bool) for v in values):
        return "bool"
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return "int"
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return "float"
    return "str"


def column_value(value: Any, kind: str) -> Any:
    """A swept value as stored in its column (see :meth:`Sweep.param_types`)."""
    if kind == "float":
        return float(value)
    if kind == "str":
        return value if isinstance(value, str) else json.dumps(value)
    return value


# -- parsing ---------------------------------------------------------------------------------
def _err(source: str, msg: str) -> SweepFileError:
    return SweepFileError(source, msg)


def _number(v: Any, where: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(source, f"{where} = {v!r}: give a finite number")
    return float(v)


def _whole(v: Any, where: str, source: str, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise _err(source, f"{where} = {v!r}: give a whole number >= {lo}")
    return int(v)


def _check_key(key: Any, where: str, source: str) -> str:
    if not isinstance(key, str) or not key:
        raise _err(source, f'{where} needs key = "table.name" (a scenario key)')
    try:
        parse_key(key)
    except RtiNmpcError as exc:
        raise _err(source, f"{where}: {exc}") from None
    return key


def _flatten(tab: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``[set]``'s keys: quoted dotted keys as written, one level of tables joined by dots."""
    out: list[tuple[str, Any]] = []
    for k, v in tab.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if not prefix and isinstance(v, Mapping) and "." not in str(k):
            out += _flatten(v, key)  # [set.plant] gain_error = 1.2 -> plant.gain_error
        else:
            out.append((key, v))
    return out


def _round(v: float) -> float:
    return float(f"{v:.12g}")


def _grid(tab: Mapping[str, Any], i: int, source: str) -> GridAxis:
    where = f"[[grid]] #{i + 1}"
    check_keys(tab, _GRID_KEYS, f"grid #{i + 1}", source)
    key = _check_key(tab.get("key"), where, source)
    where = f"[[grid]] key {key!r}"
    if "values" in tab and ("range" in tab or "steps" in tab):
        raise _err(source, f"{where}: give values, or range and steps, not both")
    if "values" in tab:
        vals = tab["values"]
        if not isinstance(vals, list):
            raise _err(source, f"{where}: values must be an array, e.g. values = [0.5, 1.0]")
        if not vals:
            raise _err(source, f"{where}: values is empty; give at least one value")
        if "spacing" in tab:
            raise _err(source, f"{where}: spacing goes with range and steps")
        return GridAxis(key, tuple(vals))
    if "range" not in tab or "steps" not in tab:
        raise _err(source, f"{where}: give values = [...], or range = [low, high] and steps")
    rng = tab["range"]
    if not isinstance(rng, list) or len(rng) != 2:
        raise _err(source, f"{where}: range must be [low, high]")
    lo = _number(rng[0], f"{where} range[0]", source)
    hi = _number(rng[1], f"{where} range[1]", source)
    if not lo < hi:
        raise _err(
            source,
            f"{where}: range = [{lo:g}, {hi:g}] is empty; give low < high "
            "(or values = [x] for one value)",
        )
    steps = _whole(tab["steps"], f"{where} steps", source, 2)
    spacing = tab.get("spacing", "linear")
    if spacing == "linear":
        pts = np.linspace(lo, hi, steps)
    elif spacing == "log":
        if lo <= 0:
            raise _err(source, f'{where}: spacing = "log" needs low > 0')
        pts = np.geomspace(lo, hi, steps)
    else:
        raise _err(source, f'{where}: spacing = {spacing!r}; use "linear" or "log"')
    return GridAxis(key, tuple(_round(float(v)) for v in pts))


def _random(tab: Mapping[str, Any], i: int, source: str) -> RandomAxis:
    check_keys(tab, _RANDOM_KEYS, f"random #{i + 1}", source)
    key = _check_key(tab.get("key"), f"[[random]] #{i + 1}", source)
    where = f"[[random]] key {key!r}"
    dist = tab.get("distribution")
    if dist not in DISTRIBUTIONS:
        raise _err(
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
            raise _err(
                source,
                f"{where}: {k!r} does not go with distribution = {dist!r} "
                f"(it takes {', '.join(need)})",
            )
    for k in need:
        if k not in tab:
            raise _err(source, f"{where}: distribution = {dist!r} needs {k}")
    size = _whole(tab["size"], f"{where} size", source, 1) if "size" in tab else None
    if dist == "choice":
        vals = tab["values"]
        if not isinstance(vals, list) or not vals:
            raise _err(source, f"{where}: values must be a non-empty array")
        return RandomAxis(key, dist, values=tuple(vals), size=size)
    nums = {
        k: _number(tab[k], f"{where} {k}", source)
        for k in ("low", "high", "mean", "std")
        if k in tab
    }
    lo, hi = nums.get("low"), nums.get("high")
    if lo is not None and hi is not None and not lo < hi:
        raise _err(
            source, f"{where}: low = {lo:g}, high = {hi:g} is an empty range; give low < high"
        )
    if dist == "loguniform" and lo is not None and lo <= 0:
        raise _err(source, f"{where}: loguniform needs low > 0")
    if dist == "normal" and not nums["std"] > 0:
        raise _err(source, f"{where}: std must be > 0")
    if dist == "integers":
        for k in ("low", "high"):
            if not isinstance(tab[k], int) or isinstance(tab[k], bool):
                raise _err(source, f"{where}: {k} must be a whole number for integers")
    return RandomAxis(
        key, dist, low=lo, high=hi, mean=nums.get("mean"), std=nums.get("std"), size=size
    )


def _controllers(raw: Any, source: str) -> tuple[ControllerSpec, ...]:
    if not isinstance(raw, list) or not raw:
        raise _err(source, "controllers must be a non-empty array of tables [[controllers]]")
    out: list[ControllerSpec] = []
    for i, t in enumerate(raw):
        tab = expect_table(t, f"controllers #{i + 1}", source)
        name = tab.get("name")
        if not isinstance(name, str) or not name.strip():
            raise _err(source, f'[[controllers]] #{i + 1} needs name = "a label"')
        if any(c.name == name for c in out):
            raise _err(source, f"[[controllers]] name {name!r} is used twice; names must differ")
        keys: list[tuple[str, Any]] = []
        for k, v in tab.items():
            if k == "name":
                continue
            if isinstance(v, Mapping) and "same_as" in v:
                if set(v) != {"same_as"} or not isinstance(v["same_as"], str):
                    raise _err(source, f'[[controllers]] {name!r}: {k} = {{ same_as = "KEY" }}')
                keys.append((k, Link(v["same_as"])))
            else:
                keys.append((k, v))
        out.append(ControllerSpec(name, tuple(keys)))
    return tuple(out)


def _inline_vehicles(data: dict[str, Any], base: Path) -> None:
    for table in ("plant", "controller"):
        tab = data.get(table)
        if not isinstance(tab, dict):
            continue
        v = tab.get("vehicle")
        if isinstance(v, str) and (v.endswith(".toml") or "/" in v):
            p = Path(v) if Path(v).is_absolute() else base / v
            if p.is_file():
                vdata = load_toml(p)
                if isinstance(vdata.get("vehicle"), Mapping) and set(vdata) == {"vehicle"}:
                    tab["vehicle"] = dict(vdata["vehicle"])


def _base(spec: Any, sweep_dir: Path, source: str) -> BaseScenario:
    if not isinstance(spec, str) or not spec:
        raise _err(source, f"[sweep] scenario = {spec!r}: give a built-in name or a TOML path")
    looks_like_path = spec.endswith(".toml") or "/" in spec or "\\" in spec
    target: str | Path = spec
    if looks_like_path and not Path(spec).is_absolute():
        target = sweep_dir / spec
    try:
        data, src, base_dir, stem = scenario_source(target)
    except RtiNmpcError as exc:
        raise _err(source, f"[sweep] scenario: {exc}") from None
    _inline_vehicles(data, base_dir)
    builtin = base_dir == SCENARIO_DIR
    command_spec = stem if builtin else str(Path(target).resolve())
    label = (
        data.get("scenario", {}).get("name", stem)
        if isinstance(data.get("scenario"), Mapping)
        else stem
    )
    return BaseScenario(command_spec, str(label), data, src, str(base_dir), stem)


def sweep_from_mapping(
    data: Mapping[str, Any],
    source: str,
    sweep_dir: str | Path = ".",
    default_name: str = "sweep",
    extra_keys: Sequence[tuple[str, Any]] = (),
) -> Sweep:
    """Build and check a :class:`Sweep` (every problem: :class:`SweepFileError`).

    ``extra_keys`` are set after ``[set]`` (the command line's ``--key``)."""
    try:
        return _parse(data, source, Path(sweep_dir), default_name, extra_keys)
    except SweepFileError:
        raise
    except FileFormatError as exc:  # from the shared strict-TOML helpers
        text = str(exc)
        prefix = f"{exc.source}: "
        raise SweepFileError(
            source, text[len(prefix) :] if text.startswith(prefix) else text
        ) from None


def _parse(
    data: Mapping[str, Any],
    source: str,
    sweep_dir: Path,
    default_name: str,
    extra_keys: Sequence[tuple[str, Any]],
) -> Sweep:
    check_keys(data, _TOP_KEYS, "top level", source)
    if "sweep" not in data:
        raise _err(source, 'missing [sweep] table (with scenario = "NAME" at least)')
    sw = expect_table(data["sweep"], "sweep", source)
    check_keys(sw, _SWEEP_KEYS, "sweep", source)
    name = sw.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise _err(source, "[sweep] name: give a non-empty string")
    desc = sw.get("description", "")
    if not isinstance(desc, str):
        raise _err(source, "[sweep] description: give a string")
    if "scenario" not in sw:
        raise _err(source, '[sweep] needs scenario = "NAME" (a built-in scenario or a TOML path)')
    specs = sw["scenario"] if isinstance(sw["scenario"], list) else [sw["scenario"]]
    if not specs:
        raise _err(source, "[sweep] scenario is an empty list")
    bases = tuple(_base(s, Path(sweep_dir), source) for s in specs)
    if len({b.command_spec for b in bases}) != len(bases):
        raise _err(source, "[sweep] scenario names the same scenario twice")
    seed = _whole(sw.get("seed", 0), "[sweep] seed", source, 0)
    runs = _whole(sw.get("runs", 1), "[sweep] runs", source, 1)
    worst = _whole(sw.get("worst", 5), "[sweep] worst", source, 0)

    set_keys: list[tuple[str, Any]] = []
    if "set" in data:
        for k, v in _flatten(expect_table(data["set"], "set", source)):
            set_keys.append((_check_key(k, "[set]", source), v))
    for k, _ in extra_keys:
        _check_key(k, "--key", source)

    graw = data.get("grid", [])
    rraw = data.get("random", [])
    if not isinstance(graw, list) or not isinstance(rraw, list):
        raise _err(source, "grid and random must be arrays of tables [[grid]] / [[random]]")
    grid = tuple(
        _grid(expect_table(t, f"grid #{i + 1}", source), i, source) for i, t in enumerate(graw)
    )
    rand = tuple(
        _random(expect_table(t, f"random #{i + 1}", source), i, source) for i, t in enumerate(rraw)
    )
    keys = [a.key for a in grid] + [r.key for r in rand]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise _err(
            source, f"key {dup[0]!r} is swept twice ([[grid]] / [[random]]); sweep each key once"
        )
    controllers = (
        _controllers(data["controllers"], source)
        if "controllers" in data
        else (ControllerSpec("scenario controller"),)
    )
    heat = sw.get("heatmap", keys[:2])
    if not isinstance(heat, list) or not all(isinstance(h, str) for h in heat) or len(heat) > 2:
        raise _err(
            source,
            '[sweep] heatmap: give one or two swept keys, e.g. heatmap = ["plant.gain_error", '
            '"plant.delay_s"]',
        )
    for h in heat:
        if h not in keys:
            raise _err(
                source,
                f"[sweep] heatmap: {h!r} is not a swept key (swept: {', '.join(keys) or 'none'})",
            )
    sweep = Sweep(
        name=name,
        source=source,
        scenarios=bases,
        controllers=controllers,
        grid=grid,
        random=rand,
        set_keys=tuple(set_keys),
        seed=seed,
        runs=runs,
        heatmap=tuple(heat),
        worst=worst,
        description=desc,
        extra_keys=tuple(extra_keys),
    )
    if sweep.n_rows > MAX_ROWS:
        raise _err(
            source,
            f"{sweep.n_rows:,} rows (runs x controllers): at most {MAX_ROWS:,}; "
            "shrink the grid or runs",
        )
    check_sweep(sweep)
    return sweep


def check_sweep(sweep: Sweep) -> None:
    """Load every base scenario with each part of the sweep before anything runs, so that an
    unknown scenario key or a bad value is one error naming where it came from."""
    src = sweep.source

    def load(base: BaseScenario, keys: list[tuple[str, Any]], blame: str) -> None:
        try:
            base.scenario(keys)
        except RtiNmpcError as exc:
            raise _err(src, f"{blame} on scenario {base.label!r}: {exc}") from None

    p0 = sweep.point(0)
    first = dict(p0.values)
    for base in sweep.scenarios:
        fixed = [(SEED_KEY, p0.plant_seed)]
        load(base, fixed + list(sweep.set_keys), "[set]")
        fixed += list(sweep.set_keys)
        load(base, fixed + list(sweep.extra_keys), "--key")
        fixed += list(sweep.extra_keys)
        for axis in sweep.grid:
            for v in axis.values:
                load(base, [*fixed, (axis.key, v)], f"[[grid]] key {axis.key!r} = {v!r}")
        for r in sweep.random:
            for v in r.support():
                load(base, [*fixed, (r.key, v)], f"[[random]] key {r.key!r} = {v!r}")
        point = [*fixed, *((k, first[k]) for k in sweep.swept_keys)]
        load(base, point, "the first grid point")
        for ctrl in sweep.controllers:
            keys = sweep.keys_for(RunPoint(0, 0, 0, p0.plant_seed, p0.values), ctrl)
            load(base, keys, f"[[controllers]] {ctrl.name!r}")


def load_sweep(spec: str | Path, extra_keys: Sequence[tuple[str, Any]] = ()) -> Sweep:
    """Load a sweep file by path or built-in study name (strict; :class:`SweepFileError`)."""
    p = resolve_sweep_path(spec)
    source = p.name if p.parent == STUDY_DIR else str(p)
    try:
        data = load_toml(p)
    except FileFormatError as exc:
        raise SweepFileError(source, str(exc).split(": ", 1)[-1]) from None
    return sweep_from_mapping(data, source, p.parent, p.stem, extra_keys)


def loads_sweep(text: str, source: str = "<sweep>", sweep_dir: str | Path = ".") -> Sweep:
    """Parse sweep TOML text (scenario paths relative to ``sweep_dir``)."""
    return sweep_from_mapping(loads_toml(text, source), source, sweep_dir)


__all__ = [
    "BaseScenario",
    "ControllerSpec",
    "GridAxis",
    "Link",
    "RandomAxis",
    "RunPoint",
    "Sweep",
    "SweepFileError",
    "builtin_studies",
    "column_value",
    "load_sweep",
    "loads_sweep",
    "resolve_sweep_path",
    "sweep_from_mapping",
]
