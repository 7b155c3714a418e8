"""Per-vehicle MAVLink endpoints on the PX4 SITL ports (docs/px4.md).

Vehicle i (sysid i+1, compid 1) has two UDP links, like ``px4-rc.mavlink``:

- **onboard** (API/offboard, mavlink mode Onboard): bound on 14580+i, sending to 127.0.0.1:14540+i
  (14549 for every i > 9, as PX4 does);
- **GCS** (mode Normal): bound on 18570+i, sending to 127.0.0.1:14550 for every vehicle.

All ports shift by ``port_offset``. A link replies to the address it last heard a valid MAVLink frame
from. Both links forward to each other what is not addressed to exactly this vehicle (PX4 ``-f``).

Receive path: per datagram, a fresh parse (a truncated or corrupt frame never poisons the next
datagram), robust parsing (bad prefix / CRC / length become counted bad data), MAVLink 2 signing when
a key is set (unsigned frames rejected except HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION;
replayed or stale timestamps rejected per (link id, sysid, compid) stream, shared by both links),
then the dispatch table. Nothing a peer sends can raise out of ``datagram_received``.

Commands follow PX4's addressing (target_system == sysid and target_component in {1, 0}, except
REQUEST_AUTOPILOT_CAPABILITIES which also accepts target_system 0; anything else gets no ACK) and
ACK results; the ACK's target is the sender's ids. DO_SET_MODE is ACKed twice, as PX4 v1.16 does.

Output is bounded whatever the input rate: PARAM_REQUEST_LIST is paced (a new one restarts it),
STATUSTEXT goes through a short queue at <= 20 Hz per link, replies are at most two per request.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hashlib
import logging
import math
import random
import socket
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub import streams
from sitl_stub.commander import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    Setpoint,
)
from sitl_stub.ftp import FtpServer, VirtualFs
from sitl_stub.rootfs import (
    GENERAL_URI,
    ComponentInformationMessage,
    ComponentMetadataMessage,
    component_general,
    px4_sitl_rootfs,
)

if TYPE_CHECKING:
    from sitl_stub.commander import Commander
    from sitl_stub.params import ParamStore
    from sitl_stub.world import Frames
    from swarmgcs.scenario.fleet import Fleet

__all__ = [
    "ALWAYS_ACCEPTED_UNSIGNED",
    "EndpointHub",
    "LinkFaultSpec",
    "LinkKind",
    "LinkStats",
    "PortPlan",
    "VehicleEndpoint",
    "signing_timestamp_now",
]

log = logging.getLogger("sitl_stub.endpoint")

COMPID = 1
# PX4 accepts these unsigned even when signing is active (docs/en/mavlink/message_signing.md).
ALWAYS_ACCEPTED_UNSIGNED = frozenset({
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink2.MAVLINK_MSG_ID_COLLISION,
})
_SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01
_HEADER_LEN_V1 = 6

# type_mask bits of SET_POSITION_TARGET_*
_M_X, _M_Y, _M_Z, _M_VX, _M_VY, _M_VZ, _M_AX, _M_AY, _M_AZ = 1, 2, 4, 8, 16, 32, 64, 128, 256
_M_FORCE, _M_YAW, _M_YAW_RATE = 512, 1024, 2048
_M_POS, _M_VEL, _M_ACC = _M_X | _M_Y | _M_Z, _M_VX | _M_VY | _M_VZ, _M_AX | _M_AY | _M_AZ
_USED_BITS = (_M_X, _M_Y, _M_Z, _M_VX, _M_VY, _M_VZ, _M_AX, _M_AY, _M_AZ, _M_YAW, _M_YAW_RATE)

_DO_SET_MODE_SECOND_ACK_S = 0.005  # wall seconds between PX4 v1.16's two DO_SET_MODE ACKs
_STATUSTEXT_INTERVAL_S = 0.05  # 20 Hz
_STATUSTEXT_QUEUE = 8
_PARAMS_PER_TICK = 4
_HASH_PARAM = "_HASH_CHECK"
_MAV_PARAM_TYPE_UINT32 = 5
_FTP_BURST_PER_TICK = 8  # burst-read packets per world tick and link (2000/s at 250 Hz)


try:  # pymavlink's own CRC uses fastcrc when it is installed; so do we
    from fastcrc import crc16 as _fastcrc16

    _mcrf4xx: Callable[[bytes, int], int] | None = _fastcrc16.mcrf4xx
except ImportError:  # pragma: no cover - pymavlink depends on fastcrc
    _mcrf4xx = None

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
    assert _mcrf4xx is not None
    crc = _mcrf4xx(hdr[1:] + p + bytes((crc_extra,)), 0xFFFF)
    return hdr + p + _CRC.pack(crc)


# SET_POSITION_TARGET_LOCAL_NED on the wire: the hot inbound message, decoded without the generic parser.
_SPT_ID = mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_SPT_CRC_EXTRA = mavlink2.MAVLink_set_position_target_local_ned_message.crc_extra
_SPT_PAYLOAD = struct.Struct("<I11fHBBB")
# Where target_system sits in a MAVLink 2 datagram (10-byte header + payload offset) for the two
# messages a ground station streams to every vehicle. MAVSDK's UDP connection sends every message
# to every remote it knows, so on PX4's shared port 14549 each of 91 vehicles receives the
# setpoints and commands of all 91 (~400 000 datagrams/s at 50 Hz): one PX4 process per vehicle
# reads and ignores them; the stub, one process for all, drops them on the raw bytes.
_TARGET_AT = {_SPT_ID: 10 + 50, mavlink2.MAVLINK_MSG_ID_COMMAND_LONG: 10 + 30}


def signing_timestamp_now() -> int:
    """MAVLink 2 signing timestamp: 10 µs units since 2015-01-01 (wall clock)."""
    return int((time.time() - _SIGNING_EPOCH_UNIX_S) * 100_000)


class LinkKind(IntEnum):
    ONBOARD = 0
    GCS = 1


@dataclass(frozen=True, slots=True)
class PortPlan:
    """PX4 SITL port scheme, shifted by ``offset``."""

    offset: int = 0
    host: str = "127.0.0.1"

    def onboard_local(self, i: int) -> int:
        return 14580 + self.offset + i

    def onboard_remote(self, i: int) -> int:
        return 14540 + self.offset + min(i, 9)

    def gcs_local(self, i: int) -> int:
        return 18570 + self.offset + i

    def gcs_remote(self, i: int) -> int:
        return 14550 + self.offset


@dataclass(frozen=True, slots=True)
class LinkFaultSpec:
    """Link faults of one vehicle (both links, both directions); times in sim seconds since boot."""

    loss_pct: float = 0.0
    delay_s: float = 0.0
    outages_s: tuple[tuple[float, float], ...] = ()

    @property
    def active(self) -> bool:
        return self.loss_pct > 0 or self.delay_s > 0 or bool(self.outages_s)


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_msgs: int = 0
    rx_bad: int = 0
    rx_unsigned_rejected: int = 0
    rx_fault_dropped: int = 0
    tx_msgs: int = 0
    tx_fault_dropped: int = 0
    tx_errors: int = 0
    forwarded: int = 0
    rx_not_for_us: int = 0  # streamed to another vehicle (nothing to forward it to): dropped unparsed
    statustext_dropped: int = 0
    counts_rx: collections.Counter[str] = field(default_factory=collections.Counter)


class _Faults:
    def __init__(self, spec: LinkFaultSpec, seed: int) -> None:
        self.spec = spec
        self._rng = random.Random(seed)

    def blocked(self, t_s: float) -> bool:
        s = self.spec
        for t0, t1 in s.outages_s:
            if t0 <= t_s < t1:
                return True
        return s.loss_pct > 0 and self._rng.random() * 100.0 < s.loss_pct


_READ_BATCH = 256
"""Datagrams read per readiness callback. asyncio's datagram transport reads one per event-loop
iteration: while the world catches up (one loop iteration per ``max_batch_wall_s``) that is ~100
datagrams/s per link, fewer than a ground station streams setpoints at speed 2 or more, so the
kernel queue filled (~170 datagrams, seconds of setpoint latency, commands ACKed late or dropped).
PX4's receiver thread, like this, reads everything that is queued."""


