"""Ground-station side of relative sensing: one vehicle's ``sense/frame``, ``sense/target``, ``sense/neighbors``.

Data path (docs/zenoh.md), with a :class:`swarmgcs.sensing_hub.SensingHub` (what :class:`swarmgcs.inputs.SensedFleet`
uses)::

    Zenoh (Rust)          hub thread (one per subscription)     event loop
    ────────────          ─────────────────────────────────     ──────────
    <prefix>/uav/*/sense/* recv() without the GIL, then up to   _dispatch, for every waiting input:
    -> FIFO channel        max_batch more (a frame's burst       its neighbour sets applied (timing
                           gathered: gaps < gather_gap_s          checks, latest set kept); then
                           waited out, ≤ gather_max_s);           every target sample of the batch
                           per sample: route by key, decode       at once (apply_target_batch:
                           (msgspec, strict), reject and count    timing checks per sample, the
                           malformed / wrong version / wrong id;  Kalman steps vectorised over the
                           accepted -> that vehicle's hand-over   vehicles, update_many)
                           deque (≤ queue_size);                  (one wake-up pending at most)
                           one call_soon_threadsafe per batch ──▶

Without a hub each input declares its own subscriptions (``sense/frame``, ``sense/target``,
``sense/neighbors``) with callbacks (zenoh-python runs each on a Python thread of its own), hands
its samples over the same way and wakes the loop once per input; its :meth:`SensingInput.run`
task (or the reader's :meth:`SensingInput.drain`) applies them one at a time. The hub exists
because that costs a Python thread per key and vehicle, each taking the GIL for each sample: at
100 vehicles a frame's samples queued for the GIL and the loop (the p99 of
``benchmarks/sensing_latency.py``, docs/results.md).

Decoding happens off the loop so a flood of garbage never reaches it. Both stages are bounded by
``queue_size`` and drop the *oldest* sample when full (newer data supersedes older for a tracker):
``dropped_handover`` counts drops while the loop was stalled, ``dropped_oldest`` drops from the
queue. Memory stays bounded and the newest samples survive whatever arrives.

Time: samples carry the sensor's stamp ``t_s`` (sim seconds with sitl_stub). "Now" comes from the
``clock`` callable given (:class:`SimClock` follows the stub's ``clock`` topic); stale
(older than ``stale_s``), future (ahead by more than ``future_s``) and out-of-order samples are
rejected and counted with the reason, and logged at most once per 5 s per reason.

The neighbour term: sensed neighbour j gives ``rel = x_j − x_i``, so the offset of eq. 5 is
``z_i − z_j = −rel`` (:meth:`SensingInput.neighbor_offsets`, for
:func:`swarmgcs.capture.interaction_from_offsets`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from swarmgcs import schema
from swarmgcs.estimate_support import OwnStateBuffer
from swarmgcs.estimation import (
    EstimatorEvent,
    EstimatorParams,
    Reject,
    TargetEstimate,
    TargetEstimator,
    UpdateResult,
    update_many,
)

SensedKind = type[schema.SensedTarget] | type[schema.SensedNeighbors] | type[schema.SensedFrame]

if TYPE_CHECKING:
    from swarmgcs.bus import Latest, ZenohBus
    from swarmgcs.config import Mission, Sensing
    from swarmgcs.sensing_hub import SensingHub

__all__ = [
    "SensingInput",
    "SensingStats",
    "SimClock",
    "apply_target_batch",
    "sensing_prefix",
    "stack_neighbor_offsets",
]

log = logging.getLogger("swarmgcs.sensing")

_MAX_NEIGHBORS = 256  # more neighbours than this in one message is malformed
_LOG_EVERY_S = 5.0


@dataclass
class SensingStats:
    """Counters of one vehicle's sensing input (totals since start)."""

    received: int = 0  # samples delivered by Zenoh (both topics)
    malformed: int = 0  # undecodable, wrong shape/type, non-finite or absurd values
    wrong_version: int = 0  # decodable version field != schema.SCHEMA_VERSION
    wrong_id: int = 0  # the message names another vehicle
    stale: int = 0
    future: int = 0
    out_of_order: int = 0
    no_clock: int = 0  # "now" unknown yet (no clock sample)
    no_own_state: int = 0  # no own position near the sample's time
    outlier: int = 0  # target sample outside the filter's innovation gate
    no_detection: int = 0  # target samples with valid = False (accepted, no update)
    target_accepted: int = 0  # target samples applied to the filter
    neighbors_accepted: int = 0
    dropped_oldest: int = 0  # queue full: the oldest queued sample was discarded
    dropped_handover: int = 0  # loop stalled: the oldest sample in the hand-over buffer was discarded
    queue_high_water: int = 0

    @property
    def rejected(self) -> int:
        return (self.malformed + self.wrong_version + self.wrong_id + self.stale + self.future
                + self.out_of_order + self.no_clock + self.no_own_state + self.outlier)


