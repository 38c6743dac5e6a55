"""Text for people: numbers in summary lines, ``--help`` formatting, output-path checks.

* :func:`num` formats a number with a few significant digits (``12.600000000000001`` ->
  ``12.6``, ``3.3561322708807877`` -> ``3.36``); :func:`converged_text` is the one spelling
  of a convergence time across commands (``converged at 1.2 s`` / ``never converged``).
* :class:`HelpFormatter` wraps descriptions to the terminal like argparse's default, but keeps
  indented blocks (tables, command examples, the exit-code list) as written, and removes reST
  markup (````code````, ``:mod:`x```, a trailing ``::``) that a module docstring may carry.
* :func:`check_output_file` / :func:`check_output_dir` check an output path *before* a long run
  (the parent exists or can be created, the path is not a directory / not a file, it is
  writable) and :func:`write_text` writes one, turning an ``OSError`` into a
  :class:`OutputPathError` that names the option and the file.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import textwrap
from pathlib import Path

from rti_nmpc.errors import RtiNmpcError

NEVER_CONVERGED = "never converged"
"""The one spelling, in every command's summary, of a run whose error never stayed below 0.1 m."""


def num(value: object, unit: str = "", digits: int = 3) -> str:
    """``value`` with ``digits`` significant digits (``n/a`` for None/NaN), then ``unit``.

    Integers and booleans print as such; very large or small magnitudes in exponent form."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    sep = " " if unit and not unit.startswith((" ", "%")) else ""
    if isinstance(value, int):
        return f"{value}{sep}{unit}"
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return f"{value}{sep}{unit}"
    if math.isnan(v):
        return "n/a"
    if math.isinf(v):
        return ("inf" if v > 0 else "-inf") + f"{sep}{unit}"
    if v != 0 and (abs(v) >= 1e6 or abs(v) < 1e-3):
        return f"{v:.{max(digits - 1, 0)}e}{sep}{unit}"
    text = f"{v:.{digits}g}"
    if "e" in text:  # e.g. 1.23e+05 from %g: write it out
        text = f"{v:.0f}"
    return f"{text}{sep}{unit}"


def converged_text(converge_time_s: float | None) -> str:
    """``converged at 1.2 s`` or :data:`NEVER_CONVERGED`."""
    if converge_time_s is None or not math.isfinite(float(converge_time_s)):
        return NEVER_CONVERGED
    return f"converged at {num(converge_time_s, 's')}"


_REST_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")
_REST_CODE = re.compile(r"``([^`]+)``")


def strip_rest(text: str) -> str:
    """Remove the reST markup of a docstring: roles, double back-quotes, literal-block ``::``."""
    text = _REST_ROLE.sub(lambda m: m.group(1), text)
    text = _REST_CODE.sub(r"\1", text)
    lines = []
    for line in text.splitlines():
        s = line.rstrip()
        if s.endswith("::"):
            s = s[:-2].rstrip() + ("" if s[:-2].rstrip().endswith(":") else ":")
            if s == ":":
                s = ""
        lines.append(s)
    return "\n".join(lines)


class HelpFormatter(argparse.HelpFormatter):
    """Wrap flowing paragraphs to the terminal width; keep indented blocks verbatim.

    A paragraph (lines separated by a blank line) whose first line starts with a space is
    printed as written (examples, tables, the exit codes); the others are re-wrapped. reST
    markup is removed (:func:`strip_rest`)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        text = strip_rest(textwrap.dedent(text)).strip("\n")
        out: list[str] = []
        for para in re.split(r"\n\s*\n", text):
            if not para.strip():
                continue
            if para.startswith((" ", "\t")) or any(
                ln.startswith(("  ", "\t")) for ln in para.splitlines()[1:]
            ):
                out.append("\n".join(indent + ln for ln in para.splitlines()))
            else:
                out.append(
                    textwrap.fill(
                        " ".join(para.split()),
                        width,
                        initial_indent=indent,
                        subsequent_indent=indent,
                    )
                )
        return "\n\n".join(out)


# -- output paths ------------------------------------------------------------------------------
class OutputPathError(RtiNmpcError, ValueError):
    """An output path (``--out``, ``--json``, ``--log``) cannot be written; names the option."""


def _first_existing(p: Path) -> Path:
    cur = p
    while not cur.exists() and cur != cur.parent:
        cur = cur.parent
    return cur


def _check_parent(p: Path, option: str, shown: str) -> None:
    anc = _first_existing(p.parent if str(p.parent) else Path("."))
    if not anc.is_dir():
        raise OutputPathError(
            f"{option} {shown}: {anc} is a file, not a directory; choose another path"
        )
    if not os.access(anc, os.W_OK | os.X_OK):
        raise OutputPathError(f"{option} {shown}: directory {anc} is not writable")


def check_output_file(path: str | Path, option: str) -> Path:
    """Check that ``path`` can be written as a file (before the run); returns it.

    ``-`` (stdout) passes. Raises :class:`OutputPathError` naming ``option``."""
    shown = str(path)
    p = Path(path)
    if shown == "-":
        return p
    if p.is_dir():
        raise OutputPathError(f"{option} {shown}: is a directory; give a file name")
    if p.exists():
        if not os.access(p, os.W_OK):
            raise OutputPathError(f"{option} {shown}: the file exists and is not writable")
        return p
    _check_parent(p, option, shown)
    return p


def check_output_dir(path: str | Path, option: str) -> Path:
    """Check that ``path`` is (or can be created as) a writable directory; returns it."""
    shown = str(path)
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise OutputPathError(f"{option} {shown}: is a file, not a directory")
        if not os.access(p, os.W_OK | os.X_OK):
            raise OutputPathError(f"{option} {shown}: directory is not writable")
        return p
    _check_parent(p, option, shown)
    return p


def write_text(path: str | Path, text: str, option: str) -> Path:
    """Write ``text`` to ``path`` (parents created); an I/O error names ``option`` and the file."""
    p = Path(path)
    try:
        if not p.parent.exists():
            p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("w") as fh:
            fh.write(text)
    except OSError as exc:
        raise OutputPathError(f"{option} {path}: cannot write: {exc.strerror or exc}") from None
    return p
