"""Per-sample log of a closed-loop run (simulated or flown), saved as ``.npz`` and ``.csv``.

Plots and metrics are computed from a :class:`SimLog` only, never from a live
controller, so the same code serves simulations and real flights (the MAVLink bridge
records its flights with :class:`LogRecorder`). This module does not import the
controllers: a step result is read by duck typing (``status.value``,
``fallback.value``, ``stability.*``, ``timing.*``, ``qp_iterations``).

Row ``k`` describes the sample at ``t[k]``: the true state (``state``; for a flight,
the best estimate), the measurement the controller used (``measured``), the
reference, the command computed from that measurement (``input``) and the step's
diagnostics. Unknown quantities are NaN (floats), ``""`` (strings) or False.
"""

from __future__ import annotations

import csv
import json
import math
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rti_nmpc.errors import RtiNmpcError

Array = NDArray[np.float64]

STATE_NAMES = ("x", "y", "z", "psi", "u", "v", "w", "r")
INPUT_NAMES = ("u_x", "u_y", "u_z", "u_psi")
FORMAT_VERSION = 1

#: (name, per-row shape, kind) of every array column; kind f = float, i = int, b = bool, s = str
COLUMNS: tuple[tuple[str, tuple[int, ...], str], ...] = (
    ("t", (), "f"),
    ("state", (8,), "f"),
    ("measured", (8,), "f"),
    ("reference", (8,), "f"),
    ("input", (4,), "f"),
    ("wind", (3,), "f"),
    ("V", (), "f"),
    ("vdot", (), "f"),
    ("vdot_lbsc", (), "f"),
    ("status", (), "s"),
    ("fallback", (), "s"),
    ("stab_enabled", (), "b"),
    ("stab_feasible", (), "b"),
    ("stab_active", (), "b"),
    ("stab_softened", (), "b"),
    ("stab_projected", (), "b"),
    ("qp_iterations", (), "i"),
    ("sqp_iterations", (), "i"),
    ("prep_s", (), "f"),
    ("feedback_s", (), "f"),
    ("total_s", (), "f"),
    ("disturbance", (4,), "f"),
)
_KIND_DTYPE = {"f": np.float64, "i": np.int64, "b": np.bool_}