_REJECT_FIELD = {
    Reject.MALFORMED: "malformed",
    Reject.FUTURE: "future",
    Reject.STALE: "stale",
    Reject.OUT_OF_ORDER: "out_of_order",
    Reject.NO_OWN_STATE: "no_own_state",
    Reject.OUTLIER: "outlier",
}


class _VersionProbe(msgspec.Struct):
    v: int


def _version_of(raw: bytes) -> int | None:
    try:
        return msgspec.json.decode(raw, type=_VersionProbe).v
    except (msgspec.ValidationError, msgspec.DecodeError):
        return None


class SimClock:
    """"Now" in the simulator's timebase, from its ``clock`` topic (a :class:`swarmgcs.bus.Latest`).

    now = newest clock t_s + wall seconds since it arrived × its speed, but at most ``max_ahead_s``
    of sim time beyond that sample (None before the first sample). The stub publishes its clock
    every 0.1 s of sim time: when samples stop the simulator is behind its speed factor or
    stalled, and "now" must not run on without it (a target estimate predicted to a "now" seconds
    ahead of the simulator is metres off). The bound leaves room for late delivery: with 0.15 s,
    "now" would stand still whenever a clock sample came > 50 ms late at speed 1, as it can at
    100 vehicles, and what is scheduled on sim time (flight log, telemetry) would bunch.
    Against real sensors stamped in UTC use ``time.time`` as the clock instead.
    """

    def __init__(self, box: Latest[schema.Clock], max_ahead_s: float = 0.5) -> None:
        self.box = box
        self.max_ahead_s = max_ahead_s

    def now(self) -> float | None:
        msg = self.box.value
        if msg is None:
            return None
        return msg.t_s + min(self.box.age_s() * msg.speed, self.max_ahead_s)


def sensing_prefix(mission: Mission) -> str:
    """The key prefix of a mission's sensing topics: ``<zenoh.prefix>/<name>``."""
    return f"{mission.zenoh.prefix.rstrip('/')}/{mission.name}"


class _Neighbors:
    """The newest accepted neighbour set; its arrays are built when first asked for (a set is
    applied at the sensing rate for every vehicle, read at the control rate)."""

    __slots__ = ("_ids", "_ids_a", "_rel_a", "_rows", "t_s")

    def __init__(self, t_s: float, ids: list[int], rows: list[tuple[float, float, float]]) -> None:
        self.t_s = t_s
        self._ids = ids
        self._rows = rows
        self._ids_a: np.ndarray | None = None
        self._rel_a: np.ndarray | None = None

    @property
    def ids(self) -> np.ndarray:  # (K,)
        if self._ids_a is None:
            self._ids_a = np.array(self._ids, dtype=np.int64)
        return self._ids_a

    @property
    def rel_m(self) -> np.ndarray:  # (K, 3)
        if self._rel_a is None:
            self._rel_a = np.array(self._rows, dtype=float).reshape(-1, 3)
        return self._rel_a


