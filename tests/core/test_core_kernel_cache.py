"""The compiled kernels' first run (issue 12, item 10): announced once, cached where a
read-only install still works."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cli.main import main
from rti_nmpc import kernels

ROOT = Path(__file__).resolve().parents[2]
needs_numba = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba is not installed")


@pytest.fixture
def cold(monkeypatch: pytest.MonkeyPatch) -> None:
    """As on a first run: not yet announced, not yet warmed up, the cache empty."""
    monkeypatch.setattr(kernels, "_ANNOUNCED", False)
    monkeypatch.setattr(kernels, "_WARM", False)
    monkeypatch.setattr(kernels, "cache_is_cold", lambda capi=True: True)


@needs_numba
def test_the_first_compilation_is_logged_once_and_never_printed(
    cold: None, caplog: pytest.LogCaptureFixture, capfd: pytest.CaptureFixture[str]
) -> None:
    with caplog.at_level(logging.INFO, logger="rti_nmpc.kernels"):
        kernels.warm_up()
        kernels.announce_compile()
    notes = [r for r in caplog.records if r.name == "rti_nmpc.kernels"]
    assert [r.getMessage() for r in notes] == [kernels.COMPILE_MESSAGE]
    assert "first run only" in kernels.COMPILE_MESSAGE
    out = capfd.readouterr()
    assert out.out == "" and out.err == ""  # the core itself prints nothing


@needs_numba
def test_a_warm_cache_is_not_announced(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(kernels, "_ANNOUNCED", False)
    monkeypatch.setattr(kernels, "cache_is_cold", lambda capi=True: False)
    with caplog.at_level(logging.INFO, logger="rti_nmpc.kernels"):
        kernels.announce_compile()
    assert not [r for r in caplog.records if r.name == "rti_nmpc.kernels"]


@needs_numba
def test_the_cli_says_so_once_on_stderr_and_not_when_quiet(
    cold: None, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "circle", "--duration", "0.3"]) == 0
    err = capsys.readouterr().err
    assert err.count("rti-nmpc: compiling the controller kernels, first run only") == 1
    kernels._ANNOUNCED = False  # (the fixture restores it)
    kernels._WARM = False
    assert main(["sim", "circle", "--duration", "0.3", "-q"]) == 0
    assert capsys.readouterr().err == ""
    # the CLI's handler is gone after the command: a library user sees nothing
    assert not logging.getLogger("rti_nmpc.kernels").handlers


_PROBE = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import rti_nmpc
    from rti_nmpc import kernels
    from rti_nmpc.measurement import within_bounds
    cold = not within_bounds._cache._cache_file._load_index()
    within_bounds(np.zeros(8), np.ones(8))
    print(json.dumps({
        "package": rti_nmpc.__file__,
        "cold": cold,
        "hits": sum(within_bounds.stats.cache_hits.values()),
        "misses": sum(within_bounds.stats.cache_misses.values()),
        "dir": within_bounds._cache._cache_path,
    }))
    """
)


def _probe(tmp_path: Path, env_extra: dict[str, str]) -> dict[str, object]:
    import json

    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(PYTHONPATH=str(tmp_path / "pkg"), PYTHONDONTWRITEBYTECODE="1", **env_extra)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def _read_only_install(tmp_path: Path) -> Path:
    """A copy of the package whose ``__pycache__`` cannot be created (a file stands there:
    what a read-only site-packages is to numba, also when the tests run as root)."""
    pkg = tmp_path / "pkg" / "rti_nmpc"
    shutil.copytree(ROOT / "rti_nmpc", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "__pycache__").write_text("not a directory\n")
    return pkg


# slow: fresh interpreters compile the kernels into a new cache (seconds each)
@pytest.mark.slow
@needs_numba
def test_a_read_only_install_caches_in_the_user_cache_dir(tmp_path: Path) -> None:
    pkg = _read_only_install(tmp_path)
    xdg = tmp_path / "xdg"
    first = _probe(tmp_path, {"XDG_CACHE_HOME": str(xdg), "TMPDIR": str(tmp_path)})
    assert Path(str(first["package"])).parent == pkg  # the copy, not the source tree
    assert first["cold"] and first["misses"] == 1
    assert str(first["dir"]).startswith(str(xdg / "numba"))
    second = _probe(tmp_path, {"XDG_CACHE_HOME": str(xdg), "TMPDIR": str(tmp_path)})
    assert not second["cold"] and second["hits"] == 1 and second["misses"] == 0


# slow: fresh interpreters compile the kernels into a new cache (seconds each)
@pytest.mark.slow
@needs_numba
def test_with_no_writable_cache_dir_at_all_the_temp_dir_is_used(tmp_path: Path) -> None:
    _read_only_install(tmp_path)
    blocked = tmp_path / "blocked"
    blocked.write_text("a file: no cache directory can be made under it\n")
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    env = {"XDG_CACHE_HOME": str(blocked), "HOME": str(blocked), "TMPDIR": str(tmpdir)}
    first = _probe(tmp_path, env)  # today: RuntimeError "cannot cache function" at import
    assert str(first["dir"]).startswith(str(tmpdir / "rti-nmpc-numba-"))
    assert first["misses"] == 1
    second = _probe(tmp_path, env)
    assert second["hits"] == 1 and second["misses"] == 0


@needs_numba
def test_numba_cache_dir_is_honoured(tmp_path: Path) -> None:
    _read_only_install(tmp_path)
    where = tmp_path / "nc"
    first = _probe(tmp_path, {"NUMBA_CACHE_DIR": str(where), "TMPDIR": str(tmp_path)})
    assert str(first["dir"]).startswith(str(where))
