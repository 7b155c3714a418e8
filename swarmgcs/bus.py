"""Zenoh on the ground-station side: a session and latest-value mailboxes for truth/target topics.

Sessions are loopback-only by default (multicast scouting off, explicit endpoints). Zenoh calls
subscriber callbacks on its own threads; for latest-value topics (the target, vehicles' truth)
the callback decodes the sample there and stores it with a single reference assignment, which
is atomic under the GIL, so the event loop reads the newest sample with no queue and nothing can
pile up. Malformed samples, wrong schema versions and out-of-order timestamps are rejected and
counted (and logged, rate-limited).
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
    """Newest decoded sample of one key, written from Zenoh's thread."""

    def __init__(self, key: str, kind: type[T]) -> None:
        self.key = key
        self.kind: type[T] = kind
        self.value: T | None = None
        self.rx_monotonic_s = -1.0
        self.received = 0
        self.rejects = _Rejects()
        self._last_log = 0.0

    def on_sample(self, sample: Any) -> None:
        try:
            msg = schema.decode(sample.payload.to_bytes(), self.kind)
        except schema.SchemaError as err:
            self.rejects.malformed += 1
            self._warn(f"{self.key}: rejected malformed sample: {err}")
            return
        cur = self.value
        if cur is not None and msg.t_s < cur.t_s:
            self.rejects.out_of_order += 1
            self._warn(f"{self.key}: rejected out-of-order sample t={msg.t_s:.3f} < {cur.t_s:.3f}")
            return
        self.value = msg
        self.rx_monotonic_s = time.monotonic()
        self.received += 1

    def age_s(self) -> float:
        """Seconds since the newest sample arrived (inf if none)."""
        return float("inf") if self.rx_monotonic_s < 0 else time.monotonic() - self.rx_monotonic_s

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

    def latest(self, key: str, kind: type[T]) -> Latest[T]:
        box: Latest[T] = Latest(key, kind)
        with self._lock:
            self._subs.append(self.session.declare_subscriber(key, box.on_sample))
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
        self.clock = bus.latest(schema.key_clock(prefix), schema.Clock)

    def rejected(self) -> int:
        boxes: list[Latest[Any]] = [self.target, self.clock, *self.vehicles]
        return sum(b.rejects.malformed + b.rejects.out_of_order for b in boxes)
