"""One UDP link of one vehicle: sockets, the receive path, the send path, link faults, STATUSTEXT pacing.

Owns the PX4 SITL port plan (``PortPlan``), the link kinds, the per-link counters (``LinkStats``) and
the fault model (loss, delay, outages in sim time). Receive path, per datagram: a fresh parse (a
truncated or corrupt frame never poisons the next datagram), robust parsing (bad prefix / CRC /
length become counted bad data), MAVLink 2 signing when a key is set (unsigned frames rejected
except ``wire.ALWAYS_ACCEPTED_UNSIGNED``; replayed or stale timestamps rejected per (link id, sysid,
compid) stream), then the vehicle's dispatch (``VehicleEndpoint.handle``). Nothing a peer sends can
raise out of ``datagram_received``. A link replies to the address it last heard a valid frame from.
"""

from __future__ import annotations

import collections
import hashlib
import logging
import random
import socket
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub.wire import (
    COMPID,
    HEADER_LEN_V1,
    SPT_CRC_EXTRA,
    SPT_ID,
    SPT_PAYLOAD,
    TARGET_AT,
    allow_unsigned,
    encode_v2,
    mcrf4xx,
    signing_timestamp_now,
)

if TYPE_CHECKING:
    from sitl_stub.endpoint import VehicleEndpoint
    from sitl_stub.ftp import FtpServer

__all__ = ["Faults", "Link", "LinkFaultSpec", "LinkKind", "LinkStats", "PortPlan"]

log = logging.getLogger("sitl_stub.endpoint")

_STATUSTEXT_INTERVAL_S = 0.05  # 20 Hz
_STATUSTEXT_QUEUE = 8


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


class Faults:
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


class Link:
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
            mav.signing.allow_unsigned_callback = allow_unsigned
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
            log.exception("vehicle %d %s link: error handling a datagram", self.vehicle.global_index, self.kind.name)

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
        if (data[7] | (data[8] << 8) | (data[9] << 16)) != SPT_ID or mcrf4xx is None:
            return None
        end = 10 + length
        if mcrf4xx(data[1:end] + bytes((SPT_CRC_EXTRA,)), 0xFFFF) != (data[end] | (data[end + 1] << 8)):
            return None
        if key is not None and not self._fast_signature_ok(data, key):
            return None
        payload = data[10:end]
        if len(payload) < 53:
            payload = payload + bytes(53 - len(payload))
        (tb, x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate, tm, ts, tc, frame) = SPT_PAYLOAD.unpack(payload[:53])
        m = mavlink2.MAVLink_set_position_target_local_ned_message(
            tb, ts, tc, frame, tm, x, y, z, vx, vy, vz, ax, ay, az, yaw, yaw_rate)
        m._msgbuf = bytearray(data)
        m._header = mavlink2.MAVLink_header(SPT_ID, flags, data[3], length, data[4], data[5], data[6])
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
        at = TARGET_AT.get(data[7] | (data[8] << 8) | (data[9] << 16))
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
            log.exception("vehicle %d %s link: error handling a message", self.vehicle.global_index, self.kind.name)

    def _parse(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = HEADER_LEN_V1 + 2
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
        elif mcrf4xx is not None:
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

    @property
    def fast(self) -> bool:
        """Frames can go straight to the socket: open, unsigned, no link faults."""
        return self.sock is not None and self.vehicle.faults is None and not self.mav.signing.sign_outgoing

    def send_frames(self, frames: list[bytes]) -> None:
        """One datagram of whole frames (``fast`` links only)."""
        try:
            self.sock.sendto(frames[0] if len(frames) == 1 else b"".join(frames),  # type: ignore[union-attr]
                             self.remote)
            self.stats.tx_msgs += len(frames)
        except OSError:
            self.stats.tx_errors += len(frames)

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