class SensingInput:
    """One vehicle's sensing subscriptions, target estimator and latest neighbour set.

    ``clock()`` returns "now" in the sensor timebase (e.g. :meth:`SimClock.now`). Feed the vehicle's
    own state with :meth:`set_own_state` (telemetry, same timebase) so each measurement is placed
    at the vehicle's position *at the measurement's time*. Use as a context manager (or
    :meth:`close`): the Zenoh subscriptions are undeclared on exit. Everything except the Zenoh
    callbacks must run on ``loop``.
    """

    def __init__(
        self,
        bus: ZenohBus,
        prefix: str,
        vehicle_id: int,
        sensing_cfg: Sensing,
        loop: asyncio.AbstractEventLoop,
        *,
        params: EstimatorParams,
        clock: Callable[[], float | None],
        queue_size: int = 16,
        on_event: Callable[[int, EstimatorEvent], None] | None = None,
        hub: SensingHub | None = None,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.vehicle_id = vehicle_id
        self.cfg = sensing_cfg
        self.params = params
        self.estimator = TargetEstimator(params)
        self.own = OwnStateBuffer()
        self.on_event = on_event
        self.on_update: Callable[[schema.SensedTarget], None] | None = None  # after each applied target sample
        self.events: deque[EstimatorEvent] = deque(maxlen=256)
        self._loop = loop
        self._clock = clock
        self._queue: asyncio.Queue[schema.SensedTarget | schema.SensedNeighbors] = asyncio.Queue(queue_size)
        self._handover: deque[schema.SensedTarget | schema.SensedNeighbors] = deque()
        self._handover_max = queue_size
        self._wakeup_pending = False
        self._lock = threading.Lock()
        self._stats = SensingStats()
        self._neighbors: _Neighbors | None = None
        self._last_log: dict[str, float] = {}
        self._closed = False
        self._subs: list[Any] = []
        self._hub = hub
        if hub is not None:  # the hub's subscription and thread deliver this vehicle's samples
            if hub.loop is not loop:
                raise ValueError("the sensing hub serves another event loop")
            hub.register(self)
            return
        session = bus.session
        self._subs.append(session.declare_subscriber(schema.key_sense_target(prefix, vehicle_id), self._on_target))
        self._subs.append(
            session.declare_subscriber(schema.key_sense_neighbors(prefix, vehicle_id), self._on_neighbors))
        self._subs.append(session.declare_subscriber(schema.key_sense_frame(prefix, vehicle_id), self._on_frame))

    @classmethod
    def from_mission(
        cls,
        bus: ZenohBus,
        mission: Mission,
        vehicle_id: int,
        loop: asyncio.AbstractEventLoop,
        clock: Callable[[], float | None],
        **kw: Any,
    ) -> SensingInput:
        """Prefix ``<zenoh.prefix>/<name>``, ``[sensing]`` and the estimator from the mission."""
        prefix = sensing_prefix(mission)
        if "queue_size" not in kw and hasattr(mission.sensing, "queue_size"):
            kw["queue_size"] = mission.sensing.queue_size
        return cls(bus, prefix, vehicle_id, mission.sensing, loop, params=EstimatorParams.from_mission(mission),
                   clock=clock, **kw)

    # ---------------------------------------------------------------------------- lifecycle
    def __enter__(self) -> SensingInput:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True
        if self._hub is not None:
            self._hub.unregister(self)
        subs, self._subs = self._subs, []
        for s in subs:
            try:
                s.undeclare()
            except Exception:  # closing must not fail the shutdown
                log.debug("undeclare failed", exc_info=True)

    # ---------------------------------------------------------------------------- Zenoh thread
    def _on_target(self, sample: Any) -> None:
        self._on_sample(sample, schema.SensedTarget)

    def _on_neighbors(self, sample: Any) -> None:
        self._on_sample(sample, schema.SensedNeighbors)

    def _on_frame(self, sample: Any) -> None:
        self._on_sample(sample, schema.SensedFrame)

    def _on_sample(self, sample: Any, kind: SensedKind) -> None:
        """Zenoh's callback (own subscriptions): take the sample, wake the loop if none is pending."""
        if self._receive(sample, kind):
            try:
                self._loop.call_soon_threadsafe(self._transfer)
            except RuntimeError:  # loop closed: shutting down
                with self._lock:
                    self._wakeup_pending = False

    def _receive(self, sample: Any, kind: SensedKind) -> bool:
        """Decode, check and hand one sample over (off the loop: Zenoh's or the hub's thread); a
        :class:`schema.SensedFrame` is handed over as its target and its neighbour parts.

        True when a transfer has to be scheduled on the loop (none was pending); the caller
        schedules it (one ``call_soon_threadsafe`` per input, or one per batch with a hub)."""
        try:
            with self._lock:
                self._stats.received += 1
            raw = b""
            try:
                raw = bytes(sample.payload.to_bytes())
                msg: schema.SensedTarget | schema.SensedNeighbors | schema.SensedFrame
                if kind is schema.SensedFrame:
                    msg = schema.decode(raw, schema.SensedFrame)
                elif kind is schema.SensedTarget:
                    msg = schema.decode(raw, schema.SensedTarget)
                else:
                    msg = schema.decode(raw, schema.SensedNeighbors)
            except schema.SchemaError as err:
                v = _version_of(raw)
                reason = "wrong_version" if v is not None and v != schema.SCHEMA_VERSION else "malformed"
                self._count(reason, f"{kind.__name__}: {err}")
                return False
            if msg.id != self.vehicle_id:
                self._count("wrong_id", f"{kind.__name__} for vehicle {msg.id} on vehicle {self.vehicle_id}'s key")
                return False
            parts = msg.split() if isinstance(msg, schema.SensedFrame) else (msg,)
            with self._lock:
                if self._closed:
                    return False
                dropped = 0
                for part in parts:
                    if len(self._handover) >= self._handover_max:
                        self._handover.popleft()
                        dropped += 1
                    self._handover.append(part)
                self._stats.dropped_handover += dropped
                wake = not self._wakeup_pending
                self._wakeup_pending = True
            if dropped:
                self._warn("dropped_handover", "event loop not draining: dropped the oldest sample")
            return wake
        except Exception:  # never let an exception escape into Zenoh's thread
            self._count("malformed", "unexpected error while decoding")
            log.debug("sensing callback failed", exc_info=True)
            return False

    # ---------------------------------------------------------------------------- event loop
    def _transfer(self) -> None:
        """Loop side of the hand-over: move buffered samples into the queue (drop-oldest)."""
        with self._lock:
            items = list(self._handover)
            self._handover.clear()
            self._wakeup_pending = False
        if self._closed:
            return
        q = self._queue
        dropped = 0
        for msg in items:
            if q.full():
                q.get_nowait()
                dropped += 1
            q.put_nowait(msg)
        with self._lock:
            self._stats.dropped_oldest += dropped
            self._stats.queue_high_water = max(self._stats.queue_high_water, q.qsize())
        if dropped:
            self._warn("dropped_oldest", f"queue full ({q.maxsize}): dropped {dropped} oldest sample(s)")

    def drain(self) -> int:
        """Process every queued sample now; returns how many."""
        n = 0
        while True:
            try:
                msg = self._queue.get_nowait()
            except asyncio.QueueEmpty:
                return n
            self._process(msg)
            n += 1

    async def run(self) -> None:
        """Consume samples as they arrive (own this task in a TaskGroup, e.g. ``uav<i>.sensing``)."""
        while True:
            msg = await self._queue.get()
            self._process(msg)
            self.drain()

    def _take(self) -> list[schema.SensedTarget]:
        """Loop side, for a hub that applies a batch on arrival: empty the queue, then the
        hand-over, in order; apply the neighbour sets and return the target samples (for
        :func:`apply_target_batch`)."""
        items: list[schema.SensedTarget | schema.SensedNeighbors] = []
        while not self._queue.empty():
            items.append(self._queue.get_nowait())
        with self._lock:
            items.extend(self._handover)
            self._handover.clear()
            self._wakeup_pending = False
        if self._closed:
            return []
        targets: list[schema.SensedTarget] = []
        now: float | None = None
        for msg in items:
            if isinstance(msg, schema.SensedTarget):
                targets.append(msg)
                continue
            if now is None:
                now = self._now()  # None: this sample is counted as no_clock
            if now is not None:
                self._process_neighbors(msg, now)
        return targets

    def _now(self) -> float | None:
        """The clock's "now", or None (counted as ``no_clock``) when it has none yet."""
        now = self._clock()
        if now is None or not math.isfinite(now):
            self._count("no_clock", "no clock yet: sample dropped")
            return None
        return now

    def _process(self, msg: schema.SensedTarget | schema.SensedNeighbors) -> None:
        now = self._now()
        if now is None:
            return
        if isinstance(msg, schema.SensedTarget):
            self._target_result(msg, self.estimator.update(msg, self.own.at_xyz(msg.t_s), now))
            self._emit_events()
        else:
            self._process_neighbors(msg, now)

    def _target_result(self, msg: schema.SensedTarget, res: UpdateResult) -> None:
        """Count one target sample's outcome and tell ``on_update`` of an applied one."""
        if not res.accepted:
            assert res.reason is not None
            self._count(_REJECT_FIELD[res.reason], f"sense/target: {res.reason.value}: {res.detail}")
        elif not msg.valid:
            with self._lock:
                self._stats.no_detection += 1
        else:
            with self._lock:
                self._stats.target_accepted += 1
            if self.on_update is not None:
                self.on_update(msg)

    def _process_neighbors(self, msg: schema.SensedNeighbors, now: float) -> None:
        t = msg.t_s
        nbs = msg.neighbors
        if not math.isfinite(t) or len(nbs) > _MAX_NEIGHBORS:
            self._count("malformed", "sense/neighbors: bad stamp or too many neighbours")
            return
        rows: list[tuple[float, float, float]] = []
        for nb in nbs:  # a handful of neighbours: plain Python is cheaper than numpy here
            x, y, z = nb.rel_pos_enu_m
            if nb.id == self.vehicle_id or not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)) or max(
                abs(x), abs(y), abs(z)
            ) > 1.0e4:
                self._count("malformed", "sense/neighbors: non-finite/absurd offset or self as neighbour")
                return
            rows.append((x, y, z))
        if t > now + self.params.future_s:
            self._count("future", f"sense/neighbors: t={t:.3f} is {t - now:.3f} s ahead")
            return
        if now - t > self.params.stale_s:
            self._count("stale", f"sense/neighbors: t={t:.3f} is {now - t:.3f} s old")
            return
        if self._neighbors is not None and t <= self._neighbors.t_s:
            self._count("out_of_order", f"sense/neighbors: t={t:.3f} <= {self._neighbors.t_s:.3f}")
            return
        self._neighbors = _Neighbors(t, [nb.id for nb in nbs], rows)
        with self._lock:
            self._stats.neighbors_accepted += 1

    def _emit_events(self) -> None:
        for ev in self.estimator.pop_events():
            self.events.append(ev)
            if ev.kind not in {"estimate_bound_within", "target_regained"}:
                log.warning("uav%d: %s %s", self.vehicle_id, ev.kind, ev.detail)
            if self.on_event is not None:
                self.on_event(self.vehicle_id, ev)

    # ---------------------------------------------------------------------------- queries
    def set_own_state(self, t_s: float, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray) -> None:
        """The vehicle's own position/velocity (ENU) at ``t_s`` in the sensor timebase."""
        self.own.push(t_s, pos_enu_m, vel_enu_m_s)

    def target_estimate(self, t_s: float) -> TargetEstimate | None:
        """The target estimate at ``t_s`` (None before the first detection). Check ``.usable``:
        LOST means hold."""
        self.drain()
        est = self.estimator.estimate(t_s)
        self._emit_events()
        return est

    def neighbor_offsets(self, t_s: float, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """(offsets (K, dim) = z_i − z_j = −rel, valid (K,)) of the newest neighbour set; empty when
        none is fresher than ``stale_s`` at ``t_s``."""
        self.drain()
        nb = self._neighbors
        if nb is None or t_s - nb.t_s > self.params.stale_s or nb.rel_m.shape[0] == 0:
            return np.zeros((0, dim)), np.zeros(0, dtype=bool)
        return -nb.rel_m[:, :dim].copy(), np.ones(nb.rel_m.shape[0], dtype=bool)

    def neighbor_ids(self) -> np.ndarray:
        nb = self._neighbors
        return nb.ids.copy() if nb is not None else np.zeros(0, dtype=np.int64)

    @property
    def stats(self) -> SensingStats:
        """A snapshot of the counters."""
        with self._lock:
            return dataclasses.replace(self._stats)

    @property
    def queue_size(self) -> int:
        """Samples waiting in the queue (≤ its maxsize)."""
        return self._queue.qsize()

    @property
    def pending_handover(self) -> int:
        """Samples received from Zenoh and not yet moved into the queue."""
        with self._lock:
            return len(self._handover)

    # ---------------------------------------------------------------------------- helpers
    def _count(self, reason: str, text: str) -> None:
        with self._lock:
            setattr(self._stats, reason, getattr(self._stats, reason) + 1)
        self._warn(reason, f"uav{self.vehicle_id}: rejected sample ({reason}): {text}")

    def _warn(self, reason: str, text: str) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last_log.get(reason, -math.inf)
            due = now - last >= _LOG_EVERY_S
            if due:
                self._last_log[reason] = now
        if due:
            log.warning(text)


def stack_neighbor_offsets(
    inputs: Sequence[SensingInput], t_s: float, dim: int
) -> tuple[np.ndarray, np.ndarray]:
    """Every vehicle's neighbour offsets padded to one array: ((N, K, dim), valid (N, K)), K ≥ 1,
    ready for ``interaction_from_offsets`` in one vectorised call."""
    per = [si.neighbor_offsets(t_s, dim) for si in inputs]
    k = max([1, *(o.shape[0] for o, _ in per)])
    off = np.zeros((len(per), k, dim))
    valid = np.zeros((len(per), k), dtype=bool)
    for i, (o, v) in enumerate(per):
        off[i, : o.shape[0]] = o
        valid[i, : v.shape[0]] = v
    return off, valid


def apply_target_batch(samples: Sequence[tuple[SensingInput, schema.SensedTarget]]) -> None:
    """Apply many vehicles' target samples at once (the sensing hub's loop side): each input's
    checks and counters as :meth:`SensingInput._process` gives them, with the Kalman steps of
    the whole batch in one vectorised :func:`swarmgcs.estimation.update_many`. "Now" is read
    once per clock per batch."""
    nows: dict[int, float | None] = {}
    items: list[tuple[TargetEstimator, schema.SensedTarget, tuple[float, float, float] | None, float]] = []
    owners: list[tuple[SensingInput, schema.SensedTarget]] = []
    for si, msg in samples:
        key = id(si._clock)
        if key not in nows:
            nows[key] = si._clock()
        now = nows[key]
        if now is None or not math.isfinite(now):
            si._count("no_clock", "no clock yet: sample dropped")
            continue
        items.append((si.estimator, msg, si.own.at_xyz(msg.t_s), now))
        owners.append((si, msg))
    results = update_many(items)
    touched: dict[int, SensingInput] = {}
    for (si, msg), res in zip(owners, results, strict=True):
        touched[id(si)] = si
        try:
            si._target_result(msg, res)
        except Exception:  # a failing on_update hook must not starve the other vehicles
            log.exception("uav%d: sensing input failed while applying a sample", si.vehicle_id)
    for si in touched.values():
        try:
            si._emit_events()
        except Exception:
            log.exception("uav%d: sensing event handler failed", si.vehicle_id)
