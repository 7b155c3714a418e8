"""The sensing hub's thread gathering a burst into one batch, and the start-up heap kept out of the
collector's way in flight (swarmgcs/sensing_hub.py, swarmgcs/heap.py). Pure unit tests: a
scripted channel stands in for Zenoh's FIFO channel."""

from __future__ import annotations

import asyncio
import gc
from collections.abc import Iterator, Sequence
from typing import Any

import pytest

from swarmgcs.bus import ZenohBus
from swarmgcs.heap import frozen_startup_heap
from swarmgcs.sensing_hub import SensingHub

EMPTY = None  # the channel is empty at this call (the next sample has not arrived yet)


class _ScriptedChannel:
    """A FIFO channel whose arrivals follow a script: ``try_recv`` takes the next entry (None when
    the script says the channel is empty at that moment); ``recv`` waits past the empty entries
    for the next sample and raises when the script is over, as a closed channel does."""

    def __init__(self, script: Sequence[str | None]) -> None:
        self._it: Iterator[str | None] = iter(script)

    def try_recv(self) -> str | None:
        return next(self._it, None)

    def recv(self) -> str:
        for item in self._it:
            if item is not None:
                return item
        raise RuntimeError("channel closed")


class _RecordingHub(SensingHub):
    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.batches: list[list[Any]] = []

    def deliver(self, samples: Sequence[Any]) -> None:
        self.batches.append(list(samples))


@pytest.fixture
def loop() -> Iterator[asyncio.AbstractEventLoop]:
    lp = asyncio.new_event_loop()
    yield lp
    lp.close()


def _pump(loop: asyncio.AbstractEventLoop, script: Sequence[str | None], **kw: Any) -> list[list[Any]]:
    hub = _RecordingHub(ZenohBus(), "swarm/t", loop, **kw)
    hub._pump(_ScriptedChannel(script))  # returns when the channel is closed
    return hub.batches


def test_a_burst_with_short_gaps_is_one_batch(loop: asyncio.AbstractEventLoop) -> None:
    """Samples that arrive while the thread waits out a gap join the batch; a gap with nothing new
    ends it. Without gathering the same arrivals are two batches (two loop wake-ups)."""
    script = ["s0", "s1", EMPTY, "s2", "s3", EMPTY, EMPTY, EMPTY, "s4", EMPTY, EMPTY]
    assert _pump(loop, script) == [["s0", "s1", "s2", "s3"], ["s4"]]  # the hub's defaults gather
    assert _pump(loop, script, gather_gap_s=0.0, gather_max_s=0.0) == [["s0", "s1"], ["s2", "s3"], ["s4"]]


def test_gathering_ends_at_gather_max_however_the_samples_trickle(loop: asyncio.AbstractEventLoop) -> None:
    """A sample after every gap would keep a batch open for ever: it is handed over at most
    ``gather_max_s`` after its first sample (each gap sleeps at least ``gather_gap_s``, so a batch
    holds at most max/gap + 1 samples here), and every sample is handed over once, in order."""
    samples = [f"s{k}" for k in range(40)]
    script: list[str | None] = []
    for s in samples:
        script += [s, EMPTY]
    batches = _pump(loop, script, gather_gap_s=0.001, gather_max_s=0.005)
    assert [s for b in batches for s in b] == samples
    assert len(batches) >= 40 // 6 and max(len(b) for b in batches) <= 6


def test_max_batch_still_bounds_a_gathered_batch(loop: asyncio.AbstractEventLoop) -> None:
    script = [f"s{k}" for k in range(10)]
    assert [len(b) for b in _pump(loop, script, max_batch=4)] == [4, 4, 2]


@pytest.mark.parametrize(("gap", "mx"), [(-0.001, 0.003), (0.004, 0.003), (0.001, 0.2), (float("nan"), 0.003),
                                         (0.0002, float("inf"))])
def test_gather_settings_are_checked(loop: asyncio.AbstractEventLoop, gap: float, mx: float) -> None:
    with pytest.raises(ValueError, match="gather_gap_s"):
        SensingHub(ZenohBus(), "swarm/t", loop, gather_gap_s=gap, gather_max_s=mx)


def test_start_up_heap_is_frozen_in_flight_and_handed_back() -> None:
    """Inside: what existed at start-up is in the permanent generation (a full collection does not
    walk it); after, also when the body raised, the collector has it back."""
    assert gc.get_freeze_count() == 0
    with frozen_startup_heap():
        assert gc.get_freeze_count() > 1000  # the modules, Zenoh's and numpy's objects, ...
    assert gc.get_freeze_count() == 0
    with pytest.raises(KeyError), frozen_startup_heap():
        raise KeyError("in flight")
    assert gc.get_freeze_count() == 0
