"""Hostile inputs on the ground station's other doors, during real stub flights (issue 14).

Both cases are judged on one short ``swarmgcs start`` flight (module-scoped ``hostile_flight``: 2
vehicles, the e2e speed, ``end_on_capture``, the bundled simulator a child of the ground station)
that gets both attacks mid-capture, one after the other; each test judges its attack on what the
ground station writes (summary.json, its console, its MQTT acks) and on the simulator's own truth (Zenoh
``<prefix>/uav/<id>/truth``):

- **a future-stamped target sample**: one well-formed ``target/truth`` with ``t_s = 1e6``, from a
  publisher using the simulator's own sender name (only the stamp is wrong), published straight
  into the ground station's Zenoh session mid-capture: it is rejected as ``future`` (counted in
  ``zenoh_rejected_by_reason``), the swarm keeps following the genuine target (no
  ``target_lost``), captured, exit 0;
- **an MQTT flood**: 1000 alternating hold/resume commands from the operator account mid-capture
  (real Mosquitto): every command gets one ack, the waiting ones are dropped as ``superseded`` (or
  ``expired``), at most the command running when the flood ends and the newest one execute after
  it, nothing is acknowledged after that, the fleet lands; exit 0 when captured, else 1
  (docs/safety.md "Exit status").

The MAVLink doors (NaN telemetry, forged and hijacked addresses, phantom sysids) are
tests/test_hostile_mavlink.py; the simulator stall/kill, outputs and SIGINT cases are
tests/test_hostile_supervisor.py.
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from conftest import HAVE_MOSQUITTO, Broker, MqttRecorder, free_port_offset, needs_mosquitto, unique_prefix
from gcs_e2e_util import (
    SWARMGCS,
    Child,
    RunResult,
    TruthRecorder,
    bundled,
    finish_run,
    started,
    stub_zenoh_from_ready,
    write_mission,
)

from swarmgcs import schema
from swarmgcs.bus import zenoh_config

pytestmark = [pytest.mark.e2e, pytest.mark.network]

SPEED = float(os.environ.get("SWARMGCS_E2E_SPEED", "2"))
ALTITUDE_M = 3.0
N = 2
FLOOD = 1000
READY_DELAY_S = 2.0  # GPS fix 2 s after boot ([sitl] ready_delay_s), not PX4 SITL's 11 s: attacks start in the capture


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _mission(tmp_path: Path, name: str, **tables: Any) -> Path:
    """The quickstart cut down to N vehicles, flown low, ending its capture once captured and held 5 s."""
    q = bundled("quickstart")
    fleet = {**q["fleet"], "count": N, "positions_enu_m": q["fleet"]["positions_enu_m"][:N]}
    ctl = {**q["control"], "altitude_m": ALTITUDE_M, "settle_hold_s": 5.0, "duration_s": 60.0,
           "end_on_capture": True, "link_timeout_s": 4.0}
    m = {**q, "name": name, "fleet": fleet, "control": ctl,
         "sitl": {"airframe": "f450", "speed": SPEED, "port_offset": free_port_offset(N),
                  "ready_delay_s": READY_DELAY_S}, **tables}
    return write_mission(tmp_path / f"{name}.toml", m)


def _all_capture(n: int) -> str:
    return r"^\[\s*[\d.]+ s\] " + " ".join(rf"uav{i}:CAPTURE" for i in range(n)) + r"\s*$"


def _matching(pub: Any) -> bool:
    """Whether a Zenoh subscriber matches ``pub`` (zenoh's stub types this property as bool; at run
    time it is a MatchingStatus)."""
    status: Any = pub.matching_status
    return bool(status.matching)


def _landed_disarmed(latest: dict[int, schema.VehicleTruth]) -> bool:
    return len(latest) == N and all(v.on_ground and not v.armed for v in latest.values())


@contextmanager
def _flight(path: Path, cwd: Path) -> Iterator[tuple[Child, TruthRecorder, str]]:
    """``swarmgcs start PATH --no-live``, the simulator's truth recorded; (child, truth, Zenoh prefix)."""
    argv = [*SWARMGCS, "start", str(path), "--no-live"]
    with started(argv, cwd=cwd) as ch:
        m = ch.wait_line(r"simulator up \((.*)\)\s*$", 60.0)
        assert m is not None, f"the ground station did not report its simulator up\n{ch.tail()}"
        zp = stub_zenoh_from_ready(m.group(1))
        assert zp is not None, f"no Zenoh endpoint in the simulator's ready line: {m.group(1)!r}"
        with TruthRecorder(prefix=zp[1], connect=zp[0]) as rec:
            yield ch, rec, zp[1]


