"""The compiled path goes through public, typed packs: the QP's own ``QpWorkspace`` (views of
its arrays), the kernels' plain-tuple arguments, and a warm-up that steps a tiny controller."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from rti_nmpc import NmpcConfig, Reference, RtiController, Vehicle, kernels
from rti_nmpc.config import Kernels
from rti_nmpc.kernels import as_kernel_arg
from rti_nmpc.packs import Linearization, QpBounds, QpScaling, QpWorkspace
from rti_nmpc.paths import Circle

needs_numba = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba is not installed")
REF = Reference(Circle.paper(), math.pi / 20)


def _stepped(kernels_mode: Kernels = "auto") -> RtiController:
    ctrl = RtiController(Vehicle.m100(), REF, NmpcConfig(horizon=4, kernels=kernels_mode))
    x = np.array([0.2, -0.1, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    ctrl.initialize(x, 0.0)
    for k in range(3):
        ctrl.feedback(x, 0.1 * k)
        ctrl.prepare(0.1 * (k + 1))
    return ctrl


def test_the_qp_owns_one_workspace_of_views_of_its_arrays() -> None:
    ctrl = _stepped("numpy")
    qp = ctrl.qp
    ws = qp.workspace
    assert isinstance(ws, QpWorkspace)
    assert isinstance(ws.bounds, QpBounds) and isinstance(ws.scaling, QpScaling)
    # the same memory the QP solves with (not copies): a write through the workspace shows
    assert ws.ax is qp.Ax and ws.q is qp.q
    assert ws.bounds.lo is qp.lo and ws.bounds.hi is qp.hi
    assert ws.bounds.e is qp.scale_e
    assert (ws.bounds.row_stab, ws.bounds.row_slack) == (qp.row_stab, qp.row_slack)
    np.testing.assert_array_equal(qp.A.data[ws.row_pos], qp.Ax[qp.a_pos_row])
    np.testing.assert_allclose(ws.scaling.s_z, qp.scale_d)
    np.testing.assert_allclose(ws.scaling.s_y, qp.scale_e / qp.scale_c)
    # the scaled A data is what OSQP was given: E A D per entry
    np.testing.assert_allclose(ws.ax_s, qp.Ax * ws.s_ax)


def test_kernel_arguments_are_plain_tuples_in_field_order() -> None:
    lin = Linearization(
        np.zeros((4, 12)),
        np.ones((4, 12)),
        np.zeros((4, 12)),
        np.zeros(4),
        np.zeros((8, 12)),
        np.zeros((2, 3), dtype=np.int64),
        np.zeros(3, dtype=np.int64),
        np.zeros(3, dtype=np.int64),
        0.1,
    )
    arg = as_kernel_arg(lin)
    assert type(arg) is tuple and len(arg) == len(Linearization._fields)
    assert arg[1] is lin.d_u and arg[-1] == 0.1
    ws = _stepped("numpy").qp.workspace
    assert ws is not None
    flat = as_kernel_arg(ws)
    assert type(flat[-2]) is tuple and type(flat[-1]) is tuple  # nested packs too
    assert flat[-2][0] is ws.bounds.lo


@needs_numba
def test_the_fused_path_writes_the_measured_state_through_the_workspace() -> None:
    ctrl = _stepped("numba")
    ws = ctrl.qp.workspace
    assert ws is not None
    x = np.array([0.25, -0.05, 0.01, 0.04, 0.1, 0.0, 0.0, 0.0])
    assert ctrl._fused_t is not None  # prepared through the fused kernel
    res = ctrl.feedback(x, 0.3)
    assert res.status.ok
    np.testing.assert_array_equal(ws.bounds.lo[:8], x)
    np.testing.assert_allclose(ws.bounds.lo_s[:8], x * ws.bounds.e[:8])


_PROBE = """
import json
from rti_nmpc import capi_kernels, kernels, rti_kernels
kernels.warm_up()
assert not kernels.cache_is_cold()  # every entry loaded or compiled and cached (no helper)
mods = {"rti_nmpc.kernels", "rti_nmpc.rti_kernels", "rti_nmpc.capi_kernels"}
assert all(k.targetoptions.get("inline") == "always" for k in kernels.HELPERS)
entries = [k for k in kernels.KERNELS if k.py_func.__module__ in mods]
assert len(entries) >= 7 and len(kernels.HELPERS) >= 10, (len(entries), len(kernels.HELPERS))
wo = sorted(k.py_func.__name__ for k in kernels.WITHOUT_CAPI)
assert wo == ["feedback_kernel", "post_kernel", "prepare_kernel"], wo
# (the path without OSQP's C API is compiled only where it is the one taken)
assert not capi_kernels.CAPI or not any(k.signatures for k in kernels.WITHOUT_CAPI)
print(json.dumps(sorted(k.py_func.__name__ for k in entries if not k.signatures)))
"""


@needs_numba
def test_the_warm_up_compiles_every_kernel_of_the_rti_path() -> None:
    """A fresh process: after ``warm_up`` (a tiny controller stepped) no kernel of the RTI
    path that Python calls is left to compile in a control step (the helpers are inlined into
    them at compile time: they have no entry of their own)."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_DISABLE_JIT"}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env=env,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_the_capi_kernels_file_records_the_kernels_file_it_was_written_for() -> None:
    """The C-API phases inline the helpers of rti_kernels.py, but numba's cache checks only
    their own file: a change of rti_kernels.py must come with a new RTI_KERNELS_DIGEST in
    capi_kernels.py, which recompiles them."""
    from rti_nmpc import capi_kernels

    assert capi_kernels.source_digest() == capi_kernels.RTI_KERNELS_DIGEST, (
        "rti_nmpc/rti_kernels.py changed: set RTI_KERNELS_DIGEST in rti_nmpc/capi_kernels.py "
        f"to {capi_kernels.source_digest()!r}"
    )


def test_the_kernels_file_records_the_packs_it_was_written_for() -> None:
    """Numba's cache checks only the kernels' own file: a change of the packs (field order,
    types) must come with a new PACKS_DIGEST there, which recompiles the kernels."""
    from rti_nmpc import packs, rti_kernels

    assert packs.packs_digest() == rti_kernels.PACKS_DIGEST, (
        "the packs changed: set PACKS_DIGEST in rti_nmpc/rti_kernels.py to "
        f"{packs.packs_digest()!r} (and update the kernels that read them)"
    )
