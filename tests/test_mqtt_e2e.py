"""MQTT telemetry and operator commands during real ``swarmgcs start`` flights (docs/telemetry.md, issue 7).

Every flight is the quickstart mission (4 simulated F450s, its own MAVLink port offset, at
tests/conftest.py::SPEED, 3x unless SWARMGCS_E2E_SPEED says otherwise)
with ``[mqtt]`` pointing at a mosquitto started by the fixtures (loopback, password file). A
subscriber (tests/conftest.py::MqttRecorder) connected before the ground station records every
message; the assertions are on what it received and on what the run left (summary.json,
flight.mcap). The complete flight and the killed flight are session fixtures shared with the
flight-log and report tests.

Rates are judged by counting messages, never by timing the code.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from conftest import (
    BAD_COMMANDS,
    COMPLETE_TABLES,
    CONTROL_RATE_HZ,
    N_VEHICLES,
    SPEED,
    STATE_RATE_HZ,
    Broker,
    MqttRecorder,
    RecordedFlight,
    Rx,
    e2e_mission,
    flying,
    needs_mosquitto,
    setpoint_rates_from_log,
    topic_json,
    unique_prefix,
)

from swarmgcs.flightlog import read_flightlog
from swarmgcs.mission import Phase

pytestmark = [pytest.mark.e2e, pytest.mark.network, needs_mosquitto]

STATE_KEYS = {"vehicle", "t_s", "mode", "armed", "pos_enu_m", "vel_enu_m_s", "s", "link_age_s", "battery",
              "mission_state"}


def _mqtt(flight: RecordedFlight) -> RecordedFlight:
    if flight.prefix is None:
        pytest.skip("flown without a broker")
    return flight


def _states(flight: RecordedFlight, vid: int) -> list[Rx]:
    return flight.on(f"vehicle/{vid}/state")


# --------------------------------------------------------------------------- (a) rates, events
@pytest.mark.timeout(240)
def test_state_messages_arrive_per_vehicle_at_state_rate(quickstart_flight: RecordedFlight) -> None:
    """Each vehicle's state arrives at state_rate_hz (counted over its whole stream), none dropped."""
    fl = _mqtt(quickstart_flight)
    assert fl.summary is not None and fl.summary["mqtt"]["dropped"] == 0, fl.summary
    counts = {}
    for vid in range(N_VEHICLES):
        states = _states(fl, vid)
        assert len(states) > 50, (vid, len(states))
        span_s = states[-1].rx_s - states[0].rx_s  # wall seconds: the rate limit runs on the wall clock
        expected = STATE_RATE_HZ * span_s + 1
        counts[vid] = (len(states), round(expected, 1))
        # at most the rate (the limiter never bursts), at least 80 % of it (event-loop stalls on a shared VM)
        assert 0.8 * expected <= len(states) <= 1.02 * expected + 1, (vid, len(states), expected)
        bodies = [m.json() for m in states]
        assert all(isinstance(b, dict) and b.keys() >= STATE_KEYS and b["vehicle"] == vid for b in bodies)
        assert all(len(b["pos_enu_m"]) == 3 for b in bodies)
        sim_t = [b["t_s"] for b in bodies]
        assert sim_t == sorted(sim_t)
        phases = [b["mission_state"] for b in bodies]
        # the stream starts when the broker connection is up, concurrently with the links (the flight
        # never waits for MQTT): before the capture, then through the mission's phases in their order
        order = [p.value for p in Phase]
        assert order.index(phases[0]) < order.index("CAPTURE") and "CAPTURE" in phases, phases[:3]
        ranks = [order.index(p) for p in phases]
        assert ranks == sorted(ranks), sorted(set(phases), key=phases.index)
        assert not any(m.retain for m in states)  # states are never retained (docs/telemetry.md)
    print(f"state messages per vehicle (received, expected at {STATE_RATE_HZ:g} Hz): {counts}")