@dataclass
class SimLog:
    """Arrays of a run, one row per controller sample, plus a JSON-able ``meta`` dict.

    ``meta`` holds at least ``name`` (label of the run), ``dt_s``, ``u_max`` and
    ``obstacles`` (list of ``{center_m, radius_m}``); simulations add ``scenario`` and
    ``controller`` (the resolved settings).
    """

    t: Array
    state: Array
    measured: Array
    reference: Array
    input: Array
    wind: Array
    V: Array
    vdot: Array
    vdot_lbsc: Array
    status: NDArray[np.str_]
    fallback: NDArray[np.str_]
    stab_enabled: NDArray[np.bool_]
    stab_feasible: NDArray[np.bool_]
    stab_active: NDArray[np.bool_]
    stab_softened: NDArray[np.bool_]
    stab_projected: NDArray[np.bool_]
    qp_iterations: NDArray[np.int64]
    sqp_iterations: NDArray[np.int64]
    prep_s: Array
    feedback_s: Array
    total_s: Array
    meta: dict[str, Any] = field(default_factory=dict)
    #: the controller's disturbance estimate (n, 4): inertial velocity offset on x, y, z (m/s)
    #: and psi (rad/s) (rti_nmpc.disturbance); NaN where the estimator is off or unknown
    #: (not given: all NaN)
    disturbance: Array = field(default_factory=lambda: np.zeros((0, 4)))

    def __post_init__(self) -> None:
        n = len(self.t)
        if n and np.asarray(self.disturbance).size == 0:
            self.disturbance = np.full((n, 4), np.nan)
        for name, shape, kind in COLUMNS:
            arr = getattr(self, name)
            arr = (
                np.asarray(arr, dtype=str)
                if kind == "s"
                else np.asarray(arr, dtype=_KIND_DTYPE[kind])
            )
            if arr.shape != (n, *shape):
                raise ValueError(f"SimLog.{name}: shape {arr.shape}, expected {(n, *shape)}")
            setattr(self, name, arr)

    # -- convenience --------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def name(self) -> str:
        """Label of the run."""
        return str(self.meta.get("name", "run"))

    @property
    def u_max(self) -> float:
        """The input bound the run was flown with (default 1)."""
        return float(self.meta.get("u_max", 1.0))

    @property
    def obstacles(self) -> list[tuple[tuple[float, float], float]]:
        """Obstacles as ``((x, y), r_s)`` pairs."""
        out = []
        for o in self.meta.get("obstacles", []) or []:
            c = o["center_m"]
            out.append(((float(c[0]), float(c[1])), float(o["radius_m"])))
        return out

    @property
    def position_error(self) -> Array:
        """Euclidean position error ``|p - p_r|`` per sample, m."""
        return np.linalg.norm(self.state[:, :3] - self.reference[:, :3], axis=1)

    # -- I/O ----------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write ``.npz`` (no pickles; ``meta`` as JSON). Returns the path written."""
        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_suffix(".npz")
        p.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name, _, _ in COLUMNS}
        meta = json.dumps({"format_version": FORMAT_VERSION, **self.meta})
        np.savez_compressed(p, meta=np.array(meta), **arrays)
        return p

    @classmethod
    def load(cls, path: str | Path) -> SimLog:
        """Read a log written by :meth:`save` (never unpickles).

        A missing, empty, truncated or damaged file raises :class:`LogFormatError` naming
        the file (no traceback of the zip/npy layers)."""
        p = Path(path)
        _check_readable(p)
        try:
            with np.load(p, allow_pickle=False) as data:
                if "meta" not in data.files or "t" not in data.files:
                    raise LogFormatError(
                        f"{p}: not a log written by 'rti-nmpc sim --out' / 'fly --log' "
                        "(no 'meta' and 't' arrays)"
                    )
                meta = json.loads(str(data["meta"]))
                if not isinstance(meta, dict):
                    raise LogFormatError(f"{p}: damaged log: 'meta' is not a JSON object")
                meta.pop("format_version", None)
                kwargs: dict[str, Any] = {}
                n = data["t"].shape[0]
                if n > MAX_LOG_ROWS:
                    raise LogFormatError(f"{p}: {n} rows, more than a log holds ({MAX_LOG_ROWS})")
                for name, shape, kind in COLUMNS:
                    if name in data.files:
                        kwargs[name] = data[name]
                    else:  # tolerate logs from older writers
                        kwargs[name] = _blank(n, shape, kind)
            log = cls(meta=meta, **kwargs)
            _check_meta(log)
            return log
        except LogFormatError:
            raise
        except _DAMAGED as exc:
            raise LogFormatError(f"{p}: damaged or not a log .npz ({_why(exc)})") from None

    @classmethod
    def load_csv(cls, path: str | Path) -> SimLog:
        """Read a log CSV written by :meth:`save_csv` (``sim --out``, ``fly --log``).

        The CSV holds no metadata: the run is named after the file, ``dt_s`` is the median
        sample interval, ``u_max`` 1 and there are no obstacles. A last line cut mid-way (a
        run that was killed) is dropped; an unparsable value reads as NaN. Raises
        :class:`LogFormatError` naming the file and the missing columns."""
        p = Path(path)
        _check_readable(p)
        header, rows, skipped = _read_csv_rows(p)
        cols = _CsvColumns(p, header, rows)
        fcol, bcol, scol, icol, block = cols.floats, cols.bools, cols.strings, cols.ints, cols.block
        col, n = cols.col, cols.n
        t = fcol("t_s")
        state = block(list(STATE_NAMES))
        meas_names = [f"{s}_meas" for s in STATE_NAMES]
        measured = block(meas_names) if all(c in col for c in meas_names) else state.copy()
        dt = float(np.median(np.diff(t))) if n > 1 and np.all(np.isfinite(t[:2])) else 0.1
        meta: dict[str, Any] = {
            "name": p.stem,
            "dt_s": dt if math.isfinite(dt) and dt > 0 else 0.1,
            "u_max": 1.0,
            "obstacles": [],
            "source": "csv",
        }
        if skipped:
            meta["csv_skipped_rows"] = skipped
        return cls(
            t=t,
            state=state,
            measured=measured,
            reference=block([f"{s}_ref" for s in STATE_NAMES]),
            input=block(list(INPUT_NAMES)),
            wind=block(["wind_x", "wind_y", "wind_z"]),
            V=fcol("V"),
            vdot=fcol("vdot"),
            vdot_lbsc=fcol("vdot_lbsc"),
            status=scol("status"),
            fallback=scol("fallback"),
            stab_enabled=bcol("stab_enabled"),
            stab_feasible=bcol("stab_feasible"),
            stab_active=bcol("stab_active"),
            stab_softened=bcol("stab_softened"),
            stab_projected=bcol("stab_projected"),
            qp_iterations=icol("qp_iterations"),
            sqp_iterations=icol("sqp_iterations"),
            prep_s=fcol("prep_ms", 1e-3),
            feedback_s=fcol("feedback_ms", 1e-3),
            total_s=fcol("total_ms", 1e-3),
            disturbance=block(["dist_x_m_s", "dist_y_m_s", "dist_z_m_s", "dist_psi_rad_s"]),
            meta=meta,
        )

    def save_csv(self, path: str | Path, append: bool = False) -> Path:
        """Write one CSV row per sample (times in s, step times in ms).

        ``append``: add the rows to an existing file without a header (a log streamed to disk
        in chunks, e.g. the bridge's flight log)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        header = (
            ["t_s"]
            + list(STATE_NAMES)
            + [f"{n}_meas" for n in STATE_NAMES]
            + [f"{n}_ref" for n in STATE_NAMES]
            + list(INPUT_NAMES)
            + [
                "wind_x",
                "wind_y",
                "wind_z",
                "V",
                "vdot",
                "vdot_lbsc",
                "pos_err_m",
                "status",
                "fallback",
                "stab_enabled",
                "stab_feasible",
                "stab_active",
                "stab_softened",
                "stab_projected",
                "qp_iterations",
                "sqp_iterations",
                "prep_ms",
                "feedback_ms",
                "total_ms",
                "dist_x_m_s",
                "dist_y_m_s",
                "dist_z_m_s",
                "dist_psi_rad_s",
            ]
        )
        err = self.position_error
        with p.open("a" if append else "w", newline="") as fh:
            w = csv.writer(fh)
            if not append:
                w.writerow(header)
            for k in range(len(self)):
                row: list[Any] = [f"{self.t[k]:.6f}"]
                row += [f"{v:.9g}" for v in self.state[k]]
                row += [f"{v:.9g}" for v in self.measured[k]]
                row += [f"{v:.9g}" for v in self.reference[k]]
                row += [f"{v:.9g}" for v in self.input[k]]
                row += [f"{v:.9g}" for v in self.wind[k]]
                row += [
                    f"{self.V[k]:.9g}",
                    f"{self.vdot[k]:.9g}",
                    f"{self.vdot_lbsc[k]:.9g}",
                    f"{err[k]:.9g}",
                    self.status[k],
                    self.fallback[k],
                ]
                row += [
                    int(getattr(self, n)[k])
                    for n in (
                        "stab_enabled",
                        "stab_feasible",
                        "stab_active",
                        "stab_softened",
                        "stab_projected",
                    )
                ]
                row += [int(self.qp_iterations[k]), int(self.sqp_iterations[k])]
                row += [
                    f"{1e3 * self.prep_s[k]:.4f}",
                    f"{1e3 * self.feedback_s[k]:.4f}",
                    f"{1e3 * self.total_s[k]:.4f}",
                ]
                row += [f"{v:.9g}" for v in self.disturbance[k]]
                w.writerow(row)
        return p


def _read_csv_rows(p: Path) -> tuple[list[str], list[list[str]], int]:
    """(header, the whole rows, the number of rows of another length skipped) of a log CSV."""
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise LogFormatError(f"{p}: empty file, not a log CSV")
            rows: list[list[str]] = []
            skipped = 0
            for row in reader:
                if len(row) != len(header):
                    skipped += 1
                    continue
                rows.append(row)
                if len(rows) > MAX_LOG_ROWS:
                    raise LogFormatError(f"{p}: more rows than a log holds ({MAX_LOG_ROWS})")
    except LogFormatError:
        raise
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise LogFormatError(f"{p}: cannot read it as a log CSV ({_why(exc)})") from None
    return header, rows, skipped


class _CsvColumns:
    """The columns of a log CSV's rows as arrays (a missing column: NaN, False, "" or 0)."""

    def __init__(self, p: Path, header: list[str], rows: list[list[str]]) -> None:
        self.col = {name: i for i, name in enumerate(header)}
        need = ["t_s", *STATE_NAMES, *(f"{n}_ref" for n in STATE_NAMES), *INPUT_NAMES]
        missing = [c for c in need if c not in self.col]
        if missing:
            more = " ..." if len(missing) > 6 else ""
            raise LogFormatError(
                f"{p}: not a log CSV written by 'rti-nmpc sim --out' / 'fly --log' "
                f"(missing columns: {', '.join(missing[:6])}{more})"
            )
        self.rows = rows
        self.n = len(rows)

    def floats(self, name: str, scale: float = 1.0) -> Array:
        if name not in self.col:
            return np.full(self.n, np.nan)
        i = self.col[name]
        return np.array([_float(r[i]) for r in self.rows], dtype=float) * scale

    def bools(self, name: str) -> NDArray[np.bool_]:
        i = self.col.get(name)
        return np.array([i is not None and r[i].strip() == "1" for r in self.rows], dtype=bool)

    def strings(self, name: str) -> NDArray[np.str_]:
        i = self.col.get(name)
        return np.array([r[i] if i is not None else "" for r in self.rows], dtype=str).reshape(
            self.n
        )

    def ints(self, name: str) -> NDArray[np.int64]:
        v = self.floats(name)
        return np.where(np.isfinite(v), v, 0).astype(np.int64)

    def block(self, names: list[str]) -> Array:
        if not self.n:
            return np.zeros((0, len(names)))
        return np.stack([self.floats(c) for c in names], axis=1)


