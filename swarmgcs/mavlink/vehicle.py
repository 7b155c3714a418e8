"""One vehicle (sysid) on a :class:`~swarmgcs.mavlink.connection.MavlinkConnection`: its pinned
address, its telemetry through the plausibility gate into a :class:`VehicleState`, waits, typed
operations (arm, takeoff, modes, land, parameters, message rates, offboard setpoints).
The per-message telemetry records are ``swarmgcs/mavlink/vehicle_telemetry.py``'s, the message
mailboxes ``swarmgcs/mavlink/mailbox.py``'s."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
from collections.abc import Callable, Collection, Iterator
from typing import TYPE_CHECKING, Final

from swarmgcs.mavlink.autopilot import MAV_AUTOPILOT_PX4, Autopilot, autopilot_for
from swarmgcs.mavlink.codec import (
    decode_param_value,
    encode_param_value,
    mavlink2,
    message_id,
    param_id_bytes,
    param_value_bytes,
)
from swarmgcs.mavlink.commands import CommandAck, CommandPolicy, LinkClosed
from swarmgcs.mavlink.mailbox import Mailbox, Matcher, MessageSubscription
from swarmgcs.mavlink.plausibility import TelemetryGate
from swarmgcs.mavlink.px4 import Px4Mode
from swarmgcs.mavlink.rates import message_ids
from swarmgcs.mavlink.stream import SetpointStream
from swarmgcs.mavlink.transport import Address
from swarmgcs.mavlink.types import (
    _FORCE_DISARM_MAGIC,
    MAV_FRAME_LOCAL_NED,
    LocalNedSetpoint,
    LocalPositionNed,
    MavMessage,
    OptVec3,
    ParamError,
    ParamTimeout,
    ParamValue,
    VehicleNotReady,
    VehicleState,
    WaitTimeout,
    _fields,
)
from swarmgcs.mavlink.vehicle_telemetry import HANDLERS, VehicleTelemetry

if TYPE_CHECKING:
    from swarmgcs.mavlink.connection import MavlinkConnection

_log = logging.getLogger("swarmgcs.mavlink.link")


# --------------------------------------------------------------------------------------------
# VehicleLink
# --------------------------------------------------------------------------------------------
class VehicleLink(VehicleTelemetry):
    """One vehicle (sysid) on a :class:`MavlinkConnection`: telemetry, waits, operations.

    Created by the connection; do not construct directly.
    """

    def __init__(self, conn: MavlinkConnection, sysid: int, compid: int) -> None:
        self._conn = conn
        self.sysid = sysid
        self.compid = compid
        self.name = f"vehicle{sysid}"
        self._loop = asyncio.get_running_loop()
        self._addr: Address | None = None
        self._gate = TelemetryGate(conn.plausibility)
        self.autopilot: Autopilot = autopilot_for(MAV_AUTOPILOT_PX4)
        """Firmware behaviour (swarmgcs/mavlink/autopilot.py), chosen by the first HEARTBEAT."""
        self.rejected: collections.Counter[str] = collections.Counter()
        """Frames of this sysid dropped, by reason: ``"<TYPE>:<reason>"`` from the plausibility gate
        (see swarmgcs.mavlink.plausibility), ``"address"`` for frames from another address than
        the pinned one."""
        self._rejected_sources: set[Address] = set()
        self._episode_t: dict[str, float] = {}
        self._implausible_since: float | None = None
        self.setpoints_refused = 0
        """Setpoints with a non-finite component refused by a SetpointStream (a hold was sent instead)."""
        self._updated = asyncio.Event()
        self._matchers: list[Matcher] = []
        self._param_locks: dict[str, asyncio.Lock] = {}
        self.message_counts: collections.Counter[str] = collections.Counter()
        """Messages received from this sysid, by type name (all components; frames skipped
        undecoded, ``MavlinkConnection(skip_unused=True)``, are counted by the codec instead)."""
        self.stream_rates: dict[int, str] | None = None
        """The connection's stream plan as sent after the first heartbeat: each message id's
        SET_MESSAGE_INTERVAL result (``"ACCEPTED"``, ``"FAILED"``, ``"no ACK"``); None before."""
        self.streams_done = asyncio.Event()
        """Set once the stream plan has been sent (or given up)."""
        super().__init__()  # the telemetry records (swarmgcs/mavlink/vehicle_telemetry.py)

    def __repr__(self) -> str:
        return f"<VehicleLink sysid={self.sysid} compid={self.compid} on {self._conn.name}>"

    # -- state --------------------------------------------------------------------------------
    @property
    def state(self) -> VehicleState:
        return VehicleState(
            sysid=self.sysid,
            compid=self.compid,
            t_s=self._loop.time(),
            heartbeat=self._hb,
            heartbeat_count=self._hb_count,
            landed_state=self._landed,
            local_position=self._local,
            global_position=self._global,
            attitude=self._attitude,
            sys_status=self._sys_status,
            gps=self._gps,
            home=self._home,
            gps_origin=self._origin,
            battery=self._battery,
            last_statustext=self._statustext,
            link_closed=self._conn.closed,
            implausible_since_s=self._implausible_since,
        )

    @property
    def local_position(self) -> LocalPositionNed | None:
        """The newest LOCAL_POSITION_NED (what ``state.local_position`` gives, without building a
        whole snapshot: the control loop reads it for every vehicle at every tick)."""
        return self._local

    def loop_time(self) -> float:
        """The event-loop clock the ``rx_t_s`` stamps use (``state.t_s``)."""
        return self._loop.time()

    @property
    def address(self) -> Address | None:
        """The vehicle's pinned remote address (UDP links): learned from its first autopilot
        HEARTBEAT on this connection; frames with its sysid from any other address are dropped
        (``rejected["address"]``). None before that and on stream links (TCP, serial)."""
        return self._addr

    @property
    def reanchored(self) -> int:
        """Times a self-consistent run of rejected samples was taken as the vehicle's new track."""
        return self._gate.reanchored

    def heartbeat_age_s(self) -> float:
        return math.inf if self._hb is None else self._loop.time() - self._hb.rx_t_s

    async def wait_for(
        self, predicate: Callable[[VehicleState], bool], timeout_s: float, *, what: str = ""
    ) -> VehicleState:
        """Wait until ``predicate(state)`` holds; returns that state.

        Re-evaluated on every telemetry update and at least every 0.25 s (so predicates on
        ``heartbeat_age_s`` work). Raises :class:`WaitTimeout` or :class:`LinkClosed`.
        """
        deadline = self._loop.time() + timeout_s
        state = self.state
        while not predicate(state):
            if self._conn.closed:
                raise LinkClosed(self._conn.close_reason)
            remaining = deadline - self._loop.time()
            if remaining <= 0:
                raise WaitTimeout(
                    f"{self.name}: {what or 'condition'} not met within {timeout_s} s "
                    f"(heartbeat age {state.heartbeat_age_s:.1f} s, mode "
                    f"{state.heartbeat.mode_name if state.heartbeat else '?'}, armed {state.armed})"
                )
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(remaining, 0.25)):
                    await self._updated.wait()
            state = self.state
        return state

    async def wait_heartbeat(self, timeout_s: float) -> VehicleState:
        """Wait for the next autopilot HEARTBEAT."""
        count = self._hb_count
        return await self.wait_for(lambda s: s.heartbeat_count > count, timeout_s, what="a heartbeat")

    @contextlib.contextmanager
    def subscribe(self, types: Collection[str] | None = None, *, maxsize: int = 256) -> Iterator[MessageSubscription]:
        """Scoped subscription to this sysid's raw messages (type names, e.g. ``{"STATUSTEXT"}``)."""
        wanted = frozenset(types) if types is not None else None

        def pred(msg: MavMessage) -> bool:
            return wanted is None or msg.get_type() in wanted

        with self._expect(pred, maxsize=maxsize, ids=None if wanted is None else message_ids(wanted)) as box:
            yield MessageSubscription(box)

    # -- commands -----------------------------------------------------------------------------
    async def command_long(
        self, command: int, params: tuple[float, ...] | list[float] = (), *, policy: CommandPolicy | None = None
    ) -> CommandAck:
        """Raw COMMAND_LONG to this vehicle's autopilot; unset params NaN."""
        return await self._conn.commands.command_long(self.sysid, self.compid, command, params, policy=policy)

    async def command_int(
        self,
        command: int,
        *,
        frame: int,
        params: tuple[float, ...] | list[float] = (),
        x: int = 0,
        y: int = 0,
        z: float = math.nan,
        policy: CommandPolicy | None = None,
    ) -> CommandAck:
        return await self._conn.commands.command_int(
            self.sysid, self.compid, command, frame=frame, params=params, x=x, y=y, z=z, policy=policy
        )

    async def arm(self, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_COMPONENT_ARM_DISARM p1=1. PX4 answers TEMPORARILY_REJECTED when checks fail."""
        return await self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), policy=policy)

    async def disarm(self, force: bool = False, *, policy: CommandPolicy | None = None) -> CommandAck:
        """p1=0; ``force`` adds p2=21196 (PX4 then skips the landed check: a kill in the air)."""
        params = (0.0, _FORCE_DISARM_MAGIC) if force else (0.0,)
        return await self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, params, policy=policy)

    async def takeoff(self, alt_m: float | None = None, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_NAV_TAKEOFF to ``alt_m`` metres above home, or to MIS_TAKEOFF_ALT if None.

        PX4 reads param7 as an AMSL altitude (navigator takeoff.cpp), so a relative altitude is
        converted with HOME_POSITION; raises :class:`VehicleNotReady` if no home is known yet.
        ``None`` sends param7 = NaN, as MAVSDK does.
        """
        if alt_m is None:
            return await self.takeoff_amsl(None, policy=policy)
        if not math.isfinite(alt_m):
            raise ValueError(f"takeoff altitude must be finite, got {alt_m!r}")
        if self._home is None:
            raise VehicleNotReady(f"{self.name}: no HOME_POSITION yet; cannot convert {alt_m} m above home to AMSL")
        return await self.takeoff_amsl(self._home.alt_amsl_m + alt_m, policy=policy)

    async def takeoff_amsl(self, alt_amsl_m: float | None, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_NAV_TAKEOFF with param7 = ``alt_amsl_m`` (NaN if None); other params NaN."""
        p7 = math.nan if alt_amsl_m is None else float(alt_amsl_m)
        params = (math.nan,) * 6 + (p7,)
        return await self.command_long(mavlink2.MAV_CMD_NAV_TAKEOFF, params, policy=policy)

    async def set_mode(
        self, mode: Px4Mode, *, confirm_timeout_s: float | None = None, policy: CommandPolicy | None = None
    ) -> CommandAck:
        """MAV_CMD_DO_SET_MODE (p1=1 custom, p2 main, p3 sub).

        With ``confirm_timeout_s`` also waits for a HEARTBEAT showing the mode (WaitTimeout).
        """
        params = self.autopilot.set_mode_params(mode)
        ack = await self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, params, policy=policy)
        if confirm_timeout_s is not None:
            await self.wait_for(lambda s: s.mode is mode, confirm_timeout_s, what=f"heartbeat in {mode.label}")
        return ack

    async def hold(self, *, confirm_timeout_s: float | None = None, policy: CommandPolicy | None = None) -> CommandAck:
        """Hold = AUTO.LOITER via DO_SET_MODE (as MAVSDK's hold())."""
        return await self.set_mode(Px4Mode.AUTO_LOITER, confirm_timeout_s=confirm_timeout_s, policy=policy)

    async def return_to_launch(
        self, *, confirm_timeout_s: float | None = None, policy: CommandPolicy | None = None
    ) -> CommandAck:
        return await self.set_mode(Px4Mode.AUTO_RTL, confirm_timeout_s=confirm_timeout_s, policy=policy)

    async def land(self, *, policy: CommandPolicy | None = None) -> CommandAck:
        """MAV_CMD_NAV_LAND with all params NaN (land where it is)."""
        return await self.command_long(mavlink2.MAV_CMD_NAV_LAND, (math.nan,) * 7, policy=policy)

    async def set_message_interval(
        self, msg_id: int, rate_hz: float | None, *, policy: CommandPolicy | None = None
    ) -> CommandAck:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0 sets it, 0 stops the stream, None restores
        the default. Unused params are NaN (PX4 fails the command if param3/4/7 are nonzero)."""
        if rate_hz is None:
            interval_us = 0.0
        elif rate_hz == 0:
            interval_us = -1.0
        elif math.isfinite(rate_hz) and rate_hz > 0:
            interval_us = 1e6 / rate_hz
        else:
            raise ValueError(f"rate_hz must be > 0, 0 (stop) or None (default), got {rate_hz!r}")
        return await self.command_long(
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us), policy=policy
        )

    async def request_message(
        self,
        msg_id: int,
        *,
        wait_s: float | None = None,
        params: tuple[float, ...] = (),
        policy: CommandPolicy | None = None,
    ) -> MavMessage | None:
        """MAV_CMD_REQUEST_MESSAGE (512). With ``wait_s``, also waits for (and returns) the message
        itself from the autopilot component; the matcher is registered before the command is sent."""
        if len(params) > 6:
            raise ValueError("at most 6 extra params")

        def pred(msg: MavMessage) -> bool:
            return bool(message_id(msg) == msg_id and msg.get_srcComponent() == self.compid)

        with self._expect(pred, maxsize=4, ids=frozenset({int(msg_id)})) as box:
            await self.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, (float(msg_id), *params), policy=policy)
            if wait_s is None:
                return None
            msg = await box.get_until(self._loop.time() + wait_s)
            if msg is None:
                raise WaitTimeout(f"{self.name}: message {msg_id} not received within {wait_s} s of the request")
            return msg

    # -- parameters ---------------------------------------------------------------------------
    async def param_get(self, name: str, *, timeout_s: float = 0.5, retries: int = 3) -> ParamValue:
        """PARAM_REQUEST_READ by name; PX4 bytewise encoding decoded (INT32 → int)."""
        pid = param_id_bytes(name)
        async with self._param_lock(name):
            with self._expect(self._param_pred(name), maxsize=8, ids=frozenset()) as box:
                for _attempt in range(retries + 1):
                    self._send(mavlink2.MAVLink_param_request_read_message(self.sysid, self.compid, pid, -1))
                    msg = await box.get_until(self._loop.time() + timeout_s)
                    if msg is not None:
                        return _param_value(msg)
        raise ParamTimeout(name, f"no PARAM_VALUE after {retries + 1} requests")

    async def param_set(
        self,
        name: str,
        value: float | int,
        *,
        param_type: int | None = None,
        timeout_s: float = 0.5,
        retries: int = 4,
    ) -> ParamValue:
        """PARAM_SET with PX4 bytewise encoding, confirmed by the PARAM_VALUE echo.

        ``param_type`` defaults to INT32 for ``int`` and REAL32 for ``float`` values (it must
        match the parameter's type on the vehicle). Raises :class:`ParamError` if the vehicle
        echoes a different value, :class:`ParamTimeout` if it never answers.
        """
        if param_type is None:
            if isinstance(value, bool):
                raise TypeError("bool is not a parameter value; pass 0 or 1")
            param_type = mavlink2.MAV_PARAM_TYPE_INT32 if isinstance(value, int) else mavlink2.MAV_PARAM_TYPE_REAL32
        want = encode_param_value(value, param_type)
        codec = self._conn.codec
        other: ParamValue | None = None
        async with self._param_lock(name):
            with self._expect(self._param_pred(name), maxsize=8, ids=frozenset()) as box:
                for _attempt in range(retries + 1):
                    # Re-encoded per try: a signed frame must not be replayed with an old timestamp.
                    data = codec.encode_param_set(self.sysid, self.compid, name, value, param_type)
                    self._conn._send_bytes(data, self._addr)
                    deadline = self._loop.time() + timeout_s
                    msg = await box.get_until(deadline)
                    while msg is not None:
                        if param_value_bytes(msg) == want:
                            return _param_value(msg)
                        other = _param_value(msg)
                        msg = await box.get_until(deadline)
        if other is not None:
            raise ParamError(name, f"vehicle kept {other.value!r} (type {other.param_type}) instead of {value!r}")
        raise ParamTimeout(name, f"no PARAM_VALUE echo after {retries + 1} PARAM_SETs")

    def _param_pred(self, name: str) -> Callable[[MavMessage], bool]:
        def pred(msg: MavMessage) -> bool:
            return bool(
                msg.get_type() == "PARAM_VALUE" and msg.get_srcComponent() == self.compid and msg.param_id == name
            )

        return pred

    def _param_lock(self, name: str) -> asyncio.Lock:
        return self._param_locks.setdefault(name, asyncio.Lock())

    # -- offboard setpoints -------------------------------------------------------------------
    def send_setpoint(self, setpoint: LocalNedSetpoint) -> int:
        """Send one SET_POSITION_TARGET_LOCAL_NED (frame 1, targeted at this autopilot).

        Returns the type_mask. Raises LinkClosed when the link is closed, ValueError for a setpoint
        with a non-finite component (nothing is sent; a :class:`SetpointStream` holds instead).
        """
        if setpoint.problem is not None:
            raise ValueError(f"{self.name}: setpoint not sent: {setpoint.problem}")
        mask = setpoint.type_mask
        x, y, z = _fields(setpoint.pos_ned_m)
        vx, vy, vz = _fields(setpoint.vel_ned_m_s)
        ax, ay, az = _fields(setpoint.acc_ned_m_s2)
        yaw = 0.0 if setpoint.yaw_rad is None else float(setpoint.yaw_rad)
        yaw_rate = 0.0 if setpoint.yaw_rate_rad_s is None else float(setpoint.yaw_rate_rad_s)
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(
            self._conn.time_boot_ms(),
            self.sysid,
            self.compid,
            MAV_FRAME_LOCAL_NED,
            mask,
            x, y, z, vx, vy, vz, ax, ay, az,
            yaw,
            yaw_rate,
        )  # fmt: skip
        self._send(msg)
        return mask

    def send_setpoint_local_ned(
        self,
        *,
        pos_ned_m: OptVec3 | None = None,
        vel_ned_m_s: OptVec3 | None = None,
        acc_ned_m_s2: OptVec3 | None = None,
        yaw_rad: float | None = None,
        yaw_rate_rad_s: float | None = None,
    ) -> int:
        """Keyword form of :meth:`send_setpoint`; e.g. planar capture (mask 2339)::

        link.send_setpoint_local_ned(pos_ned_m=(None, None, -10.0), vel_ned_m_s=(vx, vy, None),
                                     acc_ned_m_s2=(ax, ay, None), yaw_rad=0.0)
        """
        return self.send_setpoint(
            LocalNedSetpoint(
                pos_ned_m=pos_ned_m,
                vel_ned_m_s=vel_ned_m_s,
                acc_ned_m_s2=acc_ned_m_s2,
                yaw_rad=yaw_rad,
                yaw_rate_rad_s=yaw_rate_rad_s,
            )
        )

    def setpoint_stream(self, rate_hz: float = 20.0, max_age_s: float = 0.25) -> SetpointStream:
        """An async context manager streaming setpoints with a stale-setpoint hold (see SetpointStream)."""
        return SetpointStream(self, rate_hz=rate_hz, max_age_s=max_age_s)

    # -- internals ----------------------------------------------------------------------------
    def _send(self, msg: MavMessage) -> None:
        self._conn._send_message(msg, self._addr)

    @contextlib.contextmanager
    def _expect(
        self, predicate: Callable[[MavMessage], bool], *, maxsize: int, ids: frozenset[int] | None = None
    ) -> Iterator[Mailbox[MavMessage]]:
        """A mailbox of the messages ``predicate`` takes; ``ids``: the message ids it can take
        beyond USED_MESSAGE_IDS (None: any), decoded while it lasts."""
        box: Mailbox[MavMessage] = Mailbox(maxsize)
        if self._conn.closed:
            box.close(self._conn.close_reason)
        matcher = Matcher(predicate, box)
        self._matchers.append(matcher)
        self._conn._want(ids, +1)
        try:
            yield box
        finally:
            self._conn._want(ids, -1)
            self._matchers.remove(matcher)

    def _notify(self) -> None:
        self._updated.set()
        self._updated.clear()

    def _on_closed(self, reason: str) -> None:
        for matcher in self._matchers:
            matcher.box.close(reason)
        self._notify()

    def _handle(self, msg: MavMessage, addr: Address | None) -> None:
        mtype: str = msg.get_type()
        autopilot = msg.get_srcComponent() == self.compid
        pin = False
        if addr is not None and addr != self._addr:
            if self._addr is not None and not self._conn._address_change_allowed(self, msg, addr):
                self._reject_address(addr, mtype)
                return
            # not pinned yet: the first autopilot HEARTBEAT pins (once it passes the gate, below)
            pin = self._addr is not None or (autopilot and mtype == "HEARTBEAT")
        now = self._loop.time()
        if autopilot:
            reason = self._gate.check(mtype, msg, now)
            if reason is not None:
                self._reject_sample(mtype, reason, now)
                return
            if mtype == "LOCAL_POSITION_NED":
                self._implausible_since = None
        if pin:
            if self._addr is None:
                _log.info("%s: address pinned to %s", self.name, _fmt_addr(addr))
            else:
                _log.warning("%s: address moved %s → %s (signed)", self.name, _fmt_addr(self._addr), _fmt_addr(addr))
            self._addr = addr
        self.message_counts[mtype] += 1
        for matcher in tuple(self._matchers):
            if matcher.predicate(msg):
                matcher.box.put(msg)
        if not autopilot:
            return
        handler = HANDLERS.get(mtype)
        if handler is not None:
            handler(self, msg, now)
            self._notify()

    def _reject_address(self, addr: Address, mtype: str) -> None:
        self.rejected["address"] += 1
        if addr in self._rejected_sources or len(self._rejected_sources) >= _MAX_EVENT_SOURCES:
            return
        self._rejected_sources.add(addr)
        _log.warning(
            "%s: dropping frames with its sysid from %s (pinned to %s), first a %s",
            self.name, _fmt_addr(addr), _fmt_addr(self._addr), mtype,
        )
        self._conn._event("address_rejected", self.sysid, {"source": _fmt_addr(addr), "pinned": _fmt_addr(self._addr),
                                                           "message": mtype})

    def _reject_sample(self, mtype: str, reason: str, now: float) -> None:
        key = f"{mtype}:{reason}"
        self.rejected[key] += 1
        if mtype == "LOCAL_POSITION_NED" and self._implausible_since is None:
            self._implausible_since = self._local.rx_t_s if self._local is not None else now
        # one line per episode: a drop after EPISODE_GAP_S without one of this type starts a new one
        last = self._episode_t.get(mtype)
        self._episode_t[mtype] = now
        if last is None or now - last > _EPISODE_GAP_S:
            _log.warning("%s: implausible %s (%s): dropped (%d so far)", self.name, mtype, reason, self.rejected[key])
            self._conn._event("telemetry_rejected", self.sysid, {"message": mtype, "reason": reason,
                                                                 "count": self.rejected[key]})


_EPISODE_GAP_S: Final = 2.0
"""Drops of one message type closer together than this are one episode (one log line, one event)."""
_MAX_EVENT_SOURCES: Final = 64
"""Distinct foreign addresses (or phantom sysids) given an event each; beyond that only counted."""


def _fmt_addr(addr: Address | None) -> str:
    if addr is None:
        return "?"
    return f"{addr[0]}:{addr[1]}" if len(addr) >= 2 else str(addr)


def _param_value(msg: MavMessage) -> ParamValue:
    ptype = int(msg.param_type)
    return ParamValue(
        name=str(msg.param_id),
        value=decode_param_value(param_value_bytes(msg), ptype),
        param_type=ptype,
        index=int(msg.param_index),
        count=int(msg.param_count),
    )

