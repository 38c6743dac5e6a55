"""The sweep's result table, written as it goes: Parquet (pyarrow) or CSV.

``OUT/rows/part-NNNNNN.parquet`` (or ``.csv``) holds the rows in the order they arrived, one
file per flush (each written to a temporary name, then renamed: a killed sweep leaves only
whole files). At the end :meth:`ResultStore.finalize` writes ``OUT/results.parquet`` (or
``.csv``), one row per (run, controller) in run order, and removes the parts. pandas and polars
read either directly::

    pandas.read_parquet("OUT/results.parquet")     # or "OUT/rows" during the sweep
    polars.read_parquet("OUT/rows/*.parquet")

``OUT/sweep.json`` records the sweep's fingerprint; ``--resume`` refuses an output directory
written by a different sweep, and runs only the rows that are missing (or were ``lost``: a
task whose worker died more often than Dask allows).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rti_nmpc.errors import RtiNmpcError

PARTS = "rows"
META = "sweep.json"
FORMATS = ("parquet", "csv")

Columns = dict[str, list[Any]]


class StoreError(RtiNmpcError, ValueError):
    """The output directory cannot be used (another sweep's, unreadable, not writable)."""


def have_pyarrow() -> bool:
    """Whether pyarrow (Parquet) is importable."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def _pa_type(kind: str) -> Any:
    import pyarrow as pa

    return {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_(), "str": pa.string()}[kind]


def _csv_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _csv_value(text: str, kind: str) -> Any:
    if text == "":
        return None
    if kind == "int":
        return int(text)
    if kind == "float":
        return float(text)
    if kind == "bool":
        return text == "True"
    return text


class ResultStore:
    """Rows of one sweep in ``out_dir`` (see the module docstring).

    ``columns`` are ``(name, kind)`` with kind ``int``, ``float``, ``bool`` or ``str``."""

    def __init__(
        self,
        out_dir: str | Path,
        columns: Sequence[tuple[str, str]],
        fmt: str = "parquet",
        flush_rows: int = 200,
        flush_s: float = 2.0,
    ) -> None:
        if fmt not in FORMATS:
            raise StoreError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")
        if fmt == "parquet" and not have_pyarrow():
            raise StoreError(
                "Parquet needs pyarrow: pip install 'rti-nmpc[sweep]' (or use --format csv)"
            )
        self.out = Path(out_dir)
        self.columns = list(columns)
        self.kinds = dict(self.columns)
        self.fmt = fmt
        self.flush_rows = flush_rows
        self.flush_s = flush_s
        self._buffer: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        self._parts = 0
        self._meta: dict[str, Any] = {}
        self.rows_written = 0

    # -- paths --------------------------------------------------------------------------------
    @property
    def parts_dir(self) -> Path:
        """Where the rows go while the sweep runs."""
        return self.out / PARTS

    @property
    def results_path(self) -> Path:
        """The final table."""
        return self.out / f"results.{self.fmt}"

    def _part_files(self) -> list[Path]:
        if not self.parts_dir.is_dir():
            return []
        return sorted(self.parts_dir.glob(f"part-*.{self.fmt}"))

    # -- metadata -----------------------------------------------------------------------------
    def open(self, meta: Mapping[str, Any], resume: bool) -> None:
        """Check ``out_dir`` and record ``meta`` (which must hold ``fingerprint``).

        Without ``resume`` the directory must not hold rows yet; with it, its rows must come
        from the same sweep (same fingerprint and format)."""
        mp = self.out / META
        has_rows = bool(self._part_files()) or self.results_path.is_file()
        other = [p for p in ("results.parquet", "results.csv") if (self.out / p).is_file()]
        if mp.is_file():
            try:
                old = json.loads(mp.read_text())
            except (OSError, ValueError) as exc:
                raise StoreError(
                    f"{mp}: unreadable ({exc}); remove it or use another --out"
                ) from None
            if not resume and (has_rows or other):
                raise StoreError(
                    f"{self.out} already holds results of sweep {old.get('name')!r}: "
                    "pass --resume to complete them, or choose another --out"
                )
            if resume and old.get("fingerprint") != meta.get("fingerprint"):
                raise StoreError(
                    f"{self.out} holds rows of a different sweep (its file, keys or seed "
                    "changed): choose another --out, or remove that directory"
                )
            if resume and old.get("format") not in (None, self.fmt):
                raise StoreError(
                    f"{self.out} holds {old.get('format')} rows: resume with --format "
                    f"{old.get('format')}"
                )
        elif has_rows or other:
            raise StoreError(f"{self.out} holds results but no {META}; choose another --out")
        self.out.mkdir(parents=True, exist_ok=True)
        self.parts_dir.mkdir(exist_ok=True)
        self._parts = max((int(p.stem.split("-")[1]) for p in self._part_files()), default=0)
        history = old.get("executions", []) if mp.is_file() and resume else []
        self._meta = {**meta, "format": self.fmt, "executions": history}
        self._write_meta()

    def _write_meta(self) -> None:
        mp = self.out / META
        tmp = mp.with_suffix(".tmp")
        tmp.write_text(json.dumps(self._meta, indent=2, default=str) + "\n")
        os.replace(tmp, mp)

    def record_execution(self, stats: Mapping[str, Any]) -> list[dict[str, Any]]:
        """Append one execution's figures to ``sweep.json``; returns every execution so far
        (a resumed sweep keeps the earlier ones)."""
        self._meta.setdefault("executions", []).append(dict(stats))
        self._write_meta()
        return list(self._meta["executions"])

    # -- writing ------------------------------------------------------------------------------
    def add(self, rows: Iterable[Mapping[str, Any]]) -> None:
        """Buffer rows; they are written when enough have come or time has passed."""
        for r in rows:
            self._buffer.append({name: r.get(name) for name, _ in self.columns})
        if len(self._buffer) >= self.flush_rows or (
            self._buffer and time.monotonic() - self._last_flush >= self.flush_s
        ):
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows as a new part file (atomically)."""
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        self._parts += 1
        path = self.parts_dir / f"part-{self._parts:06d}.{self.fmt}"
        self._write(path, self._columns_of(self._buffer))
        self.rows_written += len(self._buffer)
        self._buffer = []

    def _columns_of(self, rows: Sequence[Mapping[str, Any]]) -> Columns:
        return {name: [r.get(name) for r in rows] for name, _ in self.columns}

    def _write(self, path: Path, cols: Columns) -> None:
        tmp = path.with_name(path.name + ".tmp")
        if self.fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            schema = pa.schema([(n, _pa_type(k)) for n, k in self.columns])
            table = pa.table(
                {n: pa.array(cols[n], type=_pa_type(k)) for n, k in self.columns}, schema=schema
            )
            pq.write_table(table, tmp)
        else:
            with tmp.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow([n for n, _ in self.columns])
                n_rows = len(next(iter(cols.values()))) if cols else 0
                for i in range(n_rows):
                    w.writerow([_csv_text(cols[n][i]) for n, _ in self.columns])
        os.replace(tmp, path)

    # -- reading ------------------------------------------------------------------------------
    def _read(self, path: Path) -> Columns:
        if self.fmt == "parquet":
            import pyarrow.parquet as pq

            try:
                table = pq.read_table(path)
            except Exception as exc:  # a damaged file: name it
                raise StoreError(f"{path}: not a readable Parquet file ({exc})") from None
            have = set(table.column_names)
            return {
                n: (table.column(n).to_pylist() if n in have else [None] * table.num_rows)
                for n, _ in self.columns
            }
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            cols: Columns = {n: [] for n, _ in self.columns}
            for rec in reader:
                for n, k in self.columns:
                    cols[n].append(_csv_value(rec.get(n) or "", k))
        return cols

    def read_all(self) -> Columns:
        """Every row written so far (results file and parts), one per (run, controller): the
        latest wins."""
        files = ([self.results_path] if self.results_path.is_file() else []) + self._part_files()
        merged: dict[tuple[int, str], int] = {}
        cols: Columns = {n: [] for n, _ in self.columns}
        for f in files:
            part = self._read(f)
            n = len(part["run"])
            for i in range(n):
                key = (int(part["run"][i]), str(part["controller"][i]))
                if key in merged:
                    j = merged[key]
                    for c in cols:
                        cols[c][j] = part[c][i]
                else:
                    merged[key] = len(cols["run"])
                    for c in cols:
                        cols[c].append(part[c][i])
        return cols

    def done_keys(self) -> set[tuple[int, str]]:
        """(run, controller) of the rows that need not run again (all but ``lost`` ones)."""
        cols = self.read_all()
        return {
            (int(r), str(c))
            for r, c, s in zip(cols["run"], cols["controller"], cols["status"], strict=True)
            if s != "lost"
        }

    def finalize(self, controller_order: Sequence[str]) -> Path:
        """Write the results table in (run, controller) order and remove the parts."""
        self.flush()
        cols = self.read_all()
        rank = {name: i for i, name in enumerate(controller_order)}
        order = sorted(
            range(len(cols["run"])),
            key=lambda i: (cols["run"][i], rank.get(cols["controller"][i], math.inf)),
        )
        self._write(self.results_path, {c: [v[i] for i in order] for c, v in cols.items()})
        for f in self._part_files():
            f.unlink()
        return self.results_path