def _common(r: RunResult) -> str:
    """Assertions every hostile-input flight shares; returns the context for the others."""
    s = r.summary
    events = [e for e in s["events"] if e["kind"] not in ("phase", "operator")]
    ctx = f"exit {r.code}; {s['vehicles']}; stderr {r.stderr[-8:]}; events {events[-20:]}"
    assert "Traceback" not in "\n".join(r.stderr + r.stdout), ctx
    assert all(v["final_phase"] == "DONE" for v in s["vehicles"].values()), ctx  # landed and disarmed
    return ctx


# --------------------------------------------------------------------- (a) future-stamped target
@dataclass
class HostileInputFlight:
    """One flight with both attacks mid-capture (tests/README.md "One flight, many tests"): the
    future-stamped target sample, then (Mosquitto installed) the MQTT flood; what each test judges."""

    r: RunResult
    run_dir: Path  # the conftest hook reads the simulator's account of its speed here
    landed: bool  # truth: every vehicle on the ground, disarmed, after the run
    t_attack_s: float  # the genuine target sample's t_s when the forged one was put
    topic: str  # the MQTT topic root of the flight
    ids: list[str]  # the flood's command ids, in order (empty without Mosquitto)
    acks: dict[str, Any]  # id -> (message, body): the first ack of each command
    msgs: list[Any]  # everything the MQTT recorder saw