@pytest.mark.timeout(240)
def test_every_event_of_the_run_arrives(quickstart_flight: RecordedFlight) -> None:
    """The events on MQTT are exactly the run's events (summary.json), in order."""
    fl = _mqtt(quickstart_flight)
    assert fl.summary is not None
    def content(e: dict[str, Any]) -> dict[str, Any]:  # without the timestamps (their clock is a separate test)
        return {k: v for k, v in e.items() if k not in ("t_s", "sim_t_s")}

    expected = [content(e) for e in fl.summary["events"]]
    assert len(expected) < 500  # the summary keeps the last 500: here it holds them all
    got = [content(m.json()) for m in fl.on("events")]
    assert got == expected
    kinds = {e["kind"] for e in got}
    assert {"phase", "capture_started", "capture_over", "operator"} <= kinds, kinds
    phase_events = sum(1 for e in got if e["kind"] == "phase")
    assert phase_events >= N_VEHICLES * 8  # WAIT_LINK ... DONE for every vehicle


@pytest.mark.timeout(240)
def test_state_and_event_timestamps_are_unix_time(quickstart_flight: RecordedFlight) -> None:
    """docs/telemetry.md: "``t_s`` is Unix time (s) at the ground station", on every topic.

    The status messages carry it (Telemetry stamps ``time.time()``); states and events must too,
    or a dashboard cannot put them on one time axis with the status and the acks.
    """
    fl = _mqtt(quickstart_flight)
    unix = [m.json()["t_s"] for m in fl.on("status") if m.json().get("t_s") is not None]
    lo, hi = min(unix) - 10.0, max(unix) + 10.0  # the flight's span in Unix time, with margin
    wrong = {}
    for rel in ("events", *(f"vehicle/{v}/state" for v in range(N_VEHICLES))):
        bad = [m.json()["t_s"] for m in fl.on(rel) if not lo <= m.json()["t_s"] <= hi]
        if bad:
            wrong[rel] = (len(bad), bad[:3])
    assert not wrong, f"t_s not Unix time (flight spans {lo:.0f}..{hi:.0f}): {wrong}"


@pytest.mark.timeout(240)
def test_status_retained_online_during_flight_offline_on_clean_exit(quickstart_flight: RecordedFlight) -> None:
    fl = _mqtt(quickstart_flight)
    statuses = [m.json() for m in fl.on("status")]
    assert statuses[0]["state"] == "online" and statuses[0]["mission"] == "quickstart"
    assert statuses[0]["vehicles"] == N_VEHICLES
    online = [s for s in statuses if s["state"] == "online"]
    span_s = fl.on("status")[-1].rx_s - fl.on("status")[0].rx_s
    assert len(online) >= int(span_s / 5.0)  # on connect, then refreshed every 5 s
    stats_keys = {"published", "dropped", "reconnects", "commands_accepted", "commands_rejected"}
    assert online[-1]["stats"].keys() >= stats_keys
    # a subscriber that joined mid-capture got the retained "online" at once
    assert fl.late_status is not None and fl.late_status.retain
    assert fl.late_status.json()["state"] == "online"
    assert statuses[-1]["state"] == "offline" and statuses[-1]["reason"] == "shutdown"


@pytest.mark.timeout(240)
def test_status_flips_offline_via_last_will_when_gcs_is_sigkilled(killed_flight: RecordedFlight) -> None:
    fl = _mqtt(killed_flight)
    before = [m for m in fl.on("status") if fl.offline_after_kill is None or m.rx_s < fl.offline_after_kill.rx_s]
    assert before and all(m.json()["state"] == "online" for m in before)
    assert fl.offline_after_kill is not None, "no offline status after the SIGKILL"
    will = fl.offline_after_kill.json()
    assert will == {"state": "offline", "reason": "connection lost", "mission": "quickstart", "t_s": None}
    # the broker notices the closed socket at once; at worst 1.5 x keepalive (10 s)
    assert fl.kill_to_offline_s is not None and fl.kill_to_offline_s < 15.0 + 1.0, fl.kill_to_offline_s
    # and it is retained: a dashboard that joins after the crash sees the ground station is gone
    assert fl.retained_after_kill is not None and fl.retained_after_kill.retain
    assert fl.retained_after_kill.json()["state"] == "offline"


