"""Reference augmentation (eq. (A1), SPEC section 2)."""

import math

import numpy as np
import pytest

from rti_nmpc import Reference, wrap_angle
from rti_nmpc.errors import ConfigError, PathError
from rti_nmpc.paths import Circle, Helix, Lemniscate, Line, Sine, Waypoints, path_from_mapping

PATHS = [
    (Circle.paper(), math.pi / 20),
    (Sine(), 0.2),
    (Line(), 0.6),
    (Helix(radius_m=1.0, pitch_m_per_rad=0.2), 0.3),
    (Lemniscate(half_width_m=1.5), 0.25),
    (
        Waypoints(
            (
                (0, 0, 1),
                (1, 0.5, 1.2),
                (2, -0.3, 1.5),
                (3, 0.2, 1.0),
                (4, 1.0, 1.3),
                (5, 0.0, 1.0),
                (6, -1, 1),
            )
        ),
        0.5,
    ),
]


@pytest.mark.parametrize(
    "path,vt", PATHS, ids=lambda p: type(p).__name__ if not isinstance(p, float) else ""
)
def test_augmentation_matches_numerical_derivatives(path, vt):
    ref = Reference(path, vt)
    t = np.linspace(0.5, 9.5, 400)
    h = 1e-4
    s = ref.sample(t)
    sp, sm = ref.sample(t + h), ref.sample(t - h)
    # eta_dot and eta_ddot are the time derivatives of the reference position and yaw
    pos_dot = (sp.state[:, :3] - sm.state[:, :3]) / (2 * h)
    np.testing.assert_allclose(s.eta_dot[:, :3], pos_dot, atol=1e-6)
    np.testing.assert_allclose(
        s.eta_ddot[:, :3], (sp.eta_dot[:, :3] - sm.eta_dot[:, :3]) / (2 * h), atol=1e-5
    )
    # yaw rate r_r = d psi_r / dt, and its derivative
    np.testing.assert_allclose(
        s.state[:, 7], (sp.state[:, 3] - sm.state[:, 3]) / (2 * h), atol=1e-5
    )
    np.testing.assert_allclose(
        s.eta_ddot[:, 3], (sp.state[:, 7] - sm.state[:, 7]) / (2 * h), atol=1e-4
    )
    # body-frame reference velocity reproduces the inertial velocity: R(psi_r) [u_r, 0] = [x', y']
    c, sn = np.cos(s.state[:, 3]), np.sin(s.state[:, 3])
    np.testing.assert_allclose(c * s.state[:, 4], s.eta_dot[:, 0], atol=1e-9)
    np.testing.assert_allclose(sn * s.state[:, 4], s.eta_dot[:, 1], atol=1e-9)
    assert np.all(s.state[:, 5] == 0.0)
    np.testing.assert_allclose(s.state[:, 6], s.eta_dot[:, 2])
    np.testing.assert_allclose(
        s.vb_dot[:, 0], (sp.state[:, 4] - sm.state[:, 4]) / (2 * h), atol=1e-5
    )


def test_yaw_is_unwrapped_over_repeated_circle_laps():
    ref = Reference(Circle.paper(), math.pi / 20)  # 40 s per lap
    t = np.arange(0, 130.0, 0.1)  # three laps and more: psi_r crosses +-pi several times
    psi = ref.sample(t).state[:, 3]
    assert np.max(np.abs(np.diff(psi))) < 0.05  # continuous, no 2 pi jumps
    assert psi[-1] - psi[0] == pytest.approx(2 * math.pi * 130 / 40, rel=1e-3)
    # windows sampled with a hint land on the hint's branch, so a controller sees no jump
    w = ref.sample(np.array([95.0, 95.1]), psi_hint=float(psi[950]))
    assert w.state[0, 3] == pytest.approx(psi[950], abs=1e-9)


def test_wrap_angle_range():
    a = np.array([-3 * math.pi, -math.pi, -0.1, 0.0, math.pi, 3 * math.pi + 0.2, 7.0])
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)


def test_near_zero_speed_holds_yaw_and_zero_rate():
    # vertical line: no horizontal motion at all -> yaw is held (the hint) and r_r = 0
    ref = Reference(Line(start_m=(0, 0, 0), direction=(0, 0, 1)), 0.5)
    s = ref.sample(np.linspace(0, 5, 11), psi_hint=0.7)
    np.testing.assert_allclose(s.state[:, 3], 0.7)
    np.testing.assert_allclose(s.state[:, 7], 0.0)
    np.testing.assert_allclose(s.state[:, 6], 0.5)
    # waypoints: after the last point the reference hovers and keeps its last yaw
    wp = Waypoints(((0, 0, 1), (1, 1, 1), (2, 1, 1)))
    ref = Reference(wp, 1.0)
    t = np.linspace(0, wp.length_m + 3.0, 200)
    s = ref.sample(t)
    after = t > wp.length_m + 0.05
    assert np.all(s.state[after, 4] == 0.0) and np.all(s.state[after, 7] == 0.0)
    last = s.state[~after, 3][-1]
    np.testing.assert_allclose(s.state[after, 3], last)
    np.testing.assert_allclose(
        s.state[after, :3], np.tile([2.0, 1.0, 1.0], (int(after.sum()), 1)), atol=1e-9
    )


def test_invalid_paths_and_timing():
    with pytest.raises(ConfigError, match="v_t"):
        Reference(Circle.paper(), 0.0)
    with pytest.raises(ConfigError, match="radius_m"):
        Circle(radius_m=-1.0)
    with pytest.raises(PathError, match="at least two"):
        Waypoints(((0, 0, 0),))
    with pytest.raises(PathError, match="coincide"):
        Waypoints(((0, 0, 0), (0, 0, 0), (1, 0, 0)))
    with pytest.raises(ConfigError, match="path.kind"):
        path_from_mapping({"kind": "spiral"})
    with pytest.raises(ConfigError, match="unknown key"):
        path_from_mapping({"kind": "circle", "radius": 1.0})
    p = path_from_mapping({"kind": "helix", "radius_m": 2.0, "center_m": [0, 0, 1]})
    assert isinstance(p, Helix) and p.radius_m == 2.0
