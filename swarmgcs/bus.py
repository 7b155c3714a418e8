"""Zenoh on the ground-station side: a session and latest-value mailboxes for truth/target topics.

Sessions are loopback-only by default (multicast scouting off, explicit endpoints). Latest-value
topics (the target, vehicles' truth, peers' states) are pulled, not pushed: each subscription has
a small ring channel (:data:`PULL_RING` slots) that Zenoh's own threads fill on the Rust side,
and the event loop takes, judges and decodes the waiting samples, oldest first, when it reads
the value (so a lone hostile sample is always seen and counted). No Python runs on Zenoh's
threads for them (except the 10 Hz clock, pushed, which other threads read too): at 100 vehicles
a push callback per sample was ~2 000 GIL acquisitions a second competing with the control loop
(benchmarks/gcs_scale.py). Nothing can pile up.
Untrusted input: malformed samples (JSON has no NaN or infinity; msgspec refuses numbers out of
range), wrong schema versions, stamps in the future (beyond :data:`FUTURE_TOLERANCE_S` of the
simulator's clock, when it publishes one) and out-of-order stamps are rejected and counted per
reason (and logged, rate-limited). No stamp can
lock a key out: a run of :data:`RESYNC_AFTER` samples that are older than the held one but in
order among themselves replaces it (counted as ``resync``): the held one was the outlier, e.g.
a far-future stamp that got in before any clock was known, or a simulator that restarted.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import zenoh

from swarmgcs import schema

if TYPE_CHECKING:
    from swarmgcs.config import Zenoh

__all__ = [
    "FUTURE_TOLERANCE_S",
    "RESYNC_AFTER",
    "Latest",
    "TruthCache",
    "ZenohBus",
    "agent_sender_allows",
    "clock_box",
    "clock_now",
    "future_limit",
    "rejected_senders",
    "zenoh_config",
]

log = logging.getLogger("swarmgcs.bus")

T = TypeVar("T", schema.TargetTruth, schema.VehicleTruth, schema.Clock, schema.AgentState)

# A sample stamped more than this many sim seconds (× the clock's speed factor when it is above 1:
# 0.5 s of wall time) after the simulator's "now" is rejected. The simulator stamps its truth with
# its own time and publishes its clock every 0.1 sim s; "now" is the newest clock extrapolated by
# up to 0.5 s (clock_now), so genuine samples are never that far ahead.
FUTURE_TOLERANCE_S = 0.5
# Consecutive older-but-mutually-ordered samples after which the held sample is dropped for them.
RESYNC_AFTER = 5
# Slots of a pulled subscription's ring channel: every sample that arrived between two reads is
# judged (a lone hostile sample is counted, not overwritten unseen); a flood beyond this many per
# read drops the oldest, which are never used either.
PULL_RING = 16
# A clock sample may run ahead of the held one by at most this (wall age x speed x 2 + 1 s): the
# simulator never runs faster than its speed factor.
_CLOCK_SLACK_S = 1.0


CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def zenoh_config(
    listen: Sequence[str],
    connect: Sequence[str],
    *,
    mode: str = "peer",
    multicast_scouting: bool = False,
    security: Zenoh | None = None,
) -> zenoh.Config:
    """A zenoh.Config with explicit endpoints and (by default) no multicast scouting.

    ``security`` (a mission's ``[zenoh]``): its ``tls`` becomes Zenoh's mutual TLS
    (``transport/link/tls``: the one certificate for listening and connecting, ``enable_mtls``,
    and ``transport/link/protocols = ["tls"]``, so no plain link is opened or accepted); its
    ``user``/password and ``users_file`` become Zenoh's user/password authentication
    (``transport/auth/usrpwd``: the credentials this node opens links with, and the dictionary it
    accepts links against). The password is read here and never logged."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast_scouting else "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    # a lost link (a router restarted, a radio outage) is retried every 0.25 s, backing off to 1 s
    # (Zenoh's default backs off to 4 s): a client is back within ~1 s of its router (docs/zenoh.md §4)
    conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    if security is not None:
        tls = security.tls
        if tls is not None:
            conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
            conf.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": tls.root_ca,
                "listen_certificate": tls.cert,
                "listen_private_key": tls.key,
                "connect_certificate": tls.cert,
                "connect_private_key": tls.key,
                "enable_mtls": True,
                "verify_name_on_connect": tls.verify_name,
            }))
        usrpwd: dict[str, str] = {}
        password = security.password_text()
        if security.user is not None and password:
            usrpwd["user"] = security.user
            usrpwd["password"] = password
        if security.users_file is not None:
            usrpwd["dictionary_file"] = security.users_file
        if usrpwd:
            conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return conf


