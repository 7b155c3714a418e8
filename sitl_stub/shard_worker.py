"""One worker process of ``sitl-stub --workers K``: a shard of the vehicles, stepped by the main process.

A worker owns its vehicles' MAVLink ports (``EndpointHub``), physics (``Fleet``), commanders and
telemetry streams, exactly as the single-process stub does for all of them (it is a ``Stub`` built
from a shard config: ``StubConfig.index_base`` keeps sysids, ports and stream phases those of the
whole fleet). It has no clock of its own: the main process (``sitl_stub.shards``) owns the clock, the
target, contacts and everything on Zenoh, and sends it ``("step", m)``; the worker runs m world
ticks and answers with its vehicles' state after each of them (a ``(m, n, STATE_FIELDS)`` float64
array: world-NED position, velocity, Euler angles, on-ground, armed, PX4 nav state index). Between
steps its event loop serves the UDP sockets, as the single-process stub does between world batches.

Protocol on the pipe (pickled tuples): worker -> main ``("ready", None)`` or ``("error", text)`` once
the sockets are bound, ``("state", tick, array, cpu_s)`` per step (cpu_s: the CPU seconds the step
took), ``("stopped", link_stats)`` after ``("stop",)``. Steps queue on the pipe (the main process
sends the next before this one is answered); one is run per event-loop iteration. An end of file
on the pipe (the main process died) ends the worker; so does the death of its parent
(PR_SET_PDEATHSIG), so no worker outlives the stub holding its ports.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import logging
import os
import signal
import sys
import time
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np

from sitl_stub.modes import NavState
from swarmgcs.heap import frozen_startup_heap

if TYPE_CHECKING:
    from sitl_stub.app import Stub, StubConfig

__all__ = ["NAV_STATES", "STATE_FIELDS", "worker_main"]

STATE_FIELDS = 12  # pos_ned_m (3), vel_ned_m_s (3), euler_rad (3), on_ground, armed, nav state index
NAV_STATES: tuple[NavState, ...] = tuple(NavState)
_NAV_INDEX = {s: k for k, s in enumerate(NAV_STATES)}
_PR_SET_PDEATHSIG = 1

log = logging.getLogger("sitl_stub.worker")


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when its parent dies (and exit now if it already has)."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:
        os._exit(1)


def sample_state(stub: Stub, out: np.ndarray) -> None:
    """Write the shard's per-vehicle state into ``out`` (n, STATE_FIELDS)."""
    f = stub.fleet
    out[:, 0:3] = f.pos_ned_m
    out[:, 3:6] = f.vel_ned_m_s
    out[:, 6:9] = f.euler_rad
    out[:, 9] = f.on_ground
    for j, c in enumerate(stub.commanders):
        out[j, 10] = c.armed
        out[j, 11] = _NAV_INDEX[c.nav_state]


class _Worker:
    def __init__(self, conn: Connection, cfg: StubConfig) -> None:
        from sitl_stub.app import Stub

        self.conn = conn
        self.stub = Stub(cfg)
        self.stub.world.contacts_enabled = False  # the main process checks contacts over all vehicles
        self.n = cfg.vehicles
        self.done: asyncio.Future[int] | None = None

    def _on_pipe(self) -> None:
        assert self.done is not None
        try:
            # one message per readiness: the event loop serves the sockets between two steps (the
            # pipe stays readable, so the next step comes on the next loop iteration)
            if self.conn.poll():
                msg = self.conn.recv()
                if msg[0] == "step":
                    self._step(int(msg[1]))
                elif msg[0] == "stop":
                    self.conn.send(("stopped", self.stub.link_stats()))
                    if not self.done.done():
                        self.done.set_result(0)
                    return
        except (EOFError, OSError):  # the main process is gone: nothing left to serve
            if not self.done.done():
                self.done.set_result(1)
        except Exception as err:  # a bug in a step: tell the main process (it ends the stub), then stop
            log.exception("step failed")
            with contextlib.suppress(Exception):
                self.conn.send(("error", f"step failed: {type(err).__name__}: {err}"))
            if not self.done.done():
                self.done.set_result(1)

    def _step(self, m: int) -> None:
        world = self.stub.world
        t0 = time.process_time()
        out = np.empty((m, self.n, STATE_FIELDS))
        for j in range(m):
            world.step_once()
            sample_state(self.stub, out[j])
        self.conn.send(("state", world.tick, out, time.process_time() - t0))

    async def serve(self) -> int:
        loop = asyncio.get_running_loop()
        hub = self.stub.build_vehicles(loop)
        try:
            try:
                await hub.open()
            except OSError as err:
                self.conn.send(("error", str(err)))
                return 1
            self.conn.send(("ready", None))
            self.done = loop.create_future()
            loop.add_reader(self.conn.fileno(), self._on_pipe)
            try:
                return await self.done
            finally:
                loop.remove_reader(self.conn.fileno())
        finally:
            hub.close()


def worker_main(conn: Connection, cfg: StubConfig, shard: int, parent_pid: int, log_level: str) -> None:
    """Entry point of a worker process (``multiprocessing`` spawn context)."""
    _die_with_parent(parent_pid)
    # Ctrl-C and SIGTERM reach the whole process group: the main process decides when workers stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    logging.basicConfig(level=getattr(logging, log_level, logging.WARNING),
                        format=f"sitl-stub worker {shard} %(levelname)s %(name)s: %(message)s")
    code = 1
    try:
        with frozen_startup_heap():  # as the single-process stub does (sitl_stub/app.py)
            code = asyncio.run(_Worker(conn, cfg).serve())
    except Exception:
        log.exception("worker %d failed", shard)
        with contextlib.suppress(Exception):
            conn.send(("error", f"worker {shard} failed (see its log)"))
    finally:
        conn.close()
    sys.exit(code)
