"""An agent when its router goes away (no flight): the mission clock stays in the simulator's
time base while the simulator's clock does not reach it, and the control loop holds its vehicle
while a peer in capture is silent (no flying on without that peer's repulsion), then resumes when
the peer is heard again, or with it as a fixed obstacle once it counts as gone.

The flights of the same case, through a real router in network namespaces: tests/test_multihost.py
(``test_*_router_killed_for_3_s_hold_then_recover``)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarmgcs import schema
from swarmgcs.config import load_mission
from swarmgcs.frames import Geodetic, LocalFrame
from swarmgcs.mavlink import LocalNedSetpoint
from swarmgcs.mission import Phase, VehicleMission
from swarmgcs.supervisor import RunOptions, Supervisor
from swarmgcs.supervisor.clock import STALE_AFTER_S, MissionClock


class _Box:
    """A latest-value box (swarmgcs.bus.Latest) whose newest sample and its age the test sets."""

    def __init__(self, value: Any = None, age_s: float = 0.0) -> None:
        self.value = value
        self.age = age_s

    def age_s(self) -> float:
        return self.age


# ------------------------------------------------------------------------------ the mission clock
def test_mission_clock_stays_in_the_simulators_time_base_through_an_outage() -> None:
    speed = 2.0
    clock = MissionClock(speed)
    before = clock.now()  # no simulator clock: wall time since the start x speed
    assert 0.0 <= before < 1.0
    box = _Box(schema.Clock(t_s=100.0, sender="sitl_stub", speed=speed), 0.05)
    clock.follow(box)
    assert clock.now() == pytest.approx(100.1)  # fresh: the sample + its age x speed
    box.age = 0.9
    assert clock.now() == pytest.approx(100.5)  # ... at most 0.5 s beyond it (a stalled simulator)
    # the clock's samples stop (a router outage): the simulator runs on, and so does the mission
    # clock, at the declared speed, in the same time base
    box.age = STALE_AFTER_S
    assert clock.now() == pytest.approx(100.0 + STALE_AFTER_S * speed)
    box.age = 4.0
    assert clock.now() == pytest.approx(108.0)
    # the clock comes back behind the extrapolation (a simulator slower than its speed factor):
    # the mission clock does not go back, it stands still until the simulator's catches up
    box.value, box.age = schema.Clock(t_s=106.0, sender="sitl_stub", speed=speed), 0.0
    assert clock.now() == pytest.approx(108.0)
    box.value = schema.Clock(t_s=108.5, sender="sitl_stub", speed=speed)
    assert clock.now() == pytest.approx(108.5)
    # a new simulator clock followed (a new run): no floor from the old one
    clock.follow(_Box(schema.Clock(t_s=3.0, sender="sitl_stub", speed=speed), 0.0))
    assert clock.now() == pytest.approx(3.0)


# ------------------------------------------------------------------------------ the control loop
class _Stream:
    def __init__(self) -> None:
        self.sent: list[LocalNedSetpoint] = []

    def update(self, sp: LocalNedSetpoint) -> None:
        self.sent.append(sp)


class _Peers:
    """PeerStates as the control loop reads it: one box per peer, and our own state's publisher."""

    def __init__(self, boxes: dict[int, _Box]) -> None:
        self.peers = boxes
        self.published = 0

    def publish(self, *args: Any, **kwargs: Any) -> None:
        self.published += 1


class _Target:
    kind = "zenoh"

    def __init__(self) -> None:
        self.fresh = True

    def now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        return (np.array([0.0, 0.0, 10.0]), np.zeros(3), np.zeros(3)) if self.fresh else None

    def truth(self) -> None:
        return None


def _peer(j: int, pos: list[float], phase: str = "CAPTURE") -> schema.AgentState:
    return schema.AgentState(t_s=1.0, sender=f"agent-{j}", id=j, pos_enu_m=(pos[0], pos[1], pos[2]),
                             vel_enu_m_s=(0.0, 0.0, 0.0), phase=phase)