class LogFormatError(RtiNmpcError, ValueError):
    """A log file (``.npz``/``.csv``) is missing, empty, truncated, damaged or not ours."""


#: the most rows a log file may hold (the simulator's sample limit, ``sim.scenario.MAX_SAMPLES``)
MAX_LOG_ROWS = 1_000_000

#: what reading a damaged .npz can raise from the zip, zlib, npy and JSON layers
_DAMAGED: tuple[type[BaseException], ...] = (
    OSError,
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    TypeError,
    AttributeError,
    NotImplementedError,
    OverflowError,
    MemoryError,
    zipfile.BadZipFile,
    zlib.error,
)


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    if "allow_pickle" in text:  # never point the user at unsafe loading
        return "it holds pickled objects, which are never loaded"
    return text[:200]


def _check_readable(p: Path) -> None:
    if p.is_dir():
        raise LogFormatError(f"{p}: is a directory, not a log file")
    if not p.exists():
        raise LogFormatError(f"{p}: no such file")
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot read it ({_why(exc)})") from None
    if size == 0:
        raise LogFormatError(f"{p}: empty file, not a log")


def _check_meta(log: SimLog) -> None:
    """The metadata the plots and metrics read must have the right types."""
    try:
        float(log.meta.get("u_max", 1.0))
        float(log.meta.get("dt_s", 0.1))
        str(log.meta.get("name", "run"))
        _ = log.obstacles
    except (TypeError, ValueError, KeyError, IndexError) as exc:
        raise LogFormatError(f"damaged log metadata ({_why(exc)})") from None


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_log(path: str | Path) -> SimLog:
    """A :class:`SimLog` from our ``.npz`` or ``.csv`` (dispatch on the suffix)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        return SimLog.load(p)
    if suffix == ".csv":
        return SimLog.load_csv(p)
    raise LogFormatError(f"{p}: not a log file; give the .npz or .csv of 'sim --out' / 'fly --log'")


def _blank(n: int, shape: tuple[int, ...], kind: str) -> Any:
    if kind == "f":
        return np.full((n, *shape), np.nan)
    if kind == "i":
        return np.zeros((n, *shape), dtype=np.int64)
    if kind == "b":
        return np.zeros((n, *shape), dtype=bool)
    return np.full((n, *shape), "", dtype="<U1")


class LogRecorder:
    """Accumulates rows and builds a :class:`SimLog` (for simulations and flights).

    Args:
        meta: the log's metadata (see :class:`SimLog`).
    """

    def __init__(self, meta: Mapping[str, Any] | None = None) -> None:
        self.meta: dict[str, Any] = dict(meta or {})
        self._rows: dict[str, list[Any]] = {name: [] for name, _, _ in COLUMNS}

    def __len__(self) -> int:
        """Complete rows: a row whose :meth:`add` was cut short (a signal raised in it) is
        not counted, nor kept by :meth:`finish`."""
        return min(len(v) for v in self._rows.values())

    def add(
        self,
        t: float,
        state: Array,
        reference: Array,
        u: Array,
        result: Any = None,
        measured: Array | None = None,
        wind: Array | None = None,
    ) -> None:
        """Append the sample at ``t``.

        ``result`` is a controller step result (duck-typed; None for an open-loop log);
        ``measured`` defaults to ``state``; ``wind`` (3,) to NaN.
        """
        r = self._rows
        st = np.asarray(state, dtype=float)
        r["t"].append(float(t))
        r["state"].append(st)
        r["measured"].append(st if measured is None else np.asarray(measured, dtype=float))
        r["reference"].append(np.asarray(reference, dtype=float))
        r["input"].append(np.asarray(u, dtype=float))
        r["wind"].append(np.full(3, np.nan) if wind is None else np.asarray(wind, dtype=float))
        if result is None:
            for name, shape, kind in COLUMNS[6:]:
                r[name].append(_blank(1, shape, kind)[0])
            return
        stab = getattr(result, "stability", None)
        timing = getattr(result, "timing", None)
        r["V"].append(float(getattr(stab, "v", np.nan)))
        r["vdot"].append(float(getattr(stab, "vdot", np.nan)))
        r["vdot_lbsc"].append(float(getattr(stab, "vdot_lbsc", np.nan)))
        status = getattr(result, "status", "")
        fallback = getattr(result, "fallback", "")
        r["status"].append(str(getattr(status, "value", status)))
        r["fallback"].append(str(getattr(fallback, "value", fallback)))
        for name in ("enabled", "feasible", "active", "softened", "projected"):
            r[f"stab_{name}"].append(bool(getattr(stab, name, False)))
        r["qp_iterations"].append(int(getattr(result, "qp_iterations", 0)))
        r["sqp_iterations"].append(int(getattr(result, "sqp_iterations", 0)))
        r["prep_s"].append(float(getattr(timing, "preparation_s", np.nan)))
        r["feedback_s"].append(float(getattr(timing, "feedback_s", np.nan)))
        r["total_s"].append(float(getattr(timing, "total_s", np.nan)))
        dist = getattr(result, "disturbance", None)
        r["disturbance"].append(
            np.full(4, np.nan) if dist is None else np.asarray(dist, dtype=float).reshape(4)
        )

    def finish(self) -> SimLog:
        """The log so far."""
        n = len(self)
        arrays: dict[str, Any] = {}
        for name, shape, kind in COLUMNS:
            vals = self._rows[name][:n]
            if not vals:
                arrays[name] = _blank(0, shape, kind)
            elif kind == "s":
                arrays[name] = np.asarray(vals, dtype=str)
            else:
                arrays[name] = np.asarray(vals, dtype=_KIND_DTYPE[kind]).reshape((n, *shape))
        return SimLog(meta=dict(self.meta), **arrays)
