"""The slower paths say so, once: no numba (the numpy reference path) and no OSQP C API."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rti_nmpc import capi_kernels, kernels, osqp_capi

_NO_NUMBA = """
import logging, sys
sys.modules["numba"] = None  # an import of numba now fails, as where it cannot be loaded
logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
import numpy as np
from rti_nmpc import NmpcConfig, Reference, RtiController, Vehicle, kernels
from rti_nmpc.paths import Circle
assert not kernels.HAVE_NUMBA and "numba" in kernels.NUMBA_PROBLEM
ref = Reference(Circle.paper(), 0.15)
for _ in range(2):  # two controllers, one notice
    ctrl = RtiController(Vehicle.m100(), ref, NmpcConfig(horizon=3))
    res = ctrl.step(np.zeros(8), 0.0)
    assert res.status.ok, res.status
try:
    NmpcConfig(kernels="numba")
except ValueError as e:
    print("ERR", e)
"""


def test_without_numba_the_numpy_path_runs_and_says_so_once() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _NO_NUMBA], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    notices = [ln for ln in out.stderr.splitlines() if "numpy reference path" in ln]
    assert len(notices) == 1, out.stderr
    assert notices[0].startswith(
        "rti_nmpc.kernels WARNING numba could not be loaded (ModuleNotFoundError"
    )
    assert "ERR kernels" in out.stdout and "numba could not be loaded" in out.stdout


def test_the_capi_fallback_is_said_once(caplog: pytest.LogCaptureFixture) -> None:
    kernels._FALLBACKS_SAID.discard("capi")
    with caplog.at_level("WARNING", logger="rti_nmpc.kernels"):
        for _ in range(3):
            kernels.announce_fallback("capi", "a test")
    said = [r.getMessage() for r in caplog.records if "C API" in r.getMessage()]
    assert said == [kernels.FALLBACK_MESSAGES["capi"].format(why="a test")]


@pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba is not installed")
def test_here_the_compiled_path_calls_osqp_through_its_c_api() -> None:
    """On our machines (the osqp wheel, numba), the fast path is the one taken by default."""
    assert osqp_capi.layout_problem() is None
    assert capi_kernels.CAPI
