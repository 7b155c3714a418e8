"""Decentralised agents (issue 6): the agent command's input checks, the shared-state exchange over a
Zenoh hub (real sessions on loopback), and how the launcher merges the agents' verdicts."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from swarmgcs import schema
from swarmgcs.agents import merge_summaries
from swarmgcs.bus import ZenohBus
from swarmgcs.inputs import PeerStates
from swarmgcs.sitlproc import free_tcp_port

SWARMGCS = [sys.executable, "-m", "swarmgcs"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--vehicle", "udpin://127.0.0.1:14540", "--id", "7", "quickstart"],
         "--id 7: the mission's fleet has vehicles 0..3"),
        (["--vehicle", "carrier-pigeon://x", "--id", "0", "quickstart"], "--vehicle:"),
        (["--vehicle", "udpin://127.0.0.1:14540", "--id", "0", "--zenoh-connect", "127.0.0.1", "quickstart"],
         "--zenoh-connect '127.0.0.1'"),
        (["--vehicle", "udpin://127.0.0.1:14540", "--id", "0", "no_such_mission"], "no_such_mission"),
    ],
)
def test_agent_rejects_bad_input_with_one_clear_line(args: list[str], message: str) -> None:
    r = subprocess.run([*SWARMGCS, "agent", *args], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.network
def test_agents_connected_only_through_a_hub_hear_each_others_state() -> None:
    """Two agents whose only configured link is a hub (a listening peer standing in for a zenohd
    router, on loopback) exchange ``uav/<id>/state``: each also listens on an ephemeral loopback
    port, which is what the supervisor does for agents (docs/zenoh.md §4)."""
    hub_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    prefix = "swarm/test_agents_hub"
    got: dict[int, threading.Event] = {0: threading.Event(), 1: threading.Event()}
    with ZenohBus([hub_ep], []), \
            ZenohBus(["tcp/127.0.0.1:0"], [hub_ep]) as a, ZenohBus(["tcp/127.0.0.1:0"], [hub_ep]) as b:
        pa = PeerStates(a, prefix, 2, [0], sender="agent-0")
        pb = PeerStates(b, prefix, 2, [1], sender="agent-1")
        a.subscribe(schema.key_agent_state(prefix, 1), lambda s: got[0].set())
        b.subscribe(schema.key_agent_state(prefix, 0), lambda s: got[1].set())
        try:
            for _ in range(100):  # publish until both have heard the other (bounded: 100 × 0.1 s)
                pa.publish(0, 1.0, np.array([1.0, 2.0, 10.0]), np.zeros(3), "CAPTURE", captured=True)
                pb.publish(1, 1.0, np.array([-1.0, 0.0, 10.0]), np.zeros(3), "CAPTURE", captured=False)
                if got[0].wait(0.05) and got[1].wait(0.05):
                    break
            assert got[0].is_set() and got[1].is_set(), "agents linked only through the hub never heard each other"
            seen_by_b = pb.fresh(5.0)[0]
            assert seen_by_b.pos_enu_m == (1.0, 2.0, 10.0) and seen_by_b.captured is True
            assert seen_by_b.phase == "CAPTURE" and seen_by_b.sender == "agent-0"
            assert pa.positions(5.0).tolist() == [[-1.0, 0.0, 10.0]]
            assert pa.positions(5.0, frozenset({"END"})).shape == (0, 3)
        finally:
            pa.close()
            pb.close()


def _part(i: int, *, captured: bool = True, violations: int = 0, settle: float | None = 20.0,
          flight_violations: int = 0) -> dict[str, object]:
    return {
        "flight": {"judged_on": "truth", "min_ellipsoidal_distance": 1.1 + i,
                   "distancing_violations": violations + flight_violations},
        "judged_on": "truth", "captured": captured, "settle_time_s": settle, "distancing_violations": violations,
        "min_ellipsoidal_distance": 1.2 + i, "final_ellipsoidal_distance": {f"uav{i}": 1.5},
        "vehicles_lost": 0, "vehicles_failed": 0, "vehicles": {f"uav{i}": {"final_phase": "DONE"}},
        "loop_jitter_ms_p99": 1.0 + i, "estimation": {"source": "sensing"}, "run_dir": f"r{i}",
    }


def test_merge_summaries_is_the_fleet_verdict() -> None:
    ok = merge_summaries("m", {0: _part(0), 1: _part(1, settle=31.5)}, {0: 0, 1: 0})
    assert ok["success"] and ok["captured"] and ok["settle_time_s"] == 31.5
    assert ok["min_ellipsoidal_distance"] == 1.2 and ok["distancing_violations"] == 0
    assert ok["final_ellipsoidal_distance"] == {"uav0": 1.5, "uav1": 1.5} and ok["judged_on"] == "truth"
    # one agent's violation, one agent's missing summary, one agent's failure: never a success
    bad = merge_summaries("m", {0: _part(0), 1: _part(1, violations=2)}, {0: 0, 1: 1})
    assert not bad["success"] and bad["distancing_violations"] == 2
    gone = merge_summaries("m", {0: _part(0), 1: None}, {0: 0, 1: 3})
    assert not gone["success"] and not gone["captured"] and gone["agents_without_summary"] == [1]
    assert gone["vehicles_lost"] == 1
    failed = merge_summaries("m", {0: _part(0), 1: _part(1)}, {0: 0, 1: 1})
    assert not failed["success"]
    # distancing is judged over the whole flight too: a violation while landing is no success
    landing = merge_summaries("m", {0: _part(0), 1: _part(1, flight_violations=1)}, {0: 0, 1: 0})
    assert not landing["success"] and landing["distancing_violations"] == 0
    assert landing["flight"]["distancing_violations"] == 1 and landing["flight"]["min_ellipsoidal_distance"] == 1.1
    assert ok["flight"] == {"judged_on": ["truth"], "min_ellipsoidal_distance": 1.1, "distancing_violations": 0}
