"""Operator commands (MQTT ``cmd``, the live page): the wire schema, the check of one payload on
its own (:func:`decode_command`), the validated :class:`OperatorCommand`, and the bounded
:class:`CommandQueue` that hands them to the supervisor (expiry, hold/resume superseding).
``swarmgcs/telemetry.py`` receives them and acknowledges each one exactly once."""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import msgspec

__all__ = ["MAX_EXPIRES_S", "Action", "CommandQueue", "CommandWire", "OperatorCommand", "decode_command"]

Action = Literal["hold", "land", "resume"]
MAX_CMD_BYTES = 4096
MAX_ID_LEN = 128
MAX_EXPIRES_S = 3600.0  # the longest "expires_s" an operator may ask for


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    """A validated operator command. Acknowledge it with ``Telemetry.ack(cmd.id, ok, reason)``."""

    id: str
    action: Action
    vehicles: tuple[int, ...]  # resolved ids, sorted ("all" → every known vehicle)
    all_vehicles: bool  # the operator wrote "all"
    received_unix_s: float
    expires_monotonic_s: float = math.inf  # not executed after this (Telemetry's clock)
    max_age_s: float = math.inf  # how long it may wait (its expires_s, or the default)


class CommandQueue:
    """Operator commands waiting for the supervisor (one consumer), bounded.

    :meth:`get` skips (and reports through ``on_drop``) commands whose age exceeded their
    ``max_age_s``; :meth:`put_nowait` of a ``hold`` or ``resume`` drops every waiting hold/resume
    whose vehicles it covers (the newer one decides the outcome; ``land`` is never dropped).
    ``on_drop(cmd, reason)`` acknowledges a dropped command.
    """

    def __init__(self, maxsize: int, on_drop: Callable[[OperatorCommand, str], None],
                 clock: Callable[[], float]) -> None:
        self._items: deque[OperatorCommand] = deque()
        self._maxsize = maxsize
        self._on_drop = on_drop
        self._clock = clock
        self._nonempty = asyncio.Event()

    def qsize(self) -> int:
        return len(self._items)

    def empty(self) -> bool:
        return not self._items

    def put_nowait(self, cmd: OperatorCommand) -> None:
        """Queue ``cmd`` (superseding waiting hold/resume); raises asyncio.QueueFull when full."""
        if cmd.action in ("hold", "resume"):
            cover = set(cmd.vehicles)
            keep: deque[OperatorCommand] = deque()
            for q in self._items:
                if q.action in ("hold", "resume") and set(q.vehicles) <= cover:
                    self._on_drop(q, f"superseded by {cmd.id!r} ({cmd.action}) before it was executed")
                else:
                    keep.append(q)
            self._items = keep
        if len(self._items) >= self._maxsize:
            raise asyncio.QueueFull
        self._items.append(cmd)
        self._nonempty.set()

    def drain(self, reason: str) -> int:
        """Drop every waiting command with ``reason`` (each gets its ack); how many there were."""
        items, self._items = self._items, deque()
        for cmd in items:
            self._on_drop(cmd, reason)
        return len(items)

    async def get(self) -> OperatorCommand:
        """The oldest waiting command that has not expired (waits for one)."""
        while True:
            while not self._items:
                self._nonempty.clear()
                await self._nonempty.wait()
            cmd = self._items.popleft()
            now = self._clock()
            if now > cmd.expires_monotonic_s:
                waited = now - (cmd.expires_monotonic_s - cmd.max_age_s)
                self._on_drop(cmd, f"expired: waited {waited:.1f} s, longer than its {cmd.max_age_s:g} s")
                continue
            return cmd


class CommandWire(msgspec.Struct, forbid_unknown_fields=True):
    """A ``cmd`` payload as the operator sends it (unknown keys refused)."""

    id: str
    action: Action
    vehicles: Literal["all"] | list[int]
    expires_s: float | None = None



def decode_command(payload: object, *, retained: bool) -> tuple[str | None, CommandWire | str]:
    """One ``cmd`` payload checked on its own (size, JSON, an object, its ``id``, not retained, the
    schema): ``(id, wire)``, or ``(id or None, why it is refused)``. What depends on the ground
    station's state (duplicate ids, ``expires_s`` bounds, known vehicles) ``Telemetry`` checks."""
    if isinstance(payload, str):
        raw = payload.encode()
    elif isinstance(payload, bytes | bytearray):
        raw = bytes(payload)
    else:
        return None, "payload must be a JSON object"
    if len(raw) > MAX_CMD_BYTES:
        return None, f"payload too large ({len(raw)} bytes > {MAX_CMD_BYTES})"
    try:
        obj = msgspec.json.decode(raw)
    except msgspec.DecodeError as err:
        return None, f"malformed JSON: {err}"
    if not isinstance(obj, dict):
        return None, "command must be a JSON object"
    raw_id = obj.get("id")
    cmd_id = raw_id if isinstance(raw_id, str) and 0 < len(raw_id) <= MAX_ID_LEN else None
    if cmd_id is None:
        return None, f"'id' must be a non-empty string of at most {MAX_ID_LEN} characters"
    if retained:
        return cmd_id, "retained command ignored (publish commands without the retain flag)"
    try:
        wire = msgspec.convert(obj, CommandWire)
    except msgspec.ValidationError as err:
        return cmd_id, f"invalid command: {err}"
    return cmd_id, wire
