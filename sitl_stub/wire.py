"""MAVLink 2 on the wire for the stub's links: frame encoding, CRC, signing timestamps and allow-list.

Owns the byte-level pieces every link shares: ``encode_v2`` (a fast, byte-identical replacement for
``msg.pack``), the CRC function, the signing clock (``signing_timestamp_now``), the messages PX4
accepts unsigned when signing is on, and the raw offsets the receive path reads without parsing
(where ``target_system`` sits in the two messages a ground station streams to every vehicle, and
SET_POSITION_TARGET_LOCAL_NED's payload layout). No sockets, no state.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "ALWAYS_ACCEPTED_UNSIGNED",
    "COMPID",
    "Codec",
    "allow_unsigned",
    "encode_v2",
    "mcrf4xx",
    "signing_timestamp_now",
]

COMPID = 1
# PX4 accepts these unsigned even when signing is active (docs/en/mavlink/message_signing.md).
ALWAYS_ACCEPTED_UNSIGNED = frozenset({
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink2.MAVLINK_MSG_ID_COLLISION,
})
SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01
HEADER_LEN_V1 = 6

try:  # pymavlink's own CRC uses fastcrc when it is installed; so do we
    from fastcrc import crc16 as _fastcrc16

    mcrf4xx: Callable[[bytes, int], int] | None = _fastcrc16.mcrf4xx
except ImportError:  # pragma: no cover - pymavlink depends on fastcrc
    mcrf4xx = None

_HDR_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


def _grab_payload(mav: object, crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> tuple[int, bytes]:
    return crc_extra, payload


def encode_v2(mav: mavlink2.MAVLink, msg: mavlink2.MAVLink_message) -> bytes:
    """MAVLink 2 frame of ``msg`` (unsigned), byte-identical to ``msg.pack(mav)`` but ~3x faster.

    The generated ``pack`` builds the payload and hands it to ``self._pack``; an instance attribute
    takes it instead, and the header and CRC are built here in one go.
    """
    msg._pack = _grab_payload
    crc_extra, payload = msg.pack(mav)
    p = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 trailing-zero truncation, >= 1 byte
    mid = msg.get_msgId()  # (not msg.id: STATUSTEXT, BATTERY_STATUS... have a field named id)
    hdr = _HDR_V2.pack(253, len(p), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF, mid >> 16)
    assert mcrf4xx is not None
    crc = mcrf4xx(hdr[1:] + p + bytes((crc_extra,)), 0xFFFF)
    return hdr + p + _CRC.pack(crc)


# SET_POSITION_TARGET_LOCAL_NED on the wire: the hot inbound message, decoded without the generic parser.
SPT_ID = mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
SPT_CRC_EXTRA = mavlink2.MAVLink_set_position_target_local_ned_message.crc_extra
SPT_PAYLOAD = struct.Struct("<I11fHBBB")
# Where target_system sits in a MAVLink 2 datagram (10-byte header + payload offset) for the two
# messages a ground station streams to every vehicle. MAVSDK's UDP connection sends every message
# to every remote it knows, so on PX4's shared port 14549 each of 91 vehicles receives the
# setpoints and commands of all 91 (~400 000 datagrams/s at 50 Hz): one PX4 process per vehicle
# reads and ignores them; the stub, one process for all, drops them on the raw bytes.
TARGET_AT = {SPT_ID: 10 + 50, mavlink2.MAVLINK_MSG_ID_COMMAND_LONG: 10 + 30}


class Codec:
    """The payload packer of one pymavlink message class, from the constructor's arguments.

    ``pack(args)`` is the payload ``cls(*args).pack(mav)`` would frame, byte for byte: the same
    ``struct`` (the class's ``unpacker``), the same fields in the same wire order (generated from
    the class's own tables: ``fieldnames``, ``ordered_fieldnames``, ``array_lengths``), without
    the message object. ``frame(args, seq, sysid, compid)`` is the whole unsigned MAVLink 2 frame
    (trailing-zero truncation, header, CRC with the class's CRC extra); ``frame_payload`` frames a
    payload packed elsewhere (``sitl_stub.stream_batch``). Classes with a ``char[]``
    field (pymavlink keeps a raw copy of those) are not supported: ``Codec.of`` gives None.
    """

    __slots__ = ("cls", "crc_extra", "crc_extra_byte", "frame", "id_tail", "msg_id", "pack")

    def __init__(self, cls: type[mavlink2.MAVLink_message]) -> None:
        names = list(cls.fieldnames)
        parts: list[str] = []
        for j, name in enumerate(cls.ordered_fieldnames):
            a = names.index(name)
            if cls.fieldtypes[a] == "char":
                raise ValueError(f"{cls.msgname}: char[] field {name!r}")
            length = cls.array_lengths[j]
            if length:
                parts.extend(f"a[{a}][{e}]" for e in range(length))
            else:
                parts.append(f"a[{a}]")
        scope: dict[str, object] = {"_pack": cls.unpacker.pack}
        exec(f"def pack(a):\n    return _pack({', '.join(parts)})\n", scope)  # generated from the class tables
        self.cls = cls
        self.pack: Callable[[tuple[object, ...]], bytes] = scope["pack"]  # type: ignore[assignment]
        self.msg_id = int(cls.id)
        self.crc_extra = int(cls.crc_extra)
        self.crc_extra_byte = bytes((self.crc_extra,))
        self.id_tail = struct.pack("<HB", self.msg_id & 0xFFFF, self.msg_id >> 16)
        self.frame = self._frame

    @classmethod
    def of(cls, msg_cls: type[mavlink2.MAVLink_message]) -> Codec | None:
        try:
            return cls(msg_cls)
        except ValueError:
            return None

    def _frame(self, args: tuple[object, ...], seq: int, sysid: int, compid: int) -> bytes:
        return self.frame_payload(self.pack(args), seq, sysid, compid)

    def frame_payload(self, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
        """The unsigned MAVLink 2 frame of a full-length payload of this message."""
        p = payload.rstrip(b"\x00") or payload[:1]
        body = bytes((len(p), 0, 0, seq, sysid, compid)) + self.id_tail + p
        assert mcrf4xx is not None
        crc = mcrf4xx(body + self.crc_extra_byte, 0xFFFF)
        return b"\xfd" + body + _CRC.pack(crc)


def signing_timestamp_now() -> int:
    """MAVLink 2 signing timestamp: 10 µs units since 2015-01-01 (wall clock)."""
    return int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000)


def allow_unsigned(mav: mavlink2.MAVLink, msg_id: int) -> bool:
    return msg_id in ALWAYS_ACCEPTED_UNSIGNED
