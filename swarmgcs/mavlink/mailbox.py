"""Scoped registrations for received MAVLink messages: a bounded drop-oldest :class:`Mailbox` with a
wake-up event and a closed state, the :class:`Matcher` a vehicle link offers each message to, and
the public :class:`MessageSubscription` (``VehicleLink.subscribe``)."""

from __future__ import annotations

import asyncio
import collections
import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from swarmgcs.mavlink.commands import LinkClosed
from swarmgcs.mavlink.types import MavMessage, WaitTimeout

__all__ = ["Mailbox", "Matcher", "MessageSubscription"]

T = TypeVar("T")


class Mailbox(Generic[T]):
    """Bounded drop-oldest queue with a wake-up event and a closed state."""

    __slots__ = ("_maxsize", "closed_reason", "dropped", "event", "items")

    def __init__(self, maxsize: int) -> None:
        self.items: collections.deque[T] = collections.deque()
        self._maxsize = maxsize
        self.event = asyncio.Event()
        self.closed_reason: str | None = None
        self.dropped = 0

    def put(self, item: T) -> None:
        if len(self.items) >= self._maxsize:
            self.items.popleft()
            self.dropped += 1
        self.items.append(item)
        self.event.set()

    def close(self, reason: str) -> None:
        self.closed_reason = reason
        self.event.set()

    async def get_until(self, deadline: float) -> T | None:
        if not self.items and self.closed_reason is None:
            self.event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(deadline):
                    await self.event.wait()
        if self.items:
            return self.items.popleft()
        if self.closed_reason is not None:
            raise LinkClosed(self.closed_reason)
        return None


class MessageSubscription:
    """Received messages of one vehicle (all components), bounded, oldest dropped when full."""

    def __init__(self, box: Mailbox[MavMessage]) -> None:
        self._box = box

    @property
    def dropped(self) -> int:
        return self._box.dropped

    def get_nowait(self) -> MavMessage | None:
        return self._box.items.popleft() if self._box.items else None

    async def get(self, timeout_s: float) -> MavMessage:
        """The next message; raises WaitTimeout, or LinkClosed once closed and drained."""
        msg = await self._box.get_until(asyncio.get_running_loop().time() + timeout_s)
        if msg is None:
            raise WaitTimeout(f"no message within {timeout_s} s")
        return msg


@dataclass(slots=True)
class Matcher:
    """A registration: messages the predicate accepts go to the box."""

    predicate: Callable[[MavMessage], bool]
    box: Mailbox[MavMessage]


# --------------------------------------------------------------------------------------------
