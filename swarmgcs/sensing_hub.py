"""The sensing hub: every vehicle's ``sense/*`` samples off one Zenoh subscription, on one thread.

What :class:`swarmgcs.inputs.SensedFleet` uses (the data path is drawn in :mod:`swarmgcs.sensing`,
whose :class:`~swarmgcs.sensing.SensingInput` decodes, checks and applies each sample): one
subscription (``<prefix>/uav/*/sense/*`` for the whole fleet, per-vehicle keys for an agent) with a
FIFO channel, one thread that takes everything that has arrived under one GIL acquisition, routes
each sample by its key to its vehicle's input, and wakes the event loop once per batch.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any

import zenoh

from swarmgcs import schema
from swarmgcs.sensing import _LOG_EVERY_S, SensedKind, SensingInput, apply_target_batch

if TYPE_CHECKING:
    from swarmgcs.bus import ZenohBus

__all__ = ["GATHER_GAP_S", "GATHER_MAX_S", "HubStats", "SensingHub"]

log = logging.getLogger("swarmgcs.sensing")

GATHER_GAP_S = 0.0002  # SensingHub: a gap this long with nothing new ends a batch ...
GATHER_MAX_S = 0.003  # ... or this long after its first sample


@dataclass
class HubStats:
    """Counters of a :class:`SensingHub` (totals since start)."""

    received: int = 0  # samples taken off Zenoh's channels
    unrouted: int = 0  # on a sensing key of no registered vehicle, or not a sensing key at all
    batches: int = 0  # batches handed over (one GIL acquisition, at most one loop wake-up each)
    largest_batch: int = 0
    wakeups: int = 0  # call_soon_threadsafe calls


_KIND_OF_TOPIC: dict[str, SensedKind] = {
    "sense/frame": schema.SensedFrame,
    "sense/target": schema.SensedTarget,
    "sense/neighbors": schema.SensedNeighbors,
}


class SensingHub:
    """The sensing keys of many vehicles on one subscription, one thread and one loop wake-up.

    Without it each :class:`SensingInput` declares a subscription per key with Python callbacks,
    and zenoh-python runs every such callback on a Python thread of its own: hundreds of threads at 100
    vehicles, each taking the GIL for every sample and waking the loop for its vehicle, so a
    frame's samples queue for the GIL behind one another and behind the loop
    (benchmarks/sensing_latency.py, docs/zenoh.md). The hub declares one subscription per key
    expression (``<prefix>/uav/*/sense/*`` for ``vehicles=None``, the process flying every
    vehicle; ``<prefix>/uav/<i>/sense/*`` per vehicle otherwise, so an agent is sent only its
    own vehicles' data) with a FIFO channel that Zenoh fills on the Rust side (no Python on
    Zenoh's threads). One thread per subscription blocks on it without the GIL, takes whatever
    has arrived (up to ``max_batch`` samples) under one GIL acquisition, routes each sample by
    its key to its vehicle's input (decoded and checked there, as before, then its bounded
    hand-over) and wakes the loop once per batch. On the loop, with ``apply_on_arrival``, the
    hub applies them there and then: each input's neighbour sets, then the target samples of
    every input at once (:func:`swarmgcs.sensing.apply_target_batch`, the Kalman steps
    vectorised over the vehicles); no per-vehicle task is needed. Without it each input's
    samples go into its queue for :meth:`SensingInput.run` or :meth:`SensingInput.drain`.

    The channel holds ``capacity`` samples: it only fills if the thread cannot get the GIL,
    then Zenoh waits (nothing is dropped silently; drops are counted in the inputs' bounded
    hand-overs). Samples on keys of no registered vehicle are counted (``unrouted``) and dropped.
    ``switch_interval_s``: lower the process's GIL switch interval (``sys.setswitchinterval``,
    5 ms by default in CPython) to this at :meth:`start`: the longest a thread that wants the GIL
    waits for one that does not release it, i.e. for each of a batch's two hand-overs (Zenoh's
    thread -> the hub's thread -> the loop). Process-wide; never raised.
    ``gather_gap_s``, ``gather_max_s``: a thread that finds its channel empty sleeps ``gather_gap_s``
    (without the GIL) and looks again, so a frame's burst of samples (the stub puts one per vehicle,
    ~2 ms for 100) becomes one batch and one loop wake-up instead of many small ones that take the
    GIL from each other; it hands over when a gap passes with nothing new, or ``gather_max_s`` after
    the batch's first sample (the most it adds to a sample's latency; 0: hand over at once).
    Use as a context manager: register the inputs (``SensingInput(..., hub=hub)``), then
    :meth:`start`; :meth:`close` undeclares the subscriptions and joins the threads (bounded).
    """

    def __init__(
        self,
        bus: ZenohBus,
        prefix: str,
        loop: asyncio.AbstractEventLoop,
        *,
        vehicles: Iterable[int] | None = None,
        capacity: int = 4096,
        max_batch: int = 256,
        apply_on_arrival: bool = True,
        switch_interval_s: float | None = None,
        gather_gap_s: float = GATHER_GAP_S,
        gather_max_s: float = GATHER_MAX_S,
    ) -> None:
        if capacity < 1 or max_batch < 1:
            raise ValueError("capacity and max_batch must be >= 1")
        if not (math.isfinite(gather_gap_s) and math.isfinite(gather_max_s) and 0.0 <= gather_gap_s <= gather_max_s
                and gather_max_s <= 0.1):
            raise ValueError("need 0 <= gather_gap_s <= gather_max_s <= 0.1 s")
        self.gather_gap_s = gather_gap_s
        self.gather_max_s = gather_max_s
        if switch_interval_s is not None and not (math.isfinite(switch_interval_s) and switch_interval_s > 0):
            raise ValueError("switch_interval_s must be > 0")
        self.switch_interval_s = switch_interval_s
        self.prefix = prefix.rstrip("/")
        self.loop = loop
        self.apply_on_arrival = apply_on_arrival
        self._bus = bus
        self._head = f"{self.prefix}/uav/"
        if vehicles is None:
            self.keys = [f"{self._head}*/sense/*"]
        else:
            self.keys = [f"{self._head}{int(i)}/sense/*" for i in sorted(set(vehicles))]
        self._capacity = capacity
        self._max_batch = max_batch
        self._inputs: dict[int, SensingInput] = {}
        self._dirty: list[SensingInput] = []
        self._pending = False
        self._lock = threading.Lock()
        self._stats = HubStats()
        self._subs: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._closed = False
        self._last_log = -math.inf

    def __enter__(self) -> SensingHub:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ---------------------------------------------------------------------------- inputs
    def register(self, si: SensingInput) -> None:
        with self._lock:
            if si.vehicle_id in self._inputs:
                raise ValueError(f"vehicle {si.vehicle_id} already has a sensing input on this hub")
            self._inputs[si.vehicle_id] = si

    def unregister(self, si: SensingInput) -> None:
        with self._lock:
            if self._inputs.get(si.vehicle_id) is si:
                del self._inputs[si.vehicle_id]

    @property
    def stats(self) -> HubStats:
        with self._lock:
            return dataclasses.replace(self._stats)

    # ---------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Declare the subscriptions and start their threads (once)."""
        if self._subs or self._closed:
            return
        sw = self.switch_interval_s
        if sw is not None and sys.getswitchinterval() > sw:  # process-wide: only ever lowered
            log.info("sensing hub: GIL switch interval %.1f -> %.1f ms", sys.getswitchinterval() * 1e3, sw * 1e3)
            sys.setswitchinterval(sw)
        session = self._bus.session
        try:
            for key in self.keys:
                sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(self._capacity))
                self._subs.append(sub)
                th = threading.Thread(target=self._pump, args=(sub.handler,), name=f"sensing-hub {key}",
                                      daemon=True)
                self._threads.append(th)
                th.start()
        except BaseException:
            self.close()
            raise

    def close(self, timeout_s: float = 2.0) -> None:
        """Undeclare the subscriptions (which ends the threads' waits) and join the threads."""
        self._closed = True
        subs, self._subs = self._subs, []
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:  # closing must not fail the shutdown
                log.debug("undeclare failed", exc_info=True)
        threads, self._threads = self._threads, []
        deadline = time.monotonic() + timeout_s
        for th in threads:
            if th is not threading.current_thread():
                th.join(max(0.0, deadline - time.monotonic()))
                if th.is_alive():
                    log.warning("%s did not end within %.1f s", th.name, timeout_s)

    # ---------------------------------------------------------------------------- hub threads
    def _pump(self, handler: Any) -> None:
        """One subscription's thread: block (GIL released) for a sample, take the rest of the
        batch without blocking, route it, wake the loop once."""
        while not self._closed:
            try:
                first = handler.recv()
            except Exception:  # the channel is closed (undeclared, session closed): done
                return
            batch = [first]
            gap, until = self.gather_gap_s, time.monotonic() + self.gather_max_s
            try:
                while len(batch) < self._max_batch:
                    nxt = handler.try_recv()
                    if nxt is None:
                        if gap <= 0.0 or time.monotonic() + gap > until:
                            break
                        time.sleep(gap)  # without the GIL: the rest of a burst arrives meanwhile
                        nxt = handler.try_recv()
                        if nxt is None:
                            break
                    batch.append(nxt)
            except Exception:  # closed while draining: route what was taken
                log.debug("sensing hub channel closed", exc_info=True)
            self.deliver(batch)

    def deliver(self, samples: Sequence[Any]) -> None:
        """Route a batch of Zenoh samples to their inputs, then wake the loop once (hub thread)."""
        dirty: list[SensingInput] = []
        unrouted = 0
        for sample in samples:
            try:
                si, kind = self._route(str(sample.key_expr))
            except Exception:  # a sample without a usable key
                si, kind = None, None
            if si is None or kind is None:
                unrouted += 1
                continue
            if si._receive(sample, kind):
                dirty.append(si)
        with self._lock:
            st = self._stats
            st.received += len(samples)
            st.unrouted += unrouted
            st.batches += 1
            st.largest_batch = max(st.largest_batch, len(samples))
            self._dirty.extend(dirty)
            wake = bool(self._dirty) and not self._pending and not self._closed
            if wake:
                self._pending = True
                st.wakeups += 1
        if unrouted:
            self._warn_unrouted(unrouted)
        if wake:
            try:
                self.loop.call_soon_threadsafe(self._dispatch)
            except RuntimeError:  # loop closed: shutting down
                with self._lock:
                    self._pending = False

    def _route(self, key: str) -> tuple[SensingInput | None, SensedKind | None]:
        """``<prefix>/uav/<id>/sense/<topic>`` -> (that vehicle's input, message type)."""
        if not key.startswith(self._head):
            return None, None
        vid_s, _, topic = key[len(self._head):].partition("/")
        kind = _KIND_OF_TOPIC.get(topic)
        if kind is None or not (vid_s.isascii() and vid_s.isdigit()) or len(vid_s) > 9:
            return None, None
        return self._inputs.get(int(vid_s)), kind

    def _warn_unrouted(self, n: int) -> None:
        now = time.monotonic()
        if now - self._last_log >= _LOG_EVERY_S:
            self._last_log = now
            log.warning("sensing hub %s: %d sample(s) on keys of no vehicle here (dropped)", self.prefix, n)

    # ---------------------------------------------------------------------------- event loop
    def _dispatch(self) -> None:
        """Loop side: apply every waiting input's samples, the target samples of all in one batch
        (or move them into each input's queue)."""
        with self._lock:
            dirty, self._dirty = self._dirty, []
            self._pending = False
        if not self.apply_on_arrival:
            for si in dirty:
                try:
                    si._transfer()
                except Exception:  # one vehicle's failure must not starve the others
                    log.exception("uav%d: sensing input failed while queueing samples", si.vehicle_id)
            return
        batch: list[tuple[SensingInput, schema.SensedTarget]] = []
        for si in dirty:
            try:
                batch.extend((si, m) for m in si._take())
            except Exception:  # one vehicle's failure must not starve the others
                log.exception("uav%d: sensing input failed while applying samples", si.vehicle_id)
        if batch:
            try:
                apply_target_batch(batch)
            except Exception:  # a bug in the batch must not take the loop down: count it, go on
                log.exception("sensing hub: applying a batch of %d target samples failed", len(batch))
