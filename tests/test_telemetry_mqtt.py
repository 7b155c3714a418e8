"""swarmgcs.telemetry against a real Mosquitto broker (loopback only, password file, no anonymous).

The broker tests carry ``@pytest.mark.network`` and skip when the ``mosquitto`` binary is absent
(Debian package ``mosquitto``). The queue / rate-limit tests at the bottom need no broker.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiomqtt
import pytest

# The broker (mosquitto on loopback, password file, no anonymous clients) and its session fixture
# ``broker`` live in tests/conftest.py, shared with the end-to-end tests.
from conftest import GCS_USER, PREFIX, Broker, needs_mosquitto

from swarmgcs.config import Mqtt
from swarmgcs.telemetry import OperatorCommand, Telemetry

_counter = iter(range(1_000_000))


def _mission() -> str:
    """A fresh mission name per test, so retained topics never leak between tests."""
    return f"m{os.getpid()}_{next(_counter)}"


async def _recv(
    client: aiomqtt.Client, pred: Callable[[aiomqtt.Message], bool], within_s: float = 5.0
) -> aiomqtt.Message:
    async with asyncio.timeout(within_s):
        async for m in client.messages:
            if pred(m):
                return m
    raise AssertionError("unreachable")


async def _collect_until(
    client: aiomqtt.Client, pred: Callable[[aiomqtt.Message], bool], within_s: float = 10.0
) -> list[tuple[float, aiomqtt.Message]]:
    out: list[tuple[float, aiomqtt.Message]] = []
    async with asyncio.timeout(within_s):
        async for m in client.messages:
            out.append((time.monotonic(), m))
            if pred(m):
                return out
    raise AssertionError("unreachable")


def _json(m: aiomqtt.Message) -> Any:
    assert isinstance(m.payload, bytes | bytearray)
    return json.loads(m.payload)


def _topic_is(t: str) -> Callable[[aiomqtt.Message], bool]:
    return lambda m: m.topic.value == t


# ---------------------------------------------------------------------------------------------
# broker tests
# ---------------------------------------------------------------------------------------------


@pytest.mark.network
@needs_mosquitto
def test_state_and_events_arrive_at_documented_rates(broker: Broker) -> None:
    """States at state_rate_hz per vehicle although published every 50 Hz tick; every event arrives."""
    name = _mission()
    rate_hz, loop_hz, duration_s, vehicles = 10.0, 50.0, 2.0, [0, 1, 2]

    async def main() -> None:
        async with broker.operator() as sub:
            await sub.subscribe(f"{PREFIX}/{name}/#", qos=1)
            async with (
                Telemetry(broker.config(state_rate_hz=rate_hz), name, vehicles) as tm,
                asyncio.TaskGroup() as tg,
            ):
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                # the subscriber timestamps messages as they arrive, concurrently with the loop
                rx = tg.create_task(
                    _collect_until(sub, lambda m: m.topic.value.endswith("/events") and _json(m)["kind"] == "done"),
                    name="test.subscriber",
                )
                loop = asyncio.get_running_loop()
                t0 = loop.time()
                k = 0
                while (t := loop.time()) < t0 + duration_s:
                    for v in vehicles:
                        tm.publish_state(
                            v,
                            {"mode": "OFFBOARD", "armed": True, "pos_enu_m": [v, 0.0, 10.0], "s": 1.1, "tick": k},
                        )
                    if k % 10 == 0:
                        tm.publish_event({"kind": "tick", "n": k // 10})
                    k += 1
                    await asyncio.sleep(max(0.0, t0 + k / loop_hz - t))
                tm.publish_event({"kind": "done"})
                got = await rx
                assert tm.stats.dropped == 0
                assert tm.stats.rate_limited > 0

        states: dict[int, list[float]] = {v: [] for v in vehicles}
        events = []
        for t_rx, m in got:
            if "/vehicle/" in m.topic.value:
                body = _json(m)
                assert m.topic.value == f"{PREFIX}/{name}/vehicle/{body['vehicle']}/state"
                assert body["mode"] == "OFFBOARD" and body["pos_enu_m"][0] == body["vehicle"]
                assert isinstance(body["t_s"], float)
                states[body["vehicle"]].append(t_rx)
            elif m.topic.value.endswith("/events"):
                events.append(_json(m))
        expected = duration_s * rate_hz  # 20 per vehicle
        for v, ts in states.items():
            assert expected - 2 <= len(ts) <= expected + 1, (v, len(ts))
            gaps = sorted(b - a for a, b in itertools.pairwise(ts))
            median_gap = gaps[len(gaps) // 2]
            assert 0.7 / rate_hz < median_gap < 1.3 / rate_hz, (v, median_gap)
        ticks = [e["n"] for e in events if e["kind"] == "tick"]
        assert ticks == list(range(len(ticks))) and len(ticks) == int(duration_s * loop_hz / 10)

    asyncio.run(main())


_HOLDER = r"""
import asyncio, sys
from swarmgcs.config import Mqtt
from swarmgcs.telemetry import Telemetry

