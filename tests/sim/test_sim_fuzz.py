"""No traceback on fuzzed scenario files and damaged logs (issue 12 floor), fixed seed, bounded.

The fuzzer is ``tests/fuzz_cli.py`` (run it with a larger count by hand: ``python
tests/fuzz_cli.py --scenarios 1000 --logs 200``). Here: 150 mutated scenario files (each
loaded; the ones that load run 10 samples through ``rti-nmpc sim``, the others must exit 2
with one line) and 40 damaged logs (.npz, .csv, .tlog through the readers, ``plot`` when
they are refused and ``identify --log``).
"""

from __future__ import annotations

from pathlib import Path

import fuzz_cli
import pytest


def test_fuzzed_scenario_files_never_give_a_traceback(tmp_path: Path) -> None:
    report = fuzz_cli.fuzz(150, 0, seed=17, workdir=tmp_path, run_samples=10, timeout_s=60.0)
    assert report.failures == []
    # the fuzzer exercises both sides: refused files and files that load and run
    assert report.counts["scenario refused"] >= 50
    assert report.counts["scenario loaded"] >= 5 and report.counts["scenario ran"] >= 5


def test_damaged_logs_never_give_a_traceback(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    report = fuzz_cli.fuzz(0, 40, seed=17, workdir=tmp_path, plot_loaded=False, timeout_s=60.0)
    assert report.failures == []
    kinds = {k.split()[1] for k in report.counts if k.startswith("log ")}
    assert {"npz", "csv"} <= kinds
    assert report.counts["log npz refused"] >= 3 and report.counts["log csv read"] >= 1


def test_the_fuzzer_detects_a_traceback(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The harness itself can fail: an unexpected exception in the loader is reported."""

    def broken(path: object) -> object:
        raise TypeError("'int' object is not iterable")

    monkeypatch.setattr(fuzz_cli, "load_scenario", broken)
    report = fuzz_cli.fuzz(3, 0, seed=1, workdir=tmp_path)
    assert len(report.failures) == 3 and "TypeError" in report.failures[0][1]
