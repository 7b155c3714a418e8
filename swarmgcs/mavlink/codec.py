"""Sans-IO MAVLink 2 codec over pymavlink's generated ``common`` dialect.

Bytes in, messages out; messages in, bytes out. No sockets, no clocks except the signing
timestamp. ``mavutil`` is never imported.

- ``decode`` never raises on bad input: bad prefixes, bad CRCs, bad lengths, bad signatures and
  truncated frames are counted in :class:`CodecStats` and dropped.
- Messages the dialect does not know (PX4 v1.16 sends ids 8, 380, 410 EVENT, 411) come back as
  pymavlink ``MAVLink_unknown`` objects whose header is filled in from the frame, so
  ``get_srcSystem()`` works for them; they are counted per id.
- ``decode(..., wanted=ids)`` skips, before pymavlink sees it, every whole frame of a datagram
  whose message id (read from its header) is not in ``ids``: no message object is built, no CRC
  or signature is checked for it (nothing reads it, so a corrupt one is skipped, not counted bad);
  skipped frames are counted per id (``CodecStats.skipped_by_id``). It skips the bytes pymavlink
  would consume for that frame, so what is decoded is what a full decode keeps of those ids. From
  the first byte that does not start a whole frame on, the rest of the datagram goes to pymavlink
  as before (bad data counted).
- Outgoing MAVLink 2 signing with an optional 32-byte key.
- PX4 bytewise parameter encoding helpers (INT32 values travel as the float with the same bytes).
"""

from __future__ import annotations

import collections
import hashlib
import logging
import math
import struct
import time
from collections.abc import Callable, Container, Mapping
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "CodecStats",
    "MavlinkCodec",
    "decode_param_value",
    "encode_param_value",
    "is_integer_param_type",
    "mavlink2",
    "message_id",
    "param_id_bytes",
    "param_value_bytes",
]

_log = logging.getLogger(__name__)

MavMessage = Any
"""A pymavlink ``MAVLink_message`` (the dialect is untyped for mypy)."""

_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z; signing timestamps count 10 µs since then
_V1_MARKER = 0xFE
_V2_MARKER = 0xFD
_V2_HEADER_LEN = 10
_V1_HEADER_LEN = 6
_IFLAG_SIGNED = 0x01  # MAVLINK_IFLAG_SIGNED: a 13-byte signature follows the checksum
_SIGNATURE_LEN = 13


@dataclass(frozen=True, slots=True)
class CodecStats:
    """Counters since the codec was created."""

    rx_bytes: int
    rx_messages: int
    rx_bad: int
    rx_unknown: int
    tx_messages: int
    tx_bytes: int
    unknown_by_id: Mapping[int, int] = field(default_factory=dict)
    last_bad_reason: str | None = None
    rx_skipped: int = 0
    """Whole frames skipped undecoded (their id not wanted: ``decode(..., wanted=...)``)."""
    skipped_by_id: Mapping[int, int] = field(default_factory=dict)