# ------------------------------------------------------------------------ (d) bad commands
@pytest.mark.timeout(240)
@pytest.mark.parametrize(("label", "ack_id", "reason"), [(c[0], c[2], c[4]) for c in BAD_COMMANDS],
                         ids=[c[0] for c in BAD_COMMANDS])
def test_malformed_or_unknown_command_mid_flight_rejected_with_reason(
    quickstart_flight: RecordedFlight, label: str, ack_id: str | None, reason: str
) -> None:
    fl = _mqtt(quickstart_flight)
    ack = fl.acks.get(label)
    assert ack is not None, f"no ack on cmd/ack for {label}"
    body = ack.json()
    assert body["id"] == ack_id and body["ok"] is False
    assert reason in body["reason"], body["reason"]


@pytest.mark.timeout(240)
def test_rejected_commands_did_not_touch_the_flight(quickstart_flight: RecordedFlight) -> None:
    fl = _mqtt(quickstart_flight)
    assert fl.summary is not None
    assert all(v["final_phase"] == "DONE" and v["error"] is None for v in fl.summary["vehicles"].values())
    ops = [e for e in fl.summary["events"] if e["kind"] == "operator"]
    assert [(e["id"], e["ok"]) for e in ops] == [("e2e-resume0", False)]  # only the valid one reached the mission
    phases = [e for e in fl.summary["events"] if e["kind"] == "phase" and e.get("to") == "HOLD"]
    assert not phases


# --------------------------------------------------------------------- (c) land, hold, resume
def _cmd(rec: MqttRecorder, topic: str, cmd_id: str, action: str, vehicles: Any, timeout_s: float = 15.0) -> Any:
    """Publish a command and wait for its ack; the ack body."""
    mark = rec.count()
    rec.publish(f"{topic}/cmd", json.dumps({"id": cmd_id, "action": action, "vehicles": vehicles}))
    ack = rec.wait_for(topic_json(f"{topic}/cmd/ack", lambda b: b.get("id") == cmd_id), timeout_s, since=mark)
    assert ack is not None, f"no ack for {cmd_id} within {timeout_s} s"
    return ack.json()


def _latest_state(rec: MqttRecorder, topic: str, vid: int) -> dict[str, Any]:
    t = f"{topic}/vehicle/{vid}/state"
    for m in reversed(rec.snapshot()):
        if m.topic == t:
            body = m.json()
            assert isinstance(body, dict)
            return body
    raise AssertionError(f"no state of vehicle {vid} yet")


def _phase_times(events: list[dict[str, Any]], vid: int, to: str) -> list[float]:
    return [float(e["t_s"]) for e in events if e["kind"] == "phase" and e["vehicle"] == vid and e["to"] == to]


def _setpoints_between(run_dir: Path, vid: int, first: Callable[[dict[str, Any]], bool],
                       then: Callable[[dict[str, Any]], bool] | None = None) -> int:
    """How many of vehicle ``vid``'s capture setpoints flight.mcap holds after the first event
    matching ``first`` and before the next one matching ``then`` (None: to the end), in the order
    the ground station wrote them (one queue, one writer thread: file order is write order).

    Judged on that order, not on the records' times: the events' ``t_s`` are rounded to 1 ms and the
    run clock stands still while it waits for a slow simulator, so a setpoint sent just after an
    event can carry a time a fraction of a millisecond before the event's."""
    import msgspec

    from swarmgcs.flightlog import FlightLogReader

    dec = msgspec.json.Decoder(dict[str, Any])
    state, n = 0, 0
    for m in FlightLogReader(run_dir / "flight.mcap").messages({"/events", f"/vehicle/{vid}/setpoint"}):
        if m.topic == "/events":
            ev = dec.decode(m.data)
            if state == 0 and first(ev):
                state = 1
            elif state == 1 and then is not None and then(ev):
                state = 2
        elif state == 1:
            n += 1
    assert state == (1 if then is None else 2), f"the events bounding vehicle {vid}'s window are not in flight.mcap"
    return n


def _phase_to(vid: int, to: str) -> Callable[[dict[str, Any]], bool]:
    return lambda e: e.get("kind") == "phase" and e.get("vehicle") == vid and e.get("to") == to


