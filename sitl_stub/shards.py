"""``sitl-stub --workers K``: the vehicles sharded over K worker processes under one lock-stepped clock.

The main process keeps what needs every vehicle at once: the world clock (pacing to ``--speed``,
slips when the machine cannot keep up, the real-time factor), the target (and the target vehicle's
MAVLink), vehicle-vehicle and vehicle-target contacts, and everything on Zenoh (clock, truth,
sensing). Each worker (``sitl_stub.shard_worker``) owns a contiguous range of vehicles: their UDP
ports, physics, commanders and telemetry streams; to the ground station nothing differs from the
single-process stub (same ports, sysids, stream phases and rates, the same ready line).

Lock-step, pipelined: the main process sends every worker ``("step", m)`` as the wall clock makes
ticks due, without waiting for the answers to the steps before, but never more than ``max_lead``
ticks beyond the last tick every shard has answered. Sim time is the same in every shard (each
counts the same ticks of the same ``dt``), ``--speed`` holds, and no shard runs more than
``max_lead`` ticks (100 ms of sim time by default) ahead of the slowest; a worker always has its
next step queued, so neither it nor the main process waits on the other's turn (a barrier per
batch made two workers slower than one on two cores). ``m`` is at most ``max_batch`` and at most
what fits in ``max_batch_wall_s`` at the worker's measured CPU per tick, and a worker runs one
step per event-loop iteration, so that it serves its sockets as often as the single-process stub
does. The answers carry each vehicle's state after every tick of the step (numpy arrays through
the pipe); the main process runs its hooks tick by tick, in the single-process order, as soon as
every shard has answered the tick.

Failure is never silent and never a hang: a worker that exits (killed, crashed) is seen at once
through its process sentinel, a step that is not answered within ``step_timeout_s`` fails, and
either ends the stub with ``WorkerError`` naming the worker, its vehicles and its exit status
(``sitl-stub`` exits 3). On the way out every worker is told to stop, waited for (bounded) and
killed if it does not.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import logging
import math
import multiprocessing
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl_stub.app import StubConfig, default_spawn_enu_m, open_zenoh, publish_sensing, publish_truth, ready_line
from sitl_stub.shard_worker import NAV_STATES, STATE_FIELDS, worker_main
from sitl_stub.world import Contact, ContactMonitor, enu_to_ned
from swarmgcs.scenario.airframe import load_airframe

if TYPE_CHECKING:
    from sitl_stub.sensing import SensingPublisher
    from sitl_stub.target_vehicle import TargetVehicle
    from sitl_stub.zenoh_bridge import TruthPublisher

__all__ = ["MAX_WORKERS", "ShardedStub", "WorkerError", "shard_ranges"]

log = logging.getLogger("sitl_stub")

MAX_WORKERS = 64
_NAV_NAMES = tuple(s.name for s in NAV_STATES)


class WorkerError(RuntimeError):
    """A worker process died, failed or stopped answering: the stub cannot go on."""


def shard_ranges(n: int, workers: int) -> list[tuple[int, int]]:
    """(first vehicle index, count) of each of ``workers`` contiguous shards of ``n`` vehicles."""
    if not 1 <= workers <= n:
        raise ValueError(f"workers must be in 1..{n}, got {workers}")
    base, extra = divmod(n, workers)
    out, first = [], 0
    for w in range(workers):
        count = base + (1 if w < extra else 0)
        out.append((first, count))
        first += count
    return out


@dataclass
class _Shard:
    index: int
    first: int
    count: int
    proc: BaseProcess
    conn: Connection
    pending: asyncio.Future[Any] | None = None
    startup: list[Any] = field(default_factory=list)
    answers: collections.deque[tuple[int, np.ndarray]] = field(default_factory=collections.deque)
    """(tick after the batch, (m, count, STATE_FIELDS) states) of answered, not yet consumed steps."""
    issued: collections.deque[tuple[int, float]] = field(default_factory=collections.deque)
    """(tick after the batch, wall time sent) of steps sent and not yet answered."""
    stats: dict[str, int] = field(default_factory=dict)
    per_tick_s: float = 0.0  # the worker's CPU per tick (EMA of its answers)
    answered_tick: int = 0

    def describe(self) -> str:
        last = self.first + self.count - 1
        return (f"worker {self.index} (vehicles {self.first}-{last}, sysid {self.first + 1}-{last + 1}, "
                f"pid {self.proc.pid})")


def _exit_text(code: int | None) -> str:
    if code is None:
        return "is gone (exit status unknown)"
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"was killed by {signal.Signals(-code).name}"
        return f"was killed by signal {-code}"
    return f"exited with status {code}"


class ShardedStub:
    """``Stub`` with its vehicles in ``workers`` processes (see the module docstring)."""

    def __init__(self, cfg: StubConfig, workers: int, *, log_level: str = "WARNING",
                 start_timeout_s: float = 60.0, step_timeout_s: float = 10.0, stop_timeout_s: float = 5.0,
                 max_batch: int = 25, max_batch_wall_s: float = 0.01, max_lead: int = 25) -> None:
        if cfg.vehicles < 1:
            raise ValueError("at least one vehicle")
        if not 1 <= workers <= MAX_WORKERS:
            raise ValueError(f"workers must be in 1..{MAX_WORKERS}, got {workers}")
        if cfg.rate_hz <= 0 or cfg.speed <= 0:
            raise ValueError("rate_hz and speed must be > 0")
        self.cfg = cfg
        self.workers = min(workers, cfg.vehicles)
        self.log_level = log_level
        self.start_timeout_s = start_timeout_s
        self.step_timeout_s = step_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.max_batch = max_batch
        self.max_batch_wall_s = max_batch_wall_s
        self.max_lead = max(1, max_lead)
        self.airframe = load_airframe(cfg.airframe)
        n = cfg.vehicles
        spawn = cfg.spawn_enu_m if cfg.spawn_enu_m is not None else default_spawn_enu_m(n)
        self._spawn_enu_m = np.asarray(spawn, dtype=float).reshape(n, 3)
        self.dt_s = 1.0 / cfg.rate_hz
        self.t_s = 0.0
        self.tick = 0
        self.slips = 0
        self._wall_start = 0.0
        self._truth_every = max(1, round(cfg.rate_hz / cfg.truth_rate_hz))
        self._clock_every = max(1, round(cfg.rate_hz / cfg.clock_rate_hz))
        self._contact_every = max(1, round(cfg.rate_hz / 25.0))  # World's contact_rate_hz
        body_radius_m = float(self.airframe.arm_length_m * 1.55)  # as Stub._body_radius_m
        target_radius_m = cfg.target.body_radius_m if cfg.target is not None else 0.3
        self.contact_list: list[Contact] = []
        self.contacts = ContactMonitor(body_radius_m, target_radius_m, self.contact_list)
        self.shards: list[_Shard] = []
        self.truth: TruthPublisher | None = None
        self.sensing: SensingPublisher | None = None
        self.target_vehicle: TargetVehicle | None = None
        self._failure: WorkerError | None = None
        self._started = False
        self._stopping = False
        self.issued_tick = 0
        self._state = np.zeros((n, STATE_FIELDS))
        self._block: dict[int, np.ndarray] = {}
        self._progress = asyncio.Event()

    # ------------------------------------------------------------------------------------ config
    def shard_config(self, first: int, count: int) -> StubConfig:
        """The StubConfig of the worker that owns vehicles first..first+count-1."""
        cfg = self.cfg
        last = first + count
        key = cfg.signing_key
        keys = key[first:last] if isinstance(key, tuple) else key
        return dataclasses.replace(
            cfg, vehicles=count, index_base=first, spawn_enu_m=self._spawn_enu_m[first:last].copy(),
            signing_key=keys, faults={i - first: f for i, f in cfg.faults.items() if first <= i < last},
            ready_delay_by_vehicle_s={i - first: s for i, s in cfg.ready_delay_by_vehicle_s.items()
                                      if first <= i < last},
            target=None, zenoh_listen=(), zenoh_connect=(), sensing=None, zenoh_security=None,
            target_vehicle_sysid=None, workers=1,
        )

    def ready_line(self) -> str:
        """The single-process stub's line, unchanged (clients parse it); the workers are logged."""
        return ready_line(self.cfg)

    @property
    def rtf(self) -> float:
        wall = time.monotonic() - self._wall_start
        return self.t_s / wall if wall > 0 and self._wall_start > 0 else 0.0

    # ------------------------------------------------------------------------------------ workers
    def _start_workers(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs threads (Zenoh)
        loop = asyncio.get_running_loop()
        for w, (first, count) in enumerate(shard_ranges(self.cfg.vehicles, self.workers)):
            parent, child = ctx.Pipe(duplex=True)
            proc = ctx.Process(target=worker_main, name=f"sitl-stub-worker-{w}",
                               args=(child, self.shard_config(first, count), w, os.getpid(), self.log_level),
                               daemon=True)
            proc.start()
            child.close()
            shard = _Shard(w, first, count, proc, parent)
            self.shards.append(shard)
            loop.add_reader(parent.fileno(), self._on_message, shard)
            loop.add_reader(proc.sentinel, self._on_exit, shard)

    def _on_exit(self, shard: _Shard) -> None:
        asyncio.get_running_loop().remove_reader(shard.proc.sentinel)
        if self._stopping:
            return
        shard.proc.join(1.0)
        self._fail(f"{shard.describe()} {_exit_text(shard.proc.exitcode)}")

    def _on_message(self, shard: _Shard) -> None:
        try:
            while shard.conn.poll():
                msg = shard.conn.recv()
                kind = msg[0] if isinstance(msg, tuple) and msg else None
                if kind == "error" and self._started:
                    self._fail(f"{shard.describe()}: {msg[1] if len(msg) > 1 else 'failed'}")
                elif kind == "state" and self._started:
                    self._on_state(shard, msg)
                elif kind == "stopped" and shard.pending is not None:
                    if shard.pending is not None and not shard.pending.done():
                        shard.pending.set_result(msg)
                    else:
                        self._fail(f"{shard.describe()} sent {kind!r} unasked")
                elif kind in ("ready", "error"):
                    shard.startup.append(msg)
                    if shard.pending is not None and not shard.pending.done():
                        shard.pending.set_result(msg)
                else:
                    self._fail(f"{shard.describe()} sent an unknown message {kind!r}")
        except (EOFError, OSError):
            asyncio.get_running_loop().remove_reader(shard.conn.fileno())
            if not self._stopping:
                shard.proc.join(1.0)
                self._fail(f"{shard.describe()} {_exit_text(shard.proc.exitcode)}")  # as _on_exit says it

    def _fail(self, text: str) -> None:
        if self._failure is not None:
            return
        log.error("%s", text)
        self._failure = WorkerError(text)
        self._progress.set()  # the clock wakes and raises it
        for s in self.shards:
            if s.pending is not None and not s.pending.done():
                s.pending.set_exception(self._failure)

    def _raise_if_failed(self) -> None:
        if self._failure is not None:
            raise self._failure

    async def _answers(self, what: str, timeout_s: float) -> list[Any]:
        """Wait (bounded) for one answer per shard to the request just sent."""
        self._raise_if_failed()
        try:
            async with asyncio.timeout(timeout_s):
                out = [await s.pending for s in self.shards if s.pending is not None]
        except TimeoutError:
            late = [s.describe() for s in self.shards if s.pending is not None and not s.pending.done()]
            self._fail(f"{', '.join(late)}: no answer to {what} within {timeout_s:g} s")
            assert self._failure is not None
            raise self._failure from None
        finally:
            for s in self.shards:
                s.pending = None
        return out

    async def _await_ready(self) -> None:
        loop = asyncio.get_running_loop()
        for s in self.shards:
            s.pending = loop.create_future()
            if s.startup:
                s.pending.set_result(s.startup[0])
        answers = await self._answers("start-up (binding its ports)", self.start_timeout_s)
        errors = [a[1] for a in answers if a[0] == "error"]
        if errors:
            raise OSError(errors[0])  # e.g. a port in use: the single-process stub's message, exit 1
        self._started = True

    def _send_step(self, m: int) -> None:
        """Ask every worker for the next m ticks (answers are consumed as they come)."""
        now = time.monotonic()
        self.issued_tick += m
        for s in self.shards:
            s.issued.append((self.issued_tick, now))
            try:
                s.conn.send(("step", m))
            except OSError as err:  # a broken pipe: the worker is most likely gone; say how, as _on_exit would
                s.proc.join(1.0)
                if s.proc.exitcode is not None:
                    self._fail(f"{s.describe()} {_exit_text(s.proc.exitcode)}")
                else:
                    self._fail(f"{s.describe()}: cannot send it a step: {err}")

    def _on_state(self, shard: _Shard, msg: tuple[Any, ...]) -> None:
        if len(msg) != 4 or not shard.issued:
            self._fail(f"{shard.describe()} sent a state unasked")
            return
        _kind, tick, arr, busy_s = msg
        want, _t_sent = shard.issued.popleft()
        m = want - shard.answered_tick
        if tick != want or not isinstance(arr, np.ndarray) or arr.shape != (m, shard.count, STATE_FIELDS):
            self._fail(f"{shard.describe()} answered step to tick {want} with tick {tick}")
            return
        shard.answers.append((tick, arr))
        shard.answered_tick = tick
        if isinstance(busy_s, float) and m > 0:
            per_tick = busy_s / m
            shard.per_tick_s = per_tick if shard.per_tick_s == 0 else 0.8 * shard.per_tick_s + 0.2 * per_tick
        before = self.tick
        self._consume()
        if self.tick != before:
            self._progress.set()

    def _consume(self) -> None:
        """Run the main process's part of every tick that all shards have answered, in tick order."""
        while all(s.answers for s in self.shards):
            end = min(s.answers[0][0] for s in self.shards)
            m = end - self.tick
            for s in self.shards:
                tick, arr = s.answers[0]
                j0 = arr.shape[0] - (tick - self.tick)  # this answer's row of self.tick + 1
                self._block[s.index] = arr[j0:j0 + m]
                if tick == end:
                    s.answers.popleft()
            for j in range(m):
                for s in self.shards:
                    self._state[s.first:s.first + s.count] = self._block[s.index][j]
                self.tick += 1
                self.t_s += self.dt_s  # the same accumulation as every worker's World: identical t_s
                self._hooks(self.t_s, self.tick, self._state)

    def _check_late(self) -> None:
        """Fail if a step has gone unanswered for step_timeout_s."""
        now = time.monotonic()
        late = [s for s in self.shards if s.issued and now - s.issued[0][1] > self.step_timeout_s]
        if late:
            self._fail(f"{', '.join(s.describe() for s in late)}: no answer to step to tick "
                       f"{late[0].issued[0][0]} within {self.step_timeout_s:g} s")

    def _stop_workers(self) -> None:
        """Tell every worker to stop; wait (bounded), then kill what is left."""
        self._stopping = True
        loop = asyncio.get_running_loop()
        for s in self.shards:
            with contextlib.suppress(Exception):
                loop.remove_reader(s.conn.fileno())
            with contextlib.suppress(Exception):
                loop.remove_reader(s.proc.sentinel)
            with contextlib.suppress(OSError, ValueError):
                s.conn.send(("stop",))
        deadline = time.monotonic() + self.stop_timeout_s
        for s in self.shards:
            with contextlib.suppress(OSError, EOFError, ValueError):
                # answers to steps still in flight come first: read up to "stopped" (bounded)
                while s.conn.poll(max(0.0, deadline - time.monotonic())):
                    msg = s.conn.recv()
                    if isinstance(msg, tuple) and msg and msg[0] == "stopped":
                        if len(msg) > 1 and isinstance(msg[1], dict):
                            s.stats = msg[1]
                        break
            s.proc.join(max(0.0, deadline - time.monotonic()))
            if s.proc.is_alive():
                log.warning("%s did not stop within %.0f s: killed", s.describe(), self.stop_timeout_s)
                s.proc.kill()
                s.proc.join(2.0)
            s.conn.close()

    # ------------------------------------------------------------------------------------ hooks
    def _target_ned(self, t_s: float) -> np.ndarray:
        from swarmgcs.scenario.targets import target_state

        assert self.cfg.target is not None
        return enu_to_ned(np.asarray(target_state(self.cfg.target, t_s)[0]))

    def _hooks(self, t_s: float, tick: int, state: np.ndarray) -> None:
        """The main process's part of a world tick, in the single-process order."""
        cfg = self.cfg
        if tick % self._contact_every == 0:
            self.contacts.check(t_s, state[:, 0:3], self._target_ned(t_s) if cfg.target is not None else None)
        pub = self.truth
        if pub is not None:
            if tick % self._clock_every == 0:
                pub.clock(t_s, cfg.speed)
            if tick % self._truth_every == 0:
                publish_truth(pub, cfg.target, t_s, state[:, 0:3], state[:, 3:6], state[:, 6:9],
                              (state[:, 9] > 0.5).tolist(), (state[:, 10] > 0.5).tolist(),
                              [_NAV_NAMES[int(k)] for k in state[:, 11]])
        if self.sensing is not None and cfg.target is not None and self.sensing.due(t_s):
            publish_sensing(self.sensing, cfg.target, t_s, state[:, 0:3])
        if self.target_vehicle is not None:
            self.target_vehicle.on_tick(t_s, self.dt_s, tick)

    # ------------------------------------------------------------------------------------ clock
    async def _clock(self) -> None:
        """Pace the issued ticks to the wall clock; at most ``max_lead`` ticks issued beyond the last
        tick every shard has answered (so no shard runs further ahead), batches of at most
        ``max_batch`` ticks and ~``max_batch_wall_s`` of a worker's work."""
        loop = asyncio.get_running_loop()
        period = self.dt_s / self.cfg.speed
        self._wall_start = time.monotonic()
        t_ref = loop.time()
        while True:
            self._raise_if_failed()
            self._check_late()
            self._raise_if_failed()
            now = loop.time()
            k = self.issued_tick
            due = math.floor((now - t_ref) / period) + 1 - k  # tick k+1 is due at t_ref + k * period
            room = self.max_lead - (k - self.tick)
            if due > 0 and room > 0:
                cap = self.max_batch
                per_tick = max(s.per_tick_s for s in self.shards)
                if per_tick > 0:
                    cap = max(1, min(cap, int(self.max_batch_wall_s / per_tick)))
                self._send_step(min(due, room, cap))
                if t_ref + self.issued_tick * period < loop.time() - 0.25:
                    # more than 0.25 s behind the wall clock: slip instead of bursting (as World.run)
                    self.slips += 1
                    t_ref = loop.time() - self.issued_tick * period
                await asyncio.sleep(0)
                continue
            if due <= 0:  # ahead of the wall clock: sleep until the next tick is due
                await asyncio.sleep(t_ref + k * period - now)
                continue
            # no room: wait until every shard has answered one more tick (bounded; _check_late fails
            # a step that stays unanswered)
            self._progress.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._progress.wait(), timeout=1.0)

    # ------------------------------------------------------------------------------------ run
    async def run(self, on_ready: Callable[[str], None] | None = None) -> None:
        cfg = self.cfg
        try:
            self._start_workers()
            await self._await_ready()
            if cfg.target_vehicle_sysid is not None and cfg.target is not None:
                from sitl_stub.target_vehicle import TargetVehicle

                self.target_vehicle = TargetVehicle(cfg.target, cfg.target_vehicle_sysid, cfg.origin,
                                                    port_offset=cfg.port_offset, rate_hz=cfg.rate_hz)
                self.target_vehicle.open()
            self.truth, self.sensing = open_zenoh(cfg)
            log.info("%d vehicles in %d workers (pids %s)", cfg.vehicles, self.workers,
                     ", ".join(str(sh.proc.pid) for sh in self.shards))
            if on_ready is not None:
                on_ready(self.ready_line())
            await self._clock()
        finally:
            self._stop_workers()
            if self.target_vehicle is not None:
                self.target_vehicle.close()
            if self.sensing is not None:
                self.sensing.close()
                self.sensing = None
            if self.truth is not None:
                self.truth.close()
                self.truth = None
            log.info("stopped at t=%.2f s (rtf %.2f, %d slips)", self.t_s, self.rtf, self.slips)

    def link_stats(self) -> dict[str, int]:
        """Totals over all vehicles and links, as the workers reported them when they stopped."""
        out: dict[str, int] = {}
        for s in self.shards:
            for k, v in s.stats.items():
                out[k] = out.get(k, 0) + v
        return out
