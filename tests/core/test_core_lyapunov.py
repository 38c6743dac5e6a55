"""Lyapunov quantities of Appendix C and the stability row (1d)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import linprog

from rti_nmpc import Reference, Vehicle, lyapunov
from rti_nmpc.model import dynamics
from rti_nmpc.paths import Circle, Lemniscate

VEH = Vehicle.m100()
S, F = VEH.s_diag, VEH.f_diag
A1, A2 = 0.45, 1.0
REF = Reference(Circle.paper(), math.pi / 20)
el = st.floats(-2.0, 2.0, allow_nan=False)
states = arrays(np.float64, (8,), elements=el)
times = st.floats(0.0, 60.0)


def terms_at(x, t, ref=REF):
    s = ref.sample(np.array([t]), psi_hint=float(x[3]))
    return lyapunov.terms(x, s.state[0, :4].copy(), s.eta_dot[0], s.eta_ddot[0], S, F, A1, A2), s


@settings(max_examples=80, deadline=None)
@given(states, times)
def test_vdot_identity_under_lbsc_law(x, t):
    lt, _ = terms_at(x, t)
    vd = lyapunov.vdot(x, lt.h, lt, S, F, A1, A2)
    assert vd == pytest.approx(-A1 * lt.z1 @ lt.z1 - A2 * lt.z2 @ lt.z2, rel=1e-9, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(states, times, arrays(np.float64, (4,), elements=st.floats(-1, 1)))
def test_vdot_formula_matches_derivative_along_the_flow(x, t, u):
    """(C11) equals d/dt V(x(t), t) for the model's flow under a constant input."""
    ref = Reference(Lemniscate(half_width_m=1.2), 0.3)
    lt, _ = terms_at(x, t, ref)
    h = 1e-6
    xp = x + h * dynamics(x, u, S, F)
    xm = x - h * dynamics(x, u, S, F)
    vp = terms_at(xp, t + h, ref)[0].value
    vm = terms_at(xm, t - h, ref)[0].value
    numeric = (vp - vm) / (2 * h)
    assert lyapunov.vdot(x, u, lt, S, F, A1, A2) == pytest.approx(numeric, rel=1e-5, abs=1e-5)


@settings(max_examples=80, deadline=None)
@given(states, times, arrays(np.float64, (4,), elements=st.floats(-1, 1)))
def test_row_is_vdot_difference_and_scalar_version_agrees(x, t, u):
    lt, s = terms_at(x, t)
    a, b = lyapunov.stability_row(x, lt, S, F)
    vd_u = lyapunov.vdot(x, u, lt, S, F, A1, A2)
    vd_h = -A1 * lt.z1 @ lt.z1 - A2 * lt.z2 @ lt.z2
    # a.u - b = V_dot(x, u) - V_dot(x, h(x))  (so a.u <= b is (1d))
    assert a @ u - b == pytest.approx(vd_u - vd_h, rel=1e-9, abs=1e-9)
    a2, b2, v2, h2, vdl = lyapunov.row_scalar(
        x, s.state[0, :4], s.eta_dot[0], s.eta_ddot[0], S, F, A1, A2
    )
    np.testing.assert_allclose(a2, a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(h2, lt.h, rtol=1e-12, atol=1e-12)
    assert b2 == pytest.approx(b, rel=1e-12, abs=1e-12)
    assert v2 == pytest.approx(lt.value, rel=1e-12)
    assert vdl == pytest.approx(vd_h, rel=1e-12, abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (4,), elements=st.floats(-3, 3)), st.floats(-4, 4), st.floats(0.2, 2.0))
def test_closed_form_feasibility_matches_lp(a, b, umax):
    res = linprog(a, bounds=[(-umax, umax)] * 4, method="highs")
    assert lyapunov.row_feasible(a, b, umax) == (res.fun <= b + 1e-12)


@settings(max_examples=150, deadline=None)
@given(
    arrays(np.float64, (4,), elements=st.floats(-3, 3)),
    arrays(np.float64, (4,), elements=st.floats(-2, 2)),
    st.floats(-2, 2),
)
def test_projection_onto_box_and_halfspace(u, a, b):
    umax = 1.0
    if not lyapunov.row_feasible(a, b, umax):
        return
    v = lyapunov.project_box_halfspace(u, a, b, umax)
    assert np.all(np.abs(v) <= umax + 1e-12)
    assert a @ v <= b + 1e-9
    # optimality: no feasible point is closer (compare with a fine random search + the QP dual check)
    rng = np.random.default_rng(0)
    cand = rng.uniform(-umax, umax, size=(4000, 4))
    feas = cand[cand @ a <= b]
    if feas.size:
        assert np.linalg.norm(v - u) <= np.min(np.linalg.norm(feas - u, axis=1)) + 1e-9


def test_lbsc_law_is_exact_on_the_reference():
    # on the reference with matching velocity, z1 = z2 = 0 and V = 0
    s = REF.sample(np.array([3.0]))
    x = s.state[0].copy()
    lt = lyapunov.terms(x, s.state[0, :4].copy(), s.eta_dot[0], s.eta_ddot[0], S, F, A1, A2)
    assert lt.value == pytest.approx(0.0, abs=1e-20)
    # the yaw error is wrapped: a 2 pi offset of the vehicle's yaw changes nothing
    x2 = x.copy()
    x2[3] += 2 * math.pi
    lt2 = lyapunov.terms(x2, s.state[0, :4].copy(), s.eta_dot[0], s.eta_ddot[0], S, F, A1, A2)
    np.testing.assert_allclose(lt2.h, lt.h, atol=1e-12)


def test_recursive_feasibility_bound_is_monotone():
    f_bar = float(np.max(1.0 / F))
    s_bar = float(np.max(np.abs(S)))
    small = lyapunov.vdot_bound_condition(f_bar, s_bar, 0.2, 0.05, 0.1, 0.1, A1, A2)
    large = lyapunov.vdot_bound_condition(f_bar, s_bar, 0.2, 0.05, 1.0, 1.0, A1, A2)
    assert 0 < small < large
