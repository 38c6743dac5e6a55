"""The flight log streamed to disk as the flight goes (``fly`` and ``identify --connect``).

:class:`StreamingRecorder` is a :class:`sim.log.LogRecorder` that keeps at most about one
second of rows in memory: every ``flush_every_s`` (s of the flight's clock) the rows so far are

* appended to a binary journal (``<base>.journal``: a sequence of ``numpy.save`` records, one
  structured array per chunk with a field per log column, exact float64), from which
  :meth:`finish` rebuilds the whole :class:`sim.log.SimLog` at the end (the same arrays as an
  in-memory recorder), and
* with a ``csv_path``, appended to the flight's ``.csv`` in the simulator's format, so after a
  crash or a kill the ``.csv`` holds every sample up to the last second (``identify --log`` and
  ``plot`` read it).

So a long flight's memory does not grow with its length. At the normal end the bridge writes
the ``.npz`` and rewrites the ``.csv`` from :meth:`finish` (identical to an unstreamed log) and
removes the journal (:meth:`discard_journal`). Without a log directory the journal is a
temporary file, removed at the end.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ._simapi import LOG_COLUMNS as _COLUMNS
from ._simapi import LogRecorder, SimLog
from .clock import WALL_CLOCK, Clock


class StreamingRecorder(LogRecorder):
    """A log recorder that streams its rows to disk (see the module docstring).

    Args:
        meta: the log's metadata (see :class:`sim.log.SimLog`).
        journal_path: the binary journal; None: a temporary file (removed by
            :meth:`discard_journal`).
        csv_path: also stream the rows to this ``.csv`` (simulator format), or None.
        flush_every_s: seconds of ``clock`` between flushes (at most this much is lost in a
            crash).
        clock: the flight's clock (the wall clock, or a lockstep test's).
    """

    def __init__(
        self,
        meta: Mapping[str, Any] | None = None,
        *,
        journal_path: str | Path | None = None,
        csv_path: str | Path | None = None,
        flush_every_s: float = 1.0,
        clock: Clock = WALL_CLOCK,
    ) -> None:
        super().__init__(meta)
        self._clock = clock
        self.flush_every_s = float(flush_every_s)
        self._temp = journal_path is None
        if journal_path is None:
            fd, name = tempfile.mkstemp(prefix="rti-nmpc-flight-", suffix=".journal")
            os.close(fd)
            journal_path = name
        self.journal_path = Path(journal_path)
        self.journal_path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = self.journal_path.open("wb")
        self.csv_path = Path(csv_path) if csv_path is not None else None
        self._csv_started = False
        self._flushed = 0  # rows already on disk
        self._held_only = False
        self._last_flush = self._clock.monotonic()
        self.flushes = 0

    def __len__(self) -> int:
        held = super().__len__()
        return held if self._held_only else self._flushed + held

    def add(self, *args: Any, **kwargs: Any) -> None:
        """Append a sample (as :meth:`sim.log.LogRecorder.add`); flush if one is due."""
        super().add(*args, **kwargs)
        if self._clock.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    def _pending(self) -> SimLog:
        """The rows held in memory as a log (sim.log's builder counts rows with len())."""
        self._held_only = True
        try:
            return super().finish()
        finally:
            self._held_only = False

    def flush(self) -> None:
        """Write the rows held in memory to the journal (and the .csv), then drop them.

        A failing disk is not allowed to stop a flight: the rows then stay in memory (and
        the final log is still complete)."""
        self._last_flush = self._clock.monotonic()
        n = super().__len__()
        if n == 0 or self._fh is None:
            return
        chunk = self._pending()
        cols = [(name, np.asarray(getattr(chunk, name))) for name, _, _ in _COLUMNS]
        table = np.empty(n, dtype=[(name, a.dtype, a.shape[1:]) for name, a in cols])
        for name, a in cols:
            table[name] = a
        try:
            np.save(self._fh, table, allow_pickle=False)  # one record per chunk
            self._fh.flush()
            if self.csv_path is not None:
                chunk.save_csv(self.csv_path, append=self._csv_started)
                self._csv_started = True
        except OSError:
            return
        self._flushed += n
        self.flushes += 1
        for rows in self._rows.values():
            rows.clear()

    def finish(self) -> SimLog:
        """The whole log so far (the journal read back plus the rows in memory)."""
        parts: list[SimLog] = []
        if self._flushed and self._fh is not None:
            self._fh.flush()
            parts.extend(_read_journal(self.journal_path))
        if super().__len__():
            parts.append(self._pending())
        if not parts:
            return self._pending()
        arrays: dict[str, Any] = {}
        for name, _, kind in _COLUMNS:
            cols = [getattr(p, name) for p in parts]
            arrays[name] = (
                np.concatenate([np.asarray(c, dtype=str) for c in cols])
                if kind == "s"
                else np.concatenate(cols)
            )
        return SimLog(meta=dict(self.meta), **arrays)

    def close(self) -> None:
        """Flush what is in memory and close the journal (kept on disk)."""
        if self._fh is not None:
            self.flush()
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh = None

    def discard_journal(self) -> None:
        """Close and remove the journal (the log has been written in full)."""
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh = None
        with contextlib.suppress(OSError):
            self.journal_path.unlink()


def _read_journal(path: Path) -> list[SimLog]:
    """The chunks of a journal written by :class:`StreamingRecorder` (a truncated last chunk,
    as a crash leaves it, is dropped)."""
    out: list[SimLog] = []
    with path.open("rb") as fh:
        for _ in range(10_000_000):  # bounded by the file's size; one chunk per iteration
            try:
                table = np.load(fh, allow_pickle=False)
                cols: dict[str, Any] = {name: np.asarray(table[name]) for name, _, _ in _COLUMNS}
            except (EOFError, ValueError, OSError, KeyError):
                break
            out.append(SimLog(**cols))
    return out
