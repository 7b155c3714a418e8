"""Per-vehicle MAVLink endpoints on the PX4 SITL ports (docs/px4.md): dispatch, commands, the hub.

Vehicle i (sysid i+1, compid 1) has two UDP links, like ``px4-rc.mavlink``:

- **onboard** (API/offboard, mavlink mode Onboard): bound on 14580+i, sending to 127.0.0.1:14540+i
  (14549 for every i > 9, as PX4 does);
- **GCS** (mode Normal): bound on 18570+i, sending to 127.0.0.1:14550 for every vehicle.

All ports shift by ``port_offset``. Both links forward to each other what is not addressed to
exactly this vehicle (PX4 ``-f``).

This module owns a vehicle's message dispatch table, forwarding, command handling (addressing,
ACKs, message intervals and requests, SET_MODE), MAVLink FTP glue, TIMESYNC / PING / mission list /
SETUP_SIGNING, and the ``EndpointHub`` that sends the due stream messages every world tick. The
pieces it composes live beside it: ``sitl_stub.link`` (sockets, the receive and send paths, faults,
STATUSTEXT pacing), ``sitl_stub.wire`` (encoding, CRC, signing), ``sitl_stub.offboard`` (setpoint
messages) and ``sitl_stub.param_protocol`` (the parameter protocol).

Commands follow PX4's addressing (target_system == sysid and target_component in {1, 0}, except
REQUEST_AUTOPILOT_CAPABILITIES which also accepts target_system 0; anything else gets no ACK) and
ACK results; the ACK's target is the sender's ids. DO_SET_MODE is ACKed twice, as PX4 v1.16 does.

Output is bounded whatever the input rate: PARAM_REQUEST_LIST is paced (a new one restarts it),
STATUSTEXT goes through a short queue at <= 20 Hz per link, replies are at most two per request.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import math
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl_stub import offboard, param_protocol, stream_batch, streams, wire
from sitl_stub.ftp import FtpServer, VirtualFs
from sitl_stub.link import Faults, Link, LinkFaultSpec, LinkKind, LinkStats, PortPlan
from sitl_stub.modes import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
)
from sitl_stub.rootfs import (
    GENERAL_URI,
    ComponentInformationMessage,
    ComponentMetadataMessage,
    component_general,
    px4_sitl_rootfs,
)
from sitl_stub.wire import ALWAYS_ACCEPTED_UNSIGNED, COMPID, allow_unsigned, encode_v2, signing_timestamp_now

if TYPE_CHECKING:
    from sitl_stub.commander import Commander
    from sitl_stub.params import ParamStore
    from sitl_stub.world import Frames
    from swarmgcs.scenario.fleet import Fleet

__all__ = [  # the link and wire names are re-exported for existing importers
    "ALWAYS_ACCEPTED_UNSIGNED",
    "EndpointHub",
    "LinkFaultSpec",
    "LinkKind",
    "LinkStats",
    "PortPlan",
    "VehicleEndpoint",
    "encode_v2",
    "signing_timestamp_now",
]

log = logging.getLogger("sitl_stub.endpoint")

_DO_SET_MODE_SECOND_ACK_S = 0.005  # wall seconds between PX4 v1.16's two DO_SET_MODE ACKs
COALESCE_MAX_BYTES = 1400
"""A coalesced datagram's size limit (an Ethernet MTU's worth after IP and UDP headers)."""
_FTP_BURST_PER_TICK = 8  # burst-read packets per world tick and link (2000/s at 250 Hz)


class VehicleEndpoint:
    """MAVLink side of one vehicle: its two links and its message handlers."""

    def __init__(self, hub: EndpointHub, index: int, commander: Commander, params: ParamStore,
                 faults: LinkFaultSpec | None, signing_key: bytes | None, seed: int) -> None:
        self.hub = hub
        self.index = index  # into this process's fleet, commanders and schedules
        self.global_index = hub.index_base + index  # in the whole fleet (a --workers shard starts at index_base)
        self.sysid = self.global_index + 1
        self.commander = commander
        self.params = params
        self.faults = Faults(faults, seed) if faults is not None and faults.active else None
        self.signing_key = signing_key
        self.text_id = 0
        plan = hub.ports
        g = self.global_index
        self.links: dict[LinkKind, Link] = {
            LinkKind.ONBOARD: Link(self, LinkKind.ONBOARD, plan.onboard_local(g), (plan.host, plan.onboard_remote(g)),
                                   signing_key),
        }
        if hub.gcs_link:
            self.links[LinkKind.GCS] = Link(self, LinkKind.GCS, plan.gcs_local(g), (plan.host, plan.gcs_remote(g)),
                                            signing_key)
        if len(self.links) == 2:  # signing stream timestamps are shared by all links (replay protection)
            self.links[LinkKind.GCS].mav.signing.stream_timestamps = (
                self.links[LinkKind.ONBOARD].mav.signing.stream_timestamps)
        own = functools.partial
        self._handlers: dict[int, Callable[[mavlink2.MAVLink_message, Link], None]] = {
            mavlink2.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            mavlink2.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: own(offboard.on_set_position_target_local_ned, self),
            mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: own(offboard.on_set_position_target_global_int,
                                                                        self),
            mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: own(offboard.on_set_attitude_target, self),
            mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: own(param_protocol.on_param_request_list, self),
            mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ: own(param_protocol.on_param_request_read, self),
            mavlink2.MAVLINK_MSG_ID_PARAM_SET: own(param_protocol.on_param_set, self),
            mavlink2.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            mavlink2.MAVLINK_MSG_ID_PING: self._on_ping,
            mavlink2.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            mavlink2.MAVLINK_MSG_ID_SETUP_SIGNING: self._on_setup_signing,
            mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            mavlink2.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_ftp,
        }
        self.attitude_target_warned = False  # sitl_stub.offboard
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
                raise OSError(err.errno, f"vehicle {self.global_index} {link.kind.name.lower()} link: cannot bind UDP "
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
    def handle(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        mid = msg.get_msgId()
        link.stats.counts_rx[msg.get_type()] += 1
        handler = self._handlers.get(mid)
        if handler is not None:
            handler(msg, link)
        self._forward(msg, link)

    def _forward(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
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

    def _on_command_long(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, link, msg.command, p, -1)

    def _on_command_int(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z)
        self._command(msg, link, msg.command, p, msg.frame)

    def ack(self, link: Link, command: int, result: int, sysid: int, compid: int) -> None:
        link.send(mavlink2.MAVLink_command_ack_message(command, result, 0, 0, sysid, compid))

    def _command(self, msg: mavlink2.MAVLink_message, link: Link, command: int, p: tuple[float, ...],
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

    def _set_message_interval(self, link: Link, p: tuple[float, ...]) -> int:
        k = self._stream_index(p[0])
        if k is None or k == 0 or not math.isfinite(p[1]):
            return MAV_RESULT_FAILED
        if any(math.isfinite(v) and v != 0 for v in (p[2], p[3], p[6])):
            return MAV_RESULT_FAILED
        interval_us = p[1]
        sched = self.hub.schedules[link.kind]
        sched.set_interval(self.index, k, -1.0 if interval_us < 0 else interval_us / 1e6, self.hub.t_s)
        return MAV_RESULT_ACCEPTED

    def _get_message_interval(self, link: Link, p: tuple[float, ...]) -> int:
        k = self._stream_index(p[0])
        if k is None:
            interval = 0  # not available
            msg_id = round(p[0]) if math.isfinite(p[0]) else 0
        else:
            interval = self.hub.schedules[link.kind].interval_us(self.index, k)
            msg_id = streams.STREAMS[k].msg_id
        link.send(mavlink2.MAVLink_message_interval_message(msg_id & 0xFFFF, interval))
        return MAV_RESULT_ACCEPTED

    def _request_message(self, link: Link, msg_id_f: float) -> int:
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

    def _on_set_mode(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        """Legacy SET_MODE: PX4 turns it into DO_SET_MODE (and ACKs command 176)."""
        if msg.target_system != self.sysid:
            return
        cm = int(msg.custom_mode)
        p = (float(msg.base_mode), float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF), 0.0, 0.0, 0.0, 0.0)
        result = self.commander.handle_command(176, p)
        self.ack(link, 176, result, msg.get_srcSystem(), msg.get_srcComponent())

    # -- MAVLink FTP (sitl_stub.ftp)
    def _on_ftp(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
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
    def _send_ftp(link: Link, replies: list[tuple[bytes, int, int]]) -> None:
        for payload, ts, tc in replies:
            link.send(mavlink2.MAVLink_file_transfer_protocol_message(0, ts, tc, list(payload)))

    def ftp_step(self, link: Link) -> bool:
        """Send the burst packets due on ``link``; False once it has no stream and no open session."""
        srv = link.ftp
        if srv is None:
            return False
        self._send_ftp(link, srv.stream(self.hub.t_s, _FTP_BURST_PER_TICK))
        return srv.streaming or srv.session_open

    # -- misc protocol
    def _on_timesync(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        if msg.tc1 == 0:
            link.send(mavlink2.MAVLink_timesync_message(int(self.hub.t_s * 1e9), msg.ts1))

    def _on_ping(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(mavlink2.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                    msg.get_srcComponent()))

    def _on_mission_request_list(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
        if msg.target_system == self.sysid and msg.target_component in (COMPID, 0):
            link.send(mavlink2.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0), 0))

    def _on_setup_signing(self, msg: mavlink2.MAVLink_message, link: Link) -> None:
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
                s.allow_unsigned_callback = allow_unsigned
                s.link_id = int(lk.kind)
        self.signing_key = key if any(key) else None


_CRC_EXTRA_BYTES = [c.crc_extra_byte if c is not None else b"" for c in streams.CODECS]


def _send_coalesced(link: Link, frames: list[bytes]) -> None:
    """A link's frames in as few datagrams as fit in ``COALESCE_MAX_BYTES`` each (whole frames)."""
    out: list[bytes] = []
    size = 0
    for frame in frames:
        if out and size + len(frame) > COALESCE_MAX_BYTES:
            link.send_frames(out)
            out, size = [], 0
        out.append(frame)
        size += len(frame)
    if out:
        link.send_frames(out)