def _z_at(log: dict[str, list[tuple[float, dict[str, Any]]]], topic: str, t_s: float) -> float:
    """z of the last record of ``topic`` at or before ``t_s``."""
    before = [m for t, m in log[topic] if t <= t_s]
    assert before, (topic, t_s)
    return float(before[-1]["pos_enu_m"][2])


@dataclass
class OperatorFlight:
    """What the operator saw and got during the land / hold / resume flight."""

    acks: dict[str, dict[str, Any]]  # command id -> its ack
    held: dict[str, Any]  # uav2's first state in HOLD
    resumed: dict[str, Any]  # uav2's first state back in CAPTURE
    landed: dict[str, Any]  # uav1's first state in DONE
    others_when_landed: dict[int, dict[str, Any]]  # the latest state of 0, 2, 3 at that moment
    code: int
    summary: dict[str, Any]
    run_dir: Path


@pytest.fixture(scope="module")
def operator_flight(broker: Broker, tmp_path_factory: pytest.TempPathFactory) -> OperatorFlight:
    """Quickstart; a few seconds into the capture: land [1], hold [2], hold [1] (refused:
    landing), resume [2]; then the capture goes on to --duration 20 and every vehicle lands."""
    tmp = tmp_path_factory.mktemp("operator-flight")
    prefix = unique_prefix()
    topic = f"{prefix}/quickstart"
    # a long settle hold keeps the capture going through the whole script (it ends at --duration)
    mission = e2e_mission(tmp / "mission.toml", mqtt=broker.config(topic_prefix=prefix),
                          control={"settle_hold_s": 60.0, "duration_s": 120.0})
    acks: dict[str, dict[str, Any]] = {}
    with MqttRecorder(broker.port, f"{prefix}/#") as rec, flying(mission, tmp / "runs", "--duration", "20") as fl:
        fl.wait_simulator()
        started = rec.wait_for(topic_json(f"{topic}/events", lambda b: b.get("kind") == "capture_started"), 60.0)
        assert started is not None, fl.child.tail()
        t_cap = float(started.json()["t_s"])
        assert rec.wait_for(topic_json(f"{topic}/vehicle/0/state", lambda b: b["t_s"] >= t_cap + 2.0), 20.0)

        acks["op-land-1"] = _cmd(rec, topic, "op-land-1", "land", [1])
        acks["op-hold-2"] = _cmd(rec, topic, "op-hold-2", "hold", [2])
        held = rec.wait_for(topic_json(f"{topic}/vehicle/2/state",
                                       lambda b: b["mission_state"] == "HOLD" and b["mode"] == "Hold"), 10.0)
        assert held is not None, _latest_state(rec, topic, 2)
        # holding for 2 sim-seconds (its state stream is the clock)
        t_held = float(held.json()["t_s"])
        assert rec.wait_for(topic_json(f"{topic}/vehicle/2/state", lambda b: b["t_s"] >= t_held + 2.0), 10.0)
        acks["op-hold-1"] = _cmd(rec, topic, "op-hold-1", "hold", [1])  # uav1 is landing
        acks["op-resume-2"] = _cmd(rec, topic, "op-resume-2", "resume", [2])
        back = rec.wait_for(topic_json(f"{topic}/vehicle/2/state",
                                       lambda b: b["mission_state"] == "CAPTURE" and b["mode"] == "Offboard"), 10.0)
        assert back is not None, _latest_state(rec, topic, 2)

        done = rec.wait_for(topic_json(f"{topic}/vehicle/1/state", lambda b: b["mission_state"] == "DONE"), 30.0)
        assert done is not None, _latest_state(rec, topic, 1)
        others = {vid: _latest_state(rec, topic, vid) for vid in (0, 2, 3)}
        code, summary = fl.finish(90.0)
    return OperatorFlight(acks, held.json(), back.json(), done.json(), others, code, summary, fl.run_dir())


