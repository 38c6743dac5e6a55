"""The import graph of the packages, read statically (``ast``): no arrow from a lower floor to
a higher one, and no module named by a string (``importlib.import_module``, ``__import__``,
``"module:function"`` hooks).

Floors: ``rti_nmpc`` (core) <- ``sim`` <- ``bridge`` <- ``identify``; ``sim`` <- ``sweep``;
the front door ``cli`` on top. Every ``import`` counts, also the ones inside functions (a
lazy import is still an arrow).
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: package -> the packages it may import (itself included)
ALLOWED: dict[str, frozenset[str]] = {
    "rti_nmpc": frozenset({"rti_nmpc"}),
    "sim": frozenset({"rti_nmpc", "sim"}),
    "bridge": frozenset({"rti_nmpc", "sim", "bridge"}),
    "identify": frozenset({"rti_nmpc", "sim", "bridge", "identify"}),
    "sweep": frozenset({"rti_nmpc", "sim", "sweep"}),
    "cli": frozenset({"rti_nmpc", "sim", "bridge", "identify", "sweep", "cli"}),
}
PACKAGES = tuple(ALLOWED)
#: a "module:function" target naming one of our modules
HOOK_STRING = re.compile(r"^(?:" + "|".join(PACKAGES) + r")(?:\.\w+)*:\w+$")


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported(path: Path, module: str | None = None) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path`` (the module ``module``, by
    default the one the path names; relative imports resolved), at any depth."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    here = (module or _module_name(path)).split(".")
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here if is_pkg else here[:-1]
                base = base[: len(base) - (node.level - 1)]
                yield node.lineno, ".".join([*base, *([node.module] if node.module else [])])
            elif node.module:
                yield node.lineno, node.module


def _graph_violations() -> list[str]:
    bad = []
    for package in PACKAGES:
        for path in _sources(package):
            for line, name in _imported(path):
                top = name.split(".")[0]
                if top in ALLOWED and top not in ALLOWED[package]:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {name} (upward)")
    return bad


def test_no_package_imports_a_higher_floor() -> None:
    assert _graph_violations() == []


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    """The walk finds relative and function-level imports (so the test above can fail)."""
    p = tmp_path / "mod.py"
    p.write_text(
        "import numpy\n\ndef f():\n    from bridge.cli import run_fly\n    from . import x\n"
    )
    assert [n for _, n in _imported(p, "sim.mod")] == ["numpy", "bridge.cli", "sim"]


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _private_imports(package: str) -> Iterator[str]:
    """``from other_package(._module) import _name`` (a dunder like __version__ is public)."""
    for path in _sources(package):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ImportFrom) or node.level or not node.module:
                continue
            parts = node.module.split(".")
            if parts[0] not in ALLOWED or parts[0] == package:
                continue
            names = [a.name for a in node.names if _private(a.name)]
            if names or any(_private(p) for p in parts):
                yield f"{path.relative_to(ROOT)}:{node.lineno} from {node.module} import {names}"


def test_no_package_imports_another_packages_private_names() -> None:
    assert [hit for package in PACKAGES for hit in _private_imports(package)] == []


def _dynamic_imports(path: Path) -> Iterator[str]:
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("import_module", "__import__", "find_spec", "spec_from_file_location"):
                yield f"{path.relative_to(ROOT)}:{node.lineno} calls {name}"
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if HOOK_STRING.match(node.value):
                yield f"{path.relative_to(ROOT)}:{node.lineno} names {node.value!r}"
        elif isinstance(node, ast.ImportFrom) and node.module == "importlib":
            yield f"{path.relative_to(ROOT)}:{node.lineno} imports from importlib"
        elif isinstance(node, ast.Import) and any(a.name == "importlib" for a in node.names):
            yield f"{path.relative_to(ROOT)}:{node.lineno} imports importlib"


def test_no_module_is_named_by_a_string() -> None:
    found = [hit for package in PACKAGES for p in _sources(package) for hit in _dynamic_imports(p)]
    assert found == []


def test_the_console_script_is_the_front_door() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    assert 'rti-nmpc = "cli.main:main"' in text
    assert not (ROOT / "sim" / "__main__.py").exists()
    assert not (ROOT / "bridge" / "__main__.py").exists()


def test_importing_the_front_ends_loads_no_optional_dependency() -> None:
    """Plotting, Dask and MAVLink are imported by the handlers that use them, so ``rti-nmpc
    --help`` (and every other subcommand) does not pay for them (numba: the core's kernels)."""
    code = (
        "import sys, cli.main, sim.cli, bridge.cli, identify.cli, sweep.cli; "
        "cli.main.main(['--help']); "
        "heavy = ('matplotlib', 'dask', 'distributed', 'pymavlink', 'pyarrow', 'pyulog'); "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"
