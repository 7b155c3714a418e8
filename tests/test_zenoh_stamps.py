"""Time-stamped Zenoh inputs on real sessions (loopback peers): a sample stamped in the future is
rejected and counted, and no stamp, however implausible, locks genuine later samples out.

Target truth and vehicle truth (:class:`swarmgcs.bus.TruthCache`), the simulator's clock itself,
and decentralised agents' states (:class:`swarmgcs.inputs.PeerStates`).
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import zenoh

from swarmgcs import schema
from swarmgcs.bus import FUTURE_TOLERANCE_S, RESYNC_AFTER, Latest, TruthCache, ZenohBus, zenoh_config
from swarmgcs.inputs import PeerStates

pytestmark = pytest.mark.network
PREFIX = "stamps/m"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def _peers() -> Iterator[tuple[zenoh.Session, ZenohBus]]:
    """A listening publisher-side session and a ground-station ZenohBus connected to it."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    pub_side = zenoh.open(zenoh_config([ep], []))
    try:
        with ZenohBus((), [ep]) as bus:
            yield pub_side, bus
    finally:
        pub_side.close()


async def _until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


def _seen(box: Latest[Any]) -> int:
    """Samples the box has judged (accepted or rejected); reading ``value`` takes a waiting one."""
    _ = box.value
    return box.received + box.rejects.total()


async def _send(pub: Any, payload: bytes, box: Latest[Any]) -> None:
    """Publish one sample and wait until the box has judged it (one at a time: the ring slot
    holds one sample, so a burst would be judged only by its newest)."""
    before = _seen(box)
    pub.put(payload)
    await _until(lambda: _seen(box) > before, 5.0, f"{box.key} to judge a sample")


async def _link(pub: Any, payload: Callable[[], bytes], box: Latest[Any]) -> None:
    """Publish until the first sample crosses (Zenoh links up asynchronously)."""
    deadline = time.monotonic() + 10.0
    while _seen(box) == 0:
        if time.monotonic() > deadline:
            raise AssertionError(f"no sample of {box.key} crossed the Zenoh link")
        pub.put(payload())
        await asyncio.sleep(0.02)


def _target(t: float, x: float | None = None) -> bytes:
    return schema.encode(schema.TargetTruth(t_s=t, sender="stub", pos_enu_m=(t if x is None else x, 0.0, 5.0),
                                            vel_enu_m_s=(1.0, 0.0, 0.0), acc_enu_m_s2=(0.0, 0.0, 0.0)))


def _clock(t: float, speed: float = 1.0) -> bytes:
    return schema.encode(schema.Clock(t_s=t, sender="stub", speed=speed))


def _state(t: float, vid: int = 1, x: float = 0.0) -> bytes:
    return schema.encode(schema.AgentState(t_s=t, sender=f"agent-{vid}", id=vid, pos_enu_m=(x, 0.0, 5.0),
                                           vel_enu_m_s=(0.0, 0.0, 0.0), phase="CAPTURE"))


def test_future_target_sample_rejected_then_genuine_samples_accepted() -> None:
    """With the simulator's clock at t = 10 s: one target/truth stamped 1e6 is rejected as
    ``future`` (the held target stays); the genuine samples after it are all accepted."""

    async def main() -> None:
        with _peers() as (side, bus):
            truth = TruthCache(bus, PREFIX, 1)
            clock = side.declare_publisher(schema.key_clock(PREFIX))
            target = side.declare_publisher(schema.key_target_truth(PREFIX))
            await _link(clock, lambda: _clock(10.0), truth.clock)
            now = truth.now()
            assert now is not None and 10.0 <= now <= 10.5
            await _link(target, lambda: _target(10.0), truth.target)
            assert truth.target.value is not None and truth.target.value.t_s == 10.0
            await _send(target, _target(1e6, x=-500.0), truth.target)
            assert truth.target.rejects.future == 1
            assert truth.target.value.t_s == 10.0 and truth.target.value.pos_enu_m[0] == 10.0
            # stamped just within the tolerance: accepted (the simulator publishes ahead of its clock)
            await _send(target, _target(10.0 + 0.5 * FUTURE_TOLERANCE_S), truth.target)
            assert truth.target.value.t_s == 10.0 + 0.5 * FUTURE_TOLERANCE_S
            for k in range(1, 6):  # genuine later samples, the clock moving on with them
                await _send(clock, _clock(10.0 + 0.1 * k), truth.clock)
                await _send(target, _target(10.25 + 0.1 * k), truth.target)
                assert truth.target.value.t_s == pytest.approx(10.25 + 0.1 * k), k
            reasons = truth.rejected_by_reason()
            assert reasons["future"] == 1 and reasons["out_of_order"] == 0 and reasons["malformed"] == 0
            assert truth.rejected() == 1

    asyncio.run(asyncio.wait_for(main(), 60.0))


