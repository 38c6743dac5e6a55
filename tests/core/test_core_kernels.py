"""The compiled (numba) hot-path kernels compute exactly what the numpy/plain-float code does."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rti_nmpc import (
    NmpcConfig,
    OsqpSettings,
    Reference,
    RtiController,
    Vehicle,
    kernels,
    lyapunov,
    rti_kernels,
)
from rti_nmpc.model import rk4_step
from rti_nmpc.paths import Circle

pytestmark = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba not installed")
VEH = Vehicle.m100()
REF = Reference(Circle.paper(), math.pi / 20)
S, F = VEH.s_diag, VEH.f_diag
vec4 = arrays(np.float64, (4,), elements=st.floats(-3, 3))


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (8,), elements=st.floats(-2, 2)), vec4, vec4, vec4)
def test_row_kernel_equals_row_scalar(x, er, ed, edd):
    a, b, v, h, vdl = lyapunov.row_scalar(x, er, ed, edd, S, F, 0.45, 1.0)
    a2, h2 = np.zeros(4), np.zeros(4)
    b2, v2, vdl2 = rti_kernels.row_kernel(x, er, ed, edd, S, F, 0.45, 1.0, a2, h2)
    np.testing.assert_allclose(a2, a, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(h2, h, rtol=1e-13, atol=1e-13)
    assert (b2, v2, vdl2) == pytest.approx((b, v, vdl), rel=1e-13, abs=1e-13)


@settings(max_examples=150, deadline=None)
@given(vec4, arrays(np.float64, (4,), elements=st.floats(-2, 2)), st.floats(-3, 3))
def test_project_kernel_equals_project_list(u, a, b):
    out = np.zeros(4)
    rti_kernels.project_kernel(u, a, b, 1.0, out)
    np.testing.assert_allclose(out, lyapunov.project_list(list(u), list(a), b, 1.0), atol=1e-12)


@pytest.mark.parametrize("horizon", [1, 7, 20])
def test_linearization_kernel_fills_the_same_qp(horizon):
    ctrls = [
        RtiController(VEH, REF, NmpcConfig(horizon=horizon, kernels=k)) for k in ("numba", "numpy")
    ]
    rng = np.random.default_rng(horizon)
    x = rng.normal(size=(horizon + 1, 8))
    u = rng.uniform(-1, 1, size=(horizon, 4))
    filled = []
    for c in ctrls:
        c.X[:] = x
        c.U[:] = u
        c.initialized = True
        ref = c._sample_reference(1.0)
        c._fill(ref)
        filled.append((c.qp.Ax.copy(), c.qp.lo.copy(), c.qp.hi.copy(), c.qp.q.copy()))
    for a, b in zip(*filled, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("input_cost_about", ["zero", "reference"])
def test_closed_loop_is_identical_with_and_without_kernels(input_cost_about):
    # accurate QPs, so that rounding differences are not amplified by early ADMM termination
    osqp = OsqpSettings(
        eps_abs=1e-10, eps_rel=1e-10, max_iter=20000, time_limit_s=0.0, polishing=True
    )
    runs = []
    for k in ("numba", "numpy"):
        cfg = NmpcConfig(kernels=k, osqp=osqp, input_cost_about=input_cost_about)
        ctrl = RtiController(VEH, REF, cfg)
        assert ctrl._fused_ok == (k == "numba")  # the compiled path covers both input costs
        x = np.zeros(8)
        us = []
        for i in range(40):
            res = ctrl.step(x, 0.1 * i)
            us.append(res.u0)
            x = rk4_step(VEH.with_gain_error(1.3), x, res.u0, 0.1, 5)
        runs.append(np.array(us))
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-7)


@pytest.mark.parametrize("horizon", [1, 7])
def test_linearization_with_a_disturbance_estimate_fills_the_same_qp(horizon):
    ctrls = [
        RtiController(VEH, REF, NmpcConfig(horizon=horizon, kernels=k, disturbance="velocity"))
        for k in ("numba", "numpy")
    ]
    rng = np.random.default_rng(horizon)
    x = rng.normal(size=(horizon + 1, 8))
    u = rng.uniform(-1, 1, size=(horizon, 4))
    filled = []
    for c in ctrls:
        c.X[:] = x
        c.U[:] = u
        c.initialized = True
        c.disturbance.estimate[:] = [0.3, -0.2, 0.1, 0.05]
        ref = c._sample_reference(1.0)
        c._fill(ref)
        filled.append((c.qp.Ax.copy(), c.qp.lo.copy(), c.qp.hi.copy(), c.qp.q.copy()))
    for a, b in zip(*filled, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # the affine terms of the rows z and psi carry dt * d (zero without the estimate)
    lo = filled[0][1]
    assert lo[8 + 2] == pytest.approx(0.1 * 0.1) and lo[8 + 3] == pytest.approx(0.1 * 0.05)


@pytest.mark.parametrize("mode", ["velocity", "model"])
def test_closed_loop_with_the_estimator_is_identical_with_and_without_kernels(mode):
    osqp = OsqpSettings(
        eps_abs=1e-10, eps_rel=1e-10, max_iter=20000, time_limit_s=0.0, polishing=True
    )
    wind = np.array([0.0, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    runs, dists = [], []
    for k in ("numba", "numpy"):
        cfg = NmpcConfig(kernels=k, osqp=osqp, disturbance=mode, dead_time=0.2)
        ctrl = RtiController(VEH, REF, cfg)
        x = np.zeros(8)
        us, ds = [], []
        sent = [np.zeros(4), np.zeros(4)]
        for i in range(40):
            res = ctrl.step(x, 0.1 * i)
            us.append(res.u0)
            ds.append(res.disturbance)
            sent.append(res.u0)
            # the plant: 0.2 s of dead time and a constant wind in y
            x = rk4_step(VEH.with_gain_error(1.3), x, sent[-3], 0.1, 5) + 0.1 * wind
        runs.append(np.array(us))
        dists.append(np.array(ds))
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-7)
    np.testing.assert_allclose(dists[0], dists[1], atol=1e-9)
    assert np.abs(dists[0][-1, 1]) > 0.05  # the estimate moved
