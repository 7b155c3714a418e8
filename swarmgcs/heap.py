"""The start-up heap out of the garbage collector's way while flying.

A full (generation 2) collection walks every tracked object: with swarmgcs's modules, Zenoh,
MAVSDK and numpy loaded that is ~56 000 objects and 35-70 ms measured on the 2-core test
machine, a stall of the event loop (and of the sensing hub's thread: it holds the GIL) in the
middle of a flight, which showed as the worst frames of ``benchmarks/sensing_latency.py``.
:func:`frozen_startup_heap` collects once, then moves what survives to the permanent
generation (:func:`gc.freeze`), so the collections in flight only walk what the flight
allocates. Everything is handed back to the collector on exit (:func:`gc.unfreeze`).

The ground station (``swarmgcs/supervisor/runner.py``) and the simulator (``sitl_stub/app.py``,
each ``--workers`` process in ``sitl_stub/shard_worker.py``; its start-up heap, ~38 000 objects,
costs 28-34 ms to collect) fly inside it.
"""

from __future__ import annotations

import contextlib
import gc
from collections.abc import Iterator

__all__ = ["frozen_startup_heap"]


@contextlib.contextmanager
def frozen_startup_heap() -> Iterator[None]:
    """Collect, freeze the surviving heap for the ``with`` body, unfreeze after (also on error)."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
