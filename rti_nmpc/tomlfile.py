"""Strict TOML reading shared by vehicle and scenario files.

Every table is checked against the keys it may hold; an unknown key is an error
that names the key and the allowed ones (a typo must never be silently ignored).
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from .errors import FileFormatError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file into a dict, turning I/O and syntax errors into :class:`FileFormatError`."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise FileFormatError(str(p), "file not found") from None
    except IsADirectoryError:
        raise FileFormatError(str(p), "is a directory, not a TOML file") from None
    except OSError as exc:
        raise FileFormatError(str(p), f"cannot read it: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise FileFormatError(
            str(p),
            f"not a TOML text file (not UTF-8: byte {exc.start} is 0x{exc.object[exc.start]:02x})",
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(str(p), f"not valid TOML: {exc}") from None


def loads_toml(text: str, source: str = "<string>") -> dict[str, Any]:
    """Parse TOML text (see :func:`load_toml`)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(source, f"not valid TOML: {exc}") from None


def check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str, source: str) -> None:
    """Raise :class:`FileFormatError` if ``table`` has a key not in ``allowed``."""
    allowed_set = set(allowed)
    unknown = sorted(set(table) - allowed_set)
    if unknown:
        raise FileFormatError(
            source,
            f"unknown key {unknown[0]!r} in [{where}]; "
            f"allowed keys: {', '.join(sorted(allowed_set))}",
        )


def expect_table(value: Any, where: str, source: str) -> Mapping[str, Any]:
    """Return ``value`` if it is a TOML table, else raise naming ``where``."""
    if not isinstance(value, Mapping):
        raise FileFormatError(source, f"[{where}] must be a table, got {type(value).__name__}")
    return value
