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
    scenario_source,
    scenario_with_keys,
)
from sim.scenario import SCENARIO_DIR

from .axes import (
    ControllerSpec,
    GridAxis,
    Link,
    RandomAxis,
    SweepFileError,
    check_key,
    err,
    parse_controllers,
    parse_grid,
    parse_random,
    whole,
)

STUDY_DIR = Path(__file__).parent / "studies"

_TOP_KEYS = ("sweep", "set", "controllers", "grid", "random")
_SWEEP_KEYS = ("name", "description", "scenario", "seed", "runs", "heatmap", "worst")
MAX_ROWS = 10_000_000
SEED_KEY = "plant.seed"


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
        raise err(source, f"[sweep] scenario = {spec!r}: give a built-in name or a TOML path")
    looks_like_path = spec.endswith(".toml") or "/" in spec or "\\" in spec
    target: str | Path = spec
    if looks_like_path and not Path(spec).is_absolute():
        target = sweep_dir / spec
    try:
        data, src, base_dir, stem = scenario_source(target)
    except RtiNmpcError as exc:
        raise err(source, f"[sweep] scenario: {exc}") from None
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


def _sweep_table(data: Mapping[str, Any], source: str) -> Mapping[str, Any]:
    if "sweep" not in data:
        raise err(source, 'missing [sweep] table (with scenario = "NAME" at least)')
    sw = expect_table(data["sweep"], "sweep", source)
    check_keys(sw, _SWEEP_KEYS, "sweep", source)
    return sw


def _text(sw: Mapping[str, Any], key: str, default: str, source: str, empty_ok: bool) -> str:
    """``[sweep] name`` (a non-empty string) or ``description`` (a string)."""
    v = sw.get(key, default)
    if not isinstance(v, str) or (not v and not empty_ok):
        raise err(source, f"[sweep] {key}: give a {'string' if empty_ok else 'non-empty string'}")
    return v


def _bases(sw: Mapping[str, Any], sweep_dir: Path, source: str) -> tuple[BaseScenario, ...]:
    """``[sweep] scenario``: one or a list of built-in names / TOML paths, each once."""
    if "scenario" not in sw:
        raise err(source, '[sweep] needs scenario = "NAME" (a built-in scenario or a TOML path)')
    specs = sw["scenario"] if isinstance(sw["scenario"], list) else [sw["scenario"]]
    if not specs:
        raise err(source, "[sweep] scenario is an empty list")
    bases = tuple(_base(s, Path(sweep_dir), source) for s in specs)
    if len({b.command_spec for b in bases}) != len(bases):
        raise err(source, "[sweep] scenario names the same scenario twice")
    return bases


def _set_keys(
    data: Mapping[str, Any], source: str, extra_keys: Sequence[tuple[str, Any]]
) -> tuple[tuple[str, Any], ...]:
    """``[set]``'s (key, value) pairs, each key checked; the ``--key`` keys checked too."""
    set_keys: list[tuple[str, Any]] = []
    if "set" in data:
        for k, v in _flatten(expect_table(data["set"], "set", source)):
            set_keys.append((check_key(k, "[set]", source), v))
    for k, _ in extra_keys:
        check_key(k, "--key", source)
    return tuple(set_keys)


def _axes(
    data: Mapping[str, Any], source: str
) -> tuple[tuple[GridAxis, ...], tuple[RandomAxis, ...]]:
    """``[[grid]]`` and ``[[random]]``, each key swept once."""
    graw = data.get("grid", [])
    rraw = data.get("random", [])
    if not isinstance(graw, list) or not isinstance(rraw, list):
        raise err(source, "grid and random must be arrays of tables [[grid]] / [[random]]")
    grid = tuple(
        parse_grid(expect_table(t, f"grid #{i + 1}", source), i, source) for i, t in enumerate(graw)
    )
    rand = tuple(
        parse_random(expect_table(t, f"random #{i + 1}", source), i, source)
        for i, t in enumerate(rraw)
    )
    keys = [a.key for a in grid] + [r.key for r in rand]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise err(
            source, f"key {dup[0]!r} is swept twice ([[grid]] / [[random]]); sweep each key once"
        )
    return grid, rand


def _heatmap(sw: Mapping[str, Any], keys: list[str], source: str) -> tuple[str, ...]:
    """``[sweep] heatmap``: one or two swept keys (default: the first two)."""
    heat = sw.get("heatmap", keys[:2])
    if not isinstance(heat, list) or not all(isinstance(h, str) for h in heat) or len(heat) > 2:
        raise err(
            source,
            '[sweep] heatmap: give one or two swept keys, e.g. heatmap = ["plant.gain_error", '
            '"plant.delay_s"]',
        )
    for h in heat:
        if h not in keys:
            raise err(
                source,
                f"[sweep] heatmap: {h!r} is not a swept key (swept: {', '.join(keys) or 'none'})",
            )
    return tuple(heat)


def _parse(
    data: Mapping[str, Any],
    source: str,
    sweep_dir: Path,
    default_name: str,
    extra_keys: Sequence[tuple[str, Any]],
) -> Sweep:
    """The :class:`Sweep` of a parsed file, table by table, then checked as a whole."""
    check_keys(data, _TOP_KEYS, "top level", source)
    sw = _sweep_table(data, source)
    name = _text(sw, "name", default_name, source, empty_ok=False)
    desc = _text(sw, "description", "", source, empty_ok=True)
    bases = _bases(sw, sweep_dir, source)
    seed = whole(sw.get("seed", 0), "[sweep] seed", source, 0)
    runs = whole(sw.get("runs", 1), "[sweep] runs", source, 1)
    worst = whole(sw.get("worst", 5), "[sweep] worst", source, 0)
    set_keys = _set_keys(data, source, extra_keys)
    grid, rand = _axes(data, source)
    controllers = (
        parse_controllers(data["controllers"], source)
        if "controllers" in data
        else (ControllerSpec("scenario controller"),)
    )
    sweep = Sweep(
        name=name,
        source=source,
        scenarios=bases,
        controllers=controllers,
        grid=grid,
        random=rand,
        set_keys=set_keys,
        seed=seed,
        runs=runs,
        heatmap=_heatmap(sw, [a.key for a in grid] + [r.key for r in rand], source),
        worst=worst,
        description=desc,
        extra_keys=tuple(extra_keys),
    )
    if sweep.n_rows > MAX_ROWS:
        raise err(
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
            raise err(src, f"{blame} on scenario {base.label!r}: {exc}") from None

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