@dataclass
class _Rejects:
    malformed: int = 0  # not the schema (or a number out of range), or the wrong version
    future: int = 0  # stamped ahead of the simulator's clock
    out_of_order: int = 0  # older than the held sample
    sender: int = 0  # a ``sender`` not allowed to publish this key ([zenoh] allowed_senders)
    resync: int = 0  # not a rejection: held sample replaced by a consistent older run

    def total(self) -> int:
        return self.malformed + self.future + self.out_of_order + self.sender


# distinct rejected senders remembered per key (the rest are counted under "<other>"): a sender
# name is chosen by whoever publishes, so the table must stay bounded
_MAX_SENDERS = 32


def agent_sender_allows(sender: str, vid: int) -> bool:
    """What ``swarmgcs agent`` sends on ``uav/<vid>/state``: ``agent-<ids>`` (ids joined by '-')
    with ``vid`` among the ids."""
    if not sender.startswith("agent-"):
        return False
    return str(vid) in sender[len("agent-"):].split("-")


def future_limit(box: Latest[schema.Clock]) -> float | None:
    """The latest stamp accepted now: the simulator's "now" plus FUTURE_TOLERANCE_S (scaled by
    its speed factor above 1); None before its first clock sample (no future check then)."""
    msg = box.value
    now = clock_now(box)
    if msg is None or now is None:
        return None
    return now + FUTURE_TOLERANCE_S * (max(msg.speed, 1.0) - 1.0)


def clock_now(box: Latest[schema.Clock], max_ahead_s: float = 0.5) -> float | None:
    """The simulator's "now": its newest clock sample's t_s plus the wall time since it arrived
    × its speed, at most ``max_ahead_s`` beyond it; None before the first sample."""
    msg = box.value
    if msg is None:
        return None
    return msg.t_s + min(box.age_s() * msg.speed, max_ahead_s)


