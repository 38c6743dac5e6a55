"""The size floors of the packages (issue 11): no source file over 600 lines, no function over
80 lines (the complexity bound, 15, is ruff's C901 in pyproject.toml). Tests and benchmarks
aside. A file or function that grows past them is split into named steps."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("rti_nmpc", "sim", "bridge", "identify", "sweep", "cli")
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80


def _sources() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def _long_functions(path: Path, root: Path = ROOT) -> list[str]:
    """Every function (methods and nested ones too) of ``path`` over the bound, named."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = (node.end_lineno or node.lineno) - node.lineno + 1
            if n > MAX_FUNCTION_LINES:
                out.append(f"{path.relative_to(root)}:{node.lineno} {node.name}: {n} lines")
    return out


def test_no_source_file_over_600_lines() -> None:
    long = [
        f"{p.relative_to(ROOT)}: {n} lines"
        for p in _sources()
        if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES
    ]
    assert long == []


def test_no_function_over_80_lines() -> None:
    assert [f for p in _sources() for f in _long_functions(p)] == []


def test_the_length_check_sees_a_long_method(tmp_path: Path) -> None:
    body = "\n".join(f"        x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    q = tmp_path / "long.py"
    q.write_text(f"class A:\n    def f(self) -> None:\n{body}\n")
    assert _long_functions(q, tmp_path) == [f"long.py:2 f: {MAX_FUNCTION_LINES + 1} lines"]
