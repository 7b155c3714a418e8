"""MAVLink connection: one transport, any number of vehicles demultiplexed by sysid."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from types import TracebackType
from typing import Any, Final, Self

from swarmgcs.mavlink.codec import MavlinkCodec, mavlink2
from swarmgcs.mavlink.commands import CommandPolicy, CommandSender, LinkClosed
from swarmgcs.mavlink.plausibility import PlausibilityLimits
from swarmgcs.mavlink.rates import USED_MESSAGE_IDS, request_streams
from swarmgcs.mavlink.transport import Address, Endpoint, Transport, TransportClosed, open_transport, parse_url
from swarmgcs.mavlink.types import (
    MAV_AUTOPILOT_INVALID,
    MAV_STATE_ACTIVE,
    MAV_TYPE_GCS,
    LinkStats,
    MavMessage,
    WaitTimeout,
)
from swarmgcs.mavlink.vehicle import _MAX_EVENT_SOURCES, VehicleLink, _fmt_addr

_log = logging.getLogger("swarmgcs.mavlink.link")

def rejected_summary(
    links: Mapping[str, VehicleLink | None], conns: Collection[MavlinkConnection]
) -> dict[str, Any]:
    """What was refused at the MAVLink boundary, for a run summary: per vehicle name, frames dropped
    by reason (``"<TYPE>:<reason>"``, ``"address"``), setpoints refused, re-anchors and the pinned
    address; per connection, phantom sysids, undecodable frames (``bad_frames``: bad CRC, truncated,
    garbage), messages of no vehicle (``foreign_messages``: includes the phantoms, other GCSs) and
    ``handler_errors`` (0 unless a bug), ``skipped_unread`` (frames of ids nothing reads, skipped
    undecoded: not drops); ``total`` over all drops."""
    vehicles: dict[str, Any] = {}
    total = 0
    for name, link in links.items():
        if link is None:
            vehicles[name] = None
            continue
        rejected = dict(sorted(link.rejected.items()))
        total += sum(rejected.values()) + link.setpoints_refused
        vehicles[name] = {
            "rejected": rejected,
            "setpoints_refused": link.setpoints_refused,
            "reanchored": link.reanchored,
            "address": _fmt_addr(link.address) if link.address is not None else None,
        }
    connections = {}
    for conn in dict.fromkeys(conns):
        bad = conn.codec.stats.rx_bad
        connections[conn.name] = {**dict(conn.rejected), "bad_frames": bad, "foreign_messages": conn._foreign,
                                  "handler_errors": conn._handler_errors, "signing": conn.signing_summary(),
                                 "skipped_unread": conn.codec.stats.rx_skipped}
        total += sum(conn.rejected.values()) + bad
    return {"total": total, "vehicles": vehicles, "connections": connections}



# --------------------------------------------------------------------------------------------
# MavlinkConnection
# --------------------------------------------------------------------------------------------
PX4_UNSIGNED_ALLOWED: Final = frozenset({
    mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink2.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE,
    mavlink2.MAVLINK_MSG_ID_COLLISION,
})
"""What PX4 accepts unsigned on a signed link. The ground station lets the codec pass them too (so
they are counted, not "bad frames"), but on a signed link only verified frames reach a vehicle's state."""

_RX_BATCH: Final = 32
"""Datagrams parsed per turn of the receive loop (~15 µs of pymavlink each: ≤ 0.5 ms per turn)."""