class _SigningMAVLink(mavlink2.MAVLink):
    """pymavlink's ``MAVLink`` with a signature check that counts why a frame was refused.

    pymavlink records a stream's timestamp *before* it compares the signature, so one forged
    frame with a far-future timestamp (any key) would make every genuine frame of that stream
    look old. Here the signature is checked first; only a verified frame moves the stream.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.sig_rejected: collections.Counter[str] = collections.Counter()
        self.sig_tolerated: collections.Counter[int] = collections.Counter()
        self._sig_failed = False

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        key = signing.secret_key
        self._sig_failed = True
        if hashlib.sha256(bytes(key) + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            self.sig_rejected["bad_signature"] += 1
            return False
        link_id = msgbuf[-13]
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (link_id, srcSystem, srcComponent)
        last = signing.stream_timestamps.get(stream)
        if last is not None and timestamp <= last:
            self.sig_rejected["replay"] += 1
            return False
        if last is None and timestamp + 6_000_000 < signing.timestamp:  # a new stream > 1 min old
            self.sig_rejected["old_timestamp"] += 1
            return False
        signing.stream_timestamps[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        self._sig_failed = False
        return True


class MavlinkCodec:
    """pymavlink ``MAVLink`` as a sans-IO encoder/decoder with counters and optional signing.

    ``decode(data, datagram=True)`` treats ``data`` as one UDP datagram: a frame cut off at the
    end is counted bad and the parser is reset, so a garbage datagram can never swallow the next
    one. With ``datagram=False`` (serial, TCP) partial frames are kept for the next chunk.
    """

    def __init__(
        self,
        system_id: int = 245,
        component_id: int = 190,
        *,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        accept_unsigned: Callable[[int], bool] | None = None,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"system_id must be 1..255, got {system_id}")
        if not 0 <= component_id <= 255:
            raise ValueError(f"component_id must be 0..255, got {component_id}")
        self._mav = _SigningMAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._rx_bad = 0
        self._rx_messages = 0
        self._rx_bytes = 0
        self._tx_messages = 0
        self._tx_bytes = 0
        self._unknown: collections.Counter[int] = collections.Counter()
        self._skipped: collections.Counter[int] = collections.Counter()
        self._last_bad_reason: str | None = None
        if signing_key is not None:
            self.enable_signing(signing_key, link_id=signing_link_id, accept_unsigned=accept_unsigned)

    # -- properties -------------------------------------------------------------------------
    @property
    def mav(self) -> Any:
        """The underlying pymavlink ``MAVLink`` object (for its ``*_encode`` helpers)."""
        return self._mav

    @property
    def system_id(self) -> int:
        return int(self._mav.srcSystem)

    @property
    def component_id(self) -> int:
        return int(self._mav.srcComponent)

    @property
    def signing_enabled(self) -> bool:
        return bool(self._mav.signing.sign_outgoing)

    @property
    def stats(self) -> CodecStats:
        return CodecStats(
            rx_bytes=self._rx_bytes,
            rx_messages=self._rx_messages,
            rx_bad=self._rx_bad,
            rx_unknown=sum(self._unknown.values()),
            tx_messages=self._tx_messages,
            tx_bytes=self._tx_bytes,
            unknown_by_id=dict(self._unknown),
            last_bad_reason=self._last_bad_reason,
            rx_skipped=sum(self._skipped.values()),
            skipped_by_id=dict(self._skipped),
        )

    # -- signing ----------------------------------------------------------------------------
    def enable_signing(
        self,
        key: bytes,
        *,
        link_id: int = 0,
        accept_unsigned: Callable[[int], bool] | None = None,
        initial_timestamp: int | None = None,
    ) -> None:
        """Sign every outgoing frame with ``key`` (32 bytes).

        Incoming frames: correctly signed ones are accepted; unsigned or badly signed ones are
        accepted only if ``accept_unsigned(msg_id)`` says so. ``None`` accepts all (a GCS that
        signs its commands but listens to anything), which matches pymavlink's permissive mode.
        """
        if len(key) != 32:
            raise ValueError(f"MAVLink signing key must be 32 bytes, got {len(key)}")
        if not 0 <= link_id <= 255:
            raise ValueError(f"signing link_id must be 0..255, got {link_id}")
        signing = self._mav.signing
        signing.secret_key = bytes(key)
        signing.link_id = link_id
        signing.sign_outgoing = True
        if initial_timestamp is None:
            initial_timestamp = int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)
        signing.timestamp = max(int(signing.timestamp), initial_timestamp)
        policy = accept_unsigned if accept_unsigned is not None else (lambda _msg_id: True)
        mav = self._mav

        def allow(_mav: Any, msg_id: int) -> bool:
            ok = bool(policy(msg_id))
            if ok:
                mav.sig_tolerated[msg_id] += 1
            elif not mav._sig_failed:
                mav.sig_rejected["unsigned"] += 1
            mav._sig_failed = False
            return ok

        signing.allow_unsigned_callback = allow

    @property
    def signing_timestamp(self) -> int:
        """The timestamp the next signed frame carries (to persist at the end of a run)."""
        return int(self._mav.signing.timestamp)

    @property
    def signing_rejected(self) -> dict[str, int]:
        """Frames refused for signing, by reason: ``unsigned``, ``bad_signature`` (wrong key or
        forged), ``replay`` (timestamp not after the last one of its stream), ``old_timestamp``."""
        return dict(self._mav.sig_rejected)

    @property
    def signing_tolerated(self) -> dict[int, int]:
        """Unsigned (or badly signed) frames let through by the ``accept_unsigned`` policy, by message id."""
        return dict(self._mav.sig_tolerated)

    def disable_signing(self) -> None:
        signing = self._mav.signing
        signing.secret_key = None
        signing.sign_outgoing = False
        signing.allow_unsigned_callback = None

    # -- encode -----------------------------------------------------------------------------
    def encode(self, msg: MavMessage) -> bytes:
        """Pack ``msg`` with this codec's ids and sequence number (and signature, if enabled)."""
        data: bytes = msg.pack(self._mav)
        self._advance(len(data))
        return data

    def encode_raw_payload(self, msg: MavMessage, payload: bytes) -> bytes:
        """Pack ``msg``'s type with a caller-built ``payload`` (exact float bit patterns)."""
        data: bytes = msg._pack(self._mav, msg.crc_extra, payload)
        self._advance(len(data))
        return data

    def encode_param_set(
        self, target_system: int, target_component: int, name: str, value: float | int, param_type: int
    ) -> bytes:
        """PARAM_SET with PX4 bytewise encoding, bit-exact for every INT32 (even NaN patterns)."""
        param_id = param_id_bytes(name)
        raw = encode_param_value(value, param_type)
        template = mavlink2.MAVLink_param_set_message(target_system, target_component, param_id, 0.0, param_type)
        payload = raw + struct.pack("<BB16sB", target_system, target_component, param_id, param_type)
        return self.encode_raw_payload(template, payload)

    def _advance(self, n: int) -> None:
        self._mav.seq = (self._mav.seq + 1) % 256
        self._mav.total_packets_sent += 1
        self._mav.total_bytes_sent += n
        self._tx_messages += 1
        self._tx_bytes += n

    # -- decode -----------------------------------------------------------------------------
    def decode(
        self, data: bytes, *, datagram: bool = True, wanted: Container[int] | None = None
    ) -> list[MavMessage]:
        """Every complete, valid message in ``data``. Never raises on malformed input.

        With ``wanted`` (datagrams only, and only while no partial frame is buffered), whole
        frames whose message id is not in it are skipped without being parsed (the module
        docstring)."""
        if wanted is not None and datagram:
            data = self.skip_unread(data, wanted)
            if not data:
                return []
        self._rx_bytes += len(data)
        out: list[MavMessage] = []
        try:
            msgs = self._mav.parse_buffer(data)
        except Exception as exc:  # pymavlink may still raise on pathological input
            self._bad(f"parser error: {exc!r}")
            self._reset_parser()
            msgs = None
        for msg in msgs or ():
            msg_id = msg.get_msgId()
            if msg_id == mavlink2.MAVLINK_MSG_ID_BAD_DATA:
                self._bad(str(getattr(msg, "reason", "bad data")))
                continue
            if msg_id == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
                if not self._fix_unknown_header(msg):
                    self._bad("unknown message with unreadable header")
                    continue
                self._unknown[int(msg.get_msgId())] += 1
            self._rx_messages += 1
            out.append(msg)
        if datagram and self._mav.buf_len() > 0:
            self._bad(f"truncated frame: {self._mav.buf_len()} bytes left at end of datagram")
            self._reset_parser()
        return out

    def skip_unread(self, data: bytes, wanted: Container[int]) -> bytes:
        """One datagram without its whole frames of ids not in ``wanted`` (counted, with their
        bytes in ``rx_bytes``); from the first byte that does not start a whole MAVLink 1/2 frame,
        the rest is kept as it is, for :meth:`decode`. ``data`` as it is while pymavlink holds a
        partial frame (never on datagrams: :meth:`decode` resets it at the end of each)."""
        if self._mav.buf_len() != 0:
            return data
        kept = self._skip_unwanted(data, wanted)
        self._rx_bytes += len(data) - len(kept)
        return kept

    def _skip_unwanted(self, data: bytes, wanted: Container[int]) -> bytes:
        n = len(data)
        i = 0
        keep: list[bytes] | None = None  # built only once a frame is skipped
        start = 0  # first byte not yet copied to keep
        skipped = self._skipped
        while i < n:
            marker = data[i]
            if marker == _V2_MARKER:
                if i + _V2_HEADER_LEN > n:
                    break
                incompat = data[i + 2]
                if incompat & ~_IFLAG_SIGNED & 0xFF:
                    break  # an incompatibility flag this dialect does not know: pymavlink decides
                end = i + _V2_HEADER_LEN + data[i + 1] + 2 + (_SIGNATURE_LEN if incompat & _IFLAG_SIGNED else 0)
                msg_id = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            elif marker == _V1_MARKER:
                if i + _V1_HEADER_LEN > n:
                    break
                end = i + _V1_HEADER_LEN + data[i + 1] + 2
                msg_id = data[i + 5]
            else:
                break
            if end > n:
                break  # truncated: pymavlink counts it
            if msg_id not in wanted:
                skipped[msg_id] += 1
                if keep is None:
                    keep = []
                if start < i:
                    keep.append(data[start:i])
                start = end
            i = end
        if keep is None:
            return data
        if start < n:
            keep.append(data[start:])
        return b"".join(keep)

    def _bad(self, reason: str) -> None:
        self._rx_bad += 1
        self._last_bad_reason = reason
        _log.debug("MAVLink rx error: %s", reason)

    def _reset_parser(self) -> None:
        mav = self._mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    @staticmethod
    def _fix_unknown_header(msg: MavMessage) -> bool:
        buf = bytes(msg.get_msgbuf())
        if len(buf) >= _V2_HEADER_LEN and buf[0] == _V2_MARKER:
            mlen, incompat, compat, seq, sysid, compid = buf[1], buf[2], buf[3], buf[4], buf[5], buf[6]
            msg_id = buf[7] | (buf[8] << 8) | (buf[9] << 16)
        elif len(buf) >= _V1_HEADER_LEN and buf[0] == _V1_MARKER:
            mlen, seq, sysid, compid, msg_id = buf[1], buf[2], buf[3], buf[4], buf[5]
            incompat = compat = 0
        else:
            return False
        msg._header = mavlink2.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)
        return True


