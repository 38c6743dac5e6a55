"""MAVLink on the wire: pymavlink with MAVLink 2, signing keys, frames read per datagram."""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .link_errors import BridgeError


def mavutil_v2() -> Any:
    """pymavlink's ``mavutil`` with MAVLink 2 selected (needed for signing and message ids > 255).

    pymavlink picks the wire protocol from the ``MAVLINK20`` environment variable when the
    dialect module is loaded (and would switch on its own when it first sees a v2 frame,
    losing signing state); select it up front, once.
    """
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        os.environ["MAVLINK20"] = "1"
        mavutil.set_dialect(mavutil.current_dialect)
    return mavutil


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key file.

    Accepted contents: 32 raw bytes; 64 hexadecimal characters; or any other text, taken as
    a passphrase and hashed with SHA-256 (as MAVProxy's ``signing setup`` does).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise BridgeError(f"signing key {p}: cannot read it ({exc.strerror})") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if len(text) == 64:
        with contextlib.suppress(ValueError):
            return bytes.fromhex(text)
    if not text:
        raise BridgeError(f"signing key {p}: the file is empty")
    return hashlib.sha256(text.encode()).digest()


class _Quiet:
    """A write-only sink for pymavlink's console prints (``redirect_stdout``)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


def _is_signed_frame(msg: Any) -> bool:
    """A MAVLink 2 frame with the signed flag (incompat_flags bit 0)."""
    try:
        buf = msg.get_msgbuf()
        return len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)
    except Exception:
        return False


def incoming_frames(conn: Any, on_bad: Callable[[], None]) -> Iterable[Any]:
    """Decoded frames waiting on a pymavlink connection (bounded per call).

    UDP is read datagram by datagram: a MAVLink frame never spans datagrams, so bytes left
    over at a datagram's end (a truncated frame) are dropped instead of being glued to the
    next datagram's frames (pymavlink's stream parser would otherwise eat good frames), and
    a datagram without any frame does not end the read (pymavlink's ``recv_msg`` returns
    None then, which would leave the rest queued). Undecodable input calls ``on_bad``.
    """
    mavutil = mavutil_v2()
    if isinstance(conn, mavutil.mavudp):
        mav = conn.mav
        for _ in range(5_000):  # bounded: one call never spins forever on a flood
            try:
                data = conn.recv()
            except OSError:
                return
            if not data:
                return
            try:
                m = mav.parse_char(data)
                while m is not None:
                    conn.post_message(m)
                    yield m
                    m = mav.parse_char(b"")
            except Exception:  # malformed bytes must never take a link down
                on_bad()
            if mav.buf_len() > 0:
                on_bad()
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = int(getattr(mavutil.mavlink, "HEADER_LEN_V1", 6)) + 2
                mav.have_prefix_error = False
        return
    for _ in range(10_000):
        try:
            msg = conn.recv_msg()
        except Exception:
            on_bad()
            continue
        if msg is None:
            return
        yield msg