class _Link:
    """One UDP link of one vehicle (a non-blocking socket read by ``loop.add_reader``)."""

    def __init__(self, vehicle: VehicleEndpoint, kind: LinkKind, local_port: int,
                 default_remote: tuple[str, int], signing_key: bytes | None) -> None:
        self.vehicle = vehicle
        self.kind = kind
        self.local_port = local_port
        self.remote = default_remote
        self.sock: socket.socket | None = None
        self.stats = LinkStats()
        mav = mavlink2.MAVLink(None, vehicle.sysid, COMPID)
        mav.robust_parsing = True
        if signing_key is not None:
            mav.signing.secret_key = signing_key
            mav.signing.link_id = int(kind)
            mav.signing.timestamp = signing_timestamp_now()
            mav.signing.sign_outgoing = True
            mav.signing.allow_unsigned_callback = _allow_unsigned
        self.mav = mav
        self._text_queue: collections.deque[mavlink2.MAVLink_statustext_message] = collections.deque(
            maxlen=_STATUSTEXT_QUEUE)
        self._text_next_t = 0.0
        self.param_cursor: int | None = None
        self.ftp: FtpServer | None = None  # PX4's MavlinkFTP of this link, made on the first request

    # -- input
    def read_ready(self) -> None:
        """Everything queued on the socket (up to _READ_BATCH datagrams), in order."""
        sock = self.sock
        if sock is None:
            return
        recvfrom = sock.recvfrom
        for _ in range(_READ_BATCH):
            try:
                data, addr = recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ECONNREFUSED reported for an earlier send (nobody listening): harmless
                self.stats.tx_errors += 1
                return
            self.datagram_received(data, addr)

    def datagram_received(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        try:
            self.stats.rx_datagrams += 1
            hub = self.vehicle.hub
            faults = self.vehicle.faults
            if faults is not None:
                if faults.blocked(hub.t_s):
                    self.stats.rx_fault_dropped += 1
                    return
                if faults.spec.delay_s > 0:
                    hub.loop.call_later(faults.spec.delay_s / hub.speed, self._receive, data, addr)
                    return
            self._receive(data, addr)
        except Exception:  # a peer must never be able to break the endpoint
            log.exception("vehicle %d %s link: error handling a datagram", self.vehicle.index, self.kind.name)

    def _fast_setpoint(self, data: bytes) -> mavlink2.MAVLink_message | None:
        """A datagram that is exactly one CRC-valid SET_POSITION_TARGET_LOCAL_NED (unsigned on a link
        without a key; on a signed link, signed with its key and not a replay), decoded directly.
        Anything else (None) goes through pymavlink, which refuses and counts what does not pass."""
        n = len(data)
        if n < 13 or data[0] != 253:
            return None
        length, flags = data[1], data[2]
        key = self.mav.signing.secret_key
        if n != length + (12 if key is None else 25) or flags != (0 if key is None else mavlink2.MAVLINK_IFLAG_SIGNED):
            return None
        if (data[7] | (data[8] << 8) | (data[9] << 16)) != _SPT_ID or _mcrf4xx is None:
            return None
        end = 10 + length
        if _mcrf4xx(data[1:end] + bytes((_SPT_CRC_EXTRA,)), 0xFFFF) != (data[end] | (data[end + 1] << 8)):
            return None
        if key is not None and not self._fast_signature_ok(data, key):
            return None
        payload = data[10:end]
        if len(payload) < 53:
            payload = payload + bytes(53 - len(payload))
        (tb, x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate, tm, ts, tc, frame) = _SPT_PAYLOAD.unpack(payload[:53])
        m = mavlink2.MAVLink_set_position_target_local_ned_message(
            tb, ts, tc, frame, tm, x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate)
        m._msgbuf = bytearray(data)
        m._header = mavlink2.MAVLink_header(_SPT_ID, flags, data[3], length, data[4], data[5], data[6])
        m._signed = key is not None
        return m

    def _fast_signature_ok(self, data: bytes, key: bytes) -> bool:
        """pymavlink's signature check (MAVLink 2 signing): the signature, then the stream's timestamp."""
        if hashlib.sha256(key + data[:-6]).digest()[:6] != data[-6:]:
            return False
        signing = self.mav.signing
        ts = int.from_bytes(data[-12:-6], "little")
        stream = (data[-13], data[5], data[6])  # (link id, sysid, compid)
        last = signing.stream_timestamps.get(stream)
        if (ts <= last) if last is not None else (ts + 6_000_000 < signing.timestamp):
            return False  # a replay, or a new stream more than a minute old
        signing.stream_timestamps[stream] = ts
        signing.timestamp = max(signing.timestamp, ts)
        return True

    def _not_for_us(self, data: bytes) -> bool:
        """A setpoint or command addressed to another vehicle, on a vehicle with one link (so nothing
        to forward it to): PX4 would parse it and ignore it; the outcome is the same unparsed."""
        if len(data) < 61 or data[0] != 253 or len(self.vehicle.links) != 1:
            return False
        at = _TARGET_AT.get(data[7] | (data[8] << 8) | (data[9] << 16))
        if at is None or data[1] <= at - 10:  # a truncated payload ends in zeros: target 0, broadcast
            return False
        ts = data[at]
        return ts not in (0, self.vehicle.sysid)

    def _receive(self, data: bytes, addr: tuple[str | int, ...]) -> None:
        try:
            if self._not_for_us(data):
                self.stats.rx_not_for_us += 1
                return
            fast = self._fast_setpoint(data)
            if fast is not None:
                self.stats.rx_msgs += 1
                self.vehicle.handle(fast, self)
                if len(addr) >= 2:
                    self.remote = (str(addr[0]), int(addr[1]))
                return
            msgs = self._parse(data)
            good = False
            for m in msgs:
                if isinstance(m, mavlink2.MAVLink_bad_data):
                    self.stats.rx_bad += 1
                    if m.reason == "Invalid signature":
                        self.stats.rx_unsigned_rejected += 1
                    continue
                if isinstance(m, mavlink2.MAVLink_unknown):
                    # pymavlink returns ids it has no definition for without checking the CRC, so random
                    # bytes become "unknown" messages: drop them (never forwarded, no address learning)
                    self.stats.rx_bad += 1
                    continue
                good = True
                self.stats.rx_msgs += 1
                self.vehicle.handle(m, self)
            if good and len(addr) >= 2:
                self.remote = (str(addr[0]), int(addr[1]))
        except Exception:
            log.exception("vehicle %d %s link: error handling a message", self.vehicle.index, self.kind.name)

    def _parse(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = _HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        out = mav.parse_buffer(data) or []
        # A frame cut at the end of the datagram stays in the parser: count it and drop it.
        if mav.buf_len() > 0:
            self.stats.rx_bad += 1
        mav.buf = bytearray()
        mav.buf_index = 0
        return out

    # -- output
    def send(self, msg: mavlink2.MAVLink_message) -> None:
        mav = self.mav
        if mav.signing.sign_outgoing:
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp_now())
            buf = msg.pack(mav)
        elif _mcrf4xx is not None:
            buf = encode_v2(mav, msg)
        else:  # pragma: no cover
            buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        if self.vehicle.faults is None and self.sock is not None:  # the common case, inlined
            try:
                self.sock.sendto(buf, self.remote)
                self.stats.tx_msgs += 1
            except OSError:
                self.stats.tx_errors += 1
            return
        self.send_raw(buf)

    def send_raw(self, buf: bytes) -> None:
        if self.sock is None:
            return
        hub = self.vehicle.hub
        faults = self.vehicle.faults
        if faults is not None:
            if faults.blocked(hub.t_s):
                self.stats.tx_fault_dropped += 1
                return
            if faults.spec.delay_s > 0:
                hub.loop.call_later(faults.spec.delay_s / hub.speed, self._sendto, buf)
                return
        self._sendto(buf)

    def _sendto(self, buf: bytes) -> None:
        # straight to the non-blocking socket (the transport's write path costs more than the syscall);
        # a full send buffer drops the datagram, as a UDP link would
        sock = self.sock
        if sock is None:
            return
        try:
            sock.sendto(buf, self.remote)
            self.stats.tx_msgs += 1
        except OSError:  # EAGAIN, or ECONNREFUSED reported for an earlier datagram (nobody listening)
            self.stats.tx_errors += 1

    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (chunked like MAVLink 2 when longer than 50 bytes)."""
        raw = text.encode("utf-8", "replace")
        if any(m.text == raw[:50] and m.chunk_seq == 0 for m in self._text_queue):
            self.stats.statustext_dropped += 1  # the same text is already waiting: no flood of copies
            return
        if len(raw) <= 50:
            chunks = [raw]
            text_id = 0
        else:
            chunks = [raw[k:k + 50] for k in range(0, len(raw), 50)]
            self.vehicle.text_id = (self.vehicle.text_id % 65535) + 1
            text_id = self.vehicle.text_id
        for seq, chunk in enumerate(chunks):
            if len(self._text_queue) == self._text_queue.maxlen:
                self.stats.statustext_dropped += 1
            self._text_queue.append(mavlink2.MAVLink_statustext_message(severity, chunk, text_id, seq))
        self.vehicle.hub.text_links.add(self)

    def flush_text(self, now_wall: float) -> bool:
        """Send the next queued STATUSTEXT if its 20 Hz slot has come; False once the queue is empty."""
        if self._text_queue and now_wall >= self._text_next_t:
            self.send(self._text_queue.popleft())
            self._text_next_t = now_wall + _STATUSTEXT_INTERVAL_S
        return bool(self._text_queue)


def _allow_unsigned(mav: mavlink2.MAVLink, msg_id: int) -> bool:
    return msg_id in ALWAYS_ACCEPTED_UNSIGNED


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in values)


class VehicleEndpoint:
    """MAVLink side of one vehicle: its two links, message handlers, parameter protocol."""

    def __init__(self, hub: EndpointHub, index: int, commander: Commander, params: ParamStore,
                 faults: LinkFaultSpec | None, signing_key: bytes | None, seed: int) -> None:
        self.hub = hub
        self.index = index
        self.sysid = index + 1
        self.commander = commander
        self.params = params
        self.faults = _Faults(faults, seed) if faults is not None and faults.active else None
        self.signing_key = signing_key
        self.text_id = 0
        plan = hub.ports
        self.links: dict[LinkKind, _Link] = {
            LinkKind.ONBOARD: _Link(self, LinkKind.ONBOARD, plan.onboard_local(index),
                                    (plan.host, plan.onboard_remote(index)), signing_key),
        }
        if hub.gcs_link:
            self.links[LinkKind.GCS] = _Link(self, LinkKind.GCS, plan.gcs_local(index),
                                             (plan.host, plan.gcs_remote(index)), signing_key)
        if len(self.links) == 2:  # signing stream timestamps are shared by all links (replay protection)
            self.links[LinkKind.GCS].mav.signing.stream_timestamps = (
                self.links[LinkKind.ONBOARD].mav.signing.stream_timestamps)
        self._handlers: dict[int, Callable[[mavlink2.MAVLink_message, _Link], None]] = {
            mavlink2.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mavlink2.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_set_position_target_local_ned,
            mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_set_position_target_global_int,
            mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            mavlink2.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            mavlink2.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            mavlink2.MAVLINK_MSG_ID_PING: self._on_ping,
            mavlink2.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mavlink2.MAVLINK_MSG_ID_SETUP_SIGNING: self._on_setup_signing,
            mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            mavlink2.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_ftp,
        }
        self._attitude_target_warned = False
        self.ftp_fs: VirtualFs | None = None  # made on the first FTP request (sitl_stub.rootfs)

    # -- lifecycle
    async def open(self) -> None:
        loop = self.hub.loop
        for link in self.links.values():
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
                sock.bind(("0.0.0.0", link.local_port))
                sock.setblocking(False)
            except OSError as err:
                sock.close()
                raise OSError(err.errno, f"vehicle {self.index} {link.kind.name.lower()} link: cannot bind UDP "
                                         f"{link.local_port}: {err.strerror}") from None
            link.sock = sock
            loop.add_reader(sock.fileno(), link.read_ready)

    def close(self) -> None:
        for link in self.links.values():
            sock, link.sock = link.sock, None
            if sock is not None:
                with contextlib.suppress(Exception):  # the loop may already be closed
                    self.hub.loop.remove_reader(sock.fileno())
                sock.close()

    # -- text
    def statustext(self, severity: int, text: str) -> None:
        """PX4's mavlink_log goes out on every link."""
        for link in self.links.values():
            link.statustext(severity, text)

    # -- dispatch
    def handle(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        mid = msg.get_msgId()
        link.stats.counts_rx[msg.get_type()] += 1
        handler = self._handlers.get(mid)
        if handler is not None:
            handler(msg, link)
        self._forward(msg, link)

    def _forward(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts == self.sysid and tc == COMPID:
            return
        for other in self.links.values():
            if other is not link:
                other.stats.forwarded += 1
                other.send_raw(bytes(msg.get_msgbuf()))

    # -- commands
    def _target_ok(self, command: int, ts: int, tc: int) -> bool:
        if command in (520, 519):  # REQUEST_AUTOPILOT_CAPABILITIES, REQUEST_PROTOCOL_VERSION
            return ts in (0, self.sysid)
        return ts == self.sysid and tc in (COMPID, 0)

    def _on_command_long(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, link, msg.command, p, -1)

    def _on_command_int(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z)
        self._command(msg, link, msg.command, p, msg.frame)

    def ack(self, link: _Link, command: int, result: int, sysid: int, compid: int) -> None:
        link.send(mavlink2.MAVLink_command_ack_message(command, result, 0, 0, sysid, compid))

    def _command(self, msg: mavlink2.MAVLink_message, link: _Link, command: int, p: tuple[float, ...],
                 frame: int) -> None:
        if not self._target_ok(command, msg.target_system, msg.target_component):
            return
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if src_sys == self.sysid and src_comp == COMPID:
            return  # PX4: ignoring CMD with same SYS/COMP ID
        if command == 511:
            result = self._set_message_interval(link, p)
        elif command == 510:
            result = self._get_message_interval(link, p)
        elif command == 512:
            result = self._request_message(link, p[0])
        elif command == 520:
            result = self._request_message(link, 148.0) if p[0] == 1.0 or math.isnan(p[0]) else (
                MAV_RESULT_ACCEPTED)
        elif command == 410:  # GET_HOME_POSITION
            self._request_message(link, 242.0)
            result = MAV_RESULT_ACCEPTED
        else:
            result = self.commander.handle_command(command, p, frame=frame)
        self.ack(link, command, result, src_sys, src_comp)
        if command == 176:
            self.hub.loop.call_later(_DO_SET_MODE_SECOND_ACK_S, self.ack, link, command, result, src_sys, src_comp)

    def _stream_index(self, msg_id_f: float) -> int | None:
        if not math.isfinite(msg_id_f):
            return None
        return streams.STREAM_INDEX.get(round(msg_id_f))

    def _set_message_interval(self, link: _Link, p: tuple[float, ...]) -> int:
        k = self._stream_index(p[0])
        if k is None or k == 0 or not math.isfinite(p[1]):
            return MAV_RESULT_FAILED
        if any(math.isfinite(v) and v != 0 for v in (p[2], p[3], p[6])):
            return MAV_RESULT_FAILED
        interval_us = p[1]
        sched = self.hub.schedules[link.kind]
        sched.set_interval(self.index, k, -1.0 if interval_us < 0 else interval_us / 1e6, self.hub.t_s)
        return MAV_RESULT_ACCEPTED

    def _get_message_interval(self, link: _Link, p: tuple[float, ...]) -> int:
        k = self._stream_index(p[0])
        if k is None:
            interval = 0  # not available
            msg_id = round(p[0]) if math.isfinite(p[0]) else 0
        else:
            interval = self.hub.schedules[link.kind].interval_us(self.index, k)
            msg_id = streams.STREAMS[k].msg_id
        link.send(mavlink2.MAVLink_message_interval_message(msg_id & 0xFFFF, interval))
        return MAV_RESULT_ACCEPTED

    def _request_message(self, link: _Link, msg_id_f: float) -> int:
        if not math.isfinite(msg_id_f):
            return MAV_RESULT_DENIED
        msg_id = round(msg_id_f)
        if msg_id in (ComponentMetadataMessage.id, ComponentInformationMessage.id):
            # PX4's streams/COMPONENT_METADATA.hpp and COMPONENT_INFORMATION.hpp: the same uri and CRC
            cls = ComponentMetadataMessage if msg_id == ComponentMetadataMessage.id else ComponentInformationMessage
            link.send(cls(int(self.hub.t_s * 1000) & 0xFFFFFFFF, component_general()[1], GENERAL_URI.encode()))
            return MAV_RESULT_ACCEPTED
        m = streams.build_message(msg_id, self.hub.snapshot(), self.index, self.sysid)
        if m is None:
            return MAV_RESULT_DENIED
        link.send(m)
        return MAV_RESULT_ACCEPTED

    def _on_set_mode(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        """Legacy SET_MODE: PX4 turns it into DO_SET_MODE (and ACKs command 176)."""
        if msg.target_system != self.sysid:
            return
        cm = int(msg.custom_mode)
        p = (float(msg.base_mode), float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF), 0.0, 0.0, 0.0, 0.0)
        result = self.commander.handle_command(176, p)
        self.ack(link, 176, result, msg.get_srcSystem(), msg.get_srcComponent())

    # -- offboard setpoints
    def _reject_setpoint(self, text: str) -> None:
        self.hub.stats_setpoints_rejected += 1
        self.statustext(2, text)

    def _on_set_position_target_local_ned(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if self.params.get_int("MAV_FWDEXTSP") != 1:
            return
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, COMPID):
            return
        frame = msg.coordinate_frame
        name = "SET_POSITION_TARGET_LOCAL_NED"
        if frame not in (1, 8):
            self._reject_setpoint(f"{name} frame {frame} unsupported")
            return
        tm = int(msg.type_mask)
        pos = [math.nan if tm & b else v for b, v in ((_M_X, msg.x), (_M_Y, msg.y), (_M_Z, msg.z))]
        vel = [math.nan if tm & b else v for b, v in ((_M_VX, msg.vx), (_M_VY, msg.vy), (_M_VZ, msg.vz))]
        acc = [math.nan if tm & b else v for b, v in ((_M_AX, msg.afx), (_M_AY, msg.afy), (_M_AZ, msg.afz))]
        yaw = math.nan if tm & _M_YAW else msg.yaw
        yaw_rate = math.nan if tm & _M_YAW_RATE else msg.yaw_rate
        self._offboard(name, frame, tm, pos, vel, acc, yaw, yaw_rate)

    def _on_set_position_target_global_int(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if self.params.get_int("MAV_FWDEXTSP") != 1:
            return
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, COMPID):
            return
        frame = msg.coordinate_frame
        name = "SET_POSITION_TARGET_GLOBAL_INT"
        if frame not in (5, 6, 11):
            self._reject_setpoint(f"{name} frame {frame} unsupported")
            return
        c = self.commander
        if frame in (6, 11) and not c.ready:
            return  # relative altitude with no valid home: silently dropped (PX4)
        tm = int(msg.type_mask)
        pos = [math.nan, math.nan, math.nan]
        if (tm & (_M_X | _M_Y | _M_Z)) != (_M_X | _M_Y | _M_Z):
            alt = float(msg.alt)
            if tm & _M_Z:
                alt = c.home_alt_amsl_m  # placeholder, masked out below
            elif not math.isfinite(alt):
                self._reject_setpoint(f"{name} invalid: non-finite")
                return
            elif frame in (6, 11):
                alt += c.home_alt_amsl_m
            w = self.hub.frames.geodetic_to_world(msg.lat_int / 1e7, msg.lon_int / 1e7, alt)
            local = self.hub.frames.world_to_local_point(self.index, (float(w[0]), float(w[1]), float(w[2])))
            pos = [math.nan if tm & b else v for b, v in zip((_M_X, _M_Y, _M_Z), local, strict=True)]
        vel = [math.nan if tm & b else v for b, v in ((_M_VX, msg.vx), (_M_VY, msg.vy), (_M_VZ, msg.vz))]
        acc = [math.nan if tm & b else v for b, v in ((_M_AX, msg.afx), (_M_AY, msg.afy), (_M_AZ, msg.afz))]
        yaw = math.nan if tm & _M_YAW else msg.yaw
        yaw_rate = math.nan if tm & _M_YAW_RATE else msg.yaw_rate
        self._offboard(name, 1, tm, pos, vel, acc, yaw, yaw_rate)

    def _offboard(self, name: str, frame: int, tm: int, pos: list[float], vel: list[float], acc: list[float],
                  yaw: float, yaw_rate: float) -> None:
        # NaN or inf in a field that the type_mask says is used: rejected (masked fields are NaN already).
        for b, v in zip(_USED_BITS, (*pos, *vel, *acc, yaw, yaw_rate), strict=True):
            if not tm & b and not math.isfinite(v):
                self._reject_setpoint(f"{name} invalid: non-finite")
                return
        has_acc = (tm & _M_ACC) != _M_ACC
        if (tm & _M_FORCE) and has_acc:
            self._reject_setpoint(f"{name} force not supported")
            return
        c = self.commander
        if frame == 8:  # BODY_NED: velocity by yaw, acceleration by full attitude, no position
            snap = self.hub.snapshot()
            e = snap.euler[self.index]
            pos = [math.nan, math.nan, math.nan]
            cy, sy = math.cos(e[2]), math.sin(e[2])
            if not math.isnan(vel[0]) or not math.isnan(vel[1]):
                vx, vy = vel[0], vel[1]
                vel = [cy * vx - sy * vy, sy * vx + cy * vy, vel[2]]
            if has_acc and _finite(acc):
                R = snap.rot[self.index]
                acc = [float(x) for x in R @ acc]
            if not math.isnan(yaw):
                yaw = math.remainder(yaw + e[2], 2 * math.pi)
        if (tm & _M_POS == _M_POS or frame == 8) and tm & _M_VEL == _M_VEL and not has_acc:
            self._reject_setpoint(f"{name} invalid: all ignored")
            return
        fr = self.hub.frames
        i = self.index
        sp = Setpoint(
            fr.local_to_world_point(i, (pos[0], pos[1], pos[2])),
            fr.local_to_world_vec(i, (vel[0], vel[1], vel[2])),
            fr.local_to_world_vec(i, (acc[0], acc[1], acc[2])),
            yaw, yaw_rate, tm, frame,
        )
        self.hub.stats_setpoints_accepted += 1
        c.on_offboard_setpoint(sp)

    def _on_set_attitude_target(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if msg.target_system not in (0, self.sysid):
            return
        if not self._attitude_target_warned:
            self._attitude_target_warned = True
            self.statustext(4, "SET_ATTITUDE_TARGET is not supported by sitl_stub")

    # -- parameters
    def _param_target_ok(self, msg: mavlink2.MAVLink_message) -> bool:
        return bool(msg.target_system == self.sysid and msg.target_component in (COMPID, 0))

    def _param_value(self, name: str) -> mavlink2.MAVLink_message:
        value, ptype = self.params.wire_value(name)
        return mavlink2.MAVLink_param_value_message(name.encode(), value, ptype, self.params.count,
                                                    self.params.index(name))

    def _hash_value(self) -> mavlink2.MAVLink_message:
        """PX4's ``_HASH_CHECK`` PARAM_VALUE: UINT32 hash, index -1 (65535 on the wire)."""
        h = self.params.hash_check()
        value = struct.unpack("<f", struct.pack("<I", h))[0]
        return mavlink2.MAVLink_param_value_message(_HASH_PARAM.encode(), value, _MAV_PARAM_TYPE_UINT32,
                                                    self.params.count, 65535)

    def _on_param_request_list(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if self._param_target_ok(msg):
            # PX4: the hash first, so that a ground station can use its cache; a restart skips it
            link.param_cursor = -1 if link.param_cursor is None else 0
            self.hub.param_senders.add((self.index, link.kind))

    def _on_param_request_read(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if not self._param_target_ok(msg):
            return
        name: str | None
        if msg.param_index >= 0:
            name = self.params.name_at(msg.param_index)
        else:
            raw = msg.param_id
            name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")
            if name == _HASH_PARAM:
                link.send(self._hash_value())
                return
            if self.params.spec(name) is None:
                name = None
        if name is not None:
            link.send(self._param_value(name))

    def _on_param_set(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if not self._param_target_ok(msg):
            return
        raw = msg.param_id
        name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")
        if name == _HASH_PARAM:  # the ground station's cache matches: stop the list (MAV_HASH_CHK_EN)
            if self.params.get_int("MAV_HASH_CHK_EN") == 1:
                link.param_cursor = None
            return
        err = self.params.handle_set(name, float(msg.param_value), int(msg.param_type))
        if err is not None:
            self.statustext(3, err)
            return
        # echoed on every link, like PX4's parameter update broadcast
        pv = self._param_value(name)
        for lk in self.links.values():
            lk.send(pv)

    def send_params_step(self, kind: LinkKind) -> bool:
        """Send the next paced PARAM_VALUEs of a PARAM_REQUEST_LIST; False when done."""
        link = self.links[kind]
        cur = link.param_cursor
        if cur is None:
            return False
        if cur == -1:
            link.send(self._hash_value())
            cur = 0
        for _ in range(_PARAMS_PER_TICK):
            name = self.params.name_at(cur)
            if name is None:
                link.param_cursor = None
                return False
            link.send(self._param_value(name))
            cur += 1
        link.param_cursor = cur
        return True

    # -- MAVLink FTP (sitl_stub.ftp)
    def _on_ftp(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, COMPID):
            return
        if link.ftp is None:
            if self.ftp_fs is None:
                self.ftp_fs = px4_sitl_rootfs(self.params)
            link.ftp = FtpServer(self.ftp_fs)
        replies = link.ftp.handle(msg.payload, (msg.get_srcSystem(), msg.get_srcComponent()), self.hub.t_s)
        self._send_ftp(link, replies)
        if link.ftp.streaming or link.ftp.session_open:
            self.hub.ftp_links.add(link)

    @staticmethod
    def _send_ftp(link: _Link, replies: list[tuple[bytes, int, int]]) -> None:
        for payload, ts, tc in replies:
            link.send(mavlink2.MAVLink_file_transfer_protocol_message(0, ts, tc, list(payload)))

    def ftp_step(self, link: _Link) -> bool:
        """Send the burst packets due on ``link``; False once it has no stream and no open session."""
        srv = link.ftp
        if srv is None:
            return False
        self._send_ftp(link, srv.stream(self.hub.t_s, _FTP_BURST_PER_TICK))
        return srv.streaming or srv.session_open

    # -- misc protocol
    def _on_timesync(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if msg.tc1 == 0:
            link.send(mavlink2.MAVLink_timesync_message(int(self.hub.t_s * 1e9), msg.ts1))

    def _on_ping(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(mavlink2.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                    msg.get_srcComponent()))

    def _on_mission_request_list(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        if msg.target_system == self.sysid and msg.target_component in (COMPID, 0):
            link.send(mavlink2.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0), 0))

    def _on_setup_signing(self, msg: mavlink2.MAVLink_message, link: _Link) -> None:
        """SETUP_SIGNING: set (or, all zero, clear) the key on all links; refused while armed."""
        if msg.target_system != self.sysid or self.commander.armed:
            return
        key = bytes(msg.secret_key)
        ts = int(msg.initial_timestamp)
        for lk in self.links.values():
            s = lk.mav.signing
            if not any(key) and ts == 0:
                s.secret_key = None
                s.sign_outgoing = False
                s.allow_unsigned_callback = None
            else:
                s.secret_key = key
                s.sign_outgoing = True
                s.timestamp = max(ts, signing_timestamp_now())
                s.allow_unsigned_callback = _allow_unsigned
                s.link_id = int(lk.kind)
        self.signing_key = key if any(key) else None


class EndpointHub:
    """All vehicle endpoints + the stream schedules; a world tick hook sends what is due."""

    def __init__(self, *, loop: asyncio.AbstractEventLoop, frames: Frames, fleet: Fleet,
                 commanders: list[Commander], params: list[ParamStore], ports: PortPlan, speed: float,
                 signing_key: bytes | Sequence[bytes | None] | None = None,
                 faults: dict[int, LinkFaultSpec] | None = None,
                 gcs_link: bool = True, seed: int = 0) -> None:
        self.loop = loop
        self.frames = frames
        self.fleet = fleet
        self.commanders = commanders
        self.ports = ports
        self.speed = speed
        self.gcs_link = gcs_link
        self.t_s = 0.0
        self.unix_start_s = time.time()
        self.thrust_max_N = float(fleet.airframe.thrust_max_N)
        n = len(commanders)
        self.schedules: dict[LinkKind, streams.StreamSchedule] = {
            LinkKind.ONBOARD: streams.StreamSchedule(n, onboard=True),
            LinkKind.GCS: streams.StreamSchedule(n, onboard=False),
        }
        self.param_senders: set[tuple[int, LinkKind]] = set()
        self.ftp_links: set[_Link] = set()
        self.text_links: set[_Link] = set()
        self.stats_setpoints_accepted = 0
        self.stats_setpoints_rejected = 0
        faults = faults or {}
        keys = [signing_key] * n if signing_key is None or isinstance(signing_key, bytes) else list(signing_key)
        if len(keys) != n:
            raise ValueError(f"{len(keys)} signing keys for {n} vehicles")
        self.vehicles = [
            VehicleEndpoint(self, i, commanders[i], params[i], faults.get(i), keys[i], seed * 7919 + i)
            for i in range(n)
        ]
        self._snap: streams.Snapshot | None = None
        self._snap_t = -1.0

    async def open(self) -> None:
        for v in self.vehicles:
            await v.open()

    def close(self) -> None:
        for v in self.vehicles:
            v.close()

    def snapshot(self) -> streams.Snapshot:
        if self._snap is None or self._snap_t != self.t_s:
            self._snap = streams.Snapshot(self.fleet, self.frames, self.commanders, self.t_s, self.unix_start_s,
                                          self.thrust_max_N)
            self._snap_t = self.t_s
        return self._snap

    def on_tick(self, t_s: float, dt_s: float, tick: int) -> None:
        """World hook: send every stream message that is due, paced params and queued texts."""
        self.t_s = t_s
        snap: streams.Snapshot | None = None
        builders = streams.BUILDERS
        vehicles = self.vehicles
        for kind, sched in self.schedules.items():
            if kind is LinkKind.GCS and not self.gcs_link:
                continue
            vi, si = sched.due(t_s)
            if vi.size == 0:
                continue
            if snap is None:
                snap = self.snapshot()
            for i, k in zip(vi.tolist(), si.tolist(), strict=True):
                m = builders[k](snap, i)
                if m is not None:
                    vehicles[i].links[kind].send(m)
        if self.param_senders:
            for i, kind in list(self.param_senders):
                if not vehicles[i].send_params_step(kind):
                    self.param_senders.discard((i, kind))
        if self.ftp_links:
            for link in list(self.ftp_links):
                if not link.vehicle.ftp_step(link):
                    self.ftp_links.discard(link)
        if self.text_links:
            now = time.monotonic()
            for link in list(self.text_links):
                if not link.flush_text(now):
                    self.text_links.discard(link)