def message_id(msg: MavMessage) -> int:
    """The message id (the real one also for ``UNKNOWN_<id>`` messages decoded by this codec)."""
    return int(msg.get_header().msgId)


# -- PX4 bytewise parameter encoding -----------------------------------------------------------
_INT_FORMATS: dict[int, str] = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink2.MAV_PARAM_TYPE_INT32: "<i",
}


def param_id_bytes(name: str) -> bytes:
    try:
        raw = name.encode("ascii")
    except UnicodeEncodeError as exc:
        raise ValueError(f"parameter name must be ASCII, got {name!r}") from exc
    if not 1 <= len(raw) <= 16:
        raise ValueError(f"parameter name must be 1..16 characters, got {name!r}")
    return raw


def is_integer_param_type(param_type: int) -> bool:
    return param_type in _INT_FORMATS


def encode_param_value(value: float | int, param_type: int) -> bytes:
    """The 4 wire bytes of ``param_value`` for ``param_type`` in PX4's bytewise encoding."""
    if param_type == mavlink2.MAV_PARAM_TYPE_REAL32:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError(f"REAL32 parameter value must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"REAL32 parameter value must be finite, got {value!r}")
        return struct.pack("<f", float(value))
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {param_type} (PX4 uses INT32=6 and REAL32=9)")
    if isinstance(value, bool) or not (isinstance(value, int) or float(value).is_integer()):
        raise TypeError(f"integer parameter value must be an int, got {value!r}")
    try:
        raw = struct.pack(fmt, int(value))
    except struct.error as exc:
        raise ValueError(f"value {value!r} out of range for MAV_PARAM_TYPE {param_type}") from exc
    return raw.ljust(4, b"\x00")


def decode_param_value(raw: bytes, param_type: int) -> float | int:
    """Inverse of :func:`encode_param_value` on the 4 wire bytes."""
    if len(raw) != 4:
        raise ValueError(f"param_value must be 4 bytes, got {len(raw)}")
    if param_type == mavlink2.MAV_PARAM_TYPE_REAL32:
        return float(struct.unpack("<f", raw)[0])
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        # Unknown type: report the float PX4 would show.
        return float(struct.unpack("<f", raw)[0])
    size = struct.calcsize(fmt)
    return int(struct.unpack(fmt, raw[:size])[0])


def param_value_bytes(msg: MavMessage) -> bytes:
    """The exact 4 ``param_value`` bytes of a decoded PARAM_VALUE.

    Read from the frame itself, because converting a float32 NaN to a Python float can change
    its bits (signalling NaNs are quietened), which would corrupt INT32 values in that range.
    """
    buf = bytes(msg.get_msgbuf())
    if len(buf) >= _V2_HEADER_LEN and buf[0] == _V2_MARKER:
        payload = buf[_V2_HEADER_LEN : _V2_HEADER_LEN + buf[1]]
    elif len(buf) >= _V1_HEADER_LEN and buf[0] == _V1_MARKER:
        payload = buf[_V1_HEADER_LEN : _V1_HEADER_LEN + buf[1]]
    else:
        return struct.pack("<f", float(msg.param_value))
    # param_value is the first field of PARAM_VALUE; MAVLink 2 trims trailing zero bytes.
    return payload[:4].ljust(4, b"\x00")
