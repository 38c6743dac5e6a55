import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings
from sitl_support import (
    cleanup_px4_tree,
    find_px4_sitl,
    find_sitl,
    px4_missing_reason,
    shared_px4_tree,
    sitl_missing_reason,
)

settings.register_profile("ci", deadline=None, derandomize=True, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


# -- SITL (tests marked ``sitl``; harness in tests/sitl_support.py) ------------------------------
@pytest.fixture(scope="session")
def sitl_dir() -> Path:
    """The ArduCopter SITL folder; skips the test with the reason when it is absent."""
    d = find_sitl()
    if d is None:
        pytest.skip(sitl_missing_reason())
    return d


@pytest.fixture(scope="session")
def px4_dir() -> Path:
    """The PX4 SITL folder (tarball); skips the test with the reason when it is absent."""
    d = find_px4_sitl()
    if d is None:
        pytest.skip(px4_missing_reason())
    return d


@pytest.fixture(scope="session")
def px4_tree(px4_dir: Path) -> Iterator[Path]:
    """The PX4 tree unpacked once per test session into a temporary directory (removed after)."""
    try:
        yield shared_px4_tree()
    finally:
        cleanup_px4_tree()
