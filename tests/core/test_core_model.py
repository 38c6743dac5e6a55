"""RK4 discretization and its analytic Jacobians (SPEC section 1)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rti_nmpc import Vehicle
from rti_nmpc.model import StructuredRk4, dynamics, rk4, rk4_with_jacobians

VEH = Vehicle.m100()
S, F = VEH.s_diag, VEH.f_diag
finite = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
states = arrays(np.float64, (8,), elements=finite)
inputs = arrays(np.float64, (4,), elements=st.floats(-1.0, 1.0))


def fd_jacobians(x, u, dt, substeps, eps=1e-6):
    a = np.zeros((8, 8))
    b = np.zeros((8, 4))
    for j in range(8):
        e = np.zeros(8)
        e[j] = eps
        a[:, j] = (rk4(x + e, u, dt, S, F, substeps) - rk4(x - e, u, dt, S, F, substeps)) / (
            2 * eps
        )
    for j in range(4):
        e = np.zeros(4)
        e[j] = eps
        b[:, j] = (rk4(x, u + e, dt, S, F, substeps) - rk4(x, u - e, dt, S, F, substeps)) / (
            2 * eps
        )
    return a, b


@settings(max_examples=60, deadline=None)
@given(states, inputs, st.sampled_from([1, 2, 4]))
def test_rk4_jacobians_match_finite_differences(x, u, substeps):
    xn, a, b = rk4_with_jacobians(x, u, 0.1, S, F, substeps)
    a_fd, b_fd = fd_jacobians(x, u, 0.1, substeps)
    np.testing.assert_allclose(xn, rk4(x, u, 0.1, S, F, substeps), atol=1e-12)
    np.testing.assert_allclose(a, a_fd, atol=2e-8)
    np.testing.assert_allclose(b, b_fd, atol=2e-8)


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.float64, (5, 8), elements=finite),
    arrays(np.float64, (5, 4), elements=st.floats(-1, 1)),
    st.sampled_from([1, 3]),
)
def test_structured_rk4_equals_generic(x, u, substeps):
    model = StructuredRk4(0.1, S, F, substeps)
    z = np.hstack([x, u])
    xn, a, b = rk4_with_jacobians(x, u, 0.1, S, F, substeps)
    xn2, a2, b2 = model.full_jacobians(z)
    np.testing.assert_allclose(xn2, xn, atol=1e-12)
    np.testing.assert_allclose(a2, a, atol=1e-12)
    np.testing.assert_allclose(b2, b, atol=1e-12)
    _, jx, jy, cx, cy = model.step(z)
    # the affine terms: c = f_d - J z for the x and y rows
    np.testing.assert_allclose(cx, xn[:, 0] - np.einsum("ij,ji->i", z, jx), atol=1e-10)
    np.testing.assert_allclose(cy, xn[:, 1] - np.einsum("ij,ji->i", z, jy), atol=1e-10)


def test_dynamics_first_order_lag_steady_state():
    # hold u for a long time: body velocity -> K u, yaw rate -> K_psi u_psi
    x = np.zeros(8)
    u = np.array([0.5, -0.2, 0.3, 0.1])
    for _ in range(300):
        x = rk4(x, u, 0.1, S, F, 2)
    np.testing.assert_allclose(x[4:], np.asarray(VEH.gain) * u, rtol=1e-6)
    # and the kinematics rotate the body velocity by the yaw: |horizontal speed| matches
    xd = dynamics(x, u, S, F)
    assert np.hypot(xd[0], xd[1]) == pytest.approx(np.hypot(x[4], x[5]), rel=1e-12)