class Latest(Generic[T]):
    """Newest decoded sample of one key.

    With a ``source`` (a Zenoh subscriber on a ring channel of ``PULL_RING`` slots) every read of
    ``value`` or ``age_s()`` first takes the samples waiting there, oldest first, so the arrival time is known to
    within the reader's period (the control loop reads the target at every tick, the monitor the
    vehicles' truth at 20 Hz). ``on_sample`` accepts one sample (decode, version and order checks).
    ``received`` counts the samples taken.
    """

    def __init__(
        self,
        key: str,
        kind: type[T],
        source: Any = None,
        *,
        now: Callable[[], float | None] | None = None,
        future_s: float = FUTURE_TOLERANCE_S,
        allow: Callable[[str], bool] | None = None,
    ) -> None:
        # ``allow(sender)``: whether that sender may publish this key (None: anyone).
        # without a source, on_sample is called from Zenoh's thread and stores with single
        # reference assignments (atomic under the GIL); readers on any thread see a whole sample.
        # ``now()``: the simulator's time (None while unknown); samples stamped more than
        # ``future_s`` after it are rejected.
        self.key = key
        self.kind: type[T] = kind
        self._source = source
        self._value: T | None = None
        self._rx_monotonic_s = -1.0
        self.received = 0
        self.rejects = _Rejects()
        self._last_log = 0.0
        self._now = now
        self._future_s = future_s
        self._allow = allow
        self.rejected_senders: dict[str, int] = {}
        self._behind_t_s = -math.inf  # the last rejected older sample's stamp
        self._behind_run = 0  # how many older samples in a row, in order among themselves

    @property
    def value(self) -> T | None:
        self._take()
        return self._value

    def _take(self) -> None:
        src = self._source
        if src is None:
            return
        try:
            sample = src.try_recv()
        except Exception:  # undeclared at shutdown: keep the last value
            self._source = None
            return
        while sample is not None:  # every queued sample is judged: none is dropped unseen
            self.on_sample(sample)
            try:
                sample = src.try_recv()
            except Exception:
                self._source = None
                return

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), self.kind)
        except schema.SchemaError as err:
            self.rejects.malformed += 1
            self._warn(f"{self.key}: rejected malformed sample: {err}")
            return
        if self._allow is not None and not self._allow(msg.sender):
            self.rejects.sender += 1
            name = msg.sender[:64]
            if name not in self.rejected_senders and len(self.rejected_senders) >= _MAX_SENDERS:
                name = "<other>"
            self.rejected_senders[name] = self.rejected_senders.get(name, 0) + 1
            self._warn(f"{self.key}: rejected a sample from sender {msg.sender[:64]!r} (not allowed to publish it)")
            return
        now = self._now() if self._now is not None else None
        if now is not None and msg.t_s > now + self._future_s:
            self.rejects.future += 1
            self._warn(f"{self.key}: rejected a sample stamped t={msg.t_s:.6g}, {msg.t_s - now:.4g} s after now")
            return
        cur = self._value
        if cur is not None and msg.t_s < cur.t_s:
            self._behind_run = self._behind_run + 1 if msg.t_s >= self._behind_t_s else 1
            self._behind_t_s = msg.t_s
            if self._behind_run < RESYNC_AFTER:
                self.rejects.out_of_order += 1
                self._warn(f"{self.key}: rejected out-of-order sample t={msg.t_s:.3f} < {cur.t_s:.6g}")
                return
            self.rejects.resync += 1
            self._warn(f"{self.key}: {RESYNC_AFTER} samples in order before the held t={cur.t_s:.6g}: it is dropped")
        self._behind_run = 0
        self._behind_t_s = -math.inf
        self._value = msg
        self._rx_monotonic_s = time.monotonic()
        self.received += 1

    def age_s(self) -> float:
        """Seconds since the newest sample arrived (inf if none)."""
        self._take()
        return float("inf") if self._rx_monotonic_s < 0 else time.monotonic() - self._rx_monotonic_s

    def _warn(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_log > 5.0:
            self._last_log = now
            log.warning(text)


class ZenohBus:
    """A Zenoh session with scoped subscriptions; close() undeclares everything.

    ``security`` (a mission's ``[zenoh]``): the session's TLS / user-password (see
    :func:`zenoh_config`) and the senders allowed on each key (:meth:`allow_for`); without it
    every sender is accepted (tests and tools that build a bare bus)."""

    def __init__(
        self,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        *,
        mode: str = "peer",
        multicast_scouting: bool = False,
        security: Zenoh | None = None,
    ) -> None:
        self._conf = zenoh_config(
            listen, connect, mode=mode, multicast_scouting=multicast_scouting, security=security
        )
        self.security = security
        self._session: zenoh.Session | None = None
        self._subs: list[Any] = []
        self._lock = threading.Lock()

    def __enter__(self) -> ZenohBus:
        self._session = zenoh.open(self._conf)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def allow_for(self, kind: str, vid: int | None = None) -> Callable[[str], bool] | None:
        """Which senders may publish ``kind`` (``target_truth``, ``vehicle_truth``, ``clock``,
        ``agent_state`` of vehicle ``vid``): None without ``security`` (anyone)."""
        if self.security is None:
            return None
        allowed = getattr(self.security.allowed_senders, kind)
        if allowed is None:  # agent_state by default: the agent that flies vid
            if vid is None:
                return None
            return lambda sender: agent_sender_allows(sender, vid)
        names = frozenset(allowed)
        return names.__contains__

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("Zenoh session is not open")
        return self._session

    def latest(
        self,
        key: str,
        kind: type[T],
        *,
        pull: bool = True,
        now: Callable[[], float | None] | None = None,
        future_s: float = FUTURE_TOLERANCE_S,
        allow: Callable[[str], bool] | None = None,
    ) -> Latest[T]:
        """The newest sample of ``key``: pulled from a ring channel of ``PULL_RING`` slots when read,
        every queued sample judged in order (read it from one thread only, the event loop's), or
        with ``pull=False`` pushed by a callback on Zenoh's thread (any thread may read it; for a
        low-rate topic read from several threads).
        ``now``/``future_s``: reject samples stamped in the future (see :class:`Latest`);
        ``allow(sender)``: reject samples from other senders."""
        sub: Any
        if pull:
            sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(PULL_RING))
            box: Latest[T] = Latest(key, kind, sub, now=now, future_s=future_s, allow=allow)
        else:
            box = Latest(key, kind, now=now, future_s=future_s, allow=allow)
            sub = self.session.declare_subscriber(key, box.on_sample)
        with self._lock:
            self._subs.append(sub)
        return box

    def subscribe(self, key: str, callback: Any) -> None:
        """Raw subscription; ``callback(sample)`` runs on a Zenoh thread."""
        with self._lock:
            self._subs.append(self.session.declare_subscriber(key, callback))

    def close(self) -> None:
        with self._lock:
            subs, self._subs = self._subs, []
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                log.debug("undeclare failed", exc_info=True)
        if self._session is not None:
            try:
                self._session.close()
            finally:
                self._session = None


