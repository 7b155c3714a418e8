"""Decentralised agents on separate hosts, through a Zenoh router (issue 18, acceptance 2).

Each agent (``swarmgcs agent``, one vehicle) runs in a network namespace of its own; the Zenoh
router, the simulator and the test's truth recorder run in the ground-side namespace
(tests/netns_util.py). An agent's only Zenoh link is one TCP connection to the router, through a
userspace relay that can delay it, emulate loss on it (as TCP retransmission delays) and cut it;
the agents cannot reach each other except through the router. The simulator also stands for each
vehicle's autopilot: the agent's MAVLink link (``udpout``) crosses the veth to it unimpaired,
like the serial link from a companion computer to its flight controller.

The mission is the paper's static six (config/missions/compare_static6.toml): the target from the
simulator's ``target/truth`` and the neighbour term from the other agents' ``uav/<id>/state``, so
every input an agent controls with passes through the router. Judged on the simulator's truth,
recorded independently of the agents (its own link to the simulator, not through the router).

Default suite: 3 agents, capture; 3 agents (speed 2) with the router killed for 3 s mid-capture.
Soak (``-m soak``): 6 agents plain, 6 agents with 20 ms one-way delay and 5 % emulated segment loss
on every agent's link, and 6 agents (speed 1) with the router killed for 3 s. In the router-kill
cases every agent holds its vehicle once its peers' states are stale (``peers_lost``), then loses
its target (``target_lost``); each agent's session reconnects by itself (``connect/retry`` in
swarmgcs/bus.py), peers and target come back, and the capture completes with no violation
(docs/zenoh.md §4 "When the router goes away").
Figures in docs/results.md ("Multi-host").
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gcs_e2e_util import (
    F450_BODY_SPAN_M,
    SITL_STUB,
    SWARMGCS,
    Child,
    TruthCapture,
    TruthRecorder,
    analyse_capture,
    bundled,
    capture_end_s,
    stub_zenoh_from_ready,
    write_mission,
)
from netns_util import Network, Proc, netns_unavailable, our_namespaces, relay_stats, start_relay, start_router

from swarmgcs.agents import merge_summaries

pytestmark = [pytest.mark.e2e, pytest.mark.network]

ROUTER_PORT = 7447  # inside the ground namespace: no clash with anything on the host
STUB_ZENOH_PORT = 7450
AGENT_SPEED = float(os.environ.get("SWARMGCS_MULTIHOST_SPEED", "1"))  # 6 agents + stub + router + relay on 2 cores
FLIGHT_TIMEOUT_S = 420.0


@pytest.fixture(scope="module", autouse=True)
def _netns() -> Iterator[None]:
    why = netns_unavailable()
    if why is not None:
        pytest.skip(f"multi-host tests need network namespaces: {why}")
    yield
    mine = [ns for ns in our_namespaces() if ns.startswith(f"swgmh{os.getpid()}")]
    assert not mine, f"namespaces left behind: {mine}"


class _ClientRecorder(TruthRecorder):
    """The truth recorder as a Zenoh *client* of the simulator (a peer would follow gossip to the
    router's loopback address, which does not exist in the test's own namespace)."""

    def __enter__(self) -> _ClientRecorder:
        import zenoh

        from swarmgcs import schema
        from swarmgcs.bus import zenoh_config

        self._session = zenoh.open(zenoh_config([], [self.connect], mode="client"))
        self._subs = [
            self._session.declare_subscriber(f"{self.prefix}/uav/*/truth", self._on_vehicle),
            self._session.declare_subscriber(schema.key_target_truth(self.prefix), self._on_target),
        ]
        return self


@dataclass
class Flight:
    summary: dict[str, Any]  # the fleet's, merged from the agents' (swarmgcs.agents.merge_summaries)
    parts: dict[int, dict[str, Any] | None]
    codes: dict[int, int]
    truth: TruthCapture
    rec: TruthRecorder
    relay: dict[str, dict[str, int]]
    outage_s: tuple[float, float] | None  # sim time of the router's kill and of its restart
    logs: Path

    def context(self) -> str:
        s = self.summary
        keys = ("captured", "settle_time_s", "min_ellipsoidal_distance", "distancing_violations", "vehicles_lost",
                "vehicles_failed", "agent_exit_codes", "agents_without_summary")
        tails = []
        for p in sorted(self.logs.glob("agent*.log")):
            tails.append(f"--- {p.name}: " + " | ".join(p.read_text(errors="replace").splitlines()[-6:]))
        return (", ".join(f"{k}={s.get(k)}" for k in keys) + f"\ntruth {self.truth}\nrelay {self.relay}\n"
                + "\n".join(tails))


def _missions(tmp: Path, n: int, speed: float, hold_s: float) -> tuple[Path, Path, dict[str, Any]]:
    """The agents' mission (Zenoh clients of the router) and the simulator's (a listening peer that
    connects to the router): the same mission otherwise, so the same key prefix."""
    base = bundled("compare_static6")
    # GPS fix 2 s after boot (PX4 SITL: 11 s) and the planar ring at 5 m with its static target
    # instead of 10 m (the same capture in the plane, less to climb and land): what is judged
    # happens in the air
    mission = {**base, "name": f"multihost{n}",
               "fleet": {**base["fleet"], "count": n},
               "target": {**base["target"], "source": "zenoh", "pos_enu_m": [*base["target"]["pos_enu_m"][:2], 5.0]},
               "control": {**base["control"], "settle_hold_s": hold_s, "altitude_m": 5.0},
               "sitl": {"airframe": "f450", "speed": speed, "ready_delay_s": 2.0}}
    agents = write_mission(tmp / "agents.toml", mission, zenoh={"mode": "client"})
    stub = write_mission(tmp / "stub.toml", mission, zenoh={"mode": "peer"})
    return agents, stub, mission


def _in_ring(n: int, P: np.ndarray, c: float, dim: int) -> Any:
    def pred(latest: dict[int, Any]) -> bool:
        if len(latest) < n:
            return False
        tgt = np.zeros(3)  # the static target of compare_static6 is at the origin (5 m up here)
        z = np.array([latest[i].pos_enu_m for i in range(n)])[:, :dim] - tgt[:dim]
        s = np.einsum("ij,jk,ik->i", z, P, z)
        return bool(all(latest[i].mode == "OFFBOARD" for i in range(n)) and s.min() > 1.0 and s.max() <= c**2)
    return pred


@contextmanager
def _scratch() -> Iterator[Path]:
    d = Path(tempfile.mkdtemp(prefix="swgmh"))  # short: the recorder's unix socket lives here
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _fly(tmp_path: Path, n: int, *, delay_ms: float = 0.0, loss_pct: float = 0.0, router_outage_s: float = 0.0,
         speed: float = AGENT_SPEED, hold_s: float = 10.0) -> Flight:
    agents_toml, stub_toml, mission = _missions(tmp_path, n, speed, hold_s)
    cap = mission["capture"]
    P, c, dim = np.asarray(cap["P"], dtype=float), float(cap["c"]), int(cap.get("dim", 3))
    logs = tmp_path / "logs"
    logs.mkdir()
    router_ep = f"tcp/127.0.0.1:{ROUTER_PORT}"
    outage: tuple[float, float] | None = None
    with _scratch() as scratch, Network(n) as net, ExitStack() as stack:
        router: list[Proc] = [start_router(net, router_ep, logs / "router.log")]

        def stop_router() -> None:  # the one running now (the outage restarts it)
            router[-1].stop()

        stack.callback(stop_router)
        links = [(f"a{s.index}", f"{s.ground_addr}:{ROUTER_PORT}", f"127.0.0.1:{ROUTER_PORT}") for s in net.sites]
        links.append(("truth", f"unix:{scratch}/truth.sock", f"127.0.0.1:{STUB_ZENOH_PORT}"))
        relay = start_relay(net, links, logs / "relay.log", delay_ms=delay_ms, loss_pct=loss_pct)
        stack.callback(relay.stop)
        relay.send("set truth delay_ms=0 loss_pct=0")  # the judge's own link is not impaired
        stub = Child(net.exec_argv(net.ground, [
            *SITL_STUB, "--mission", str(stub_toml), "--zenoh-listen", f"tcp/127.0.0.1:{STUB_ZENOH_PORT}",
            "--zenoh-connect", router_ep, "--log-level", "INFO"]))
        stack.callback(stub.stop)
        m = stub.wait_line(r"^sitl-stub ready: .*", 60.0, stream="out")
        assert m is not None, f"sitl-stub did not get ready\n{stub.tail()}"
        zp = stub_zenoh_from_ready(m.group(0))
        assert zp is not None, m.group(0)
        rec = stack.enter_context(_ClientRecorder(prefix=zp[1], connect=f"unixsock-stream/{scratch}/truth.sock"))
        assert rec.wait_for(lambda latest: len(latest) == n, 30.0), "no truth through the recorder's link"
        kids: dict[int, Child] = {}
        for s in net.sites:
            argv = [*SWARMGCS, "agent", str(agents_toml), "--id", str(s.index),
                    "--vehicle", f"udpout://{s.ground_addr}:{14580 + s.index}",
                    "--zenoh-connect", f"tcp/{s.ground_addr}:{ROUTER_PORT}",
                    "--runs-dir", str(tmp_path / f"uav{s.index}"), "--json", "--no-live"]
            kids[s.index] = Child(net.exec_argv(s.ns, argv))
            stack.callback(kids[s.index].stop)
        if router_outage_s > 0:
            in_ring = _in_ring(n, P, c, dim)

            def ended() -> bool:  # an agent that has ended (its vehicle lost, landed) never gets there
                return any(ch.proc.poll() is not None for ch in kids.values())

            assert rec.wait_for(lambda lt: in_ring(lt) or ended(), FLIGHT_TIMEOUT_S) and not ended(), \
                f"the fleet never got into the ring\n{kids[0].tail()}"
            t_kill = max(v.t_s for v in rec.latest().values())
            router[-1].kill()
            # the outage lasts router_outage_s of wall time: timed on the simulator's clock
            assert rec.wait_for(lambda lt: max(v.t_s for v in lt.values()) >= t_kill + router_outage_s * speed, 60.0)
            router.append(start_router(net, router_ep, logs / "router.log"))
            outage = (t_kill, max(v.t_s for v in rec.latest().values()))
        for i, ch in kids.items():
            assert ch.wait_exit(FLIGHT_TIMEOUT_S) is not None, f"agent {i} did not end\n{ch.tail()}"
        parts: dict[int, dict[str, Any] | None] = {}
        codes: dict[int, int] = {}
        for i, ch in kids.items():
            ch.join_output()
            (logs / f"agent{i}.log").write_text("\n".join(ch.err))
            codes[i] = int(ch.proc.returncode)
            parts[i] = next((json.loads(x) for x in reversed(ch.out) if x.startswith("{")), None)
        summary = merge_summaries(mission["name"], parts, codes)
        truth = analyse_capture(rec, n, P, c, dim, capture_end_s(summary))
        stats = relay_stats(relay)
    return Flight(summary, parts, codes, truth, rec, stats, outage, logs)


# ------------------------------------------------------------------- the harness itself
def test_namespaces_isolate_the_agents_and_are_removed_even_on_failure() -> None:
    """Each agent reaches the ground side, never another agent; the namespaces (and their veth
    pairs) are gone after the block, also when it raised."""
    import subprocess
    import sys

    probe = "import socket,sys; s=socket.socket(); s.settimeout(2); s.connect((sys.argv[1], 9))"
    with pytest.raises(RuntimeError, match="inside"), Network(2) as net:
        names = [net.ground, *(s.ns for s in net.sites)]
        assert set(names) <= set(our_namespaces())
        a0, a1 = net.sites
        to_peer = subprocess.run(net.exec_argv(a0.ns, [sys.executable, "-c", probe, a1.addr]),
                                 capture_output=True, text=True, timeout=30, check=False)
        assert to_peer.returncode != 0 and "unreachable" in to_peer.stderr, to_peer.stderr
        # the ground side answers (nothing listens on port 9: refused, i.e. reached)
        to_ground = subprocess.run(net.exec_argv(a0.ns, [sys.executable, "-c", probe, a0.ground_addr]),
                                   capture_output=True, text=True, timeout=30, check=False)
        assert "ConnectionRefusedError" in to_ground.stderr, to_ground.stderr
        raise RuntimeError("inside")
    assert not set(names) & set(our_namespaces())


def test_relay_delays_emulates_loss_and_cuts_the_link(tmp_path: Path) -> None:
    """The relay (in the ground namespace) between an agent-side client and a ground-side echo
    server: every round trip takes at least twice the one-way delay; ``down`` holds every byte
    until ``up``; the emulated segment loss is counted near its rate."""
    import sys

    echo = ("import socket; l=socket.create_server(('127.0.0.1', 9000)); print('ready', flush=True)\n"
            "c,_=l.accept()\n"
            "while (d := c.recv(65536)): c.sendall(d)")
    client = ("import socket,sys,time; s=socket.create_connection((sys.argv[1], 9001), timeout=10)\n"
              "for line in sys.stdin:\n"
              "    n=int(line); t=time.monotonic(); s.sendall(b'x'*n); got=0\n"
              "    while got < n: got += len(s.recv(65536))\n"
              "    print(round((time.monotonic()-t)*1000, 1), flush=True)")
    with Network(1) as net:
        site = net.sites[0]
        srv = Proc(net.exec_argv(net.ground, [sys.executable, "-c", echo]), tmp_path / "echo.log")
        try:
            assert srv.line(30.0) == "ready"
            relay = start_relay(net, [("a0", f"{site.ground_addr}:9001", "127.0.0.1:9000")], tmp_path / "relay.log",
                                delay_ms=20.0)
            cl = Proc(net.exec_argv(site.ns, [sys.executable, "-c", client, site.ground_addr]), tmp_path / "client.log")
            try:
                def rtt_ms(nbytes: int, timeout_s: float = 10.0) -> float | None:
                    assert cl.proc.stdin is not None
                    cl.proc.stdin.write(f"{nbytes}\n".encode())
                    cl.proc.stdin.flush()
                    line = cl.line(timeout_s)
                    return None if line is None else float(line)

                first = rtt_ms(100, 30.0)  # the first one also waits for the relay's upstream connect
                assert first is not None
                rtts = [rtt_ms(100) for _ in range(5)]
                assert all(r is not None and r >= 40.0 for r in rtts), rtts
                relay.send("down a0")
                assert rtt_ms(100, 1.0) is None  # held: nothing comes back while the link is down
                relay.send("up a0")
                assert cl.line(10.0) is not None  # ... and the held bytes are delivered after
                relay.send("set a0 delay_ms=0 loss_pct=5")
                before = relay_stats(relay)["a0"]
                for _ in range(20):
                    assert rtt_ms(64 * 1448) is not None
                st = relay_stats(relay)["a0"]
                assert st["held_by_outage"] >= 1 and st["connections"] == 1 and before["lost_segments"] == 0, st
                segs = st["segments"] - before["segments"]
                assert segs > 2000 and 2.0 < 100.0 * st["lost_segments"] / segs < 10.0, st
            finally:
                cl.stop()
                relay.stop()
        finally:
            srv.kill()


def _captured_on_truth(f: Flight, n: int, c: float) -> None:
    s, ctx = f.summary, f.context()
    assert s["agents"] == n and s["agent_exit_codes"] == {f"uav{i}": 0 for i in range(n)}, ctx
    assert s["judged_on"] == "truth" and s["success"] is True and s["captured"] is True, ctx
    assert s["distancing_violations"] == 0 and s["vehicles_lost"] == 0 and s["vehicles_failed"] == 0, ctx
    assert s["flight"]["distancing_violations"] == 0, ctx
    t = f.truth
    assert t.ticks > 20 and t.min_s > 1.0 and t.flight_min_s > 1.0, ctx
    assert t.min_separation_m > F450_BODY_SPAN_M, ctx
    assert t.settle_time_s is not None and all(1.0 < v <= c**2 for v in t.final_s.values()), ctx
    for i in range(n):  # every agent heard every other one, and only through the router
        part = f.parts[i]
        assert part is not None and part["peers_heard"] == n - 1, ctx
    for name, st in f.relay.items():
        if name != "truth":
            assert st["connections"] >= 1 and st["bytes"] > 0, (name, st)


def _report(label: str, f: Flight) -> None:
    s, t = f.summary, f.truth
    agent_links = [st for name, st in f.relay.items() if name != "truth"]
    segs = sum(st["segments"] for st in agent_links)
    lost = sum(st["lost_segments"] for st in agent_links)
    print(f"\nmultihost {label}: captured {s['captured']}, settle {s['settle_time_s']} s (truth "
          f"{t.settle_time_s:.1f} s), min s {t.min_s:.3f} (flight {t.flight_min_s:.3f}), min separation "
          f"{t.min_separation_m:.2f} m, violations {s['distancing_violations']}, relay: {segs} segments, "
          f"{lost} lost ({100.0 * lost / max(segs, 1):.1f} %), {sum(st['connections'] for st in agent_links)} "
          f"connections")


def test_three_agents_on_three_hosts_capture(tmp_path: Path) -> None:
    """Default suite: 3 agents in 3 namespaces, the router, the simulator: capture, no violation."""
    f = _fly(tmp_path, 3, speed=float(os.environ.get("SWARMGCS_MULTIHOST_SHORT_SPEED", "2")), hold_s=5.0)
    _captured_on_truth(f, 3, 1.5)
    _report("3 agents", f)


@pytest.mark.soak
@pytest.mark.parametrize(("delay_ms", "loss_pct"), [(0.0, 0.0), (20.0, 5.0)], ids=["clean", "delay20_loss5"])
def test_six_agents_on_six_hosts_capture(tmp_path: Path, delay_ms: float, loss_pct: float) -> None:
    f = _fly(tmp_path, 6, delay_ms=delay_ms, loss_pct=loss_pct)
    _captured_on_truth(f, 6, 1.5)
    if loss_pct > 0:
        segs = sum(st["segments"] for n, st in f.relay.items() if n != "truth")
        lost = sum(st["lost_segments"] for n, st in f.relay.items() if n != "truth")
        assert segs > 1000 and 0.5 * loss_pct < 100.0 * lost / segs < 2.0 * loss_pct, f.relay
    _report(f"6 agents, {delay_ms:g} ms delay, {loss_pct:g} % loss", f)


def _router_killed(tmp_path: Path, n: int, speed: float, hold_s: float) -> None:
    """The router is killed mid-capture (every agent in the ring) and restarted 3 s of wall time
    later. Within the neighbour term's freshness bound (0.3 s of sim time, at least 0.25 s) every
    agent has lost its peers' states (``peers_lost``) and holds its vehicle; after
    ``sensing.coast_s`` its target too (``target_lost``). Each agent's Zenoh session reconnects by
    itself (``connect/retry`` in swarmgcs/bus.py), the peers and the target are regained, and the
    capture completes with no violation on truth."""
    f = _fly(tmp_path, n, router_outage_s=3.0, speed=speed, hold_s=hold_s)
    assert f.outage_s is not None
    t_kill, t_back = f.outage_s
    _captured_on_truth(f, n, 1.5)
    ctx = f.context()
    kinds: dict[str, int] = {}
    stop_s = 1.5  # sim s from the first hold setpoint to standing still (F450, from capture speeds)
    delays: dict[str, list[float]] = {"peers_lost": [], "target_lost": [], "peers_back": [], "target_regained": []}
    for i in range(n):
        part = f.parts[i]
        assert part is not None
        s = json.loads((Path(part["run_dir"]) / "summary.json").read_text())  # events: not in the --json line
        ev = [e for e in s["events"] if e["kind"] != "phase"]
        # peers_back: the peers heard again (peers_regained), or silent for longer than the bound
        # after which a peer counts as gone (peers_gone: a fixed obstacle where it was last heard;
        # at speed 2 that bound, 3 s of wall time, is as long as the outage)
        back = {"peers_regained", "peers_gone"}
        first = {k: next((e for e in ev if (e["kind"] in back if k == "peers_back" else e["kind"] == k)
                          and e["t_s"] >= t_kill), None) for k in delays}
        assert all(first.values()), (i, ev[:30], ctx)
        peers_lost, target_lost = first["peers_lost"], first["target_lost"]
        assert peers_lost is not None and target_lost is not None
        # the peers go first (0.3 s of sim time), the target after coast_s; both stamped in the
        # simulator's time base while its clock does not reach the agent (swarmgcs/supervisor/clock.py)
        assert peers_lost["t_s"] <= target_lost["t_s"] <= t_back + 1.0, (i, ev[:30])
        assert peers_lost["peers"] and set(peers_lost["peers"]) <= set(range(n)) - {i}, (i, peers_lost)
        for k, e in first.items():
            assert e is not None
            delays[k].append(e["t_s"] - (t_kill if k.endswith("lost") else t_back))
        kinds[first["peers_back"]["kind"]] = kinds.get(first["peers_back"]["kind"], 0) + 1  # type: ignore[index]
        assert s["peer_stale_ticks"] > 0 and s["target_stale_ticks"] > 0, (i, s["peer_stale_ticks"])
        # holding: from the peers' loss (+ the time to stop) until the router was back
        t_hold = peers_lost["t_s"] + stop_s
        held = [m for m in f.rec.of(i) if t_hold <= m.t_s <= t_back]
        assert held and max(math.hypot(m.vel_enu_m_s[0], m.vel_enu_m_s[1]) for m in held) < 0.3, (i, held[-3:])
        assert all(m.mode == "OFFBOARD" and m.armed for m in held), (i, held[-3:])
    assert f.summary["capture_end_s"] is not None and f.summary["capture_end_s"] > t_back, ctx

    def span(v: list[float]) -> str:
        return f"{min(v):+.2f}..{max(v):+.2f} s"

    print(f"\nrouter killed at t={t_kill:.1f} s for {t_back - t_kill:.1f} s (sim, speed {speed:g}): "
          f"peers_lost {span(delays['peers_lost'])} and target_lost {span(delays['target_lost'])} after the kill, "
          f"peers back {span(delays['peers_back'])} and target_regained {span(delays['target_regained'])} "
          f"after the restart ({kinds})")
    _report(f"{n} agents, router killed 3 s", f)


def test_three_agents_router_killed_for_3_s_hold_then_recover(tmp_path: Path) -> None:
    """Default suite: the router-kill case with 3 agents at speed 2 (``_router_killed``)."""
    _router_killed(tmp_path, 3, float(os.environ.get("SWARMGCS_MULTIHOST_SHORT_SPEED", "2")), hold_s=5.0)


@pytest.mark.soak
def test_six_agents_router_killed_for_3_s_hold_then_recover(tmp_path: Path) -> None:
    """Soak: the router-kill case with 6 agents at speed 1 (``_router_killed``)."""
    _router_killed(tmp_path, 6, AGENT_SPEED, hold_s=30.0)
