"""Obstacle cost: gradient, convexified Hessian (SPEC section 4)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rti_nmpc import ConfigError, Obstacle, ObstacleCost

OBS = (Obstacle((1.0, -0.6), 0.25), Obstacle((2.5, 0.3), 0.4))
pts = arrays(np.float64, (6, 2), elements=st.floats(-1.0, 4.0))


@pytest.mark.parametrize("form", ["logistic", "exponential"])
@settings(max_examples=40, deadline=None)
@given(p=pts)
def test_gradient_and_hessian_match_finite_differences(form, p):
    cost = ObstacleCost(OBS, form=form)
    _, grad, hess = cost.evaluate(p)
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        num = (cost.evaluate(p + e)[0] - cost.evaluate(p - e)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, j], num, rtol=1e-5, atol=1e-4)
        num_h = (cost.evaluate(p + e)[1] - cost.evaluate(p - e)[1]) / (2 * h)
        np.testing.assert_allclose(cost.exact_hessian(p)[:, :, j], num_h, rtol=1e-4, atol=1e-2)
    # convexified Hessian is symmetric positive semidefinite
    np.testing.assert_allclose(hess, np.transpose(hess, (0, 2, 1)))
    assert np.all(np.linalg.eigvalsh(hess) >= -1e-9)


def test_logistic_values():
    cost = ObstacleCost((Obstacle((0.0, 0.0), 0.25),))
    v, _, _ = cost.evaluate(np.array([[0.25, 0.0], [5.0, 0.0]]))
    assert v[0] == pytest.approx(1000.0)  # lambda / 2 on the safety circle
    assert v[1] < 1e-6
    assert cost.clearance(np.array([[1.0, 0.0]]))[0] == pytest.approx(0.75)


def test_invalid_obstacles():
    with pytest.raises(ConfigError, match="radius_m"):
        Obstacle((0.0, 0.0), 0.0)
    with pytest.raises(ConfigError, match="center_m"):
        Obstacle((0.0,), 0.2)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="obstacle_form"):
        ObstacleCost(OBS, form="quadratic")  # type: ignore[arg-type]