def clock_box(bus: ZenohBus, prefix: str) -> Latest[schema.Clock]:
    """The simulator's ``clock``, pushed (read on any thread). A clock sample further ahead of the
    held one than the simulator could have run (twice its speed factor over the wall time since,
    plus 1 s) is rejected as in the future."""
    box: Latest[schema.Clock]

    def bound() -> float | None:  # on Zenoh's thread, while a clock sample is judged
        msg = box._value
        if msg is None:
            return None
        age = time.monotonic() - box._rx_monotonic_s
        return msg.t_s + age * max(msg.speed, 1e-3) * 2.0 + _CLOCK_SLACK_S

    box = bus.latest(
        schema.key_clock(prefix), schema.Clock, pull=False, now=bound, future_s=0.0, allow=bus.allow_for("clock")
    )
    return box


class TruthCache:
    """The simulator's ground truth (target and vehicles), when a simulator publishes it."""

    def __init__(self, bus: ZenohBus, prefix: str, n_vehicles: int) -> None:
        # pushed: the time base is also read on Zenoh's threads (the sensing checks), and its
        # arrival time must be exact (sim now = its t_s + the time since it arrived × speed).
        # A clock sample far ahead of the held one (more than the simulator could have run) is
        # rejected as in the future.
        self.clock = clock_box(bus, prefix)
        clock = self.clock

        def now() -> float | None:
            return future_limit(clock)

        self.target = bus.latest(
            schema.key_target_truth(prefix), schema.TargetTruth, now=now, allow=bus.allow_for("target_truth")
        )
        allow_v = bus.allow_for("vehicle_truth")
        self.vehicles = [
            bus.latest(schema.key_vehicle_truth(prefix, i), schema.VehicleTruth, now=now, allow=allow_v)
            for i in range(n_vehicles)
        ]

    def now(self) -> float | None:
        """The simulator's time (None until its first clock sample)."""
        return clock_now(self.clock)

    def boxes(self) -> list[Latest[Any]]:
        return [self.target, self.clock, *self.vehicles]

    def rejected(self) -> int:
        return sum(b.rejects.total() for b in self.boxes())

    def rejected_by_reason(self) -> dict[str, int]:
        """Rejected samples per reason, summed over the truth keys (and ``resync`` events)."""
        out: dict[str, int] = {}
        for b in self.boxes():
            for k, v in asdict(b.rejects).items():
                out[k] = out.get(k, 0) + v
        return out

    def rejected_by_sender(self) -> dict[str, dict[str, int]]:
        """Samples rejected for their ``sender``: per key, per sender name."""
        return rejected_senders(self.boxes())


def rejected_senders(boxes: Sequence[Latest[Any]]) -> dict[str, dict[str, int]]:
    """{key: {sender: rejected samples}} over the boxes that rejected any."""
    return {b.key: dict(b.rejected_senders) for b in boxes if b.rejected_senders}
