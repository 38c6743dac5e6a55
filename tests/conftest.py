import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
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

#: a CPU hog: one busy interpreter per core (bounded by ``timeout`` in the command itself)
HOG = "import time\nend = time.monotonic() + {s}\nwhile time.monotonic() < end: pass"


@contextlib.contextmanager
def _hog(cores: int = 2, max_s: float = 120.0) -> Iterator[None]:
    """Both cores busy while the block runs (each hog also quits by itself after ``max_s``)."""
    procs = [
        subprocess.Popen([sys.executable, "-c", HOG.format(s=max_s)], start_new_session=True)
        for _ in range(cores)
    ]
    try:
        yield
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(5.0)


@pytest.fixture
def cpu_hog() -> Callable[..., contextlib.AbstractContextManager[None]]:
    """``with cpu_hog(): ...`` runs the block with both cores loaded (the hogs are killed)."""
    return _hog


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    """Compile (or load from numba's cache) the controller kernels once per test process,
    before its first test: on a fresh clone that takes 15-20 s (more with both cores busy),
    which must not count against a test's own wall-clock watchdog (a loopback flight's 60 s
    included the first controller's compilation)."""
    from rti_nmpc import kernels

    kernels.warm_up()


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