def test_implausible_stamp_before_any_clock_cannot_lock_out_the_target() -> None:
    """No clock known yet (real vehicles, an external tracker): a first sample stamped 1e6 is
    held, but the genuine stream behind it takes over after RESYNC_AFTER samples (``resync``),
    and from then on every genuine sample is accepted."""

    async def main() -> None:
        with _peers() as (side, bus):
            truth = TruthCache(bus, PREFIX, 1)
            target = side.declare_publisher(schema.key_target_truth(PREFIX))
            await _link(target, lambda: _target(1e6, x=-500.0), truth.target)
            assert truth.now() is None and truth.target.value is not None and truth.target.value.t_s == 1e6
            for k in range(RESYNC_AFTER - 1):
                await _send(target, _target(20.0 + 0.1 * k), truth.target)
                assert truth.target.value.t_s == 1e6, k  # not yet: one late sample is no proof
            await _send(target, _target(20.0 + 0.1 * (RESYNC_AFTER - 1)), truth.target)
            assert truth.target.value.t_s == pytest.approx(20.0 + 0.1 * (RESYNC_AFTER - 1))
            assert truth.target.rejects.resync == 1
            assert truth.target.rejects.out_of_order == RESYNC_AFTER - 1
            for k in range(RESYNC_AFTER, RESYNC_AFTER + 5):
                await _send(target, _target(20.0 + 0.1 * k), truth.target)
                assert truth.target.value.t_s == pytest.approx(20.0 + 0.1 * k)
            # genuine reordering (one late sample among in-order ones) is still rejected, not a resync
            await _send(target, _target(20.0), truth.target)
            await _send(target, _target(30.0), truth.target)
            assert truth.target.value.t_s == 30.0 and truth.target.rejects.resync == 1

    asyncio.run(asyncio.wait_for(main(), 60.0))


def test_forged_clock_far_ahead_is_rejected() -> None:
    """The clock itself: a sample 1e6 s ahead of the held one (more than the simulator could have
    run since) is rejected; "now" stays on the genuine clock, and so does the target check."""

    async def main() -> None:
        with _peers() as (side, bus):
            truth = TruthCache(bus, PREFIX, 1)
            clock = side.declare_publisher(schema.key_clock(PREFIX))
            target = side.declare_publisher(schema.key_target_truth(PREFIX))
            await _link(clock, lambda: _clock(10.0), truth.clock)
            await _send(clock, _clock(1e6), truth.clock)
            assert truth.clock.rejects.future == 1
            now = truth.now()
            assert now is not None and now < 11.0
            await _send(clock, _clock(10.1), truth.clock)
            assert truth.clock.value is not None and truth.clock.value.t_s == 10.1
            await _link(target, lambda: _target(1e5), truth.target)
            assert truth.target.value is None and truth.target.rejects.future >= 1

    asyncio.run(asyncio.wait_for(main(), 60.0))


def test_future_agent_state_rejected_then_genuine_states_accepted() -> None:
    """Decentralised agents: a peer's ``uav/<id>/state`` stamped 1e6 while the clock says 10 s is
    rejected as ``future``; the peer's genuine states after it are accepted."""

    async def main() -> None:
        with _peers() as (side, bus):
            peers = PeerStates(bus, PREFIX, 2, owned=[0], sender="agent-0")
            try:
                clock = side.declare_publisher(schema.key_clock(PREFIX))
                state = side.declare_publisher(schema.key_agent_state(PREFIX, 1))
                await _link(clock, lambda: _clock(10.0), peers._clock)
                box = peers.peers[1]
                await _link(state, lambda: _state(10.0, x=1.0), box)
                assert box.value is not None and box.value.t_s == 10.0
                await _send(state, _state(1e6, x=-500.0), box)
                assert box.rejects.future == 1 and box.value.pos_enu_m[0] == 1.0
                for k in range(1, 4):
                    await _send(state, _state(10.0 + 0.1 * k, x=1.0 + k), box)
                    assert box.value.pos_enu_m[0] == 1.0 + k
                assert peers.rejected_by_reason()["future"] == 1
                assert set(peers.fresh(5.0)) == {1}
            finally:
                peers.close()

    asyncio.run(asyncio.wait_for(main(), 60.0))


def test_future_tolerance_is_half_a_wall_second_at_the_clock_speed() -> None:
    """At speed 10 the simulator runs 5 sim s in 0.5 wall s: a vehicle truth stamped 4 s after the
    last clock sample is accepted (a clock sample late on the link), one 6 s after is not."""

    async def main() -> None:
        with _peers() as (side, bus):
            truth = TruthCache(bus, PREFIX, 1)
            clock = side.declare_publisher(schema.key_clock(PREFIX))
            veh = side.declare_publisher(schema.key_vehicle_truth(PREFIX, 0))

            def v(t: float) -> bytes:
                return schema.encode(schema.VehicleTruth(t_s=t, sender="stub", id=0, sysid=1, pos_enu_m=(0.0, 0.0, 5.0),
                                                         vel_enu_m_s=(0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0),
                                                         armed=True, on_ground=False, mode="OFFBOARD"))

            await _link(clock, lambda: _clock(100.0, speed=10.0), truth.clock)
            box = truth.vehicles[0]
            await _link(veh, lambda: v(100.0), box)
            await _send(veh, v(104.0), box)
            assert box.value is not None and box.value.t_s == 104.0 and box.rejects.future == 0
            now = truth.now()
            assert now is not None and now <= 100.5
            await _send(veh, v(106.0 + (now - 100.0)), box)
            assert box.value.t_s == 104.0 and box.rejects.future == 1

    asyncio.run(asyncio.wait_for(main(), 60.0))
