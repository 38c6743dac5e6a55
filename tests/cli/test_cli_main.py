"""The front door ``rti-nmpc`` (:mod:`cli.main`): every subcommand reachable with its help, one
error policy (one line ``rti-nmpc: error: ...``, exit 2) for all of them, one version."""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

import rti_nmpc
import sim.cli
from cli.main import _run, build_parser, main
from rti_nmpc.errors import UsageError

ROOT = Path(__file__).resolve().parents[2]

SUBCOMMANDS = {
    "sim",
    "compare",
    "plot",
    "scenarios",
    "profile",
    "fly",
    "plant",
    "identify",
    "sweep",
}


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_subcommand_is_registered_with_a_handler() -> None:
    subs = _subcommands(build_parser())
    assert set(subs) == SUBCOMMANDS
    for name, p in subs.items():
        assert callable(p.get_default("func")), name


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_subcommand_help_works(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([name, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: rti-nmpc {name}")


def test_top_level_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(f"    {name} " in out for name in SUBCOMMANDS)


def test_no_subcommand_prints_the_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_version_is_the_package_metadata(capsys: pytest.CaptureFixture[str]) -> None:
    assert rti_nmpc.__version__ == version("rti-nmpc")
    assert main(["-V"]) == 0
    assert capsys.readouterr().out.strip() == f"rti-nmpc {version('rti-nmpc')}"


def test_version_is_written_in_one_place() -> None:
    """Only rti_nmpc/__init__.py defines ``__version__`` (from the metadata), and no
    package source types a version number in."""
    defined = []
    for package in ("rti_nmpc", "sim", "bridge", "identify", "sweep", "cli"):
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                targets = (
                    node.targets
                    if isinstance(node, ast.Assign)
                    else [node.target]
                    if isinstance(node, ast.AnnAssign)
                    else []
                )
                if any(getattr(t, "id", None) == "__version__" for t in targets):
                    defined.append(str(path.relative_to(ROOT)))
            assert f'"{version("rti-nmpc")}"' not in path.read_text(), path
    assert defined == ["rti_nmpc/__init__.py"]


def _handler(exc: BaseException):  # type: ignore[no-untyped-def]
    def handler(args: argparse.Namespace) -> int:
        raise exc

    return handler


@pytest.mark.parametrize(
    ("exc", "line"),
    [
        (UsageError("--duration -1: give a finite number > 0"), "--duration -1"),
        (ValueError("bad\n  value"), "bad value"),
        (
            FileNotFoundError(2, "No such file or directory", "nope.toml"),
            "nope.toml: No such file or directory",
        ),
        (
            ModuleNotFoundError("No module named 'pymavlink'", name="pymavlink"),
            "needs pymavlink, which is not installed: pip install 'rti-nmpc[mavlink]'",
        ),
        (
            ModuleNotFoundError("No module named 'distributed'", name="distributed"),
            "pip install 'rti-nmpc[sweep]'",
        ),
    ],
)
def test_one_error_policy_for_every_handler(
    exc: BaseException, line: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _run(argparse.Namespace(func=_handler(exc))) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("rti-nmpc: error: ") and line in err[0]


def test_an_import_error_of_our_own_is_not_hidden() -> None:
    """A broken import in the packages is a bug to see, not a missing optional dependency."""
    with pytest.raises(ImportError):
        _run(argparse.Namespace(func=_handler(ImportError("cannot import x", name="bridge.y"))))


def test_ctrl_c_exits_130(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(argparse.Namespace(func=_handler(KeyboardInterrupt()))) == 130
    assert capsys.readouterr().err.strip() == "rti-nmpc: interrupted"


def test_sweep_without_dask_is_one_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    assert main(["sweep", "robustness", "--no-plots", "--out", str(tmp_path / "o"), "-q"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["rti-nmpc: error: sweep runs on Dask: pip install 'rti-nmpc[sweep]'"]


def test_plot_of_a_flight_log_goes_to_the_injected_review(tmp_path: Path) -> None:
    """sim's ``plot`` hands a .tlog to the flight review it was given (the front door gives
    identify's); without one it is a one-line error, not an import of identify."""
    seen: list[list[str]] = []
    parser = argparse.ArgumentParser()
    sim.cli.add_subcommands(
        parser.add_subparsers(), flight_review=lambda a: seen.append(a.logs) or 0
    )
    args = parser.parse_args(["plot", str(tmp_path / "f.tlog")])
    if not _plots_available():
        pytest.skip("matplotlib is not installed")
    assert args.func(args) == 0 and seen == [[str(tmp_path / "f.tlog")]]
    parser = argparse.ArgumentParser()
    sim.cli.add_subcommands(parser.add_subparsers())
    args = parser.parse_args(["plot", str(tmp_path / "f.tlog")])
    with pytest.raises(UsageError, match="flight review"):
        args.func(args)


def _plots_available() -> bool:
    from sim.plots import available

    return available()


def test_python_dash_m_cli_is_the_command() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "cli", "scenarios", "--show", "nope"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert r.returncode == 2
    assert r.stderr.startswith("rti-nmpc: error: ") and r.stderr.count("\n") == 1
    assert "Traceback" not in r.stderr


def test_plant_without_pymavlink_is_one_line_exit_2() -> None:
    """A missing optional dependency, found when the subcommand runs: one line naming the
    extra, exit 2, no traceback (in a fresh process: nothing of pymavlink imported yet)."""
    code = (
        "import sys; sys.modules['pymavlink'] = None; from cli.main import main; "
        "sys.exit(main(['plant', '--listen', 'udpin:127.0.0.1:0', '--duration', '0.2']))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.splitlines() == [
        "rti-nmpc: error: this command needs pymavlink, which is not installed: "
        "pip install 'rti-nmpc[mavlink]'"
    ]
