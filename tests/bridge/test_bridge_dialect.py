"""bridge.dialect: mode encodings of ArduPilot and PX4, commands, detection."""

import math

from bridge import dialect as dl


def test_px4_custom_mode_encoding():
    # union px4_custom_mode {uint16 reserved; uint8 main_mode; uint8 sub_mode}: main in bits 16-23
    assert dl.PX4_OFFBOARD == 6 << 16 == 393216
    assert dl.PX4_HOLD == (4 << 16) | (3 << 24)
    assert dl.PX4_LAND == (4 << 16) | (6 << 24)
    assert dl.px4_split(dl.PX4_LAND) == (4, 6)
    assert dl.px4_mode_name(dl.PX4_OFFBOARD) == "OFFBOARD"
    assert dl.px4_mode_name(dl.PX4_HOLD) == "AUTO.LOITER"


def test_set_mode_commands():
    c = dl.ARDUPILOT.set_mode_command(dl.COPTER_MODES["GUIDED"])
    assert c.command == dl.MAV_CMD_DO_SET_MODE == 176
    assert c.params[:2] == (dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4.0)
    c = dl.PX4.set_mode_command(dl.PX4_OFFBOARD)
    assert c.params[:3] == (1.0, 6.0, 0.0)
    c = dl.PX4.set_mode_command(dl.PX4_LAND)
    assert c.params[:3] == (1.0, 4.0, 6.0)
    for d, m in ((dl.ARDUPILOT, 9), (dl.PX4, dl.PX4_HOLD)):
        assert d.custom_mode_from_command(d.set_mode_command(m).params) == m


def test_other_commands():
    assert dl.arm_command(True).params[0] == 1.0 and dl.arm_command(False).params[0] == 0.0
    assert dl.arm_command().command == 400
    mi = dl.message_interval_command(dl.MSG_ID_LOCAL_POSITION_NED, 50.0)
    assert mi.command == 511 and mi.params[:2] == (32.0, 20000.0)  # interval in microseconds
    assert dl.message_interval_command(30, 0).params[1] == -1.0  # disable
    to = dl.takeoff_command(2.5)
    assert to.command == 22 and to.params[6] == 2.5 and math.isnan(to.params[3])


def test_detection_and_modes():
    assert dl.detect(dl.MAV_AUTOPILOT_ARDUPILOTMEGA) is dl.ARDUPILOT
    assert dl.detect(dl.MAV_AUTOPILOT_PX4) is dl.PX4
    assert dl.detect(dl.MAV_AUTOPILOT_GENERIC) is None
    assert not dl.is_vehicle_heartbeat(dl.MAV_TYPE_GCS, dl.MAV_AUTOPILOT_INVALID)
    assert not dl.is_vehicle_heartbeat(dl.MAV_TYPE_ONBOARD_CONTROLLER, dl.MAV_AUTOPILOT_INVALID)
    assert dl.is_vehicle_heartbeat(dl.MAV_TYPE_QUADROTOR, dl.MAV_AUTOPILOT_PX4)
    assert dl.ARDUPILOT.flight_mode == 4 and dl.ARDUPILOT.mode_name(5) == "LOITER"
    assert dl.ARDUPILOT.exit_mode("land") == 9 and dl.PX4.exit_mode("loiter") == dl.PX4_HOLD
    # PX4 ignores the sub mode outside AUTO
    assert dl.PX4.same_mode(dl.PX4_OFFBOARD | (3 << 24), dl.PX4_OFFBOARD)
    assert not dl.PX4.same_mode(dl.PX4_HOLD, dl.PX4_LAND)


def test_ekf_readiness_flags():
    ok = dl.EKF_ATTITUDE | dl.EKF_VELOCITY_HORIZ | dl.EKF_POS_HORIZ_REL | dl.EKF_POS_HORIZ_ABS
    assert dl.ekf_can_fly(ok)
    assert not dl.ekf_can_fly(ok | dl.EKF_CONST_POS_MODE)
    assert not dl.ekf_can_fly(ok & ~dl.EKF_POS_HORIZ_ABS)
    assert (dl.EKF_POS_HORIZ_ABS, dl.EKF_CONST_POS_MODE) == (16, 128)
