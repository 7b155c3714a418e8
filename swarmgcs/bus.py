"""Zenoh on the ground-station side: a session and latest-value mailboxes for truth/target topics.

Sessions are loopback-only by default (multicast scouting off, explicit endpoints). Latest-value
topics (the target, vehicles' truth, peers' states) are pulled, not pushed: each subscription has
a one-slot ring channel that Zenoh's own threads fill on the Rust side (the newest sample
replaces the one before), and the event loop takes and decodes the newest sample when it reads
the value. No Python runs on Zenoh's threads for them (except the 10 Hz clock, pushed, which
other threads read too): at 100 vehicles a push callback per sample was ~2 000 GIL acquisitions
a second competing with the control loop (benchmarks/gcs_scale.py). Nothing can pile up.
Malformed samples, wrong schema versions and out-of-order timestamps are rejected and counted
(and logged, rate-limited).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Generic, TypeVar

import zenoh

from swarmgcs import schema

__all__ = ["Latest", "TruthCache", "ZenohBus", "zenoh_config"]

log = logging.getLogger("swarmgcs.bus")

T = TypeVar("T", schema.TargetTruth, schema.VehicleTruth, schema.Clock, schema.AgentState)


def zenoh_config(
    listen: Sequence[str], connect: Sequence[str], *, mode: str = "peer", multicast_scouting: bool = False
) -> zenoh.Config:
    """A zenoh.Config with explicit endpoints and (by default) no multicast scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast_scouting else "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


@dataclass
class _Rejects:
    malformed: int = 0
    out_of_order: int = 0


class Latest(Generic[T]):
    """Newest decoded sample of one key.

    With a ``source`` (a Zenoh subscriber on a one-slot ring channel) every read of ``value`` or
    ``age_s()`` first takes the newest sample waiting there, so the arrival time is known to
    within the reader's period (the control loop reads the target at every tick, the monitor the
    vehicles' truth at 20 Hz). ``on_sample`` accepts one sample (decode, version and order checks).
    ``received`` counts the samples taken (older ones replaced in the slot are never decoded).
    """

    def __init__(self, key: str, kind: type[T], source: Any = None) -> None:
        # without a source, on_sample is called from Zenoh's thread and stores with single
        # reference assignments (atomic under the GIL); readers on any thread see a whole sample
        self.key = key
        self.kind: type[T] = kind
        self._source = source
        self._value: T | None = None
        self._rx_monotonic_s = -1.0
        self.received = 0
        self.rejects = _Rejects()
        self._last_log = 0.0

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
        if sample is not None:
            self.on_sample(sample)

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), self.kind)
        except schema.SchemaError as err:
            self.rejects.malformed += 1
            self._warn(f"{self.key}: rejected malformed sample: {err}")
            return
        cur = self._value
        if cur is not None and msg.t_s < cur.t_s:
            self.rejects.out_of_order += 1
            self._warn(f"{self.key}: rejected out-of-order sample t={msg.t_s:.3f} < {cur.t_s:.3f}")
            return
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
    """A Zenoh session with scoped subscriptions; close() undeclares everything."""

    def __init__(
        self,
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        *,
        mode: str = "peer",
        multicast_scouting: bool = False,
    ) -> None:
        self._conf = zenoh_config(listen, connect, mode=mode, multicast_scouting=multicast_scouting)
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

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("Zenoh session is not open")
        return self._session

    def latest(self, key: str, kind: type[T], *, pull: bool = True) -> Latest[T]:
        """The newest sample of ``key``: pulled from a one-slot ring channel when read (read it
        from one thread only, the event loop's), or with ``pull=False`` pushed by a callback on
        Zenoh's thread (any thread may read it; for a low-rate topic read from several threads)."""
        sub: Any
        if pull:
            sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
            box: Latest[T] = Latest(key, kind, sub)
        else:
            box = Latest(key, kind)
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


class TruthCache:
    """The simulator's ground truth (target and vehicles), when a simulator publishes it."""

    def __init__(self, bus: ZenohBus, prefix: str, n_vehicles: int) -> None:
        self.target = bus.latest(schema.key_target_truth(prefix), schema.TargetTruth)
        self.vehicles = [
            bus.latest(schema.key_vehicle_truth(prefix, i), schema.VehicleTruth) for i in range(n_vehicles)
        ]
        # pushed: the time base is also read on Zenoh's threads (the sensing checks), and its
        # arrival time must be exact (sim now = its t_s + the time since it arrived × speed)
        self.clock = bus.latest(schema.key_clock(prefix), schema.Clock, pull=False)

    def rejected(self) -> int:
        boxes: list[Latest[Any]] = [self.target, self.clock, *self.vehicles]
        return sum(b.rejects.malformed + b.rejects.out_of_order for b in boxes)