def _agent(tmp_path: Path, boxes: dict[int, _Box]) -> tuple[Supervisor, VehicleMission, _Peers, _Target]:
    mission = load_mission("compare_static6")  # planar ring at 10 m, six vehicles
    sup = Supervisor(mission, RunOptions(mission_path=Path("x"), owned=(0,)), tmp_path)
    o = mission.origin
    v = VehicleMission(index=0, sysid=1, conn=None, ctx=sup.ctx)  # type: ignore[arg-type]
    v.phase = Phase.CAPTURE
    v.frame = LocalFrame.from_origins(Geodetic(o.lat_deg, o.lon_deg, o.alt_m), sup.ctx.mission_origin)
    v.stream = _Stream()  # type: ignore[assignment]
    m = (np.array([7.0, 0.0, 10.0]), np.array([0.0, 0.8, 0.0]))
    v.measured_enu = lambda max_age_s: m  # type: ignore[method-assign]
    sup.vehicles = [v]
    peers = _Peers(boxes)
    sup.peers = peers  # type: ignore[assignment]
    target = _Target()
    sup.target_src = target  # type: ignore[assignment]
    return sup, v, peers, target


def test_neighbour_term_fresh_peers_live_unknown_ones_hold_gone_ones_fixed(tmp_path: Path) -> None:
    boxes = {1: _Box(_peer(1, [0.0, 7.0, 10.0])), 2: _Box(_peer(2, [-7.0, 0.0, 10.0])),
             3: _Box(_peer(3, [0.0, -7.0, 10.0])), 4: _Box(_peer(4, [5.0, 5.0, 10.0], phase="LANDING")),
             5: _Box()}  # fmt: skip
    sup, _, _, _ = _agent(tmp_path, boxes)
    fresh, gone = sup._peer_age_limits()
    assert fresh == pytest.approx(0.3) and gone == pytest.approx(6.0)  # speed 1, link_timeout_s 3
    boxes[2].age = fresh + 0.05  # silent: where is it?
    boxes[3].age = gone + 0.5  # silent for long: gone (its autopilot's failsafe, or its agent holds it)
    assert sup._peers_unknown() == [2]
    nb = sup._neighbours(np.array([0]), 0.0)
    assert nb is not None and nb.others_pos_m is not None
    # 1 where it is, 3 as a fixed obstacle where last heard; not 2 (unknown: the loop holds), not 4
    # (not in capture), not 5 (never heard)
    np.testing.assert_allclose(nb.others_pos_m, [[0.0, 7.0], [0.0, -7.0]])


async def _ticks(sup: Supervisor, k: int) -> None:
    for _ in range(k):
        sup._ticked.clear()
        async with asyncio.timeout(5.0):
            await sup._ticked.wait()


def test_agent_holds_while_a_peer_is_silent_then_resumes(tmp_path: Path) -> None:
    boxes = {j: _Box(_peer(j, [7.0 * np.cos(j), 7.0 * np.sin(j), 10.0])) for j in range(1, 6)}
    sup, v, peers, target = _agent(tmp_path, boxes)
    stream: Any = v.stream
    hold = v._hold_setpoint()

    async def run() -> None:
        task = asyncio.create_task(sup.capture_loop())
        try:
            await _ticks(sup, 3)
            assert v.setpoints_sent > 0 and stream.sent[-1] != hold  # flying the capture law
            # the router goes: every peer silent beyond the freshness bound
            fresh, gone = sup._peer_age_limits()
            for b in boxes.values():
                b.age = fresh + 0.1
            sent = v.setpoints_sent
            await _ticks(sup, 3)
            assert v.setpoints_sent == sent and stream.sent[-1] == hold  # held, no capture setpoint
            assert peers.published > 0  # our own state is still shared
            target.fresh = False  # ... and after coast_s the target too: still held (stale guard)
            await _ticks(sup, 2)
            # back: the peers and the target heard again
            for b in boxes.values():
                b.age = 0.0
            target.fresh = True
            await _ticks(sup, 3)
            assert v.setpoints_sent > sent and stream.sent[-1] != hold
            # one peer silent again, this time for good: held until it counts as gone, then flown
            # with it as a fixed obstacle
            boxes[3].age = fresh + 0.1
            sent = v.setpoints_sent
            await _ticks(sup, 2)
            assert v.setpoints_sent == sent
            boxes[3].age = gone + 0.1
            await _ticks(sup, 3)
            assert v.setpoints_sent > sent
        finally:
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

    asyncio.run(run())
    kinds = [(e["kind"], e.get("peers")) for e in sup.stats.events if e["kind"] != "phase"]
    assert kinds == [("peers_lost", [1, 2, 3, 4, 5]), ("target_lost", None), ("peers_regained", None),
                     ("target_regained", None), ("peers_lost", [3]), ("peers_gone", [3])]
    assert sup.stats.peer_stale_ticks >= 5 and sup.stats.target_stale_ticks >= 2
