"""MQTT telemetry out and operator commands in (aiomqtt), never in the way of control.

Topics under ``<topic_prefix>/<mission>/`` (docs/telemetry.md, payloads in docs/telemetry.md):

- ``status`` — retained ``{"state": "online"|"offline", "t_s", "mission", ...}``; the broker
  publishes the retained last-will ``{"state": "offline", "reason": "connection lost"}`` when the
  ground station dies or its link goes silent (1.5 × keepalive); a clean exit publishes
  ``{"state": "offline", "reason": "shutdown"}``. While online it is refreshed every
  ``status_interval_s`` with the counters.
- ``vehicle/<id>/state`` — per vehicle, at most ``state_rate_hz`` (QoS 0, not retained).
- ``events`` — QoS 1, never rate-limited.
- ``cmd`` — operator commands in: ``{"id": str, "action": "hold"|"land"|"resume",
  "vehicles": "all" | [ids], "expires_s": float (optional)}``; QoS 1.
- ``cmd/ack`` — ``{"id", "ok", "reason", "t_s"}``; every command gets exactly one: malformed,
  unknown, duplicate and retained commands are rejected here automatically; a command still
  waiting ``expires_s`` (default ``command_max_age_s``, 5 s) after it arrived is dropped with
  ``expired`` and a waiting hold/resume is dropped with ``superseded`` when a newer hold/resume
  for the same vehicles arrives (a flood of hold/resume pairs leaves at most one to execute); the
  caller acknowledges the commands it takes from :attr:`Telemetry.commands` with :meth:`Telemetry.ack`.

Authorisation is the broker's: username/password (a mosquitto ``password_file``,
``allow_anonymous false``) and optionally TLS (``tls = true`` or ``tls = {ca, cert, key}``: the
broker verified against the CA, and a client certificate when given); the broker's ACL file
decides who may write ``cmd`` (operators) and who only reads (dashboards) (docs/telemetry.md).

Non-blocking contract: :meth:`Telemetry.publish_state`, :meth:`Telemetry.publish_event` and
:meth:`Telemetry.ack` are synchronous, O(1), never await and never raise; call them from the
event-loop thread. They encode to JSON and append to one bounded queue (``queue_size``) drained
by a background task; when the queue is full the oldest *state* is dropped first, events and
acks only when no state is left to drop (both counted). The connection is retried forever with
capped, jittered exponential backoff; a lost broker only costs dropped states.

The commands' schema, the check of one payload and their queue are ``swarmgcs/operator_commands.py``.
The rest is one unit: the outbound queue, its counters and the broker session share one state and
one background task.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import random
import socket
import ssl
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import aiomqtt
import msgspec
import numpy as np

from swarmgcs.config import Mqtt
from swarmgcs.operator_commands import MAX_EXPIRES_S, Action, CommandQueue, OperatorCommand, decode_command

__all__ = [
    "Action",
    "CommandQueue",
    "OperatorCommand",
    "Telemetry",
    "TelemetryStats",
    "Topics",
]

_log = logging.getLogger(__name__)

_SEEN_IDS = 1024  # command ids remembered to refuse duplicates


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, set | frozenset | tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")



@dataclass(frozen=True, slots=True)
class TelemetryStats:
    """Counters of a :class:`Telemetry` (a snapshot)."""

    published: int  # messages handed to the broker connection
    dropped_states: int  # states dropped because the queue was full
    dropped_events: int  # events/acks dropped because the queue was full of events
    rate_limited: int  # publish_state calls skipped by the per-vehicle rate limit
    encode_errors: int  # payloads that could not be encoded to JSON
    queued: int  # messages waiting
    commands_accepted: int
    commands_rejected: int
    commands_expired: int  # accepted, but waited longer than their expires_s: dropped unexecuted
    commands_superseded: int  # accepted hold/resume dropped unexecuted for a newer one
    connects: int  # successful connections
    reconnects: int  # successful connections after the first
    connect_failures: int  # failed connection attempts
    connected: bool
    last_error: str | None

    @property
    def dropped(self) -> int:
        return self.dropped_states + self.dropped_events


@dataclass(frozen=True, slots=True)
class Topics:
    """The topic names of one mission."""

    base: str

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def cmd(self) -> str:
        return f"{self.base}/cmd"

    @property
    def cmd_ack(self) -> str:
        return f"{self.base}/cmd/ack"

    def state(self, vehicle: int) -> str:
        return f"{self.base}/vehicle/{vehicle}/state"


@dataclass(slots=True)
class _Out:
    topic: str
    payload: bytes
    qos: int
    retain: bool
    priority: bool


class Telemetry:
    """MQTT publisher / operator-command subscriber of one mission.

    ::

        async with Telemetry(mission.mqtt, mission.name, known_vehicles=range(n)) as tm:
            tm.publish_state(0, {"mode": "OFFBOARD", "armed": True, "pos_enu_m": [...], ...})
            tm.publish_event({"kind": "violation", "vehicle": 0, "text": "s < 1"})
            cmd = await tm.commands.get()          # OperatorCommand
            tm.ack(cmd.id, True, "landing 3 vehicles")

    Entering starts the background link task (it does not wait for the broker: use
    :meth:`wait_connected` if you want to); exiting publishes the retained ``offline`` status
    (bounded by ``close_timeout_s``) and stops it.

    Args:
        config: the mission's ``[mqtt]`` table.
        mission: mission name (topic level under the prefix).
        known_vehicles: ids accepted in commands and used for ``"all"``.
        client_id: MQTT client identifier (default ``swarmgcs-<mission>-<pid>``).
        keepalive_s: MQTT keepalive; the broker fires the last-will after 1.5× this of silence.
        timeout_s: per-operation timeout (connect, QoS-1 publish acks).
        backoff_initial_s, backoff_max_s: reconnect backoff (doubling, ±20 % jitter, capped).
        status_interval_s: how often the retained ``online`` status is refreshed with counters.
        command_queue_size: bound of :attr:`commands`; commands beyond it are rejected ("busy").
        command_max_age_s: how long a command without ``expires_s`` may wait in :attr:`commands`
            before it is dropped as ``expired`` (``clock`` seconds).
        close_timeout_s: how long exit may take to flush and publish ``offline``.
        clock: monotonic clock (s) used for the state rate limit (injectable for tests).
    """

    def __init__(
        self,
        config: Mqtt,
        mission: str,
        known_vehicles: Iterable[int] = (),
        *,
        client_id: str | None = None,
        keepalive_s: int = 10,
        timeout_s: float = 5.0,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 10.0,
        status_interval_s: float = 5.0,
        command_queue_size: int = 64,
        command_max_age_s: float = 5.0,
        close_timeout_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.mission = mission
        self.topics = Topics(f"{config.topic_prefix.rstrip('/')}/{mission}")
        self._known: frozenset[int] = frozenset(int(v) for v in known_vehicles)
        self._client_id = client_id or f"swarmgcs-{mission}-{os.getpid()}"
        self._keepalive_s = keepalive_s
        self._timeout_s = timeout_s
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._status_interval_s = status_interval_s
        self._close_timeout_s = close_timeout_s
        self._clock = clock
        self._period_s = 1.0 / config.state_rate_hz
        self._queue_size = config.queue_size
        self._enc = msgspec.json.Encoder(enc_hook=_enc_hook)

        self._command_max_age_s = command_max_age_s
        self.commands = CommandQueue(command_queue_size, self._drop_command, clock)

        self._states: deque[_Out] = deque()
        self._prio: deque[_Out] = deque()
        self._next_due: dict[int, float] = {}
        self._state_topic: dict[int, str] = {}
        self._pending: set[str] = set()
        self._seen: deque[str] = deque()
        self._seen_set: set[str] = set()
        self._wake = asyncio.Event()
        self._closing_evt = asyncio.Event()
        self._connected_evt = asyncio.Event()
        self._closing = False
        self._closed = False
        self._tg: asyncio.TaskGroup | None = None
        self._link_task: asyncio.Task[None] | None = None
        self._started_unix_s = time.time()
        self._session_connected = False

        self._published = 0
        self._dropped_states = 0
        self._dropped_events = 0
        self._rate_limited = 0
        self._encode_errors = 0
        self._accepted = 0
        self._rejected = 0
        self._expired = 0
        self._superseded = 0
        self._connects = 0
        self._connect_failures = 0
        self._last_error: str | None = None

    # -- properties -------------------------------------------------------------------------

    @property
    def known_vehicles(self) -> frozenset[int]:
        return self._known

    @known_vehicles.setter
    def known_vehicles(self, ids: Iterable[int]) -> None:
        self._known = frozenset(int(v) for v in ids)

    @property
    def connected(self) -> bool:
        return self._connected_evt.is_set()

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(
            published=self._published,
            dropped_states=self._dropped_states,
            dropped_events=self._dropped_events,
            rate_limited=self._rate_limited,
            encode_errors=self._encode_errors,
            queued=len(self._states) + len(self._prio),
            commands_accepted=self._accepted,
            commands_rejected=self._rejected,
            commands_expired=self._expired,
            commands_superseded=self._superseded,
            connects=self._connects,
            reconnects=max(0, self._connects - 1),
            connect_failures=self._connect_failures,
            connected=self.connected,
            last_error=self._last_error,
        )

    async def wait_connected(self) -> None:
        """Wait until connected to the broker (bound it with ``asyncio.timeout``)."""
        await self._connected_evt.wait()

    # -- lifecycle --------------------------------------------------------------------------

    async def __aenter__(self) -> Telemetry:
        if self._tg is not None:
            raise RuntimeError("Telemetry is not reentrant")
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._link_task = self._tg.create_task(self._link(), name=f"telemetry.{self.mission}.link")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._tg is not None and self._link_task is not None
        self._closing = True
        self._closing_evt.set()
        self._wake.set()
        try:
            # asyncio.wait neither cancels the task nor raises its exception when it times out
            # or when we are cancelled; the finally below does the cancelling.
            await asyncio.wait({self._link_task}, timeout=self._close_timeout_s)
        finally:
            self._link_task.cancel()
            self._closed = True
            # The caller's exception (if any) propagates unchanged: the task group only waits
            # for its (cancelled) children here.
            await self._tg.__aexit__(None, None, None)

    # -- hot path (sync, non-blocking) ------------------------------------------------------

    def state_due(self, vehicle: int) -> bool:
        """Whether :meth:`publish_state` would accept a state for ``vehicle`` now (no side effects).

        Lets the caller skip building the state dict on ticks the rate limit would discard.
        """
        return self._clock() >= self._next_due.get(vehicle, -math.inf)

    def publish_state(self, vehicle: int, state: Mapping[str, Any]) -> bool:
        """Queue the state of one vehicle, rate-limited to ``state_rate_hz``.

        Returns True if queued, False if skipped by the rate limit (or refused). The payload is
        ``{"vehicle": id, "t_s": unix time, **state}`` (the caller's keys win).
        """
        now = self._clock()
        due = self._next_due.get(vehicle, -math.inf)
        if now < due:
            self._rate_limited += 1
            return False
        period = self._period_s
        # Keep the schedule (average rate exact under jitter); restart it after a long gap.
        self._next_due[vehicle] = due + period if now - due < period else now + period
        topic = self._state_topic.get(vehicle)
        if topic is None:
            topic = self._state_topic[vehicle] = self.topics.state(vehicle)
        payload = self._encode({"vehicle": vehicle, "t_s": time.time(), **state})
        if payload is None:
            return False
        return self._push(_Out(topic, payload, 0, False, False))

    def publish_event(self, event: Mapping[str, Any]) -> bool:
        """Queue an event (QoS 1, never rate-limited). Payload ``{"t_s": unix time, **event}``."""
        payload = self._encode({"t_s": time.time(), **event})
        if payload is None:
            return False
        return self._push(_Out(self.topics.events, payload, 1, False, True))

    def ack(self, cmd_id: str, ok: bool, reason: str = "") -> bool:
        """Acknowledge a delivered command on ``cmd/ack``; False if ``cmd_id`` is not pending."""
        if cmd_id not in self._pending:
            _log.warning("mqtt: ack for unknown or already acknowledged command %r ignored", cmd_id)
            return False
        self._pending.discard(cmd_id)
        self._push_ack(cmd_id, ok, reason)
        return True

    def _encode(self, obj: Mapping[str, Any]) -> bytes | None:
        try:
            return self._enc.encode(obj)
        except (TypeError, ValueError, OverflowError) as err:
            self._encode_errors += 1
            if self._encode_errors <= 10 or self._encode_errors % 1000 == 0:
                _log.warning("mqtt: payload not JSON-encodable (%s); %d so far", err, self._encode_errors)
            return None

    def _push(self, item: _Out) -> bool:
        if self._closed:
            if item.priority:
                self._dropped_events += 1
            else:
                self._dropped_states += 1
            return False
        if len(self._states) + len(self._prio) >= self._queue_size:
            if self._states:
                self._states.popleft()
                self._dropped_states += 1
            elif not item.priority:
                self._dropped_states += 1
                return False
            else:
                self._prio.popleft()
                self._dropped_events += 1
        (self._prio if item.priority else self._states).append(item)
        self._wake.set()
        return True

    def _push_ack(self, cmd_id: str | None, ok: bool, reason: str) -> None:
        payload = self._enc.encode({"id": cmd_id, "ok": ok, "reason": reason, "t_s": time.time()})
        self._push(_Out(self.topics.cmd_ack, payload, 1, False, True))

    def _pop(self) -> _Out | None:
        if self._prio:
            return self._prio.popleft()
        if self._states:
            return self._states.popleft()
        return None

    # -- commands ---------------------------------------------------------------------------

    def _reject(self, cmd_id: str | None, reason: str) -> None:
        self._rejected += 1
        _log.warning("mqtt: command %r rejected: %s", cmd_id, reason)
        self._push_ack(cmd_id, False, reason)

    def _handle_command(self, payload: object, *, retained: bool) -> None:
        cmd_id, wire = decode_command(payload, retained=retained)
        if isinstance(wire, str):
            self._reject(cmd_id, wire)
            return
        assert cmd_id is not None
        if cmd_id in self._seen_set:
            self._reject(cmd_id, "duplicate command id")
            return
        max_age = self._command_max_age_s
        if wire.expires_s is not None:
            if not (math.isfinite(wire.expires_s) and 0.0 < wire.expires_s <= MAX_EXPIRES_S):
                self._reject(cmd_id, f"invalid command: 'expires_s' must be in (0, {MAX_EXPIRES_S:g}] seconds")
                return
            max_age = wire.expires_s
        self._remember(cmd_id)
        if wire.vehicles == "all":
            vehicles = tuple(sorted(self._known))
            all_vehicles = True
        else:
            if not wire.vehicles:
                self._reject(cmd_id, "'vehicles' must be \"all\" or a non-empty list of vehicle ids")
                return
            unknown = sorted(set(wire.vehicles) - self._known)
            if unknown:
                self._reject(cmd_id, f"unknown vehicle ids {unknown} (known: {sorted(self._known)})")
                return
            vehicles = tuple(sorted(set(wire.vehicles)))
            all_vehicles = False
        cmd = OperatorCommand(cmd_id, wire.action, vehicles, all_vehicles, time.time(),
                              self._clock() + max_age, max_age)
        self._pending.add(cmd_id)
        try:
            self.commands.put_nowait(cmd)
        except asyncio.QueueFull:
            self._pending.discard(cmd_id)
            self._reject(cmd_id, "busy: command queue full")
            return
        self._accepted += 1

    def _drop_command(self, cmd: OperatorCommand, reason: str) -> None:
        """A queued command dropped unexecuted (expired or superseded): its one ack."""
        if reason.startswith("expired"):
            self._expired += 1
        elif reason.startswith("superseded"):
            self._superseded += 1
        _log.warning("mqtt: command %r (%s) dropped: %s", cmd.id, cmd.action, reason)
        self._pending.discard(cmd.id)
        self._push_ack(cmd.id, False, reason)

    def _remember(self, cmd_id: str) -> None:
        self._seen.append(cmd_id)
        self._seen_set.add(cmd_id)
        if len(self._seen) > _SEEN_IDS:
            self._seen_set.discard(self._seen.popleft())

    # -- link -------------------------------------------------------------------------------

    def _status(self, state: Literal["online", "offline"], reason: str | None = None) -> bytes:
        st = self.stats
        body: dict[str, Any] = {
            "state": state,
            "t_s": time.time(),
            "mission": self.mission,
            "started_t_s": self._started_unix_s,
            "vehicles": len(self._known),
        }
        if reason is not None:
            body["reason"] = reason
        if state == "online":
            body["stats"] = {
                "published": st.published,
                "dropped": st.dropped,
                "reconnects": st.reconnects,
                "commands_accepted": st.commands_accepted,
                "commands_rejected": st.commands_rejected,
            }
        return self._enc.encode(body)

    def _tls_context(self) -> ssl.SSLContext | None:
        """None (plain TCP), or TLS that verifies the broker's certificate and host name against
        ``tls.ca`` / ``ca_file`` (the system CAs when neither is given) and, with ``tls.cert`` +
        ``tls.key``, presents this client's certificate (brokers with ``require_certificate``)."""
        tls = self.config.tls
        if tls is False:
            return None
        if tls is True:
            return ssl.create_default_context(cafile=self.config.ca_file)
        ctx = ssl.create_default_context(cafile=tls.ca or self.config.ca_file)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        if tls.cert is not None:
            ctx.load_cert_chain(tls.cert, tls.key)
        return ctx

    async def _link(self) -> None:
        backoff = self._backoff_initial_s
        failures = 0
        while not self._closing:
            try:
                await self._session()
                break  # a clean end: we are closing
            except asyncio.CancelledError:
                raise
            except Exception as err:  # MqttError, OSError, ssl errors, groups of them
                self._connected_evt.clear()
                msg = _leaf_message(err)
                self._last_error = msg
                if self._closing:
                    break
                if self._session_connected:
                    _log.warning("mqtt: connection to %s:%d lost: %s", self.config.host, self.config.port, msg)
                    backoff = self._backoff_initial_s
                    failures = 0
                else:
                    self._connect_failures += 1
                    if failures < 3 or self._connect_failures % 50 == 0:
                        _log.warning(
                            "mqtt: cannot connect to %s:%d: %s (retrying with backoff)",
                            self.config.host,
                            self.config.port,
                            msg,
                        )
                    failures += 1
            delay = backoff * random.uniform(0.8, 1.2)
            backoff = min(backoff * 2.0, self._backoff_max_s)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay):
                    await self._closing_evt.wait()
        self._connected_evt.clear()

    async def _session(self) -> None:
        self._session_connected = False
        client = aiomqtt.Client(
            self.config.host,
            self.config.port,
            username=self.config.username,
            password=self.config.password,
            identifier=self._client_id,
            will=aiomqtt.Will(
                self.topics.status,
                self._enc.encode(
                    {"state": "offline", "reason": "connection lost", "mission": self.mission, "t_s": None}
                ),
                qos=1,
                retain=True,
            ),
            clean_session=True,
            keepalive=self._keepalive_s,
            timeout=self._timeout_s,
            tls_context=self._tls_context(),
            max_queued_incoming_messages=256,
            # small messages at a few Hz: don't let Nagle + delayed ACK add ~40 ms per message
            socket_options=((socket.IPPROTO_TCP, socket.TCP_NODELAY, 1),),
            logger=_log,
        )
        async with client:
            self._session_connected = True
            self._connects += 1
            if self._connects > 1:
                _log.info("mqtt: reconnected to %s:%d", self.config.host, self.config.port)
            await client.publish(self.topics.status, self._status("online"), qos=1, retain=True)
            await client.subscribe(self.topics.cmd, qos=1)
            self._connected_evt.set()
            async with asyncio.TaskGroup() as tg:
                rx = tg.create_task(self._receive(client), name=f"telemetry.{self.mission}.rx")
                await self._send(client)
                rx.cancel()
            self._connected_evt.clear()
            with contextlib.suppress(aiomqtt.MqttError):
                await client.publish(
                    self.topics.status, self._status("offline", "shutdown"), qos=1, retain=True, timeout=1.0
                )

    async def _receive(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            if message.topic.matches(self.topics.cmd):
                self._handle_command(message.payload, retained=bool(message.retain))

    async def _send(self, client: aiomqtt.Client) -> None:
        next_status = time.monotonic() + self._status_interval_s
        while True:
            now = time.monotonic()
            if now >= next_status and not self._closing:
                await client.publish(self.topics.status, self._status("online"), qos=1, retain=True)
                next_status = now + self._status_interval_s
            item = self._pop()
            if item is None:
                if self._closing:
                    return
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(max(0.0, next_status - time.monotonic())):
                        await self._wake.wait()
                continue
            try:
                await client.publish(item.topic, item.payload, qos=item.qos, retain=item.retain)
            except BaseException:
                if item.priority:  # events and acks are re-sent after a reconnect
                    self._prio.appendleft(item)
                raise
            self._published += 1
            # A QoS 0 publish completes without suspending: without this the states of every
            # vehicle (due together) went out in one run of ~6 ms at 100 vehicles, and a control
            # tick falling due meanwhile waited for all of them.
            await asyncio.sleep(0)


def _leaf_message(err: BaseException) -> str:
    while isinstance(err, BaseExceptionGroup) and err.exceptions:
        err = err.exceptions[0]
    return f"{type(err).__name__}: {err}"