@pytest.fixture(scope="module")
def hostile_flight(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> HostileInputFlight:
    import zenoh

    tmp_path = tmp_path_factory.mktemp("hostile_input")
    broker: Broker | None = request.getfixturevalue("broker") if HAVE_MOSQUITTO else None
    name = "hostile_input"
    prefix = unique_prefix()
    topic = f"{prefix}/{name}"
    ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    tables: dict[str, Any] = {"zenoh": {"listen": [ep]}}
    if broker is not None:
        tables["mqtt"] = broker.config(topic_prefix=prefix).model_dump(exclude_none=True)
    path = _mission(tmp_path, name, **tables)
    ids = [f"flood-{k}" for k in range(FLOOD)] if broker is not None else []
    acks: dict[str, Any] = {}
    with ExitStack() as stack:
        mq = stack.enter_context(MqttRecorder(broker.port, f"{topic}/#")) if broker is not None else None
        ch, rec, zprefix = stack.enter_context(_flight(path, tmp_path))
        assert ch.wait_line(_all_capture(N), 90.0), ch.tail()
        # 1. one target sample stamped t = 1e6 s, straight into the ground station's Zenoh listener
        attacker = zenoh.open(zenoh_config([], [ep]))  # a peer linked straight to the ground station
        stack.callback(attacker.close)
        pub = attacker.declare_publisher(schema.key_target_truth(zprefix))
        deadline = time.monotonic() + 10.0
        while not _matching(pub):  # the ground station's subscriber is reached
            assert time.monotonic() < deadline, "the ground station's target subscriber never matched"
            time.sleep(0.02)
        genuine = rec.target[-1]
        pub.put(schema.encode(schema.TargetTruth(
            t_s=1e6, sender="sitl_stub", pos_enu_m=genuine.pos_enu_m, vel_enu_m_s=genuine.vel_enu_m_s,
            acc_enu_m_s2=genuine.acc_enu_m_s2)))
        t_attack_s = genuine.t_s
        # 2. the flood: alternating hold/resume of vehicle 1 from the operator account
        if mq is not None:
            for k, cmd_id in enumerate(ids):
                action = "hold" if k % 2 == 0 else "resume"  # the last one is a resume
                mq.publish(f"{topic}/cmd", json.dumps({"id": cmd_id, "action": action, "vehicles": [1]}))

            def every_ack(m: Any) -> bool:
                if m.topic == f"{topic}/cmd/ack":
                    body = m.json()
                    acks.setdefault(body["id"], (m, body))
                return len(acks) == FLOOD

            assert mq.wait_for(every_ack, 30.0), f"{len(acks)} of {FLOOD} acks\n{ch.tail()}"
        r = finish_run(ch, tmp_path, 120.0)
        landed = rec.wait_for(_landed_disarmed, 5.0)
        if not landed:
            print(f"not landed and disarmed: {rec.latest()}")
        msgs = mq.snapshot() if mq is not None else []
    return HostileInputFlight(r, r.run_dir, landed, t_attack_s, topic, ids, acks, msgs)


def test_a_future_stamped_target_sample_is_rejected_and_the_swarm_keeps_the_real_target(
    hostile_flight: HostileInputFlight,
) -> None:
    """One ``target/truth`` stamped t = 1e6 s, sender "sitl_stub", into the ground station's own
    Zenoh listener mid-capture: rejected as ``future``; the genuine samples that follow are used
    (no target_lost), the capture succeeds, every vehicle lands, exit 0."""
    fl = hostile_flight
    r = fl.r
    ctx = _common(r)
    assert fl.landed, ctx
    s = r.summary
    assert s["zenoh_rejected_by_reason"]["truth"]["future"] >= 1, (s["zenoh_rejected_by_reason"], ctx)
    assert not any(e["kind"] == "target_lost" for e in s["events"]), ctx
    assert s["capture_end_s"] is not None and s["capture_end_s"] > fl.t_attack_s, ctx
    assert s["captured"] is True and s["distancing_violations"] == 0, ctx
    assert r.code == 0, ctx


@needs_mosquitto
def test_an_mqtt_hold_resume_flood_leaves_no_backlog_and_the_fleet_lands(hostile_flight: HostileInputFlight) -> None:
    """1000 alternating hold/resume for every vehicle, from the operator account, mid-capture:
    every command is acknowledged once; the waiting ones are dropped ``superseded``/``expired``;
    after the flood at most the command then running and the newest (a resume) execute, and then
    nothing; the fleet lands; summary.json counts the drops; exit 0 when captured, else 1."""
    fl = hostile_flight
    r, ids, acks, topic = fl.r, fl.ids, fl.acks, fl.topic
    all_acks = [m for m in fl.msgs if m.topic == f"{topic}/cmd/ack"]
    newest = f"'{ids[-1]}'"
    mark = next(k for k, m in enumerate(all_acks)
                if m.json()["id"] == ids[-1] or newest in str(m.json().get("reason", "")))
    acked_after_flood = {m.json()["id"] for m in all_acks[mark:]}
    ctx = _common(r)
    assert fl.landed, ctx
    s = r.summary
    assert len(all_acks) == FLOOD and set(acks) == set(ids), ctx  # exactly one ack each
    dropped = {i for i, (_, b) in acks.items() if re.match(r"(superseded|expired)", str(b.get("reason", "")))}
    executed = [i for i in ids if i not in dropped]
    after = [i for i in executed if i in acked_after_flood]
    print(f"flood: {len(executed)} executed, {len(dropped)} dropped ({s['mqtt']}); executed after the flood: "
          f"{after}; exit {r.code}, captured {s['captured']}")
    assert dropped, ("the flood never outpaced execution: nothing to supersede", ctx)
    assert len(after) <= 2, (after, ctx)  # the one running when the newest arrived, and the newest
    # the newest command (a resume) is never dropped: it executes (ok, or "not on hold" when the
    # command executed before it was a resume too)
    assert ids[-1] in executed, (acks[ids[-1]][1], ctx)
    assert s["mqtt"]["commands_superseded"] + s["mqtt"]["commands_expired"] == len(dropped), (s["mqtt"], ctx)
    ops = [e for e in s["events"] if e["kind"] == "operator"]
    assert {e["id"] for e in ops} <= set(executed), ctx  # no dropped command reached the fleet
    assert r.code == (0 if s["success"] else 1), ctx
    assert s["captured"] is True and r.code == 0, ctx  # the newest command resumed the capture
