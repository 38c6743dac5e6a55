"""bridge.mavlink_io: filtering, signing, malformed input, the vehicle clock, the .tlog (fast, loopback)."""

import socket
import time

import pytest

from bridge import dialect as dl
from bridge.mavlink_io import Link, VehicleClock, load_signing_key, mavutil_v2


@pytest.fixture
def pair():
    """A bridge-side Link listening on a free loopback port and a raw sender socket."""
    made = []

    def _pair(**kw):
        link = Link("udpin:127.0.0.1:0", **kw)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        made.append((link, sock))
        return link, sock, ("127.0.0.1", link.local_port)

    yield _pair
    for link, sock in made:
        link.close()
        sock.close()


def frames(sysid, comp=1, key=None, mode=dl.COPTER_MODES["GUIDED"], ts_offset=0):
    mavutil = mavutil_v2()
    mav = mavutil.mavlink.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 1
        # MAVLink 2 signing timestamps: 10 us units since 2015-01-01, increasing per stream
        mav.signing.timestamp = int((time.time() - 1420070400) * 1e5) + ts_offset
    hb = mav.heartbeat_encode(
        dl.MAV_TYPE_QUADROTOR,
        dl.MAV_AUTOPILOT_ARDUPILOTMEGA,
        dl.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        mode,
        dl.MAV_STATE_ACTIVE,
    ).pack(mav)
    lp = mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav)
    return hb, lp


def test_locks_onto_the_first_vehicle_and_ignores_other_systems(pair):
    link, sock, addr = pair()
    gcs = mavutil_v2().mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sock.sendto(
        gcs.heartbeat_encode(dl.MAV_TYPE_GCS, dl.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs), addr
    )
    hb, lp = frames(7)
    sock.sendto(hb, addr)
    link.wait_heartbeat(1.0)
    assert (link.target_system, link.target_component) == (7, 1)  # not the GCS
    other_hb, other_lp = frames(9, mode=dl.COPTER_MODES["LAND"])
    comp_hb, comp_lp = frames(7, comp=42, mode=dl.COPTER_MODES["LAND"])
    for f in (other_hb, other_lp, comp_hb, comp_lp, lp):
        sock.sendto(f, addr)
    assert link.wait_for(lambda: link.state.local_position is not None, 1.0)
    link.poll(0.05)
    assert link.state.custom_mode == dl.COPTER_MODES["GUIDED"]
    assert link.state.local_position.msg.get_srcSystem() == 7
    assert link.stats.rx_other_system >= 4


def test_malformed_bytes_do_not_hide_good_frames(pair):
    link, sock, addr = pair()
    hb, _lp = frames(1)
    # a truncated MAVLink 2 frame at the end of a datagram, then a good one in the next
    for _ in range(50):
        sock.sendto(b"\xfd\x1c\x00\x00\x07\x01\x01\x20\x00\x00" + b"\x01\x02", addr)
        sock.sendto(bytes(range(256)), addr)
        sock.sendto(hb, addr)
    assert link.wait_for(lambda: link.state.heartbeats >= 50, 2.0)
    assert link.stats.rx_bad >= 50


def test_signing_rejects_unsigned_and_wrongly_signed(pair, tmp_path):
    key = bytes(range(32))
    link, sock, addr = pair(signing_key=key)
    spoof_hb, _ = frames(1, mode=dl.COPTER_MODES["LOITER"])
    bad_hb, _ = frames(1, key=bytes(32), mode=dl.COPTER_MODES["LAND"])
    good_hb, _ = frames(1, key=key, ts_offset=1000)
    sock.sendto(spoof_hb, addr)
    sock.sendto(bad_hb, addr)
    link.poll(0.1)
    assert link.state.heartbeat is None and link.stats.rx_unsigned_rejected == 2
    sock.sendto(good_hb, addr)
    assert link.wait_heartbeat(1.0).custom_mode == dl.COPTER_MODES["GUIDED"]
    # without signing the same spoof is accepted: the protection is the key, not luck
    plain, sock2, addr2 = pair()
    sock2.sendto(spoof_hb, addr2)
    assert plain.wait_heartbeat(1.0).custom_mode == dl.COPTER_MODES["LOITER"]


def test_signing_key_file_formats(tmp_path):
    raw = bytes(range(32))
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "pass").write_text("correct horse battery staple\n")
    assert load_signing_key(tmp_path / "raw") == raw
    assert load_signing_key(tmp_path / "hex") == raw
    import hashlib

    assert (
        load_signing_key(tmp_path / "pass")
        == hashlib.sha256(b"correct horse battery staple").digest()
    )
    with pytest.raises(Exception, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def test_vehicle_clock_rate_and_prediction():
    c = VehicleClock(window_s=2.0, min_span_s=0.2)
    assert c.rate == 1.0 and not c.known
    for i in range(11):  # 10x real time
        c.update(100.0 + i * 0.5, 10.0 + i * 0.05)
    assert c.rate == pytest.approx(10.0)
    assert c.now(10.6) == pytest.approx(105.0 + 10.0 * 0.1)
    assert c.wall_duration(1.0) == pytest.approx(0.1)
    c.update(1.0, 10.7)  # the vehicle rebooted
    assert c.resets == 1 and c.last_vehicle_s == 1.0


def test_tlog_records_both_directions(pair, tmp_path):
    path = tmp_path / "x.tlog"
    link, sock, addr = pair(tlog=path)
    hb, _lp = frames(1)
    sock.sendto(hb, addr)
    link.wait_heartbeat(1.0)
    link.send_heartbeat()
    link.close()
    tl = mavutil_v2().mavlink_connection(str(path))
    got = []
    while (m := tl.recv_match(blocking=False)) is not None:
        got.append((m.get_type(), m.get_srcSystem()))
    tl.close()
    assert ("HEARTBEAT", 1) in got  # from the vehicle and from us (sys 1, comp 191)
    assert sum(1 for t, _ in got if t == "HEARTBEAT") >= 2