@pytest.mark.timeout(150)
def test_operator_land_lands_one_vehicle_mid_capture_while_the_others_go_on(operator_flight: OperatorFlight) -> None:
    op = operator_flight
    land = op.acks["op-land-1"]
    assert (land["ok"], land["reason"]) == (True, ""), land
    # telemetry: uav1 DONE = landed and disarmed, on the ground; the others capturing, in the air
    assert op.landed["armed"] is False and op.landed["pos_enu_m"][2] < 0.5, op.landed
    for vid, st in op.others_when_landed.items():
        assert st["mission_state"] == "CAPTURE" and st["mode"] == "Offboard" and st["pos_enu_m"][2] > 3.0, (vid, st)
    # summary: uav1 DONE without error, everybody else too (they landed at the end of the mission)
    summary = op.summary
    assert summary["vehicles"]["uav1"]["final_phase"] == "DONE" and summary["vehicles"]["uav1"]["error"] is None
    assert all(v["final_phase"] == "DONE" for v in summary["vehicles"].values()), summary["vehicles"]
    assert op.code == (0 if summary["success"] else 1)
    ops = [(e["id"], e["action"], e["ok"]) for e in summary["events"] if e["kind"] == "operator"]
    assert ops == [("op-land-1", "land", True), ("op-hold-2", "hold", True), ("op-hold-1", "hold", False),
                   ("op-resume-2", "resume", True)]
    # ground truth (flight.mcap): uav1 on the ground when DONE and at the end, the others flying then
    ev = summary["events"]
    t_done1, t_end1 = _phase_times(ev, 1, "DONE")[0], _phase_times(ev, 1, "END")[0]
    log = read_flightlog(op.run_dir / "flight.mcap", topics=lambda t: t.endswith(("/truth", "/setpoint")))
    assert _z_at(log, "/vehicle/1/truth", t_done1) < 0.3
    assert log["/vehicle/1/truth"][-1][1]["pos_enu_m"][2] < 0.3
    for vid in (0, 2, 3):
        assert _z_at(log, f"/vehicle/{vid}/truth", t_done1) > 4.0, vid
    # the capture law stopped for uav1 at its END and went on for the others after uav1 was down
    assert _setpoints_between(op.run_dir, 1, _phase_to(1, "END")) == 0
    assert log["/vehicle/1/setpoint"] and all(t <= t_end1 + 0.001 for t, _ in log["/vehicle/1/setpoint"])
    for vid in (0, 3):
        assert any(t > t_done1 + 1.0 for t, _ in log[f"/vehicle/{vid}/setpoint"]), vid


@pytest.mark.timeout(150)
def test_operator_hold_then_resume(operator_flight: OperatorFlight) -> None:
    op = operator_flight
    assert (op.acks["op-hold-2"]["ok"], op.acks["op-hold-2"]["reason"]) == (True, "")
    assert (op.acks["op-resume-2"]["ok"], op.acks["op-resume-2"]["reason"]) == (True, "")
    assert op.held["mission_state"] == "HOLD" and op.held["mode"] == "Hold" and op.held["armed"]
    assert op.resumed["mission_state"] == "CAPTURE" and op.resumed["mode"] == "Offboard"
    ev = op.summary["events"]
    t_hold2, t_resume2 = _phase_times(ev, 2, "HOLD")[0], _phase_times(ev, 2, "CAPTURE")[-1]
    assert t_resume2 > t_hold2 + 2.0
    log = read_flightlog(op.run_dir / "flight.mcap", topics={"/vehicle/2/setpoint", "/vehicle/2/truth"})
    sp2 = [t for t, _ in log["/vehicle/2/setpoint"]]
    # no capture setpoint while holding
    assert _setpoints_between(op.run_dir, 2, _phase_to(2, "HOLD"), _phase_to(2, "CAPTURE")) == 0
    assert sum(1 for t in sp2 if t > t_resume2) > 0.5 * CONTROL_RATE_HZ * 2.0  # and again after the resume
    assert _z_at(log, "/vehicle/2/truth", t_resume2) > 4.0  # it hovered meanwhile


@pytest.mark.timeout(150)
def test_operator_command_for_a_vehicle_not_capturing_is_refused_with_reason(operator_flight: OperatorFlight) -> None:
    ack = operator_flight.acks["op-hold-1"]
    assert ack["ok"] is False and ack["reason"].startswith("uav1 is "), ack  # "uav1 is END, not capturing"
    assert "not capturing" in ack["reason"]