async def main() -> None:
    cfg = Mqtt.model_validate_json(sys.argv[1])
    async with Telemetry(cfg, sys.argv[2], [0, 1]) as tm:
        async with asyncio.timeout(20):
            await tm.wait_connected()
        print("connected", flush=True)
        await asyncio.sleep(60)

asyncio.run(main())
"""


@pytest.mark.network
@needs_mosquitto
def test_status_flips_offline_via_last_will_on_sigkill(broker: Broker) -> None:
    name = _mission()
    status = f"{PREFIX}/{name}/status"
    cfg = broker.config()

    async def main() -> None:
        async with broker.operator() as sub:
            await sub.subscribe(status, qos=1)
            proc = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                _HOLDER,
                cfg.model_dump_json(),
                name,
                stdout=asyncio.subprocess.DEVNULL,
                stderr=asyncio.subprocess.PIPE,
            )
            try:
                m = await _recv(sub, lambda m: _json(m)["state"] == "online", within_s=30)
                assert _json(m)["mission"] == name
                assert proc.returncode is None  # still running: the kill below is what ends it
                proc.send_signal(signal.SIGKILL)
                m = await _recv(sub, lambda m: _json(m)["state"] == "offline", within_s=10)
                assert _json(m)["reason"] == "connection lost"
            finally:
                if proc.returncode is None:
                    proc.kill()
                async with asyncio.timeout(10):
                    _, err = await proc.communicate()
            # -SIGKILL, or 255 when asyncio's child watcher lost the status under heavy load
            assert proc.returncode != 0, err.decode()
        # the offline status is retained: a late subscriber sees it
        async with broker.operator() as late:
            await late.subscribe(status, qos=1)
            m = await _recv(late, lambda m: True)
            assert m.retain and _json(m)["state"] == "offline"

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
def test_clean_exit_publishes_retained_offline(broker: Broker) -> None:
    name = _mission()
    status = f"{PREFIX}/{name}/status"

    async def main() -> None:
        async with Telemetry(broker.config(), name, [0]) as tm:
            async with asyncio.timeout(5):
                await tm.wait_connected()
        async with broker.operator() as late:
            await late.subscribe(status, qos=1)
            m = await _recv(late, lambda m: True)
            assert m.retain
            assert _json(m)["state"] == "offline" and _json(m)["reason"] == "shutdown"

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
@pytest.mark.parametrize(
    ("username", "password"),
    [(None, None), (GCS_USER, "wrong"), ("nobody", "x")],
    ids=["anonymous", "wrong-password", "unknown-user"],
)
def test_unauthenticated_client_is_refused(broker: Broker, username: str | None, password: str | None) -> None:
    async def main() -> None:
        with pytest.raises(aiomqtt.MqttError) as err:
            async with aiomqtt.Client("127.0.0.1", broker.port, username=username, password=password, timeout=5):
                pass
        assert "authori" in str(err.value).lower()

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
def test_telemetry_with_bad_credentials_keeps_retrying_without_raising(broker: Broker) -> None:
    async def main() -> None:
        cfg = broker.config(password="wrong")
        async with Telemetry(cfg, _mission(), [0], backoff_initial_s=0.02, backoff_max_s=0.05) as tm:
            async with asyncio.timeout(5):
                while tm.stats.connect_failures < 3:  # no event to await: poll the counter
                    tm.publish_state(0, {"mode": "HOLD"})
                    await asyncio.sleep(0.01)
            assert not tm.connected
            assert "authori" in (tm.stats.last_error or "").lower()

    asyncio.run(main())


_BAD_COMMANDS: list[tuple[bytes, str | None, str]] = [
    (b"land now", None, "malformed JSON"),
    (b"[1, 2]", None, "JSON object"),
    (json.dumps({"action": "land", "vehicles": "all"}).encode(), None, "'id'"),
    (json.dumps({"id": "", "action": "land", "vehicles": "all"}).encode(), None, "'id'"),
    (json.dumps({"id": "c1", "action": "fly", "vehicles": "all"}).encode(), "c1", "$.action"),
    (json.dumps({"id": "c2", "action": "land", "vehicles": [7, 1]}).encode(), "c2", "unknown vehicle ids [7]"),
    (json.dumps({"id": "c3", "action": "land", "vehicles": []}).encode(), "c3", "non-empty"),
    (json.dumps({"id": "c4", "action": "land", "vehicles": "all", "x": 1}).encode(), "c4", "unknown field"),
    (json.dumps({"id": "c5", "action": "land", "vehicles": [True]}).encode(), "c5", "Expected `int`"),
    (json.dumps({"id": "c6", "action": "land"}).encode(), "c6", "missing required field"),
    (json.dumps({"id": "c7", "action": "land", "vehicles": "some"}).encode(), "c7", "$.vehicles"),
    (b'{"id": "c8", "action": "land", "vehicles": "all", "pad": "' + b"x" * 5000 + b'"}', None, "too large"),
]


@pytest.mark.network
@needs_mosquitto
@pytest.mark.parametrize(
    ("payload", "ack_id", "reason"),
    _BAD_COMMANDS,
    ids=[
        "not-json",
        "not-object",
        "no-id",
        "empty-id",
        "unknown-action",
        "unknown-vehicle",
        "empty-vehicles",
        "unknown-field",
        "bool-vehicle",
        "missing-vehicles",
        "bad-vehicles-word",
        "too-large",
    ],
)
def test_malformed_or_unknown_command_rejected_with_reason(
    broker: Broker, payload: bytes, ack_id: str | None, reason: str
) -> None:
    name = _mission()

    async def main() -> None:
        async with broker.operator() as op:
            await op.subscribe(f"{PREFIX}/{name}/cmd/ack", qos=1)
            async with Telemetry(broker.config(), name, [0, 1, 2]) as tm:
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                await op.publish(f"{PREFIX}/{name}/cmd", payload, qos=1)
                ack = _json(await _recv(op, lambda m: True))
                assert ack["ok"] is False
                assert ack["id"] == ack_id
                assert reason in ack["reason"], ack["reason"]
                assert tm.commands.empty()
                assert tm.stats.commands_rejected == 1

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
def test_retained_and_duplicate_commands_rejected(broker: Broker) -> None:
    name = _mission()
    cmd_topic = f"{PREFIX}/{name}/cmd"

    async def main() -> None:
        async with broker.operator() as op:
            await op.subscribe(f"{PREFIX}/{name}/cmd/ack", qos=1)
            # a retained "land" left on the broker must not land a ground station that starts later
            await op.publish(
                cmd_topic, json.dumps({"id": "r1", "action": "land", "vehicles": "all"}), qos=1, retain=True
            )
            async with Telemetry(broker.config(), name, [0, 1]) as tm:
                ack = _json(await _recv(op, lambda m: True))
                assert ack["id"] == "r1" and not ack["ok"] and "retained" in ack["reason"]
                valid = json.dumps({"id": "d1", "action": "hold", "vehicles": [0]})
                await op.publish(cmd_topic, valid, qos=1)
                cmd = await asyncio.wait_for(tm.commands.get(), 5)
                assert cmd.id == "d1"
                await op.publish(cmd_topic, valid, qos=1)
                ack = _json(await _recv(op, lambda m: True))
                assert ack["id"] == "d1" and not ack["ok"] and "duplicate" in ack["reason"]
                assert tm.ack("d1", True, "holding")
                ack = _json(await _recv(op, lambda m: True))
                assert ack == {"id": "d1", "ok": True, "reason": "holding", "t_s": ack["t_s"]}
            await op.publish(cmd_topic, b"", qos=1, retain=True)  # clear the retained command

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
def test_valid_command_delivered_and_acked(broker: Broker) -> None:
    name = _mission()

    async def main() -> None:
        async with broker.operator() as op:
            await op.subscribe(f"{PREFIX}/{name}/cmd/ack", qos=1)
            async with Telemetry(broker.config(), name, [0, 1, 2, 3]) as tm:
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                await op.publish(
                    f"{PREFIX}/{name}/cmd", json.dumps({"id": "L1", "action": "land", "vehicles": [2, 1, 2]}), qos=1
                )
                cmd = await asyncio.wait_for(tm.commands.get(), 5)
                assert isinstance(cmd, OperatorCommand)
                assert (cmd.id, cmd.action, cmd.vehicles, cmd.all_vehicles) == ("L1", "land", (1, 2), False)
                assert tm.ack("L1", True, "landing 2 vehicles")
                assert not tm.ack("L1", True)  # acked once only
                ack = _json(await _recv(op, lambda m: True))
                assert (ack["id"], ack["ok"], ack["reason"]) == ("L1", True, "landing 2 vehicles")

                await op.publish(
                    f"{PREFIX}/{name}/cmd", json.dumps({"id": "A1", "action": "resume", "vehicles": "all"})
                )
                cmd = await asyncio.wait_for(tm.commands.get(), 5)
                assert (cmd.action, cmd.vehicles, cmd.all_vehicles) == ("resume", (0, 1, 2, 3), True)
                tm.ack("A1", False, "not holding")
                ack = _json(await _recv(op, lambda m: True))
                assert (ack["id"], ack["ok"], ack["reason"]) == ("A1", False, "not holding")
                assert tm.stats.commands_accepted == 2 and tm.stats.commands_rejected == 0

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
def test_broker_outage_never_blocks_and_publishing_resumes(tmp_path: Path) -> None:
    b = Broker(tmp_path / "own-broker")
    b.start()
    name = _mission()
    vehicles = list(range(5))
    clock = [0.0]
    max_call_s = 0.0

    def tick(tm: Telemetry, n: int) -> None:
        nonlocal max_call_s
        for _ in range(n):
            clock[0] += 0.02
            for v in vehicles:
                t = time.perf_counter()
                tm.publish_state(v, {"mode": "OFFBOARD", "pos_enu_m": [1.0, 2.0, 3.0]})
                max_call_s = max(max_call_s, time.perf_counter() - t)

    async def main() -> None:
        cfg = b.config(queue_size=50, state_rate_hz=50.0)
        try:
            async with Telemetry(
                cfg, name, vehicles, backoff_initial_s=0.05, backoff_max_s=0.3, clock=lambda: clock[0]
            ) as tm:
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                async with b.operator() as sub:
                    await sub.subscribe(f"{PREFIX}/{name}/vehicle/+/state")
                    tick(tm, 1)
                    await _recv(sub, lambda m: True)
                b.stop()
                async with asyncio.timeout(5):
                    while tm.connected:  # noqa: ASYNC110 - Telemetry offers no "link lost" event
                        await asyncio.sleep(0.01)
                dropped_before = tm.stats.dropped_states
                for _ in range(20):  # keep "flying" while the broker is down
                    tick(tm, 5)
                    tm.publish_event({"kind": "tick"})
                    await asyncio.sleep(0.01)
                st = tm.stats
                assert not st.connected
                assert st.dropped_states > dropped_before
                assert st.queued <= cfg.queue_size
                b.start()  # same port
                async with asyncio.timeout(15):
                    await tm.wait_connected()
                async with b.operator() as sub:
                    await sub.subscribe(f"{PREFIX}/{name}/#", qos=1)
                    tm.publish_event({"kind": "back"})
                    tick(tm, 2)
                    await _recv(sub, lambda m: m.topic.value.endswith("/events") and _json(m)["kind"] == "back")
                    await _recv(sub, lambda m: "/vehicle/" in m.topic.value)
                assert tm.stats.reconnects >= 1
                assert tm.stats.dropped_events == 0  # events were preferred over states
        finally:
            b.stop()
        print(f"max publish_state call during outage: {max_call_s * 1e6:.1f} us")

    asyncio.run(main())


# ---------------------------------------------------------------------------------------------
# no broker: rate limit and drop policy (fake clock)
# ---------------------------------------------------------------------------------------------


def _offline(queue_size: int = 1000, rate_hz: float = 5.0) -> tuple[Telemetry, list[float]]:
    clock = [100.0]
    cfg = Mqtt(host="127.0.0.1", port=1, state_rate_hz=rate_hz, queue_size=queue_size)
    return Telemetry(cfg, "unit", [0, 1], clock=lambda: clock[0]), clock


def test_state_rate_limit_keeps_the_average_rate_under_jitter() -> None:
    tm, clock = _offline(rate_hz=5.0)
    accepted = 0
    for k in range(500):  # 10 s of a 50 Hz loop whose ticks jitter by ±3 ms
        clock[0] = 100.0 + k * 0.02 + (0.003 if k % 2 else -0.003)
        due = tm.state_due(0)
        ok = tm.publish_state(0, {"k": k})
        assert ok == due
        accepted += ok
    assert accepted == 50
    assert tm.stats.rate_limited == 450
    clock[0] += 60.0  # after a long gap the schedule restarts instead of bursting
    assert tm.publish_state(0, {})
    assert not tm.publish_state(0, {})


def test_full_queue_drops_oldest_state_first_and_keeps_events() -> None:
    tm, clock = _offline(queue_size=10, rate_hz=50.0)
    for k in range(8):
        clock[0] += 1.0
        assert tm.publish_state(0, {"k": k})
    for k in range(5):
        assert tm.publish_event({"kind": "e", "n": k})
    st = tm.stats
    assert (st.queued, st.dropped_states, st.dropped_events) == (10, 3, 0)
    for k in range(10):  # only events left: the oldest event goes
        tm.publish_event({"kind": "f", "n": k})
    st = tm.stats
    assert st.queued == 10 and st.dropped_states == 8 and st.dropped_events == 5
    clock[0] += 1.0
    assert not tm.publish_state(1, {})  # a state cannot displace an event
    assert tm.stats.dropped_states == 9


def test_unencodable_payload_is_counted_not_raised() -> None:
    tm, _ = _offline()
    assert not tm.publish_event({"obj": object()})
    assert tm.stats.encode_errors == 1
    import numpy as np

    assert tm.publish_event({"pos_enu_m": np.array([1.0, 2.0, 3.0]), "s": np.float64(1.2)})


# ---------------------------------------------------------------------------------------------
# command expiry and superseded hold/resume (real broker, fake clock for the ages)
# ---------------------------------------------------------------------------------------------


def _cmd(cid: str, action: str, vehicles: Any = "all", **kw: Any) -> str:
    return json.dumps({"id": cid, "action": action, "vehicles": vehicles, **kw})


async def _handled(op: aiomqtt.Client, topic: str, sync_id: str) -> list[Any]:
    """Publish an invalid command and wait for its rejection: commands are handled in order, so
    every command published before it has been handled. Returns the acks that came before it."""
    await op.publish(topic, json.dumps({"id": sync_id}), qos=1)
    acks = [_json(m) for _, m in await _collect_until(op, lambda m: _json(m)["id"] == sync_id)]
    return acks[:-1]


@pytest.mark.network
@needs_mosquitto
def test_commands_expire_with_expires_s_or_the_default_max_age(broker: Broker) -> None:
    """A command still waiting after its ``expires_s`` (or the default max age) is never handed
    to the supervisor: its ack says ``expired``; fresh commands behind it are delivered."""
    name = _mission()
    clock = [1000.0]

    async def main() -> None:
        async with broker.operator() as op:
            await op.subscribe(f"{PREFIX}/{name}/cmd/ack", qos=1)
            async with Telemetry(broker.config(), name, [0, 1], clock=lambda: clock[0],
                                 command_max_age_s=5.0) as tm:
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                topic = f"{PREFIX}/{name}/cmd"
                await op.publish(topic, _cmd("e1", "land", [0], expires_s=2.0), qos=1)
                await op.publish(topic, _cmd("e2", "land", [1]), qos=1)  # default: 5 s
                assert await _handled(op, topic, "sync-1") == [] and tm.commands.qsize() == 2
                clock[0] += 3.0  # e1 is now 3 s old (> 2 s), e2 within its 5 s
                await op.publish(topic, _cmd("e3", "hold", [0], expires_s=60.0), qos=1)
                cmd = await asyncio.wait_for(tm.commands.get(), 5)
                assert cmd.id == "e2"
                ack = _json(await _recv(op, lambda m: True))
                assert (ack["id"], ack["ok"]) == ("e1", False) and ack["reason"].startswith("expired"), ack
                assert "3.0 s" in ack["reason"] and "2 s" in ack["reason"]
                tm.ack("e2", True, "landing")
                clock[0] += 10.0  # e3 (60 s) survives what the default would not
                cmd = await asyncio.wait_for(tm.commands.get(), 5)
                assert (cmd.id, cmd.max_age_s) == ("e3", 60.0)
                tm.ack("e3", True, "holding")
                acks = [_json(m) for _, m in await _collect_until(op, lambda m: _json(m)["id"] == "e3")]
                assert [a["id"] for a in acks] == ["e2", "e3"]
                st = tm.stats
                assert (st.commands_accepted, st.commands_expired, st.commands_superseded) == (3, 1, 0)
                assert st.commands_rejected == 1  # the sync command

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
@pytest.mark.parametrize("expires", [0, -1.0, 1e9, "soon", [1.0]])
def test_invalid_expires_s_rejected(broker: Broker, expires: Any) -> None:
    name = _mission()

    async def main() -> None:
        async with broker.operator() as op:
            await op.subscribe(f"{PREFIX}/{name}/cmd/ack", qos=1)
            async with Telemetry(broker.config(), name, [0]) as tm:
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                await op.publish(f"{PREFIX}/{name}/cmd", _cmd("x1", "hold", expires_s=expires), qos=1)
                ack = _json(await _recv(op, lambda m: True))
                assert (ack["id"], ack["ok"]) == ("x1", False) and "expires_s" in ack["reason"], ack
                assert tm.commands.empty() and tm.stats.commands_rejected == 1

    asyncio.run(main())


@pytest.mark.network
@needs_mosquitto
def test_flood_of_hold_resume_leaves_one_to_execute(broker: Broker) -> None:
    """1000 alternating hold/resume commands for the whole fleet while the supervisor is busy:
    each new one supersedes the waiting one (its ack says so), so when the flood stops one
    command is left to execute — the last — not a backlog of 1000; a waiting ``land`` is kept."""
    name = _mission()

    async def main() -> None:
        async with broker.operator() as op:
            await op.subscribe(f"{PREFIX}/{name}/cmd/ack", qos=1)
            async with Telemetry(broker.config(), name, [0, 1, 2, 3]) as tm:
                async with asyncio.timeout(5):
                    await tm.wait_connected()
                topic = f"{PREFIX}/{name}/cmd"
                await op.publish(topic, _cmd("land-2", "land", [2]), qos=1)
                for k in range(1000):
                    await op.publish(topic, _cmd(f"f{k}", "hold" if k % 2 == 0 else "resume"), qos=1)
                acks = await _collect_until(op, lambda m: _json(m)["id"] == "f998", within_s=60.0)
                bodies = [_json(m) for _, m in acks]
                assert [b["id"] for b in bodies] == [f"f{k}" for k in range(999)]
                assert all(not b["ok"] and b["reason"].startswith("superseded by") for b in bodies)
                assert bodies[0]["reason"].startswith("superseded by 'f1' (resume)")
                # what is left for the supervisor: the land, then the last resume
                assert tm.commands.qsize() == 2
                first = await asyncio.wait_for(tm.commands.get(), 5)
                last = await asyncio.wait_for(tm.commands.get(), 5)
                assert (first.id, first.action) == ("land-2", "land")
                assert (last.id, last.action) == ("f999", "resume")
                assert tm.commands.empty()
                st = tm.stats
                assert (st.commands_accepted, st.commands_superseded, st.commands_rejected) == (1001, 999, 0)
                # a hold for one vehicle does not supersede a waiting hold for the fleet
                await op.publish(topic, _cmd("h-all", "hold"), qos=1)
                await op.publish(topic, _cmd("h-0", "hold", [0]), qos=1)
                assert await _handled(op, topic, "sync-2") == [] and tm.commands.qsize() == 2
                assert [(await tm.commands.get()).id for _ in range(2)] == ["h-all", "h-0"]

    asyncio.run(main())


def test_commands_still_waiting_when_the_fleet_stops_each_get_one_ack() -> None:
    """CommandQueue.drain: what the operator loop calls as it stops; every waiting command is
    answered once (not counted as superseded or expired), the queue is left empty."""
    from swarmgcs.telemetry import CommandQueue, OperatorCommand

    dropped: list[tuple[str, str]] = []
    q = CommandQueue(10, lambda c, why: dropped.append((c.id, why)), clock=lambda: 0.0)
    for i, action in enumerate(("land", "hold")):
        q.put_nowait(OperatorCommand(f"c{i}", action, (i,), False, 0.0))  # type: ignore[arg-type]
    assert q.drain("not executed: stopping") == 2
    assert dropped == [("c0", "not executed: stopping"), ("c1", "not executed: stopping")]
    assert q.empty() and q.drain("again") == 0
