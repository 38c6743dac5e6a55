"""bridge.frames: every conversion against known values, and round trips (hypothesis)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge import frames

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
angle = st.floats(-3 * math.pi, 3 * math.pi, allow_nan=False, allow_infinity=False)
rate = st.floats(-5.0, 5.0, allow_nan=False, allow_infinity=False)


def ang_close(a, b, tol=1e-9):
    return abs(frames.wrap_pi(a - b)) < tol


def test_known_values():
    # NED north 1, east 2, down 3 -> ENU x = east, y = north, z = up
    assert frames.ned_to_enu(1.0, 2.0, 3.0) == (2.0, 1.0, -3.0)
    # heading north (0) = ENU yaw pi/2; heading east (pi/2) = ENU yaw 0
    assert math.isclose(frames.yaw_ned_to_enu(0.0), math.pi / 2)
    assert math.isclose(frames.yaw_ned_to_enu(math.pi / 2), 0.0, abs_tol=1e-15)
    # turning clockwise (NED +) is turning counter-clockwise negative
    assert frames.yaw_rate_ned_to_enu(0.3) == -0.3
    # FLU left = FRD -right
    assert frames.frd_to_flu(1.0, 2.0, 3.0, 0.5) == (1.0, -2.0, -3.0, -0.5)
    # facing north (ENU yaw pi/2), forward body velocity 1 m/s -> ENU (0, 1): north
    vx, vy = frames.body_to_local(1.0, 0.0, math.pi / 2)
    assert abs(vx) < 1e-15 and math.isclose(vy, 1.0)


def test_wrap_pi_range():
    for a in (-math.pi, math.pi, 3 * math.pi, -3 * math.pi, 0.0, 7.0):
        w = frames.wrap_pi(a)
        assert -math.pi < w <= math.pi
        assert ang_close(w, a)
    assert frames.wrap_pi(-math.pi) == math.pi


def test_state_from_ned_facing_north_flying_forward():
    tel = frames.NedTelemetry((10.0, -2.0, -3.0), (1.5, 0.0, -0.5), 0.0, 0.2)
    x = frames.state_from_ned(tel)
    # position (east, north, up), yaw pi/2, forward 1.5, left 0, climbing 0.5, turning cw -> r < 0
    np.testing.assert_allclose(x, [-2.0, 10.0, 3.0, math.pi / 2, 1.5, 0.0, 0.5, -0.2], atol=1e-12)


@given(finite, finite, finite)
def test_ned_enu_round_trip(a, b, c):
    assert frames.enu_to_ned(*frames.ned_to_enu(a, b, c)) == (a, b, c)


@given(angle)
def test_yaw_round_trip(psi):
    assert ang_close(frames.yaw_enu_to_ned(frames.yaw_ned_to_enu(psi)), psi)


@given(finite, finite, finite, rate)
def test_body_frd_flu_round_trip(u, v, w, r):
    assert frames.flu_to_frd(*frames.frd_to_flu(u, v, w, r)) == (u, v, w, r)


@given(finite, finite, angle)
def test_body_local_round_trip(u, v, psi):
    vx, vy = frames.body_to_local(u, v, psi)
    u2, v2 = frames.local_to_body(vx, vy, psi)
    assert math.isclose(u2, u, abs_tol=1e-9) and math.isclose(v2, v, abs_tol=1e-9)
    assert math.isclose(math.hypot(vx, vy), math.hypot(u, v), abs_tol=1e-9)


@given(finite, finite, finite, angle, rate, rate, rate, rate)
def test_state_telemetry_round_trip(x, y, z, psi, u, v, w, r):
    s = np.array([x, y, z, psi, u, v, w, r])
    back = frames.state_from_ned(frames.ned_from_state(s))
    np.testing.assert_allclose(back[[0, 1, 2, 4, 5, 6, 7]], s[[0, 1, 2, 4, 5, 6, 7]], atol=1e-9)
    assert ang_close(back[3], psi)


@given(finite, finite, finite, angle, rate, rate, rate, rate)
def test_odometry_matches_local_position(x, y, z, psi, u, v, w, r):
    s = np.array([x, y, z, psi, u, v, w, r])
    tel = frames.ned_from_state(s)
    q = frames.quaternion_from_yaw(tel.yaw_ned)
    ub, vb, wb, rb = frames.flu_to_frd(u, v, w, r)
    od = frames.state_from_odometry(tel.pos_ned, q, (ub, vb, wb), rb)
    np.testing.assert_allclose(od[[0, 1, 2, 4, 5, 6, 7]], s[[0, 1, 2, 4, 5, 6, 7]], atol=1e-9)
    assert ang_close(od[3], psi)


@given(rate, rate, rate, rate, angle)
def test_command_round_trip_local_ned(ux, uy, uz, ur, psi):
    cmd = np.array([ux, uy, uz, ur])
    back = frames.local_ned_to_command(*frames.command_to_local_ned(cmd, psi), psi)
    np.testing.assert_allclose(back, cmd, atol=1e-9)


@given(rate, rate, rate, rate)
def test_command_round_trip_body(ux, uy, uz, ur):
    cmd = np.array([ux, uy, uz, ur])
    np.testing.assert_allclose(frames.body_frd_to_command(*frames.command_to_body_frd(cmd)), cmd)


@given(
    st.lists(finite, min_size=8, max_size=8), st.lists(finite, min_size=8, max_size=8), angle, angle
)
def test_anchor_round_trip_and_maps_initial_pose(xs, xl, ys, yl):
    scen0 = np.array(xs)
    scen0[3] = ys
    veh = np.array(xl)
    veh[3] = yl
    a = frames.Anchor.from_poses(scen0, veh)
    m = a.to_local(scen0)
    np.testing.assert_allclose(m[:3], veh[:3], atol=1e-9)
    assert ang_close(m[3], veh[3])
    np.testing.assert_allclose(m[4:], scen0[4:])  # body quantities are frame-free
    back = a.to_scenario(a.to_local(veh))
    np.testing.assert_allclose(back, veh, atol=1e-8)


def test_anchor_rotation_keeps_distances():
    a = frames.Anchor((1.0, 2.0, 3.0), 0.7)
    p = np.array([0.5, 0.0, 1.0, 0, 0, 0, 0, 0])
    q = np.array([0.0, 0.5, 2.0, 0, 0, 0, 0, 0])
    d_s = np.linalg.norm(p[:3] - q[:3])
    d_l = np.linalg.norm(a.to_local(p)[:3] - a.to_local(q)[:3])
    assert d_l == pytest.approx(d_s)