class MavlinkConnection:
    """One MAVLink transport carrying any number of vehicles (demultiplexed by sysid).

    An async context manager: ``__aenter__`` opens the transport and starts the named tasks in
    a TaskGroup; ``__aexit__`` stops them, fails pending commands/waits with
    :class:`LinkClosed` and closes the transport. A transport that closes by itself (TCP EOF,
    serial unplugged) closes the connection the same way.

    Untrusted input: ``sysids`` (the vehicles this connection is for) keeps any other sysid from
    becoming a vehicle (counted as ``rejected["phantom_sysid"]``); each vehicle's address is pinned
    by its first heartbeat (see :attr:`VehicleLink.address`); received telemetry passes a
    :class:`~swarmgcs.mavlink.plausibility.TelemetryGate` built with ``plausibility``. The GCS
    HEARTBEAT goes to the pinned vehicles' addresses only. ``on_event(kind, sysid, detail)`` is
    called once per drop episode / foreign source (``telemetry_rejected``, ``address_rejected``,
    ``phantom_sysid``), never per frame.

    Less of the vehicles' wire (``swarmgcs/mavlink/rates.py``): with ``stream_plan`` each vehicle is
    sent those SET_MESSAGE_INTERVALs after its first heartbeat (a background task; results in
    :attr:`VehicleLink.stream_rates`); with ``skip_unused`` the frames of ids nothing reads
    (:data:`~swarmgcs.mavlink.rates.USED_MESSAGE_IDS` plus what subscriptions and requests ask
    for) are skipped undecoded, counted in ``codec.stats.skipped_by_id``.
    """

    def __init__(
        self,
        url: str | Endpoint,
        *,
        system_id: int = 245,
        component_id: int = 190,
        heartbeat_hz: float = 1.0,
        command_policy: CommandPolicy | None = None,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        signing_timestamp: int | None = None,
        autopilot_component_id: int = 1,
        name: str | None = None,
        rx_queue_size: int = 4096,
        connect_timeout_s: float = 5.0,
        serial_thread: bool | None = None,
        sysids: Collection[int] | None = None,
        plausibility: PlausibilityLimits | None = None,
        on_event: Callable[[str, int, dict[str, Any]], None] | None = None,
        stream_plan: Sequence[tuple[int, float]] | None = None,
        skip_unused: bool = False,
    ) -> None:
        self.stream_plan = None if stream_plan is None else tuple(stream_plan)
        self._skip_unused = skip_unused
        self._extra_ids: collections.Counter[int] = collections.Counter()
        self._want_all = 0
        self._wanted: frozenset[int] | None = USED_MESSAGE_IDS if skip_unused else None
        self.endpoint = parse_url(url) if isinstance(url, str) else url
        self.sysids: frozenset[int] | None = None if sysids is None else frozenset(int(s) for s in sysids)
        self.plausibility = plausibility or PlausibilityLimits()
        self._on_event = on_event
        self.rejected: collections.Counter[str] = collections.Counter()
        """Connection-level drops: ``phantom_sysid`` (an autopilot sysid not in ``sysids``)."""
        self._phantoms: set[int] = set()
        if not (math.isfinite(heartbeat_hz) and heartbeat_hz >= 0):
            raise ValueError(f"heartbeat_hz must be >= 0, got {heartbeat_hz!r}")
        self.name = name or self.endpoint.url
        self.system_id = system_id
        self.component_id = component_id
        self.autopilot_component_id = autopilot_component_id
        self._heartbeat_hz = heartbeat_hz
        self._rx_queue_size = rx_queue_size
        self._connect_timeout_s = connect_timeout_s
        self._serial_thread = serial_thread
        self.codec = MavlinkCodec(system_id, component_id)
        if signing_key is not None:
            self.codec.enable_signing(signing_key, link_id=signing_link_id, initial_timestamp=signing_timestamp,
                                      accept_unsigned=PX4_UNSIGNED_ALLOWED.__contains__)
        self._unsigned_dropped: collections.Counter[str] = collections.Counter()
        self._unsigned_used = 0
        self._unsigned_heard: set[int] = set()
        self.commands = CommandSender(
            self._send_to_sysid, system_id=system_id, component_id=component_id, policy=command_policy
        )
        self._transport: Transport | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._vehicles: dict[int, VehicleLink] = {}
        self._closed = False
        self._close_reason = "not open"
        self._started = False
        self._updated: asyncio.Event | None = None
        self._t0 = 0.0
        self._foreign = 0
        self._handler_errors = 0

    # -- lifecycle ----------------------------------------------------------------------------
    async def __aenter__(self) -> Self:
        if self._started:
            raise RuntimeError("MavlinkConnection can be entered once")
        self._started = True
        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        self._updated = asyncio.Event()
        self._transport = await open_transport(
            self.endpoint,
            rx_queue_size=self._rx_queue_size,
            connect_timeout_s=self._connect_timeout_s,
            serial_thread=self._serial_thread,
        )
        self._close_reason = "open"
        tg = asyncio.TaskGroup()
        await tg.__aenter__()
        self._tg = tg
        self._tasks.append(tg.create_task(self._receive_loop(), name=f"{self.name}.receive"))
        if self._heartbeat_hz > 0:
            self._tasks.append(tg.create_task(self._heartbeat_loop(), name=f"{self.name}.heartbeat"))
        _log.info("%s: open (local %s)", self.name, self._transport.local_address)
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> bool | None:
        self._mark_closed("connection closed")
        for task in self._tasks:
            task.cancel()
        try:
            if self._tg is not None:
                if exc_type is not None and not issubclass(exc_type, asyncio.CancelledError):
                    # Our tasks are already cancelled: let the body's own exception propagate
                    # unwrapped (TaskGroup would fold it into an ExceptionGroup).
                    await self._tg.__aexit__(None, None, None)
                else:
                    await self._tg.__aexit__(exc_type, exc, tb)
            return None
        finally:
            if self._transport is not None:
                await self._transport.aclose()

    def _mark_closed(self, reason: str) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_reason = reason
        _log.info("%s: closed: %s", self.name, reason)
        self.commands.close(reason)
        for vehicle in self._vehicles.values():
            vehicle._on_closed(reason)
        self._notify()

    # -- properties ---------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def close_reason(self) -> str:
        return self._close_reason

    @property
    def transport(self) -> Transport:
        if self._transport is None:
            raise RuntimeError("connection not open")
        return self._transport

    @property
    def local_address(self) -> Address | None:
        return None if self._transport is None else self._transport.local_address

    @property
    def vehicles(self) -> Mapping[int, VehicleLink]:
        return dict(self._vehicles)

    @property
    def stats(self) -> LinkStats:
        return LinkStats(
            transport=self.transport.stats,
            codec=self.codec.stats,
            commands=self.commands.stats,
            foreign_messages=self._foreign,
            handler_errors=self._handler_errors,
            rejected=dict(self.rejected),
        )

    def time_boot_ms(self) -> int:
        """Milliseconds since this connection opened (for outgoing time_boot_ms fields)."""
        return int((asyncio.get_running_loop().time() - self._t0) * 1000) & 0xFFFFFFFF

    # -- vehicles -----------------------------------------------------------------------------
    def vehicle(self, sysid: int) -> VehicleLink:
        """The VehicleLink for ``sysid`` (created if needed, e.g. before its first heartbeat)."""
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {sysid}")
        if sysid == self.system_id:
            raise ValueError(f"sysid {sysid} is this ground station's own")
        if self.sysids is not None and sysid not in self.sysids:
            raise ValueError(f"sysid {sysid} is not one of this connection's vehicles {sorted(self.sysids)}")
        link = self._vehicles.get(sysid)
        if link is None:
            link = VehicleLink(self, sysid, self.autopilot_component_id)
            self._vehicles[sysid] = link
            if self._closed:
                link._on_closed(self._close_reason)
        return link

    async def wait_vehicle(self, sysid: int | None = None, *, timeout_s: float) -> VehicleLink:
        """Wait for a HEARTBEAT from ``sysid``'s autopilot (any vehicle if None)."""
        if self._updated is None:
            raise RuntimeError("connection not open")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s

        def found() -> VehicleLink | None:
            for sid, v in self._vehicles.items():
                if (sysid is None or sid == sysid) and v._hb is not None:
                    return v
            return None

        link = found()
        while link is None:
            if self._closed:
                raise LinkClosed(self._close_reason)
            remaining = deadline - loop.time()
            if remaining <= 0:
                who = "any vehicle" if sysid is None else f"sysid {sysid}"
                if self.signed:
                    heard = "" if sysid not in self._unsigned_heard else " (only unsigned or wrongly signed frames)"
                    raise WaitTimeout(
                        f"{self.name}: no signed reply from {who} within {timeout_s} s{heard} — does the vehicle "
                        "have this key? (swarmgcs keys provision MISSION)"
                    )
                raise WaitTimeout(f"{self.name}: no heartbeat from {who} within {timeout_s} s")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self._updated.wait()
            link = found()
        return link

    def _notify(self) -> None:
        if self._updated is not None:
            self._updated.set()
            self._updated.clear()

    # -- sending ------------------------------------------------------------------------------
    def send_message(self, msg: MavMessage, addr: Address | None = None) -> bool:
        """Encode and send a raw message (to ``addr``, or to every known remote). LinkClosed if closed."""
        return self._send_message(msg, addr)

    def _send_message(self, msg: MavMessage, addr: Address | None) -> bool:
        if self._closed:
            raise LinkClosed(self._close_reason)
        return self._send_bytes(self.codec.encode(msg), addr)

    def _send_bytes(self, data: bytes, addr: Address | None) -> bool:
        if self._closed or self._transport is None:
            raise LinkClosed(self._close_reason)
        try:
            return self._transport.send(data, addr)
        except TransportClosed as exc:
            self._mark_closed(f"transport closed: {exc}")
            raise LinkClosed(self._close_reason) from exc

    def _send_to_sysid(self, sysid: int, msg: MavMessage) -> None:
        link = self._vehicles.get(sysid)
        self._send_message(msg, None if link is None else link._addr)

    def _event(self, kind: str, sysid: int, detail: dict[str, Any]) -> None:
        if self._on_event is None:
            return
        try:
            self._on_event(kind, sysid, detail)
        except Exception:  # a recorder's failure must not stop the receive loop
            _log.exception("%s: on_event(%s) failed", self.name, kind)

    @property
    def signed(self) -> bool:
        """True if this connection signs its frames and accepts only verified ones into state."""
        return self.codec.signing_enabled

    def signing_summary(self) -> dict[str, Any]:
        """Signing figures for summary.json: ``signed``; frames refused by reason; unsigned frames
        PX4 would tolerate (HEARTBEAT, RADIO_STATUS …) that were dropped unused, by type; and
        ``unsigned_used``: unsigned frames that reached a vehicle's state (0 on a signed link)."""
        if not self.signed:
            return {"signed": False}
        mav = self.codec.mav
        return {
            "signed": True,
            "link_id": int(mav.signing.link_id),
            "verified_frames": int(mav.signing.goodsig_count),
            "rejected": dict(sorted(self.codec.signing_rejected.items())),
            "unsigned_dropped": dict(sorted(self._unsigned_dropped.items())),
            "unsigned_used": self._unsigned_used,
        }

    def _address_change_allowed(self, link: VehicleLink, msg: MavMessage, addr: Address) -> bool:
        """May ``link``'s pinned address move to ``addr`` on the strength of ``msg``?

        Never on an unsigned link: anyone can put a vehicle's sysid in a frame. This is the hook for
        MAVLink 2 signing: a signed link may accept a frame from a new address when the frame's
        signature was verified with the vehicle's key (the codec drops badly signed frames), so a
        vehicle whose network address changes (DHCP, a roaming radio) keeps its link.
        """
        return bool(self.codec.signing_enabled and getattr(msg, "_signed", False))

    # -- tasks --------------------------------------------------------------------------------
    def _heartbeat_targets(self) -> list[Address | None]:
        """Where the GCS HEARTBEAT goes: on a UDP-in port, the pinned vehicles only (never an
        address that merely sent something); on a fixed peer (UDP-out, TCP, serial) the peer."""
        if self.endpoint.scheme != "udpin":
            return [None]
        return list(dict.fromkeys(v._addr for v in self._vehicles.values() if v._addr is not None))

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self._heartbeat_hz
        msg = mavlink2.MAVLink_heartbeat_message(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE, 3)
        while not self._closed:
            try:
                for addr in self._heartbeat_targets():
                    self._send_message(msg, addr)
            except LinkClosed:
                return
            await asyncio.sleep(period)

    async def _receive_loop(self) -> None:
        transport = self.transport
        codec = self.codec
        datagram = transport.datagram
        try:
            while not self._closed:
                batch = await transport.recv_batch(_RX_BATCH, timeout_s=1.0)
                wanted = self._wanted if datagram else None
                for data, addr in batch:
                    if wanted is not None:
                        data = codec.skip_unread(data, wanted)  # frames nothing reads: unparsed
                        if not data:
                            continue
                    for msg in codec.decode(data, datagram=datagram):
                        try:
                            self._dispatch(msg, addr)
                        except Exception:
                            self._handler_errors += 1
                            if self._handler_errors <= 10:
                                _log.exception("%s: error handling %s", self.name, msg.get_type())
                if len(batch) == _RX_BATCH:
                    # More is queued: let the loop run (a control tick may be due) before the next
                    # batch. recv_batch does not suspend while its queue is non-empty, so without
                    # this a backlog of thousands of datagrams (one port shared by 91 vehicles)
                    # is parsed in one go, tens of milliseconds with the loop held.
                    await asyncio.sleep(0)
        except TransportClosed as exc:
            self._mark_closed(f"transport closed: {exc}")

    def _dispatch(self, msg: MavMessage, addr: Address | None) -> None:
        sysid = int(msg.get_srcSystem())
        if sysid in (0, self.system_id):
            self._foreign += 1
            return
        mtype = msg.get_type()
        if self.codec.signing_enabled and not getattr(msg, "_signed", False):
            # tolerated by PX4's rule (the codec refused every other unsigned frame): counted, never used
            self._unsigned_dropped[mtype] += 1
            self._unsigned_heard.add(sysid)
            return
        link = self._vehicles.get(sysid)
        if link is None:
            if (
                mtype == "HEARTBEAT"
                and int(msg.get_srcComponent()) == self.autopilot_component_id
                and int(msg.autopilot) != MAV_AUTOPILOT_INVALID
                and int(msg.type) != MAV_TYPE_GCS
            ):
                if self.sysids is not None and sysid not in self.sysids:
                    self._phantom(sysid, addr)
                    return
                _log.info("%s: new vehicle sysid %d from %s", self.name, sysid, addr)
                link = self.vehicle(sysid)
            else:
                if mtype == "COMMAND_ACK" and (self.sysids is None or sysid in self.sysids):
                    self.commands.handle_ack(msg)  # a command to a vehicle not heard yet (no pin to check)
                self._foreign += 1
                return
        if mtype == "COMMAND_ACK":
            moved = addr is not None and link._addr is not None and addr != link._addr
            if moved and addr is not None and not self._address_change_allowed(link, msg, addr):
                link._reject_address(addr, mtype)
                return
            self.commands.handle_ack(msg)
        if not getattr(msg, "_signed", False) and self.codec.signing_enabled:
            self._unsigned_used += 1
        link._handle(msg, addr)
        if mtype == "HEARTBEAT" and self.stream_plan is not None and link.stream_rates is None and link._hb is not None:
            self._start_stream_setup(link)

    # -- what is asked for and decoded --------------------------------------------------------
    def _start_stream_setup(self, link: VehicleLink) -> None:
        plan = self.stream_plan
        link.stream_rates = {}
        if plan is None or self._tg is None or self._closed:
            link.streams_done.set()
            return

        async def setup() -> None:
            try:
                link.stream_rates = await request_streams(link, plan)
            except Exception:  # a bug here must not end the connection's task group: only dearer
                _log.exception("%s: stream rates not set", link.name)
            finally:
                link.streams_done.set()

        self._tasks.append(self._tg.create_task(setup(), name=f"{self.name}.streams.{link.sysid}"))

    def _want(self, ids: frozenset[int] | None, delta: int) -> None:
        """A subscription of ``ids`` (None: every id) starts (+1) or ends (-1): what is decoded follows."""
        if ids is None:
            self._want_all += delta
        else:
            for i in ids:
                self._extra_ids[i] += delta
                if self._extra_ids[i] <= 0:
                    del self._extra_ids[i]
        if not self._skip_unused or self._want_all > 0:
            self._wanted = None
        else:
            self._wanted = USED_MESSAGE_IDS | frozenset(self._extra_ids) if self._extra_ids else USED_MESSAGE_IDS

    def _phantom(self, sysid: int, addr: Address | None) -> None:
        self.rejected["phantom_sysid"] += 1
        self._foreign += 1
        if sysid in self._phantoms or len(self._phantoms) >= _MAX_EVENT_SOURCES:
            return
        self._phantoms.add(sysid)
        _log.warning("%s: heartbeat from sysid %d (%s), not a vehicle of this mission: ignored",
                     self.name, sysid, _fmt_addr(addr))
        self._event("phantom_sysid", sysid, {"source": _fmt_addr(addr)})