@pytest.mark.timeout(150)
def test_summary_setpoint_rate_is_the_capture_rate(operator_flight: OperatorFlight) -> None:
    """summary.json ``setpoint_rate_hz`` is the rate the capture law sent setpoints at (docs/telemetry.md).

    uav0 and uav3 captured without interruption from their CAPTURE to the end of the capture, then
    landed: flight.mcap holds one ``/vehicle/<i>/setpoint`` record per setpoint sent.
    """
    from_log = setpoint_rates_from_log(operator_flight.run_dir)
    reported = operator_flight.summary["setpoint_rate_hz"]
    print(f"setpoint rate: summary {reported}, flight.mcap {from_log}")
    for vid in (0, 3):
        assert from_log[vid] >= 0.9 * CONTROL_RATE_HZ, from_log
        assert reported[f"uav{vid}"] == pytest.approx(from_log[vid], rel=0.05), (vid, reported, from_log)


# ------------------------------------------------------------------- (e) broker lost mid-flight
@pytest.mark.timeout(300)
def test_broker_stopped_mid_flight_changes_neither_capture_nor_control_rate(
    quickstart_flight: RecordedFlight, tmp_path: Path
) -> None:
    """The same flight with the broker killed a few seconds into the capture: same outcome, same rate."""
    base = _mqtt(quickstart_flight)
    assert base.summary is not None
    b = Broker(tmp_path / "broker")
    b.start()
    try:
        prefix = unique_prefix()
        topic = f"{prefix}/quickstart"
        mission = e2e_mission(tmp_path / "mission.toml", mqtt=b.config(topic_prefix=prefix,
                                                                       state_rate_hz=STATE_RATE_HZ),
                              **COMPLETE_TABLES)
        with MqttRecorder(b.port, f"{prefix}/#") as rec, flying(mission, tmp_path / "runs") as fl:
            fl.wait_simulator()
            started = rec.wait_for(topic_json(f"{topic}/events", lambda m: m.get("kind") == "capture_started"), 60.0)
            assert started is not None, fl.child.tail()
            t_cap = float(started.json()["t_s"])
            assert rec.wait_for(topic_json(f"{topic}/vehicle/0/state", lambda m: m["t_s"] >= t_cap + 2.0), 20.0)
            b.stop()  # mid-capture, for the rest of the flight
            code, summary = fl.finish(120.0)
    finally:
        b.stop()

    ref = base.summary
    rates = setpoint_rates_from_log(fl.run_dir())
    ref_rates = setpoint_rates_from_log(base.run_dir)
    print(f"broker up: captured {ref['captured']}, settle {ref['settle_time_s']}, violations "
          f"{ref['distancing_violations']}, jitter p99 {ref['loop_jitter_ms_p99']:.1f} ms, setpoints/s {ref_rates}")
    print(f"broker down: captured {summary['captured']}, settle {summary['settle_time_s']}, violations "
          f"{summary['distancing_violations']}, jitter p99 {summary['loop_jitter_ms_p99']:.1f} ms, setpoints/s {rates}")
    # the broker really was gone: states were dropped, never a reconnect
    # states published while the broker was down were dropped or are still queued: never sent
    undelivered = summary["mqtt"]["dropped"] + summary["mqtt"]["queued"]
    assert undelivered > 0 and summary["mqtt"]["connects"] == 1, summary["mqtt"]
    # capture outcome unchanged
    assert ref["captured"] is True and ref["distancing_violations"] == 0, ref
    assert summary["captured"] is True and summary["distancing_violations"] == 0, summary
    assert all(v["final_phase"] == "DONE" for v in summary["vehicles"].values()), summary["vehicles"]
    assert summary["vehicles_lost"] == 0 and code == 0
    # control rate unchanged: every vehicle's capture setpoints per sim-second (from flight.mcap),
    # at least 90 % of the control rate and of the same flight with the broker up
    for vid in range(N_VEHICLES):
        assert rates[vid] >= 0.9 * CONTROL_RATE_HZ, (vid, rates[vid])
        assert rates[vid] >= 0.9 * ref_rates[vid], (vid, rates[vid], ref_rates[vid])
    assert math.isclose(summary["speed"], SPEED)