class EndpointHub:
    """All vehicle endpoints + the stream schedules; a world tick hook sends what is due."""

    def __init__(self, *, loop: asyncio.AbstractEventLoop, frames: Frames, fleet: Fleet,
                 commanders: list[Commander], params: list[ParamStore], ports: PortPlan, speed: float,
                 signing_key: bytes | Sequence[bytes | None] | None = None,
                 faults: dict[int, LinkFaultSpec] | None = None,
                 gcs_link: bool = True, seed: int = 0, index_base: int = 0, coalesce: bool = False) -> None:
        self.loop = loop
        self.coalesce = coalesce
        self.index_base = index_base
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
            LinkKind.ONBOARD: streams.StreamSchedule(n, onboard=True, index_base=index_base),
            LinkKind.GCS: streams.StreamSchedule(n, onboard=False, index_base=index_base),
        }
        self.param_senders: set[tuple[int, LinkKind]] = set()
        self.ftp_links: set[Link] = set()
        self.text_links: set[Link] = set()
        self.stats_setpoints_accepted = 0
        self.stats_setpoints_rejected = 0
        faults = faults or {}
        keys = [signing_key] * n if signing_key is None or isinstance(signing_key, bytes) else list(signing_key)
        if len(keys) != n:
            raise ValueError(f"{len(keys)} signing keys for {n} vehicles")
        self.vehicles = [
            VehicleEndpoint(self, i, commanders[i], params[i], faults.get(i), keys[i], seed * 7919 + index_base + i)
            for i in range(n)
        ]
        self._links: dict[LinkKind, list[Link]] = {  # every vehicle's link of each kind it has
            kind: [v.links[kind] for v in self.vehicles] for kind in LinkKind
            if all(kind in v.links for v in self.vehicles)}
        # per vehicle and stream: a frame's (sysid, compid, msgid) header bytes
        self._frame_tails: list[list[bytes]] = [
            [bytes((v.sysid, COMPID)) + (c.id_tail if c is not None else b"") for c in streams.CODECS]
            for v in self.vehicles]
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

    def _send_due(self, snap: streams.Snapshot, kind: LinkKind, vi: np.ndarray, si: np.ndarray) -> None:
        """Send the due (vehicle, stream) pairs in schedule order (vehicle by vehicle, streams in
        ``STREAMS`` order). The frequent streams' payloads are packed in one batch per stream. The
        frames of ``fast`` links are built first, then sent link by link straight to the socket,
        one datagram per frame as PX4 sends them (or, with ``coalesce``, a vehicle's frames of the
        tick in datagrams of at most ``COALESCE_MAX_BYTES``)."""
        nstreams = len(streams.STREAMS)
        batches: list[Iterator[bytes | None] | None] = [None] * nstreams
        if vi.size >= stream_batch.BATCH_MIN:
            counts = np.bincount(si, minlength=nstreams).tolist()
            for k, build in stream_batch.BATCH_BUILDERS.items():
                if counts[k] >= stream_batch.BATCH_MIN:
                    batches[k] = iter(build(snap, vi[si == k]))
        builders, codecs, classes = streams.BUILDERS, streams.CODECS, streams.MESSAGE_CLASSES
        extras = _CRC_EXTRA_BYTES
        links = self._links[kind]
        all_tails = self._frame_tails
        crc16 = wire.mcrf4xx
        assert crc16 is not None
        pending: list[tuple[Link, list[bytes]]] = []  # the fast links' frames, link by link
        out: list[bytes] = []
        link: Link | None = None
        fast = False
        seq = 0
        tails = all_tails[0] if all_tails else []
        for i, k in zip(vi.tolist(), si.tolist(), strict=True):
            lk = links[i]
            if lk is not link:
                if link is not None and fast:
                    link.mav.seq = seq
                link, fast = lk, lk.fast
                seq = lk.mav.seq
                tails = all_tails[i]
                if fast:
                    out = []
                    pending.append((lk, out))
            batch = batches[k]
            codec = codecs[k]
            if batch is not None and codec is not None and fast:
                payload = next(batch)
                if payload is None:
                    continue
            else:
                if batch is not None:
                    next(batch)
                args = builders[k](snap, i)
                if args is None:
                    continue
                if codec is None or not fast:  # (a link is fast for all its frames or for none)
                    lk.send(classes[k](*args))
                    continue
                payload = codec.pack(args)
            # Codec.frame_payload, inlined: the link's next frame (its sequence number)
            p = payload.rstrip(b"\x00") or payload[:1]
            body = bytes((len(p), 0, 0, seq)) + tails[k] + p
            out.append(b"\xfd" + body + crc16(body + extras[k], 0xFFFF).to_bytes(2, "little"))
            seq = (seq + 1) & 0xFF
        if link is not None and fast:
            link.mav.seq = seq
        if self.coalesce:
            for lk, frames in pending:
                _send_coalesced(lk, frames)
            return
        for lk, frames in pending:
            sendto = lk.sock.sendto  # type: ignore[union-attr]
            remote = lk.remote
            sent = 0
            for frame in frames:
                try:
                    sendto(frame, remote)
                    sent += 1
                except OSError:  # EAGAIN, or ECONNREFUSED reported for an earlier datagram: dropped, counted
                    lk.stats.tx_errors += 1
            lk.stats.tx_msgs += sent

    def on_tick(self, t_s: float, dt_s: float, tick: int) -> None:
        """World hook: send every stream message that is due, paced params and queued texts."""
        self.t_s = t_s
        snap: streams.Snapshot | None = None
        vehicles = self.vehicles
        for kind, sched in self.schedules.items():
            if kind is LinkKind.GCS and not self.gcs_link:
                continue
            vi, si = sched.due(t_s)
            if vi.size == 0:
                continue
            if snap is None:
                snap = self.snapshot()
            self._send_due(snap, kind, vi, si)
        if self.param_senders:
            for i, kind in list(self.param_senders):
                if not param_protocol.send_params_step(vehicles[i], kind):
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
