"""bridge.setpoint: type_mask constants and golden SET_POSITION_TARGET_LOCAL_NED fields."""

import math

import numpy as np
import pytest

from bridge import setpoint as sp
from bridge.mavlink_io import mavutil_v2


def test_type_mask_constants():
    assert sp.TYPE_MASK_VELOCITY_YAW_RATE == 0x05C7 == 1479
    assert sp.TYPE_MASK_VELOCITY_ONLY == 0x0DC7 == 3527
    m = sp.TYPE_MASK_VELOCITY_YAW_RATE
    # velocity and yaw rate used, position, acceleration and yaw ignored
    assert not m & (sp.IGNORE_VX | sp.IGNORE_VY | sp.IGNORE_VZ | sp.IGNORE_YAW_RATE)
    assert m & sp.IGNORE_POSITION == sp.IGNORE_POSITION
    assert m & sp.IGNORE_ACCEL == sp.IGNORE_ACCEL
    assert m & sp.IGNORE_YAW
    assert not m & sp.FORCE_SET
    assert (sp.MAV_FRAME_LOCAL_NED, sp.MAV_FRAME_BODY_NED, sp.MAV_FRAME_BODY_OFFSET_NED) == (
        1,
        8,
        9,
    )


# Known input: normalized u = [0.5, -0.25, 0.4, 0.2] with input_scale [2, 2, 1, 0.5]
# -> body FLU command [1.0 m/s forward, -0.5 m/s left (= 0.5 right), 0.4 m/s up, 0.1 rad/s ccw];
# the vehicle faces north-east: heading 45 deg (NED) = ENU yaw 45 deg.
U = np.array([0.5, -0.25, 0.4, 0.2])
SCALE = (2.0, 2.0, 1.0, 0.5)
PSI_ENU = math.pi / 4
S = math.sqrt(0.5)


def test_golden_local_ned():
    cmd = sp.scaled_command(U, SCALE)
    np.testing.assert_allclose(cmd, [1.0, -0.5, 0.4, 0.1])
    f = sp.velocity_setpoint(
        cmd,
        PSI_ENU,
        frame=sp.MAV_FRAME_LOCAL_NED,
        time_boot_ms=12345,
        target_system=1,
        target_component=1,
    )
    # forward (NE) 1 m/s + right (SE) 0.5 m/s: north = S*1 - S*0.5, east = S*1 + S*0.5; up 0.4 -> down -0.4
    expect = dict(
        time_boot_ms=12345,
        target_system=1,
        target_component=1,
        coordinate_frame=1,
        type_mask=1479,
        x=0.0,
        y=0.0,
        z=0.0,
        vx=0.5 * S,
        vy=1.5 * S,
        vz=-0.4,
        afx=0.0,
        afy=0.0,
        afz=0.0,
        yaw=0.0,
        yaw_rate=-0.1,
    )
    got = f.as_dict()
    assert set(got) == set(expect)
    for k, v in expect.items():
        assert got[k] == pytest.approx(v, abs=1e-12), k


def test_golden_body_ned():
    cmd = sp.scaled_command(U, SCALE)
    f = sp.velocity_setpoint(
        cmd,
        PSI_ENU,
        frame=sp.MAV_FRAME_BODY_NED,
        time_boot_ms=12345,
        target_system=7,
        target_component=1,
    )
    expect = dict(
        time_boot_ms=12345,
        target_system=7,
        target_component=1,
        coordinate_frame=8,
        type_mask=1479,
        x=0.0,
        y=0.0,
        z=0.0,
        vx=1.0,
        vy=0.5,
        vz=-0.4,
        afx=0.0,
        afy=0.0,
        afz=0.0,
        yaw=0.0,
        yaw_rate=-0.1,
    )
    got = f.as_dict()
    for k, v in expect.items():
        assert got[k] == pytest.approx(v, abs=1e-12), k
    # BODY_OFFSET_NED: same numbers, frame 9
    f9 = sp.velocity_setpoint(cmd, PSI_ENU, frame=sp.MAV_FRAME_BODY_OFFSET_NED, time_boot_ms=12345)
    assert f9.coordinate_frame == 9 and (f9.vx, f9.vy, f9.vz) == (f.vx, f.vy, f.vz)


def test_golden_wire_bytes_round_trip():
    """The encoded MAVLink message carries exactly these fields (float32 on the wire)."""
    mavutil = mavutil_v2()
    mav = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    f = sp.velocity_setpoint(sp.scaled_command(U, SCALE), PSI_ENU, time_boot_ms=12345)
    msg = sp.encode(mav, f)
    buf = msg.pack(mav)
    dec = mavutil.mavlink.MAVLink(None).decode(bytearray(buf))
    assert dec.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert dec.type_mask == 1479 and dec.coordinate_frame == 1 and dec.time_boot_ms == 12345
    for k in ("vx", "vy", "vz", "yaw_rate"):
        assert getattr(dec, k) == pytest.approx(getattr(f, k), rel=1e-6), k
    assert (dec.x, dec.y, dec.z, dec.afx, dec.afy, dec.afz, dec.yaw) == (0, 0, 0, 0, 0, 0, 0)


def test_hold_is_zero_velocity():
    f = sp.hold_setpoint(time_boot_ms=1)
    assert (f.vx, f.vy, f.vz, f.yaw_rate) == (0.0, 0.0, 0.0, 0.0) and f.type_mask == 1479


def test_non_finite_refused():
    with pytest.raises(ValueError, match="finite"):
        sp.velocity_setpoint(np.array([math.nan, 0, 0, 0]), 0.0)
    with pytest.raises(ValueError, match="frame"):
        sp.velocity_setpoint(np.zeros(4), 0.0, frame=7)


def test_decode_honours_type_mask_and_frame():
    psi = 0.3
    cmd = np.array([0.4, -0.2, 0.1, 0.05])
    f = sp.velocity_setpoint(cmd, psi)
    vx, vy, vz, yr = f.vx, f.vy, f.vz, f.yaw_rate
    d = sp.decode_velocity(1, 1479, vx, vy, vz, yr, psi)
    np.testing.assert_allclose(d.cmd_flu, cmd, atol=1e-12)
    d = sp.decode_velocity(1, 3527, vx, vy, vz, yr, psi)  # yaw rate ignored
    assert not d.yaw_rate_used and d.cmd_flu[3] == 0.0
    d = sp.decode_velocity(1, 0x0DF8, vx, vy, vz, yr, psi)  # position only
    assert d.cmd_flu is None and "velocity" in d.reason
    d = sp.decode_velocity(12, 1479, vx, vy, vz, yr, psi)  # BODY_FRD: not accepted here
    assert not d.frame_ok and d.cmd_flu is None
