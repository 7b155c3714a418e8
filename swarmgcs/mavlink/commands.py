"""The MAVLink command protocol (COMMAND_LONG / COMMAND_INT → COMMAND_ACK), ground-station side.

- A pending-ack table keyed by ``(target sysid, target compid, command)``; an entry is registered
  before the first send and removed in ``finally`` (a scoped registration, as in skybrush).
- A deadline per try (``CommandPolicy.timeout_s``, 0.5 s like MAVSDK) and bounded retries; each
  resend of a COMMAND_LONG increments ``confirmation`` as the protocol says.
- ``MAV_RESULT_IN_PROGRESS`` stops resending and extends the wait (3 s per progress ACK, capped).
- ACKs are matched on command id plus the sender's sysid/compid, and must be addressed to us
  (target 0 or our own ids); others are ignored. A target compid of 0 matches any compid.
- Duplicate ACKs are ignored: the first final ACK ends the exchange, and the next command with
  the same (target, command id) waits ``duplicate_ack_window_s`` after it, so that PX4's second
  DO_SET_MODE ACK (4–12 ms later, docs/px4.md) cannot be taken as the next command's ACK.
- One command in flight per (target sysid, command id); others queue on a lock (bounded wait).
- Every wait also wakes on "link closed" and raises :class:`LinkClosed`, so nothing hangs.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Final

from swarmgcs.mavlink.codec import mavlink2

__all__ = [
    "MAV_RESULT_ACCEPTED",
    "MAV_RESULT_CANCELLED",
    "MAV_RESULT_DENIED",
    "MAV_RESULT_FAILED",
    "MAV_RESULT_IN_PROGRESS",
    "MAV_RESULT_TEMPORARILY_REJECTED",
    "MAV_RESULT_UNSUPPORTED",
    "CommandAck",
    "CommandDenied",
    "CommandError",
    "CommandFailed",
    "CommandPolicy",
    "CommandSender",
    "CommandSenderStats",
    "CommandTemporarilyRejected",
    "CommandTimeout",
    "CommandUnsupported",
    "LinkClosed",
    "command_name",
    "result_name",
]

_log = logging.getLogger(__name__)

MAV_RESULT_ACCEPTED: Final = 0
MAV_RESULT_TEMPORARILY_REJECTED: Final = 1
MAV_RESULT_DENIED: Final = 2
MAV_RESULT_UNSUPPORTED: Final = 3
MAV_RESULT_FAILED: Final = 4
MAV_RESULT_IN_PROGRESS: Final = 5
MAV_RESULT_CANCELLED: Final = 6

_RESULT_NAMES: Final = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "UNSUPPORTED_MAV_FRAME",
}


def result_name(result: int | None) -> str:
    if result is None:
        return "no ACK"
    return _RESULT_NAMES.get(result, f"MAV_RESULT({result})")


def command_name(command: int) -> str:
    entry = mavlink2.enums.get("MAV_CMD", {}).get(command)
    return str(entry.name) if entry is not None else f"MAV_CMD({command})"


class LinkClosed(ConnectionError):
    """The MAVLink connection was closed while (or before) waiting."""


class CommandError(Exception):
    """A command did not succeed. Carries the command id, the final result and the attempts."""

    def __init__(
        self,
        command: int,
        result: int | None,
        attempts: int,
        *,
        target_system: int,
        target_component: int,
        progress: int | None = None,
        result_param2: int = 0,
        detail: str = "",
    ) -> None:
        self.command = command
        self.result = result
        self.attempts = attempts
        self.target_system = target_system
        self.target_component = target_component
        self.progress = progress
        self.result_param2 = result_param2
        text = (
            f"{command_name(command)} ({command}) to {target_system}/{target_component}: "
            f"{result_name(result)} after {attempts} attempt{'s' if attempts != 1 else ''}"
        )
        if detail:
            text += f" ({detail})"
        super().__init__(text)


class CommandTemporarilyRejected(CommandError):
    """MAV_RESULT_TEMPORARILY_REJECTED: valid, but not now (PX4: arming denied, bad mode)."""


class CommandDenied(CommandError):
    """MAV_RESULT_DENIED."""


class CommandUnsupported(CommandError):
    """MAV_RESULT_UNSUPPORTED: unknown command or bad parameter."""


class CommandFailed(CommandError):
    """MAV_RESULT_FAILED, CANCELLED, *_ONLY or any other non-success result."""


class CommandTimeout(CommandError):
    """No final ACK: every try timed out, or IN_PROGRESS stopped coming, or the queue was busy."""


@dataclass(frozen=True, slots=True)
class CommandPolicy:
    """Timing of one command exchange."""

    timeout_s: float = 0.5
    """Deadline per try (MAVSDK DEFAULT_TIMEOUT_S)."""
    retries: int = 3
    """Resends after the first try (MAVSDK DEFAULT_RETRIES: 4 sends in all)."""
    in_progress_timeout_s: float = 3.0
    """Wait after each IN_PROGRESS ACK (MAVSDK)."""
    max_wait_s: float = 60.0
    """Cap on the whole exchange, however many IN_PROGRESS ACKs arrive."""
    duplicate_ack_window_s: float = 0.05
    """Quiet time after an exchange before the same (target, command) is sent again."""
    lock_timeout_s: float = 30.0
    """How long to queue behind another in-flight command with the same (target, command)."""

    def __post_init__(self) -> None:
        for name in ("timeout_s", "in_progress_timeout_s", "max_wait_s", "lock_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CommandPolicy.{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.duplicate_ack_window_s) and self.duplicate_ack_window_s >= 0):
            raise ValueError(f"CommandPolicy.duplicate_ack_window_s must be >= 0, got {self.duplicate_ack_window_s!r}")
        if self.retries < 0:
            raise ValueError(f"CommandPolicy.retries must be >= 0, got {self.retries!r}")


@dataclass(frozen=True, slots=True)
class CommandAck:
    """A successful exchange."""

    command: int
    result: int
    progress: int
    result_param2: int
    attempts: int
    elapsed_s: float
    source_system: int
    source_component: int


@dataclass(frozen=True, slots=True)
class CommandSenderStats:
    sent: int
    resent: int
    acks_matched: int
    acks_unmatched: int
    acks_misaddressed: int


@dataclass(frozen=True, slots=True)
class _Ack:
    command: int
    result: int
    progress: int
    result_param2: int
    source_system: int
    source_component: int


class _Pending:
    """One registration in the pending-ack table: a small mailbox with a wake-up event."""

    __slots__ = ("closed_reason", "event", "items")

    def __init__(self) -> None:
        self.items: collections.deque[_Ack] = collections.deque(maxlen=16)
        self.event = asyncio.Event()
        self.closed_reason: str | None = None

    def put(self, ack: _Ack) -> None:
        self.items.append(ack)
        self.event.set()

    def close(self, reason: str) -> None:
        self.closed_reason = reason
        self.event.set()

    async def get(self, deadline: float) -> _Ack | None:
        """The next ACK, or None once ``deadline`` (loop time) passes."""
        if not self.items and self.closed_reason is None:
            self.event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout_at(deadline):
                    await self.event.wait()
        if self.closed_reason is not None:
            raise LinkClosed(self.closed_reason)
        return self.items.popleft() if self.items else None


_ERRORS: Final[dict[int, type[CommandError]]] = {
    MAV_RESULT_TEMPORARILY_REJECTED: CommandTemporarilyRejected,
    MAV_RESULT_DENIED: CommandDenied,
    MAV_RESULT_UNSUPPORTED: CommandUnsupported,
}

SendFn = Callable[[int, Any], None]
"""``send(target_system, message)``: encode and transmit; raises LinkClosed when closed."""


class CommandSender:
    """Command protocol state for one connection (all targets share one pending-ack table)."""

    def __init__(
        self,
        send: SendFn,
        *,
        system_id: int,
        component_id: int,
        policy: CommandPolicy | None = None,
    ) -> None:
        self._send = send
        self._system_id = system_id
        self._component_id = component_id
        self.policy = policy or CommandPolicy()
        self._pending: dict[tuple[int, int, int], _Pending] = {}
        self._locks: dict[tuple[int, int], asyncio.Lock] = {}
        self._quiet_until: dict[tuple[int, int], float] = {}
        self._closed_reason: str | None = None
        self._sent = self._resent = 0
        self._matched = self._unmatched = self._misaddressed = 0

    @property
    def stats(self) -> CommandSenderStats:
        return CommandSenderStats(
            sent=self._sent,
            resent=self._resent,
            acks_matched=self._matched,
            acks_unmatched=self._unmatched,
            acks_misaddressed=self._misaddressed,
        )

    @property
    def in_flight(self) -> tuple[tuple[int, int, int], ...]:
        """Keys ``(target sysid, compid, command)`` currently awaiting an ACK."""
        return tuple(self._pending)

    # -- receive path -------------------------------------------------------------------------
    def handle_ack(self, msg: Any) -> bool:
        """Feed a received COMMAND_ACK; True if it matched a command in flight."""
        src_sys, src_comp = int(msg.get_srcSystem()), int(msg.get_srcComponent())
        tgt_sys, tgt_comp = int(msg.target_system), int(msg.target_component)
        if tgt_sys not in (0, self._system_id) or tgt_comp not in (0, self._component_id):
            self._misaddressed += 1
            return False
        command = int(msg.command)
        pending = self._pending.get((src_sys, src_comp, command)) or self._pending.get((src_sys, 0, command))
        if pending is None:
            self._unmatched += 1  # duplicate, late, or from a vehicle we did not ask
            return False
        self._matched += 1
        pending.put(
            _Ack(
                command=command,
                result=int(msg.result),
                progress=int(msg.progress),
                result_param2=int(msg.result_param2),
                source_system=src_sys,
                source_component=src_comp,
            )
        )
        return True

    def close(self, reason: str = "link closed") -> None:
        """Fail every waiting command with LinkClosed and refuse new ones."""
        if self._closed_reason is None:
            self._closed_reason = reason
        for pending in self._pending.values():
            pending.close(reason)

    # -- API ----------------------------------------------------------------------------------
    async def command_long(
        self,
        target_system: int,
        target_component: int,
        command: int,
        params: Sequence[float] = (),
        *,
        policy: CommandPolicy | None = None,
    ) -> CommandAck:
        """Send COMMAND_LONG; params beyond those given are NaN (PX4's "unset")."""
        p = _params(params, 7)

        def build(attempt: int) -> Any:
            return mavlink2.MAVLink_command_long_message(
                target_system, target_component, command, min(attempt, 255), *p
            )

        return await self._exchange(target_system, target_component, command, build, policy)

    async def command_int(
        self,
        target_system: int,
        target_component: int,
        command: int,
        *,
        frame: int,
        params: Sequence[float] = (),
        x: int = 0,
        y: int = 0,
        z: float = math.nan,
        policy: CommandPolicy | None = None,
    ) -> CommandAck:
        """Send COMMAND_INT (x/y are degE7 or local ints as the frame says); params 1–4 NaN-padded."""
        p = _params(params, 4)

        def build(_attempt: int) -> Any:
            return mavlink2.MAVLink_command_int_message(
                target_system, target_component, frame, command, 0, 0, *p, int(x), int(y), float(z)
            )

        return await self._exchange(target_system, target_component, command, build, policy)

    # -- internals ----------------------------------------------------------------------------
    @contextlib.contextmanager
    def _register(self, key: tuple[int, int, int]) -> Iterator[_Pending]:
        if key in self._pending:  # guarded by the per-(target, command) lock
            raise RuntimeError(f"command {key} already in flight")
        pending = _Pending()
        self._pending[key] = pending
        try:
            yield pending
        finally:
            if self._pending.get(key) is pending:
                del self._pending[key]

    def _check_open(self) -> None:
        if self._closed_reason is not None:
            raise LinkClosed(self._closed_reason)

    async def _exchange(
        self,
        target_system: int,
        target_component: int,
        command: int,
        build: Callable[[int], Any],
        policy: CommandPolicy | None,
    ) -> CommandAck:
        pol = policy or self.policy
        self._check_open()
        loop = asyncio.get_running_loop()
        lock_key = (target_system, command)
        lock = self._locks.setdefault(lock_key, asyncio.Lock())

        def error(cls: type[CommandError], result: int | None, attempts: int, **kw: Any) -> CommandError:
            return cls(command, result, attempts, target_system=target_system, target_component=target_component, **kw)

        try:
            async with asyncio.timeout(pol.lock_timeout_s):
                await lock.acquire()
        except TimeoutError:
            raise error(
                CommandTimeout, None, 0, detail=f"another one still in flight after {pol.lock_timeout_s} s"
            ) from None
        attempts = 0
        try:
            self._check_open()
            quiet = self._quiet_until.get(lock_key, 0.0) - loop.time()
            if quiet > 0:
                await asyncio.sleep(quiet)
                self._check_open()
            with self._register((target_system, target_component, command)) as pending:
                t0 = loop.time()
                hard_deadline = t0 + pol.max_wait_s
                self._send(target_system, build(0))
                attempts, self._sent = 1, self._sent + 1
                deadline = t0 + pol.timeout_s
                progress: _Ack | None = None
                while loop.time() < hard_deadline:
                    ack = await pending.get(min(deadline, hard_deadline))
                    now = loop.time()
                    if ack is None:
                        if now < min(deadline, hard_deadline):
                            continue  # spurious wake-up
                        if progress is not None or attempts > pol.retries:
                            break
                        _log.debug("%s to %d: no ACK, resending (%d)", command_name(command), target_system, attempts)
                        self._send(target_system, build(attempts))
                        attempts, self._sent, self._resent = attempts + 1, self._sent + 1, self._resent + 1
                        deadline = now + pol.timeout_s
                        continue
                    if ack.result == MAV_RESULT_IN_PROGRESS:
                        progress = ack
                        deadline = now + pol.in_progress_timeout_s
                        continue
                    if ack.result == MAV_RESULT_ACCEPTED:
                        return CommandAck(
                            command=command,
                            result=ack.result,
                            progress=ack.progress,
                            result_param2=ack.result_param2,
                            attempts=attempts,
                            elapsed_s=now - t0,
                            source_system=ack.source_system,
                            source_component=ack.source_component,
                        )
                    raise error(
                        _ERRORS.get(ack.result, CommandFailed),
                        ack.result,
                        attempts,
                        progress=ack.progress,
                        result_param2=ack.result_param2,
                    )
                if progress is not None:
                    raise error(
                        CommandTimeout,
                        MAV_RESULT_IN_PROGRESS,
                        attempts,
                        progress=progress.progress,
                        detail="IN_PROGRESS, then silence",
                    )
                raise error(CommandTimeout, None, attempts)
        finally:
            if attempts:
                self._quiet_until[lock_key] = loop.time() + pol.duplicate_ack_window_s
            lock.release()


def _params(params: Sequence[float], n: int) -> list[float]:
    if len(params) > n:
        raise ValueError(f"at most {n} params, got {len(params)}")
    out = [float(v) for v in params]
    return out + [math.nan] * (n - len(out))
